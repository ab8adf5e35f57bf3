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
from dataclasses import dataclass
from pathlib import Path
from tempfile import TemporaryDirectory

import numpy as np
import pandas as pd

from reports.ablation import ablation_envs, build_ablation
from reports.collect import filter_runs, final_over_last, resolve_duplicates
from reports.errors import ReportInputError
from reports.labels import (
    DEFAULT_INTERVAL,
    DEFAULT_VARIANT,
    PAPER_ENV_ORDER,
    PAPER_METHOD_ORDER,
    REFERENCE_METHODS,
    SUITE_SHORT_NAMES,
    TABLE_BLOCKS,
    Interval,
    env_label,
    method_label,
    ordered,
    score_spec,
    suite_label,
    suite_short_name,
)
from reports.plots import CONFIDENCE, plot_ablation, plot_learning_curves
from reports.render import MISSING, Table, html_document, to_csv, to_latex, to_markdown
from reports.results import TSNE_ARTIFACT
from reports.sources import RunSource, StoreSource
from reports.stats import require_unique_cells
from reports.style import band_caption, save_figure
from reports.tables import AGGREGATE_REFERENCE, build_adaptation_gain, build_aggregate, build_table1
from reports.tsne import (
    REFERENCES,
    Latents,
    TsnePanel,
    embed,
    held_references,
    plot_tsne,
    reference_table,
    separation_scores,
)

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
TSNE_SOURCES = (TSNE_ARTIFACT, "latents.npz")
"""Where `render_tsne` reads a run's latents: the t-SNE study's embedding first, else the last evaluation's."""


def print_note(note: str) -> None:
    """The default ``notify``: one line on stderr (stdout lists the written files)."""
    print(f"reports: note: {note}", file=sys.stderr)


def as_source(
    source: str | RunSource,
    experiment_names: Sequence[str] | None = None,
    include_unfinished: bool = False,
    kinds: Sequence[str] | None = ("run",),
) -> RunSource:
    """A tracking URI is read as a `StoreSource` with these options; a source is used as it is."""
    return StoreSource(source, experiment_names, include_unfinished, kinds) if isinstance(source, str) else source


def _selected_runs(
    source: RunSource,
    include_unfinished: bool,
    budget: str | None,
    methods: Sequence[str] | None,
    envs: Sequence[str] | None,
    kinds: Sequence[str] | None = ("run",),
    notify: Notify | None = print_note,
) -> pd.DataFrame:
    runs = filter_runs(source.runs(), budget, methods, envs)
    if runs.empty:
        where = source.describe()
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


def table_blocks(runs: pd.DataFrame, envs: Sequence[str] | None) -> list[tuple[str, list[str]]]:
    """Table 1's blocks (`labels.TABLE_BLOCKS`: ML1, the ML1 controls, MuJoCo, then "Other tasks") that have runs,
    each with its envs in ``envs``' order (else the paper's)."""
    present = [env for env in envs if env in set(runs["env"])] if envs else ordered(runs["env"], PAPER_ENV_ORDER)
    blocks = [(title, [env for env in present if env in members]) for title, members in TABLE_BLOCKS]
    known = {env for _, members in TABLE_BLOCKS for env in members}
    blocks.append(("Other tasks", [env for env in present if env not in known]))
    return [(title, block) for title, block in blocks if block]


Blocks = list[tuple[str, Table]]
"""One table per block of `table_blocks`, with the block's title."""


def _table1_tables(
    runs: pd.DataFrame, envs: Sequence[str] | None, method_order: Sequence[str], final_window: int = 1
) -> Blocks:
    """Table 1 of every block: the first labelled ``tab:table1``, the others ``tab:table1-<title>``."""
    tables = []
    for n, (title, block) in enumerate(table_blocks(runs, envs)):
        label = "tab:table1" if n == 0 else f"tab:table1-{title.lower().replace(' ', '-')}"
        tables.append((title, build_table1(runs, block, method_order, label=label, final_window=final_window)))
    return tables


def _blocks_markdown(parts: Blocks) -> str:
    """The tables in Markdown, each under a ``## <title>`` heading when there are several."""
    several = len(parts) > 1
    return "\n".join(f"## {title}\n\n{to_markdown(t)}" if several else to_markdown(t) for title, t in parts)


def _write_table1(tables: Blocks, out_dir: Path) -> dict[str, Path]:
    """``table1.{md,tex,html}``, one table per block."""
    return {
        "table1.md": _write(out_dir / "table1.md", _blocks_markdown(tables)),
        "table1.tex": _write(out_dir / "table1.tex", "\n".join(to_latex(t) for _, t in tables)),
        "table1.html": _write(out_dir / "table1.html", html_document([t for _, t in tables])),
    }


def _write_table1_csv(tables: Blocks, out_dir: Path) -> dict[str, Path]:
    """``table1.csv``: every block's cells in one CSV (`_csv`)."""
    return {"table1.csv": _write(out_dir / "table1.csv", _csv(tables))}


def _write_adaptation(
    runs: pd.DataFrame, out_dir: Path, envs: Sequence[str] | None, method_order: Sequence[str], final_window: int = 1
) -> dict[str, Path]:
    """``adaptation.md``: every method's adaptation gain, in Table 1's blocks."""
    gains = [
        (title, build_adaptation_gain(runs, block, method_order, final_window=final_window))
        for title, block in table_blocks(runs, envs)
    ]
    return {"adaptation.md": _write(out_dir / "adaptation.md", _blocks_markdown(gains))}


def _write_if_any(out_dir: Path, name: str, text: str | None) -> dict[str, Path]:
    """``name`` holding ``text``; no file where there is no text."""
    return {} if text is None else {name: _write(out_dir / name, text)}


def _csv(tables: Blocks) -> str:
    """Every block's cells in one CSV, with a leading ``block`` column."""
    lines = []
    for n, (title, table) in enumerate(tables):
        body = to_csv(table).splitlines()
        lines += (["block," + body[0]] if n == 0 else []) + [f'"{title}",{line}' for line in body[1:]]
    return "\n".join(lines) + "\n"


def render_all(
    source: str | RunSource,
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
    final_window: int = 1,
) -> dict[str, Path]:
    """Write every table and figure the selected runs support into ``out_dir``:
    ``table1.{md,tex,html}``; ``aggregate.md`` (one section per success-scored suite; for a return-scored
    suite the probability of improvement over all its envs, then one section per env: returns of different
    envs are not comparable);
    ``curves_<suite>.{pdf,png}`` per suite (``curves_ml1``, ``curves_mujoco``, ...);
    ``ablation.{pdf,png}`` when MetaCARD has runs of its default and another variant on one
    env (``_ablation_variants``), with ``ablation.md``, each variant's difference from the default
    and its ``interval`` interval (``reports.ablation``: ``t`` or ``bootstrap``); and
    ``captions.md``, one caption per figure.

    ``envs`` also fixes the column order. ``reps``/``seed``: bootstrap resamples and seed.
    ``kinds``: run kinds read (default ``run``; None: all). ``notify`` receives one line per
    resolved duplicate (None: silent). ``final_window``: each run's final score is the mean of its last
    ``final_window`` evaluations (`reports.collect.final_over_last`; default 1, the last one, the paper's)
    in every table. Returns file name -> path. Raises ``ReportInputError`` on bad input.
    """
    source = as_source(source, experiment_names, include_unfinished, kinds)
    runs = _selected_runs(source, include_unfinished, budget, methods, envs, kinds, notify)
    require_unique_cells(runs)
    curves = source.curves(runs)
    runs = final_over_last(runs, curves, final_window)
    out_dir.mkdir(parents=True, exist_ok=True)
    tables = _table1_tables(runs, envs, method_order, final_window)
    written = _write_table1(tables, out_dir)
    written.update(_write_table1_csv(tables, out_dir))
    written.update(_write_adaptation(runs, out_dir, envs, method_order, final_window))
    aggregate = aggregate_markdown(runs, envs, method_order, reps, seed, final_window)
    written.update(_write_if_any(out_dir, "aggregate.md", aggregate))
    written.update(_write_if_any(out_dir, "ablation.md", ablation_markdown(runs, envs, reps, seed, interval)))
    suites = ordered(runs["suite"], tuple(SUITE_SHORT_NAMES))
    curve_files, captions = _write_curves(curves, out_dir, envs, method_order, suites)
    ablation_files, ablation_captions = _write_ablation_figure(curves, out_dir, envs)
    written.update(curve_files)
    written.update(ablation_files)
    written.update(_write_captions(out_dir, captions + ablation_captions))
    return written


def aggregate_markdown(
    runs: pd.DataFrame,
    envs: Sequence[str] | None,
    method_order: Sequence[str],
    reps: int,
    seed: int,
    final_window: int = 1,
) -> str | None:
    """``aggregate.md``: one section per block of Table 1 (`table_blocks`) of a success-scored suite (the ML1
    tasks apart from the ML1 controls); for a return-scored suite of several envs where MetaCARD ran, first the
    probability of improvement over all of them (scale-free), then one section per env (returns of different envs
    are not comparable); None without runs."""
    sections = []
    order = [*method_order, *(m for m in REFERENCE_METHODS if m not in method_order)]
    for suite in ordered(runs["suite"], tuple(SUITE_SHORT_NAMES)):
        suite_runs = runs[runs["suite"] == suite]
        if score_spec(suite).metric == "success_rate":
            groups = table_blocks(suite_runs, envs)
        else:
            suite_envs = [env for env in envs if env in set(suite_runs["env"])] if envs else None
            every = suite_envs or ordered(suite_runs["env"], PAPER_ENV_ORDER)
            groups = [(env_label(env), [env]) for env in every]
            ran = set(zip(suite_runs["method"], suite_runs["variant"], strict=True))
            if len(every) > 1 and AGGREGATE_REFERENCE in ran:
                groups.insert(0, (f"{suite_label(suite)}, all tasks", list(every)))
        for title, group_envs in groups:
            aggregate = build_aggregate(suite_runs, group_envs, order, reps=reps, seed=seed, final_window=final_window)
            sections.append(f"## {title}\n\n{to_markdown(aggregate)}")
    return "\n".join(sections) if sections else None


def ablation_markdown(
    runs: pd.DataFrame, envs: Sequence[str] | None, reps: int, seed: int, interval: Interval
) -> str | None:
    """``ablation.md``: each MetaCARD variant's final score and adaptation gain against the default, on the envs
    where both ran; None where no env has two variants."""
    method, _ = ABLATION
    varied = ablation_envs(runs, method)
    order = [env for env in envs if env in varied] if envs else varied
    if not order:
        return None
    parts = []
    for title, score in (("Final score", "final"), ("Adaptation gain", "gain")):
        table = build_ablation(runs, method, order, reps=reps, seed=seed, score=score, interval=interval)
        if any(cell.text != MISSING for row in table.rows for cell in row.cells):  # gain: needs return_episode_1
            parts.append(f"## {title}\n\n{to_markdown(table)}")
    return "\n".join(parts)


def _write_curves(
    curves: pd.DataFrame, out_dir: Path, envs: Sequence[str] | None, method_order: Sequence[str], suites: list[str]
) -> tuple[dict[str, Path], list[str]]:
    """``curves_<suite>`` per suite, and each figure's line of ``captions.md``."""
    written: dict[str, Path] = {}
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
    return written, captions


def _write_ablation_figure(
    curves: pd.DataFrame, out_dir: Path, envs: Sequence[str] | None
) -> tuple[dict[str, Path], list[str]]:
    """``ablation`` where MetaCARD has variants (`_ablation_variants`), and its line of ``captions.md``; nothing
    otherwise."""
    method, pair = ABLATION
    variants = _ablation_variants(curves, method, pair)
    if variants is None:
        return {}, []
    written = dict(save_figure(plot_ablation(curves, envs, method, variants), out_dir, "ablation"))
    ablation_curves = curves[(curves["method"] == method) & curves["variant"].isin(variants)]
    others = ", ".join(method_label(method, variant) for variant in variants[1:])
    what = f"Meta-test score of {method_label(method)} and its variants ({others})"
    if variants == list(pair):
        what = f"Meta-test score of {method_label(method)} with and without L_CARD (beta = 0)"
    return written, [f"- `ablation`: {_curve_caption(ablation_curves[ablation_curves['split'] == 'test'], what)}"]


def _write_captions(out_dir: Path, captions: list[str]) -> dict[str, Path]:
    """``captions.md``, one line per figure; no file without figures."""
    if not captions:
        return {}
    return {"captions.md": _write(out_dir / "captions.md", "# Figure captions\n\n" + "\n".join(captions) + "\n")}


def render_tsne(
    source: str | RunSource,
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
    """Fig. 6: t-SNE of each method's latents on ``env``, one panel per method, written to ``tsne_<env>.png``
    with the separation scores in ``tsne_<env>.md``: per run its ``latents_tsne.npz`` (the t-SNE study's
    embedding, several trials per task, or a results record's ``latents_tsne``) where it has one, else its
    ``latents.npz`` (the last evaluation's, one latent per task and trial).

    Per method, the run of seed ``seed`` (default: its smallest seed) is used; ``split`` is
    "train", "test" or "all" (colours then distinguish train and test tasks). Methods whose
    run has no ``latents.npz`` are listed in the Markdown. ``random_state`` seeds t-SNE and
    the probe's folds.
    """
    source = as_source(source, experiment_names, include_unfinished, kinds)
    runs = _selected_runs(source, include_unfinished, budget, methods, [env], kinds, notify)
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
    files, _ = render_tsne_runs(source, out_dir, env, chosen_runs, TSNE_SOURCES, split, random_state, skipped)
    return files


def _tsne_caption(env: str, split: str, panels: Sequence[TsnePanel]) -> str:
    """The t-SNE figure's caption: what a point and a colour are, how many of them, what the titles' scores are."""
    counts = sorted({panel.labels.size for panel in panels})
    tasks = sorted({np.unique(panel.labels).size for panel in panels})
    points = f"{counts[0]}" if len(counts) == 1 else f"{counts[0]}–{counts[-1]}"
    num_tasks = f"{tasks[0]}" if len(tasks) == 1 else f"{tasks[0]}–{tasks[-1]}"
    text = (
        f"t-SNE of latent contexts on {env_label(env)} ({split} tasks), one panel per method (the seed in its"
        f" title): each point is the posterior mean z of one task in one meta-test trial, coloured by task (key"
        f" below the panels); {points} points over {num_tasks} tasks per panel. Under each title, the silhouette"
        " and the cross-validated probe accuracy of task identity in the latent space itself (not in the 2-D map)"
    )
    if all(panel.untrained is not None for panel in panels):
        return text + f", each beside the same score of the {REFERENCES['z_untrained']} (iteration 0) on the same rows."
    if any(panel.untrained is not None for panel in panels):
        return text + f"; where known, beside the same score of the {REFERENCES['z_untrained']} (iteration 0)."
    return text + "."


def _set_caption(out_dir: Path, stem: str, text: str) -> Path:
    """``captions.md`` in ``out_dir`` with the entry of figure ``stem`` set to ``text``; the other entries (the
    curves' and the ablation's, written by `render_all`) are kept."""
    path = out_dir / "captions.md"
    lines = path.read_text(encoding="utf-8").rstrip("\n").splitlines() if path.exists() else ["# Figure captions", ""]
    entry = f"- `{stem}`: "
    lines = [line for line in lines if not line.startswith(entry)] + [entry + text]
    return _write(path, "\n".join(lines) + "\n")


@dataclass(frozen=True)
class _ScoredLatents:
    """One run's latents of the chosen split, their task labels and separation scores."""

    title: str
    latents: Latents
    labels: np.ndarray  # [K] task index, or "split/task" with split "all"
    scores: dict[str, float]  # `separation_scores`


def _score_runs(
    source: RunSource, runs: Sequence[tuple[str, str]], names: Sequence[str], split: str, random_state: int
) -> tuple[list[_ScoredLatents], list[str]]:
    """Stage 1 of `render_tsne_runs`: each (title, run_id)'s latents, from the first of the artifact ``names``
    it has, with their scores; and a line per run that cannot be drawn, saying why."""
    scored, skipped, artifact = [], [], " or ".join(names)
    with TemporaryDirectory() as tmp:
        for title, run_id in runs:
            dst = Path(tmp) / run_id.replace("/", "_").replace(":", "_")
            found = (source.artifact(run_id, name, dst / Path(name).stem) for name in names)
            path = next((p for p in found if p is not None), None)
            label = title.rsplit(" (seed", 1)[0]
            if path is None:
                skipped.append(f"{label}: run {run_id} has no {artifact}")
                continue
            latents = Latents.from_npz(path).select(None if split == "all" else split)
            if latents.z.ndim < 2 or latents.z.shape[1] == 0:
                skipped.append(f"{label}: no latent context (its z has no dimensions)")
                continue
            labels = (
                np.char.add(np.char.add(latents.split, "/"), latents.task_index.astype(str))
                if split == "all"
                else latents.task_index
            )
            try:
                scores = separation_scores(latents.z, labels, random_state)
            except ReportInputError:  # e.g. a last evaluation's latents: one per task
                skipped.append(
                    f"{label}: run {run_id}'s {path.name} has too few latents per task to score"
                    f" (a {TSNE_ARTIFACT} of several trials would: docs/reports.md)"
                )
                continue
            scored.append(_ScoredLatents(title, latents, labels, scores))
    return scored, skipped


def _with_references(scored: Sequence[_ScoredLatents], split: str) -> list[tuple[str, Latents]]:
    """The (title, latents) of the runs whose latents hold references, which are scored on one split only."""
    return [(run.title, run.latents) for run in scored if run.latents.references and split != "all"]


def _reference_scores(
    scored: Sequence[_ScoredLatents], with_refs: Sequence[tuple[str, Latents]], random_state: int
) -> tuple[str, dict[str, dict[str, float]]] | None:
    """Stage 2 of `render_tsne_runs`: `reference_table` of the runs whose latents hold references (None without
    any), reusing their learned scores from stage 1."""
    if not with_refs:
        return None
    return reference_table(with_refs, random_state, learned={run.title: run.scores for run in scored})


def _untrained_scores(reference: tuple[str, dict[str, dict[str, float]]] | None) -> dict[str, dict[str, float]]:
    """The untrained encoder's `separation_scores` by title, read from `_reference_scores` (runs without
    ``z_untrained`` are left out)."""
    by_title = reference[1] if reference else {}
    prefix = "z_untrained/"
    return {
        title: {key[len(prefix) :]: value for key, value in scores.items() if key.startswith(prefix)}
        for title, scores in by_title.items()
        if any(key.startswith(prefix) for key in scores)
    }


def _tsne_markdown(
    env: str, split: str, scored: Sequence[_ScoredLatents], with_refs: Sequence[tuple[str, Latents]],
    artifact: str, skipped: Sequence[str], reference: tuple[str, dict[str, dict[str, float]]] | None,
) -> str:  # fmt: skip
    """Stage 4 of `render_tsne_runs`: ``tsne_<env>.md``, the separation scores of each run beside chance, the
    skipped runs, and the reference table (`_reference_scores`) where the latents hold references."""
    held = [REFERENCES[key] for key in held_references(with_refs)]
    rows = []
    for run in scored:
        chance = np.unique(run.labels, return_counts=True)[1].max() / run.labels.size  # the majority-class guess
        rows.append(
            f"| {run.title} | {run.latents.z.shape[0]} | {np.unique(run.labels).size} | "
            f"{run.scores['silhouette']:.3f} | {run.scores['probe_accuracy']:.3f} | {chance:.3f} |"
        )
    markdown = [
        "| Method | latents | tasks | silhouette | probe accuracy | probe chance |",
        "|---|---:|---:|---:|---:|---:|",
        *rows,
        "",
        f"Separation of task identity in the latent space, {env_label(env)} ({split} tasks): silhouette "
        "(Euclidean, [-1, 1]) and cross-validated logistic-regression probe accuracy, next to the accuracy "
        "of always guessing the most frequent task. An untrained encoder's latents are a fixed random function of "
        "the context and can already tell tasks apart: "
        + (
            f"the table below puts the same scores of the {' and of the '.join(held)} beside the learned ones."
            if with_refs
            else f"this {artifact} holds no references (the tsne study's latents_tsne.npz does; docs/reports.md)."
        ),
        *(f"- skipped {line}" for line in skipped),
    ]
    if reference:
        markdown += ["", reference[0]]
    return "\n".join(markdown) + "\n"


def tsne_scores_markdown(
    source: str | RunSource, env: str, runs: Sequence[tuple[str, str]], split: str = "test", random_state: int = 0
) -> str:
    """What `render_tsne_runs` writes to ``tsne_<env>.md`` (the separation scores, beside those of the references
    the latents hold), from each run's `TSNE_ARTIFACT` alone and without drawing: the results page's Fig. 6
    section. Deterministic in ``random_state``."""
    scored, skipped = _score_runs(as_source(source), runs, (TSNE_ARTIFACT,), split, random_state)
    if not scored:
        raise ReportInputError(f"no latents to score for {env}: " + "; ".join(skipped))
    with_refs = _with_references(scored, split)
    reference = _reference_scores(scored, with_refs, random_state)
    return _tsne_markdown(env, split, scored, with_refs, TSNE_ARTIFACT, skipped, reference)


def render_tsne_runs(
    source: str | RunSource,
    out_dir: Path,
    env: str,
    runs: Sequence[tuple[str, str]],
    artifact: str | Sequence[str] = "latents.npz",
    split: str = "test",
    random_state: int = 0,
    skipped: Sequence[str] = (),
) -> tuple[dict[str, Path], dict[str, dict[str, float]]]:
    """t-SNE panels of the given (title, run_id) runs from their ``artifact`` (keys of ``latents.npz``; several
    names: the first one each run has):
    writes ``tsne_<env>.{pdf,png}`` and ``tsne_<env>.md``, sets the figure's entry of ``captions.md``
    (`_set_caption`) and returns the files and the separation scores by title. A panel whose latents hold
    ``z_untrained`` shows the untrained encoder's scores beside its own."""
    names = (artifact,) if isinstance(artifact, str) else tuple(artifact)
    scored, unscored = _score_runs(as_source(source), runs, names, split, random_state)
    skipped = [*skipped, *unscored]
    if not scored:
        raise ReportInputError(f"nothing to draw for {env}: " + "; ".join(skipped))
    with_refs = _with_references(scored, split)
    reference = _reference_scores(scored, with_refs, random_state)
    untrained = _untrained_scores(reference)
    panels = [  # stage 3: the pictures
        TsnePanel(run.title, embed(run.latents.z, random_state), run.labels, run.scores, untrained.get(run.title))
        for run in scored
    ]
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = f"tsne_{env}"
    figure = plot_tsne(panels, f"t-SNE of latent contexts, {env_label(env)} ({split} tasks)")
    markdown = _tsne_markdown(env, split, scored, with_refs, " or ".join(names), skipped, reference)
    files = {
        **save_figure(figure, out_dir, stem),
        f"{stem}.md": _write(out_dir / f"{stem}.md", markdown),
        "captions.md": _set_caption(out_dir, stem, _tsne_caption(env, split, panels)),
    }
    return files, {run.title: run.scores for run in scored}
