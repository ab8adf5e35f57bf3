"""From a tracking URI to report files: the functions behind ``python -m reports``, for
nox sessions and the harness too (which may log the returned files as MLflow artifacts).

Run selection: FINISHED runs of kind ``run`` (``collect``), filtered by budget, methods and
envs; several runs of one configuration in a cell are reduced to the latest FINISHED one
(``collect.resolve_duplicates``), each such choice reported through ``notify`` (default: a
``reports: note:`` line on stderr); runs of different configurations in one cell are refused.
Figures are written as PDF and PNG (``style.save_figure``) with their captions in
``captions.md``.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from tempfile import TemporaryDirectory

import numpy as np
import pandas as pd

from reports.ablation import ablation_envs, build_ablation
from reports.collect import download_artifact, filter_runs, load_curves, load_runs, resolve_duplicates
from reports.errors import ReportInputError
from reports.labels import (
    DEFAULT_INTERVAL,
    DEFAULT_VARIANT,
    PAPER_METHOD_ORDER,
    SUITE_SHORT_NAMES,
    Interval,
    env_label,
    method_label,
    ordered,
    score_spec,
    suite_label,
    suite_short_name,
)
from reports.plots import CONFIDENCE, plot_ablation, plot_learning_curves
from reports.render import MISSING, to_html, to_latex, to_markdown
from reports.stats import require_unique_cells
from reports.style import band_caption, save_figure
from reports.tables import build_aggregate, build_table1
from reports.tsne import Latents, TsnePanel, embed, plot_tsne, reference_table, separation_scores

ABLATION = ("metacard", (DEFAULT_VARIANT, "no-lcard"))
"""Fig. 7: MetaCARD with and without L_CARD (beta = 0). Other MetaCARD variants in the runs
(``full``, ``scale-free``, ``strong-lcard``) join the figure where they ran on the same envs."""


def _ablation_variants(curves: pd.DataFrame, method: str, pair: Sequence[str]) -> list[str] | None:
    """The variants of ``method`` the ablation figure draws: the default first, then every
    other variant, kept only if some env has test curves of all of them; else ``pair`` if some
    env has both; else None (no figure)."""
    runs = curves[(curves["method"] == method) & (curves["split"] == "test")]
    by_env = [set(group["variant"]) for _, group in runs.groupby("env")]
    present = sorted(set(runs["variant"]) - {DEFAULT_VARIANT})
    for variants in ([DEFAULT_VARIANT, *present], list(pair)):
        if len(variants) > 1 and any(set(variants) <= env_variants for env_variants in by_env):
            return variants
    return None


Notify = Callable[[str], None]


def print_note(note: str) -> None:
    """The default ``notify``: one line on stderr (stdout lists the written files)."""
    print(f"reports: note: {note}", file=sys.stderr)


def _selected_runs(
    tracking_uri: str,
    experiment_names: Sequence[str] | None,
    include_unfinished: bool,
    budget: str | None,
    methods: Sequence[str] | None,
    envs: Sequence[str] | None,
    kinds: Sequence[str] | None = ("run",),
    notify: Notify | None = print_note,
) -> pd.DataFrame:
    loaded = load_runs(tracking_uri, experiment_names, include_unfinished, kinds)
    runs = filter_runs(loaded, budget, methods, envs)
    if runs.empty:
        where = f"experiments {list(experiment_names)}" if experiment_names else "the store"
        filters = ", ".join(
            f"{name} {value}" for name, value in (("budget", budget), ("methods", methods), ("envs", envs)) if value
        )
        status = "runs" if include_unfinished else "FINISHED runs"
        kind = "" if kinds is None else f" of kind {'/'.join(kinds)}"
        raise ReportInputError(f"no {status}{kind} in {where}" + (f" with {filters}" if filters else ""))
    runs, notes = resolve_duplicates(runs)
    for note in notes if notify is not None else ():
        notify(note)
    return runs


def _curve_caption(curves: pd.DataFrame, what: str) -> str:
    seeds = curves.groupby(["method", "variant", "env"])["seed"].nunique().tolist() or [1]
    return f"{what}, against environment steps; {band_caption(seeds, CONFIDENCE)}."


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
    kinds: Sequence[str] | None = ("run",),
    notify: Notify | None = print_note,
    interval: Interval = DEFAULT_INTERVAL,
) -> dict[str, Path]:
    """Write every table and figure the selected runs support into ``out_dir``:
    ``table1.{md,tex,html}``; ``aggregate.md`` (one section per success-scored suite, one per
    env of a return-scored suite: returns of different envs are not comparable);
    ``curves_<suite>.{pdf,png}`` per suite (``curves_ml1``, ``curves_mujoco``, ...);
    ``ablation.{pdf,png}`` when MetaCARD has runs of its default and another variant on one
    env (``_ablation_variants``), with ``ablation.md``, each variant's difference from the default
    and its ``interval`` interval (``reports.ablation``: ``t`` or ``bootstrap``); and
    ``captions.md``, one caption per figure.

    ``envs`` also fixes the column order. ``reps``/``seed``: bootstrap resamples and seed.
    ``kinds``: run kinds read (default ``run``; None: all). ``notify`` receives one line per
    resolved duplicate (None: silent). Returns file name -> path. Raises
    ``ReportInputError`` on bad input.
    """
    runs = _selected_runs(tracking_uri, experiment_names, include_unfinished, budget, methods, envs, kinds, notify)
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
        suite_runs = runs[runs["suite"] == suite]
        suite_envs = [env for env in envs if env in set(suite_runs["env"])] if envs else None
        if score_spec(suite).metric == "success_rate":
            groups = [(suite_label(suite), suite_envs)]
        else:  # returns of different envs are not comparable: one aggregate per env
            groups = [(env_label(env), [env]) for env in (suite_envs or ordered(suite_runs["env"], ()))]
        for title, group_envs in groups:
            aggregate = build_aggregate(suite_runs, group_envs, method_order, reps=reps, seed=seed)
            sections.append(f"## {title}\n\n{to_markdown(aggregate)}")
    if sections:
        written["aggregate.md"] = _write(out_dir / "aggregate.md", "\n".join(sections))
    method, _ = ABLATION
    varied = ablation_envs(runs, method)
    order = [env for env in envs if env in varied] if envs else varied
    if order:
        parts = []
        for title, score in (("Final score", "final"), ("Adaptation gain", "gain")):
            table = build_ablation(runs, method, order, reps=reps, seed=seed, score=score, interval=interval)
            if any(cell.text != MISSING for row in table.rows for cell in row.cells):  # gain: needs return_episode_1
                parts.append(f"## {title}\n\n{to_markdown(table)}")
        written["ablation.md"] = _write(out_dir / "ablation.md", "\n".join(parts))
    curves = load_curves(tracking_uri, runs=runs)
    captions = []
    for suite in ordered(curves["suite"], suites):
        stem = f"curves_{suite_short_name(suite)}"
        suite_curves = curves[curves["suite"] == suite]
        title = f"Meta-test performance, {suite_label(suite)}"
        figure = plot_learning_curves(suite_curves, envs, method_order=method_order, title=title)
        written.update(save_figure(figure, out_dir, stem))
        spec = score_spec(suite)
        what = f"Meta-test {spec.unit} on {suite_label(suite)}, one panel per task"
        captions.append(f"- `{stem}`: {_curve_caption(suite_curves[suite_curves['metric'] == spec.metric], what)}")
    method, pair = ABLATION
    variants = _ablation_variants(curves, method, pair)
    if variants is not None:
        written.update(save_figure(plot_ablation(curves, envs, method, variants), out_dir, "ablation"))
        ablation_curves = curves[(curves["method"] == method) & curves["variant"].isin(variants)]
        others = ", ".join(method_label(method, variant) for variant in variants[1:])
        what = f"Meta-test score of {method_label(method)} and its variants ({others})"
        if variants == list(pair):
            what = f"Meta-test score of {method_label(method)} with and without L_CARD (beta = 0)"
        captions.append(f"- `ablation`: {_curve_caption(ablation_curves[ablation_curves['split'] == 'test'], what)}")
    if captions:
        written["captions.md"] = _write(out_dir / "captions.md", "# Figure captions\n\n" + "\n".join(captions) + "\n")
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
    kinds: Sequence[str] | None = ("run",),
    notify: Notify | None = print_note,
) -> dict[str, Path]:
    """Fig. 6: t-SNE of each method's ``latents.npz`` on ``env``, one panel per method,
    written to ``tsne_<env>.png`` with the separation scores in ``tsne_<env>.md``.

    Per method, the run of seed ``seed`` (default: its smallest seed) is used; ``split`` is
    "train", "test" or "all" (colours then distinguish train and test tasks). Methods whose
    run has no ``latents.npz`` are listed in the Markdown. ``random_state`` seeds t-SNE and
    the probe's folds.
    """
    runs = _selected_runs(tracking_uri, experiment_names, include_unfinished, budget, methods, [env], kinds, notify)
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
    writes ``tsne_<env>.{pdf,png}`` and ``tsne_<env>.md`` and returns the files and the separation
    scores by title."""
    panels, lines, scores, skipped, with_refs = [], [], {}, list(skipped), []
    with TemporaryDirectory() as tmp:
        for title, run_id in runs:
            path = download_artifact(tracking_uri, run_id, artifact, Path(tmp) / run_id)
            if path is None:
                label = title.rsplit(" (seed", 1)[0]
                skipped.append(f"{label}: run {run_id} has no {artifact}")
                continue
            latents = Latents.from_npz(path).select(None if split == "all" else split)
            if latents.references and split != "all":
                with_refs.append((title, latents))
            labels = (
                np.char.add(np.char.add(latents.split, "/"), latents.task_index.astype(str))
                if split == "all"
                else latents.task_index
            )
            scores[title] = separation_scores(latents.z, labels, random_state)
            panels.append(TsnePanel(title, embed(latents.z, random_state), labels, scores[title]))
            chance = np.unique(labels, return_counts=True)[1].max() / labels.size  # the majority-class guess
            lines.append(
                f"| {title} | {latents.z.shape[0]} | {np.unique(labels).size} | "
                f"{scores[title]['silhouette']:.3f} | {scores[title]['probe_accuracy']:.3f} | {chance:.3f} |"
            )
    if not panels:
        raise ReportInputError(f"no {artifact} to draw for {env}: " + "; ".join(skipped))
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = f"tsne_{env}"
    figure = plot_tsne(panels, f"t-SNE of latent contexts, {env_label(env)} ({split} tasks)")
    markdown = [
        "| Method | latents | tasks | silhouette | probe accuracy | probe chance |",
        "|---|---:|---:|---:|---:|---:|",
        *lines,
        "",
        f"Separation of task identity in the latent space, {env_label(env)} ({split} tasks): silhouette "
        "(Euclidean, [-1, 1]) and cross-validated logistic-regression probe accuracy, next to the accuracy "
        "of always guessing the most frequent task. On ML1 even untrained encoders separate the tasks well: "
        + (
            "the table below puts the same scores of an untrained encoder and of the raw context features beside"
            " the learned ones."
            if with_refs
            else f"this {artifact} holds no references (the tsne study's latents_tsne.npz does; docs/reports.md)."
        ),
        *(f"- skipped {line}" for line in skipped),
    ]
    if with_refs:
        markdown += ["", reference_table(with_refs, random_state)[0]]
    files = {
        **save_figure(figure, out_dir, stem),
        f"{stem}.md": _write(out_dir / f"{stem}.md", "\n".join(markdown) + "\n"),
    }
    return files, scores
