"""Between an MLflow store and the results dataset: ``python -m reports export`` and ``import``.

Export writes one file per FINISHED benchmark run (tag ``kind=run``), refusing to replace a file that holds
another config or the same config with other values unless ``force``. Import creates ordinary MLflow runs
from records (tag ``source=results``, metric histories at exactly the exported steps, ``config.json`` and
``latents.npz`` artifacts), so the reference curves sit beside a user's own runs in the MLflow UI. An
imported run carries ``results.*`` tags, so exporting it again writes byte-identical files.
"""

from __future__ import annotations

import json
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mlflow import MlflowClient
from mlflow.entities import Metric, Param, Run

from reports.collect import _experiments, _search_runs, _tracking_errors, connect, run_kind
from reports.results import (
    HOST_TAGS,
    IMPORT_TAG_PREFIX,
    TAG_FIELDS,
    TSNE_ARTIFACT,
    TSNE_FIELD,
    TSNE_TRIAL_TAGS,
    VERSION_TAG_PREFIX,
    ResultsError,
    build_record,
    dumps,
    latents_arrays,
    read_record,
    record_path,
    tsne_arrays,
)

MAX_METRICS, MAX_PARAMS, MAX_PARAM_LENGTH = 1000, 100, 6000
"""MLflow's log_batch limits (params are cut to the length every store accepts)."""
SOURCE_TAG = "source"


@dataclass(frozen=True)
class Exported:
    path: Path
    status: str
    """"written", "unchanged" (the file already holds these bytes) or "replaced" (``force``)."""


def _history(client: MlflowClient, run_id: str, key: str) -> list[tuple[int, float]]:
    points = sorted(client.get_metric_history(run_id, key), key=lambda m: (m.step, m.timestamp))
    return [(int(m.step), float(m.value)) for m in points]


def _artifact_json(client: MlflowClient, run_id: str, name: str, tmp: Path) -> Any | None:
    if name not in {info.path for info in client.list_artifacts(run_id)}:
        return None
    return json.loads(Path(client.download_artifacts(run_id, name, str(tmp))).read_text(encoding="utf-8"))


def _artifact_npz(client: MlflowClient, run_id: str, name: str, tmp: Path) -> dict[str, np.ndarray] | None:
    if name not in {info.path for info in client.list_artifacts(run_id)}:
        return None
    with np.load(client.download_artifacts(run_id, name, str(tmp))) as data:
        return {key: data[key] for key in data.files}


def record_from_run(client: MlflowClient, run: Run, experiment: str) -> dict[str, Any]:
    """The results record of one tracked run (its ``config.json`` artifact must exist)."""
    with tempfile.TemporaryDirectory() as tmp:
        config = _artifact_json(client, run.info.run_id, "config.json", Path(tmp) / "config")
        if config is None:
            raise ResultsError(f"run {run.info.run_id} has no config.json artifact: not a harness run")
        latents = _artifact_npz(client, run.info.run_id, "latents.npz", Path(tmp) / "latents")
        latents_tsne = _artifact_npz(client, run.info.run_id, TSNE_ARTIFACT, Path(tmp) / "tsne")
    histories = {key: _history(client, run.info.run_id, key) for key in run.data.metrics}
    source = {
        "run_id": run.info.run_id,
        "experiment": experiment,
        "start_time": run.info.start_time,
        "end_time": run.info.end_time,
    }
    return build_record(run.data.tags, config, histories, source, latents, latents_tsne)


def _is_benchmark_run(tags: dict[str, str]) -> bool:
    """A harness run (tag ``kind=run``) with its config hash: what the results dataset holds."""
    return run_kind(tags) == "run" and "config_hash" in tags


def _benchmark_runs(
    tracking_uri: str, experiments: Sequence[str] | None, budget: str | None
) -> tuple[MlflowClient, list[tuple[Run, str]]]:
    client = connect(tracking_uri)
    with _tracking_errors(tracking_uri):
        names = _experiments(client, experiments)
        runs = _search_runs(client, list(names), include_unfinished=False) if names else []
    chosen = [
        (run, names[run.info.experiment_id])
        for run in runs
        if _is_benchmark_run(run.data.tags) and (budget is None or run.data.tags.get("budget") == budget)
    ]
    return client, sorted(chosen, key=lambda pair: (pair[0].info.end_time or 0, pair[0].info.run_id))


def export_runs(
    tracking_uri: str,
    out: Path,
    experiments: Sequence[str] | None = None,
    budget: str | None = None,
    force: bool = False,
) -> list[Exported]:
    """Write every FINISHED ``kind=run`` run of the store into the dataset at ``out``.

    Every file is checked before any is written: a path that holds another config, or this config with other
    values, raises `ResultsError` unless ``force``; two runs of one config in the store export the latest.
    """
    client, runs = _benchmark_runs(tracking_uri, experiments, budget)
    if not runs:
        where = f"experiments {list(experiments)}" if experiments else "the store"
        raise ResultsError(f"no FINISHED runs of kind run in {where}" + (f" with budget {budget}" if budget else ""))
    latest: dict[str, dict[str, Any]] = {}
    with _tracking_errors(tracking_uri):
        for run, experiment in runs:  # sorted by end time: a later run of one config replaces the earlier
            record = record_from_run(client, run, experiment)
            latest[record["config_hash"]] = record
    planned = [_planned_file(out, record, force) for record in latest.values()]
    return _write_planned(planned)


def export_run(tracking_uri: str, run_id: str, out: Path, force: bool = False) -> Exported:
    """Write one FINISHED run of the store into the dataset at ``out``, as `export_runs` would (the same file, the
    same refusals): `harness run --results` and `harness study --results` publish each run the minute it ends."""
    client = connect(tracking_uri)
    with _tracking_errors(tracking_uri):
        run = client.get_run(run_id)
        if run.info.status != "FINISHED":
            raise ResultsError(f"run {run_id} is {run.info.status}, not FINISHED: nothing was written")
        if not _is_benchmark_run(run.data.tags):
            raise ResultsError(f"run {run_id} is not a benchmark run (tag kind=run): nothing was written")
        experiment = client.get_experiment(run.info.experiment_id).name
        record = record_from_run(client, run, experiment)
    again = f"python -m reports export --tracking-uri {tracking_uri} --out {out} --force"
    return _write_planned([_planned_file(out, record, force, again)])[0]


def _planned_file(
    out: Path, record: dict[str, Any], force: bool, replace_with: str = "--force"
) -> tuple[Path, str, str]:
    """(path, text, status) of ``record`` in the dataset at ``out``; raises `ResultsError` where the path holds
    other values and not ``force`` (the message names ``replace_with``, the command that would replace it)."""
    path = out / record_path(record)
    text = dumps(record)
    if not path.exists():
        return path, text, "written"
    if path.read_text(encoding="utf-8") == text:
        return path, text, "unchanged"
    if not force:
        held = _held_hash(path)
        what = "its config" if held == record["config_hash"] else f"config {held}"
        raise ResultsError(
            f"{path} already holds {what} with other values than run {record['source']['run_id']}"
            f" (config {record['config_hash']}); nothing was written; {replace_with} replaces it"
        )
    return path, text, "replaced"


def _write_planned(planned: list[tuple[Path, str, str]]) -> list[Exported]:
    for path, text, status in planned:
        if status != "unchanged":
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text, encoding="utf-8")
    return [Exported(path, status) for path, _, status in sorted(planned)]


def _held_hash(path: Path) -> str:
    try:
        return str(json.loads(path.read_text(encoding="utf-8")).get("config_hash"))
    except (json.JSONDecodeError, OSError, AttributeError):
        return "unreadable"


# ---- import ----------------------------------------------------------------------------------------


def _flatten(config: dict[str, Any], prefix: str = "") -> dict[str, str]:
    flat: dict[str, str] = {}
    for key, value in config.items():
        if isinstance(value, dict):
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = str(value)[:MAX_PARAM_LENGTH]
    return flat


def _tags(record: dict[str, Any], path: str) -> dict[str, str]:
    tags = {name: str(record[name]) for name in TAG_FIELDS if record.get(name) is not None}
    tags["seed"] = str(record["seed"])
    if record.get(TSNE_FIELD) is not None:
        tags.update({tag: str(record[TSNE_FIELD][key]) for tag, key in zip(TSNE_TRIAL_TAGS, ("trials", "tasks"))})
    tags.update({tag: str(record["host"][name]) for name, tag in HOST_TAGS.items() if record["host"].get(name)})
    tags.update({f"{VERSION_TAG_PREFIX}{k}": str(v) for k, v in record["versions"].items()})
    tags[SOURCE_TAG] = "results"
    tags["cell"] = f"{record['env']}/{record['method']}/{record['variant']}"
    imported = {
        "path": path,
        "source_run_id": record["source"]["run_id"],
        "source_experiment": record["source"]["experiment"],
        "wall_s": repr(record["wall_s"]),
        "cpu_s": "none" if record["cpu_s"] is None else repr(record["cpu_s"]),
    }
    tags.update({f"{IMPORT_TAG_PREFIX}{k}": v for k, v in imported.items()})
    variant = "" if record["variant"] == "default" else f"-{record['variant']}"
    tags["mlflow.runName"] = f"{record['method']}{variant}-{record['env']}-s{record['seed']}"
    tags["mlflow.note.content"] = f"Imported from the results dataset ({path}); rerun: {record['command']}."
    return tags


def _metrics(record: dict[str, Any]) -> list[Metric]:
    columns, timestamp = record["evaluations"], int(record["source"]["start_time"])
    out = []
    for key, values in columns["metrics"].items():
        for step, value in zip(columns["env_steps"], values, strict=True):
            if value is not None:
                out.append(Metric(key, float(value), timestamp, int(step)))
    for step, iteration in zip(columns["env_steps"], columns["iteration"], strict=True):
        if iteration is not None:
            out.append(Metric("progress/iteration", float(iteration), timestamp, int(step)))
    return out


def _import_one(client: MlflowClient, experiment_id: str, record: dict[str, Any], path: str) -> str:
    run = client.create_run(experiment_id, start_time=int(record["source"]["start_time"]), tags=_tags(record, path))
    run_id = run.info.run_id
    params = [Param(k, v) for k, v in _flatten(record["config"]).items()]
    for i in range(0, len(params), MAX_PARAMS):
        client.log_batch(run_id, params=params[i : i + MAX_PARAMS])
    metrics = _metrics(record)
    for i in range(0, len(metrics), MAX_METRICS):
        client.log_batch(run_id, metrics=metrics[i : i + MAX_METRICS])
    client.log_dict(run_id, record["config"], "config.json")
    if record["latents"] is not None:
        with tempfile.TemporaryDirectory() as tmp:
            npz = Path(tmp) / "latents.npz"
            np.savez(npz, **latents_arrays(record["latents"]))
            client.log_artifact(run_id, str(npz))
    if record.get(TSNE_FIELD) is not None:
        with tempfile.TemporaryDirectory() as tmp:
            npz = Path(tmp) / TSNE_ARTIFACT
            np.savez(npz, **tsne_arrays(record[TSNE_FIELD]))
            client.log_artifact(run_id, str(npz))
    client.set_terminated(run_id, "FINISHED", end_time=int(record["source"]["end_time"]))
    return run_id


def import_records(
    files: Sequence[tuple[Path, dict[str, Any]]],
    tracking_uri: str,
    experiment: str,
    relative_to: Path | None = None,
    notify: Callable[[str], None] | None = None,
) -> list[str]:
    """Create one FINISHED MLflow run per record in ``experiment`` (created if missing); returns the run ids.

    A record whose config hash already has a run of ``source=results`` in the experiment is skipped (``notify``
    says so), so importing a dataset twice adds nothing.
    """
    client = MlflowClient(tracking_uri=tracking_uri)
    with _tracking_errors(tracking_uri):
        found = client.get_experiment_by_name(experiment)
        tags = {"mlflow.experimentKind": "custom_model_development"}  # MLflow 3's model-training view
        experiment_id = found.experiment_id if found else client.create_experiment(experiment, tags=tags)
        present = {
            run.data.tags.get("config_hash")
            for run in _search_runs(client, [experiment_id], include_unfinished=True)
            if run.data.tags.get(SOURCE_TAG) == "results"
        }
        ids = []
        for path, record in files:
            inside = relative_to is not None and path.is_relative_to(relative_to)
            shown = str(path.relative_to(relative_to)) if inside else str(path)
            if record["config_hash"] in present:
                if notify is not None:
                    notify(f"{shown}: config {record['config_hash']} is already imported; skipped")
                continue
            ids.append(_import_one(client, experiment_id, record, shown))
            present.add(record["config_hash"])
    return ids


def read_dataset_file(path: Path) -> dict[str, Any]:
    """`reports.results.read_record`, re-exported for the CLI."""
    return read_record(path)
