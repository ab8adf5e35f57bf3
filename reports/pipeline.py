"""From a tracking URI to report files: the functions behind ``python -m reports``, for
nox sessions and the harness too (which may log the returned files as MLflow artifacts).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from tempfile import TemporaryDirectory

import numpy as np
import pandas as pd

from reports.collect import download_artifact, filter_runs, load_curves, load_runs
from reports.errors import ReportInputError
from reports.labels import (
    DEFAULT_VARIANT,
    PAPER_METHOD_ORDER,
    SUITE_SHORT_NAMES,
    env_label,
    method_label,
    ordered,
    score_spec,
    suite_short_name,
)
from reports.plots import plot_ablation, plot_learning_curves
from reports.render import to_html, to_latex, to_markdown
from reports.stats import require_unique_cells
from reports.tables import build_aggregate, build_table1
from reports.tsne import Latents, TsnePanel, embed, plot_tsne, separation_scores

ABLATION = ("metacard", (DEFAULT_VARIANT, "no-lcard"))
"""Fig. 7: MetaCARD with and without L_CARD (beta = 0)."""


def _selected_runs(
    tracking_uri: str,
    experiment_names: Sequence[str] | None,
    include_unfinished: bool,
    budget: str | None,
    methods: Sequence[str] | None,
    envs: Sequence[str] | None,
) -> pd.DataFrame:
    runs = filter_runs(load_runs(tracking_uri, experiment_names, include_unfinished), budget, methods, envs)
    if runs.empty:
        where = f"experiments {list(experiment_names)}" if experiment_names else "the store"
        filters = ", ".join(
            f"{name} {value}" for name, value in (("budget", budget), ("methods", methods), ("envs", envs)) if value
        )
        kind = "runs" if include_unfinished else "FINISHED runs"
        raise ReportInputError(f"no {kind} in {where}" + (f" with {filters}" if filters else ""))
    return runs


def _write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def render_all(
    tracking_uri: str,
    out_dir: Path,
    experiment_names: Sequence[str] | None = None,
    budget: str | None = None,
    methods: Sequence[str] | None = None,
    envs: Sequence[str] | None = None,
    include_unfinished: bool = False,
    method_order: Sequence[str] = PAPER_METHOD_ORDER,
    reps: int = 2000,
    seed: int = 0,
) -> dict[str, Path]:
    """Write every table and figure the selected runs support into ``out_dir``:
    ``table1.{md,tex,html}``; ``aggregate.md`` (one section per success-scored suite);
    ``curves_<suite>.png`` per suite (``curves_ml1.png``, ``curves_mujoco.png``, ...); and
    ``ablation.png`` when MetaCARD has both "default" and "no-lcard" runs.

    ``envs`` also fixes the column order. ``reps``/``seed``: bootstrap resamples and seed.
    Returns file name -> path. Raises ``ReportInputError`` on bad input.
    """
    runs = _selected_runs(tracking_uri, experiment_names, include_unfinished, budget, methods, envs)
    require_unique_cells(runs)
    out_dir.mkdir(parents=True, exist_ok=True)
    table = build_table1(runs, envs, method_order)
    written = {
        "table1.md": _write(out_dir / "table1.md", to_markdown(table)),
        "table1.tex": _write(out_dir / "table1.tex", to_latex(table)),
        "table1.html": _write(out_dir / "table1.html", to_html(table)),
    }
    suites = ordered(runs["suite"], tuple(SUITE_SHORT_NAMES))
    sections = []
    for suite in suites:
        if score_spec(suite).metric != "success_rate":
            continue
        suite_runs = runs[runs["suite"] == suite]
        suite_envs = [env for env in envs if env in set(suite_runs["env"])] if envs else None
        aggregate = build_aggregate(suite_runs, suite_envs, method_order, reps=reps, seed=seed)
        sections.append(f"## {suite}\n\n{to_markdown(aggregate)}")
    if sections:
        written["aggregate.md"] = _write(out_dir / "aggregate.md", "\n".join(sections))
    curves = load_curves(tracking_uri, runs=runs)
    for suite in ordered(curves["suite"], suites):
        name = f"curves_{suite_short_name(suite)}.png"
        suite_curves = curves[curves["suite"] == suite]
        title = f"Meta-test performance, {suite}"
        plot_learning_curves(suite_curves, envs, method_order=method_order, title=title).savefig(
            out_dir / name, dpi=150
        )
        written[name] = out_dir / name
    method, variants = ABLATION
    ablation_runs = curves[(curves["method"] == method) & (curves["split"] == "test")]
    if any(set(variants) <= set(group["variant"]) for _, group in ablation_runs.groupby("env")):
        plot_ablation(curves, envs, method, variants).savefig(out_dir / "ablation.png", dpi=150)
        written["ablation.png"] = out_dir / "ablation.png"
    return written


def render_tsne(
    tracking_uri: str,
    out_dir: Path,
    env: str,
    experiment_names: Sequence[str] | None = None,
    budget: str | None = None,
    methods: Sequence[str] | None = None,
    variant: str = DEFAULT_VARIANT,
    split: str = "test",
    seed: int | None = None,
    random_state: int = 0,
    include_unfinished: bool = False,
    method_order: Sequence[str] = PAPER_METHOD_ORDER,
) -> dict[str, Path]:
    """Fig. 6: t-SNE of each method's ``latents.npz`` on ``env``, one panel per method,
    written to ``tsne_<env>.png`` with the separation scores in ``tsne_<env>.md``.

    Per method, the run of seed ``seed`` (default: its smallest seed) is used; ``split`` is
    "train", "test" or "all" (colours then distinguish train and test tasks). Methods whose
    run has no ``latents.npz`` are listed in the Markdown. ``random_state`` seeds t-SNE and
    the probe's folds.
    """
    runs = _selected_runs(tracking_uri, experiment_names, include_unfinished, budget, methods, [env])
    runs = runs[runs["variant"] == variant]
    require_unique_cells(runs)
    chosen_runs, skipped = [], []
    for method in ordered(runs["method"], method_order):
        method_runs = runs[runs["method"] == method]
        chosen = method_runs[method_runs["seed"] == (method_runs["seed"].min() if seed is None else seed)]
        if chosen.empty:
            skipped.append(f"{method_label(method, variant)}: no run of seed {seed}")
            continue
        run = chosen.iloc[0]
        chosen_runs.append((f"{method_label(method, variant)} (seed {run['seed']})", run["run_id"]))
    files, _ = render_tsne_runs(tracking_uri, out_dir, env, chosen_runs, "latents.npz", split, random_state, skipped)
    return files


def render_tsne_runs(
    tracking_uri: str,
    out_dir: Path,
    env: str,
    runs: Sequence[tuple[str, str]],
    artifact: str = "latents.npz",
    split: str = "test",
    random_state: int = 0,
    skipped: Sequence[str] = (),
) -> tuple[dict[str, Path], dict[str, dict[str, float]]]:
    """t-SNE panels of the given (title, run_id) runs from their ``artifact`` (keys of ``latents.npz``):
    writes ``tsne_<env>.png`` and ``tsne_<env>.md`` and returns the files and the separation scores by title."""
    panels, lines, scores, skipped = [], [], {}, list(skipped)
    with TemporaryDirectory() as tmp:
        for title, run_id in runs:
            path = download_artifact(tracking_uri, run_id, artifact, Path(tmp) / run_id)
            if path is None:
                label = title.rsplit(" (seed", 1)[0]
                skipped.append(f"{label}: run {run_id} has no {artifact}")
                continue
            latents = Latents.from_npz(path).select(None if split == "all" else split)
            labels = (
                np.char.add(np.char.add(latents.split, "/"), latents.task_index.astype(str))
                if split == "all"
                else latents.task_index
            )
            scores[title] = separation_scores(latents.z, labels, random_state)
            panels.append(TsnePanel(title, embed(latents.z, random_state), labels, scores[title]))
            lines.append(
                f"| {title} | {latents.z.shape[0]} | {np.unique(labels).size} | "
                f"{scores[title]['silhouette']:.3f} | {scores[title]['probe_accuracy']:.3f} |"
            )
    if not panels:
        raise ReportInputError(f"no {artifact} to draw for {env}: " + "; ".join(skipped))
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = f"tsne_{env}"
    plot_tsne(panels, f"t-SNE of latent contexts, {env_label(env)} ({split} tasks)").savefig(
        out_dir / f"{stem}.png", dpi=150
    )
    markdown = [
        "| Method | latents | tasks | silhouette | probe accuracy |",
        "|---|---:|---:|---:|---:|",
        *lines,
        "",
        f"Separation of task identity in the latent space, {env_label(env)} ({split} tasks): silhouette "
        "(Euclidean, [-1, 1]) and cross-validated logistic-regression probe accuracy.",
        *(f"- skipped {line}" for line in skipped),
    ]
    files = {
        f"{stem}.png": out_dir / f"{stem}.png",
        f"{stem}.md": _write(out_dir / f"{stem}.md", "\n".join(markdown) + "\n"),
    }
    return files, scores
