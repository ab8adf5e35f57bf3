"""The one place `harness` calls `reports`: a study's tables and figures, Fig. 6 from its latents, the
published results record `harness reproduce` reruns, the hints `harness run` prints at the end, and the export of
each finished run into the results dataset (``--results``). Each import
stays inside its function, so the CLI and the training path never load pandas or matplotlib (tests/test_layers.py
pins that this is the only such module)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any


def render_tables(
    uri: str,
    out_dir: Path,
    experiment: str,
    *,
    budget: str,
    methods: Sequence[str],
    envs: Sequence[str],
    reps: int,
) -> tuple[dict[str, Path], list[str]]:
    """Table 1, the curves and the captions of one study's experiment; a report error becomes a line of
    ``errors`` (e.g. nothing finished yet), not an exception, so the study's summary still prints."""
    from reports.errors import ReportInputError
    from reports.pipeline import render_all

    try:
        files = render_all(uri, out_dir, [experiment], budget=budget, methods=methods, envs=envs, reps=reps)
    except ReportInputError as exc:
        return {}, [f"tables: {exc}"]
    return dict(files), []


def render_tsne(
    uri: str,
    out_dir: Path,
    env: str,
    runs: Mapping[tuple[str, str], tuple[int, str]],
    artifact: str,
    random_state: int = 0,
) -> tuple[dict[str, Path], dict[str, dict[str, float]]]:
    """Fig. 6 on ``env``: one panel per (method, variant) of ``runs`` (-> (seed, run id)), in the paper's order,
    from each run's ``artifact``. Raises ``ValueError`` (reports' ReportInputError) when nothing can be drawn."""
    from reports.labels import PAPER_METHOD_ORDER, method_label, ordered_rows
    from reports.pipeline import render_tsne_runs

    panels = []
    for method, variant in ordered_rows(set(runs), PAPER_METHOD_ORDER):
        seed, run_id = runs[(method, variant)]
        panels.append((f"{method_label(method, variant)} (seed {seed})", run_id))
    return render_tsne_runs(uri, out_dir, env, panels, artifact, "test", random_state)


def read_record(path: Path) -> dict[str, Any]:
    """One results file (`reports.results`), validated: schema, hash, complete."""
    from reports.results import read_record as read

    return read(path)


def run_hints(metrics: Mapping[str, float], history: Any, config: Mapping[str, Any]) -> list[str]:
    """The end-of-run hints (`reports.hints.run_hints`): ``metrics`` the run's last values, ``history(key)`` a
    metric's (env step, value) history, ``config`` the run's config as a dict (how many test episodes an
    evaluation scores)."""
    from harness.suites import suite_kind
    from reports.hints import run_hints as hints
    from reports.hints import scored_test_episodes

    return hints(metrics, history, scored_test_episodes(config, suite_kind(config["env"])))


def store_record(uri: str, run_id: str) -> dict[str, Any]:
    """The results record of one finished run in the store at ``uri`` (`reports.exchange.record_from_run`)."""
    from harness.store import tracking
    from reports.exchange import record_from_run

    client = tracking.client(uri)
    run = tracking.call_store(uri, client.get_run, run_id)
    experiment = tracking.call_store(uri, client.get_experiment, run.info.experiment_id).name
    return record_from_run(client, run, experiment)


def write_record(path: Path, record: Mapping[str, Any]) -> None:
    """Write one results file as `reports export` writes it (`reports.results.dumps`)."""
    from reports.results import dumps

    path.write_text(dumps(record), encoding="utf-8")


def publish_run(uri: str, run_id: str, root: Path) -> tuple[Path, str]:
    """Export one finished run into the results dataset at ``root`` (`reports.exchange.export_run`): its file's
    path and "written", "unchanged" or "replaced". Raises ``ValueError`` (reports' ResultsError), one line, where
    the file holds other values: the run stays in the store, and nothing is written."""
    import os

    from reports.exchange import export_run

    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")  # one bar per artifact read otherwise
    done = export_run(uri, run_id, root)
    return done.path, done.status
