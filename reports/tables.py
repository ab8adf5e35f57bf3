"""Table 1 of the paper (final score per method and env, Train and Test, mean ± SE over
seeds) and the aggregate table beyond it (IQM with stratified-bootstrap CIs, probability
of improvement of MetaCARD over each baseline). Both are ``render.Table`` values; render
them with ``to_markdown``, ``to_latex`` or ``to_html``.

Input: a ``collect.load_runs`` frame, already filtered to one budget/study (a cell with
two runs raises ``ReportInputError``).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence

import numpy as np
import pandas as pd

from reports.collect import metric_key
from reports.errors import ReportInputError
from reports.labels import (
    AVERAGE_RETURN,
    DEFAULT_VARIANT,
    GOAL_REVEALED_ENVS,
    PAPER_ENV_ORDER,
    PAPER_METHOD_ORDER,
    REFERENCE_METHODS,
    REVEALED_MARK,
    SPLITS,
    SUCCESS_PERCENT,
    ScoreSpec,
    env_label,
    method_label,
    ordered,
    ordered_rows,
    score_spec,
)
from reports.render import MISSING, Cell, Row, Table, to_html, to_latex, to_markdown
from reports.stats import (
    iqm,
    mean_and_se,
    probability_of_improvement,
    probability_of_improvement_ci,
    require_unique_cells,
    score_matrix,
    stratified_bootstrap_ci,
    welch_interval,
)

__all__ = [
    "AGGREGATE_REFERENCE",
    "build_adaptation_gain",
    "build_aggregate",
    "build_table1",
    "env_scores",
    "summarise_final",
    "to_html",
    "to_latex",
    "to_markdown",
]

SUBCOLUMNS: tuple[str, ...] = tuple(split.capitalize() for split in SPLITS)
SUMMARY_COLUMNS: tuple[str, ...] = (
    "method", "variant", "label", "env", "suite", "split", "metric", "n_seeds", "mean", "se"
)  # fmt: skip


def env_scores(frame: pd.DataFrame, envs: Sequence[str]) -> dict[str, ScoreSpec]:
    """The score of each env, from its ``suite`` tag; raises if an env has several suites."""
    specs = {}
    for env in envs:
        suites = frame.loc[frame["env"] == env, "suite"].unique()
        if len(suites) > 1:
            raise ReportInputError(f"env {env!r} is tagged with several suites: {sorted(suites)}")
        if len(suites) == 0:
            raise ReportInputError(f"no runs for env {env!r}")
        specs[env] = score_spec(suites[0])
    return specs


def _select_envs(frame: pd.DataFrame, envs: Sequence[str] | None) -> list[str]:
    return ordered(frame["env"], PAPER_ENV_ORDER) if envs is None else list(envs)


def summarise_final(frame: pd.DataFrame, envs: Sequence[str] | None = None) -> pd.DataFrame:
    """Mean and standard error over seeds of the final score of every (method, variant,
    env, split), scaled for display (success in percent, return as is).

    Returns ``SUMMARY_COLUMNS``, one row per cell with at least one run; seeds without
    the metric (NaN) are not counted.
    """
    require_unique_cells(frame)
    envs = _select_envs(frame, envs)
    records = []
    for env, spec in env_scores(frame, envs).items():
        env_rows = frame[frame["env"] == env]
        for split in SPLITS:
            key = metric_key(split, spec.metric)
            for (method, variant), group in env_rows.groupby(["method", "variant"]):
                values = group[key].dropna().to_numpy(dtype=float) * spec.scale  # [S]
                if values.size == 0:
                    continue
                mean, se = mean_and_se(values)
                records.append(
                    (method, variant, method_label(method, variant), env, group["suite"].iloc[0],
                     split, spec.metric, values.size, mean, se)
                )  # fmt: skip
    return pd.DataFrame(records, columns=list(SUMMARY_COLUMNS))


def mark_best(cells: list[Cell], decimals: int) -> list[Cell]:
    """Bold the column's highest value and every value less than one displayed unit
    (``10**-decimals``) below it: differences the reader cannot see are ties, all bold.
    A column where every present value ties (all 0.00, or a single entry) has no bold:
    nothing stands out."""
    present = [cell.value for cell in cells if cell.value is not None]
    if not present:
        return cells
    best, unit = max(present), 10.0**-decimals * (1 - 1e-9)  # a difference of exactly one unit is visible

    def tie(value: float | None) -> bool:
        return value is not None and best - value < unit

    if all(tie(value) for value in present):
        return cells
    return [Cell(cell.text, cell.value, tie(cell.value)) for cell in cells]


def _mark_meta_rl(cells: list[Cell], row_keys: Sequence[tuple[str, str]], decimals: int) -> list[Cell]:
    """`mark_best` over the meta-RL rows of a column only: the reference rows (memoryless SAC, the oracle)
    bound what inference can add; they are not contenders, so they are never bolded."""
    ranked = [r for r, (method, _) in enumerate(row_keys) if method not in REFERENCE_METHODS]
    marked = dict(zip(ranked, mark_best([cells[r] for r in ranked], decimals), strict=True))
    return [marked.get(r, cell) for r, cell in enumerate(cells)]


def tie_rule(decimals: int) -> str:
    """The bolding rule of ``_mark_meta_rl`` in words, for captions."""
    return (
        f"best meta-RL mean per column in bold (the reference rows, SAC and the oracle, are not ranked), with every"
        f" mean less than {10.0**-decimals:.{decimals}f} below it (a tie at the displayed precision); no bold where"
        " all tie"
    )


def cell_text(mean: float, se: float, n_seeds: int, decimals: int) -> str:
    """``"mean ± SE"``; with one seed the SE is unknown, so ``"mean (n=1)"``."""
    if n_seeds == 1:
        return f"{mean:.{decimals}f} (n=1)"
    return f"{mean:.{decimals}f} ± {se:.{decimals}f}"


def final_words(final_window: int) -> str:
    """What a run's final score is, for captions: its last evaluation, or its last ``final_window`` averaged."""
    return "" if final_window == 1 else f" (each run's mean over its last {final_window} evaluations)"


def _table1_caption(
    specs: dict[str, ScoreSpec], summary: pd.DataFrame, decimals: int, final_window: int = 1
) -> tuple[str, tuple[str, ...]]:
    """Caption naming the scores, and a note on seed counts where a cell has an unusual one."""
    return_envs = [env_label(env) for env, spec in specs.items() if spec == AVERAGE_RETURN]
    if len(return_envs) == len(specs):
        scores = AVERAGE_RETURN.unit
    else:
        on_returns = f" and {AVERAGE_RETURN.unit} on {', '.join(return_envs)}" if return_envs else ""
        scores = SUCCESS_PERCENT.unit + on_returns
    single = " (n=1: one seed, no standard error)" if (summary["n_seeds"] == 1).any() else ""
    caption = (
        f"Final meta-test {scores}{final_words(final_window)}: mean ± standard error over seeds{single}; "
        f"{tie_rule(decimals)}; {MISSING}: no finished run."
    )
    if summary.empty:
        return caption, ()
    typical = Counter(summary["n_seeds"]).most_common(1)[0][0]
    odd = []
    for (label, env), cell in summary.groupby(["label", "env"], sort=False):
        counts = "/".join(str(n) for n in cell["n_seeds"].unique())
        if counts != str(typical):
            odd.append(f"{label} on {env_label(env)}: {counts}")
    return caption, (f"Seeds per cell: {typical}" + (f", except {'; '.join(odd)}" if odd else "") + ".",)


def _row_order(frame: pd.DataFrame, method_order: Sequence[str]) -> list[tuple[str, str]]:
    """Rows: the meta-RL methods in ``method_order`` (unknown ones appended), then the reference rows."""
    order = [*[m for m in method_order if m not in REFERENCE_METHODS], *REFERENCE_METHODS]
    keys = ordered_rows(zip(frame["method"], frame["variant"], strict=True), order)
    return [k for k in keys if k[0] not in REFERENCE_METHODS] + [k for k in keys if k[0] in REFERENCE_METHODS]


def _group_label(env: str) -> str:
    return env_label(env) + (REVEALED_MARK if env in GOAL_REVEALED_ENVS else "")


REVEALED_NOTE = (
    f"{REVEALED_MARK} The goal is a fixed offset of an object the observation shows (harness envs --inference):"
    " a memoryless policy can solve the task, so these columns measure control, not task inference."
)


def _difference_cell(x: np.ndarray, y: np.ndarray, decimals: int, bound: float | None = None) -> Cell:
    """``mean(y) − mean(x)`` with Welch's 95 % t interval (docs/reports.md), clipped to ±``bound`` where given
    (the widest a difference of two bounded scores can be); one seed in an arm: ``(n=1)``."""
    if x.size == 0 or y.size == 0:
        return Cell(MISSING)
    delta = float(y.mean() - x.mean())
    if x.size < 2 or y.size < 2:
        return Cell(f"{delta:.{decimals}f} (n={min(x.size, y.size)})")
    low, high = welch_interval(x, y)
    if bound is not None:  # two seeds an arm: 1-2 degrees of freedom, a t quantile of 4.3-12.7
        low, high = max(low, -bound), min(high, bound)
    return Cell(_interval_text(delta, low, high, decimals))


def _gap_row(frame: pd.DataFrame, envs: Sequence[str], specs: dict[str, ScoreSpec], decimals: int) -> Row | None:
    """Inference gap per column: oracle − sac, over their seeds; None without both reference methods."""
    sac, oracle = REFERENCE_METHODS
    default = frame[frame["variant"] == DEFAULT_VARIANT]
    if not {sac, oracle} <= set(default["method"]):
        return None
    cells = []
    for env in envs:
        spec = specs[env]
        for split in SPLITS:
            key = metric_key(split, spec.metric)
            arm = {
                m: default.loc[(default["method"] == m) & (default["env"] == env), key].dropna().to_numpy(float)
                * spec.scale
                for m in (sac, oracle)
            }
            bound = None if spec.bounds is None else spec.bounds[1] - spec.bounds[0]  # success: ±100 points
            cells.append(_difference_cell(arm[sac], arm[oracle], decimals, bound))
    return Row(f"Inference gap ({oracle} − {sac})", tuple(cells))


def build_table1(
    frame: pd.DataFrame,
    envs: Sequence[str] | None = None,
    method_order: Sequence[str] = PAPER_METHOD_ORDER,
    decimals: int = 2,
    label: str = "tab:table1",
    final_window: int = 1,
) -> Table:
    """Table 1: rows = (method, variant) in ``method_order`` (unknown methods appended,
    variants after their method's default), then the reference rows ``sac`` and ``oracle`` and, where both
    ran, their difference (the inference gap, Welch 95 % interval); a Train and a Test column per env
    (paper order unless ``envs`` is given), cells ``"mean ± SE"`` with ``decimals`` decimals. Bold marks the
    best meta-RL method; a column of a task whose goal the observation reveals carries `REVEALED_MARK`.
    ``final_window``: how many last evaluations each run's final score in ``frame`` averages
    (`reports.collect.final_over_last`), named in the caption."""
    envs = _select_envs(frame, envs)
    frame = frame[frame["env"].isin(envs)]
    specs = env_scores(frame, envs)
    summary = summarise_final(frame, envs).set_index(["method", "variant", "env", "split"])
    row_keys = _row_order(frame, method_order)
    columns = [[] for _ in range(len(envs) * len(SPLITS))]  # one list of cells per column
    for method, variant in row_keys:
        for i, (env, split) in enumerate((env, split) for env in envs for split in SPLITS):
            key = (method, variant, env, split)
            if key in summary.index:
                mean, se, n = summary.loc[key, "mean"], summary.loc[key, "se"], int(summary.loc[key, "n_seeds"])
                columns[i].append(Cell(cell_text(mean, se, n, decimals), float(mean)))
            else:
                columns[i].append(Cell(MISSING))
    columns = [_mark_meta_rl(column, row_keys, decimals) for column in columns]
    rows = [
        Row(method_label(method, variant), tuple(column[r] for column in columns))
        for r, (method, variant) in enumerate(row_keys)
    ]
    gap = _gap_row(frame, envs, specs, decimals)
    rows += [gap] if gap is not None else []
    caption, notes = _table1_caption(specs, summary.reset_index(), decimals, final_window)
    if gap is not None:
        notes += (
            "Inference gap: the oracle's mean minus the memoryless SAC's, with Welch's 95 % t interval where both"
            " have two or more seeds (on success rates clipped to ±100, the widest a difference of two success"
            " rates can be); it is what task inference can add on this task at this budget.",
        )
    if set(envs) & GOAL_REVEALED_ENVS:
        notes += (REVEALED_NOTE,)
    return Table(
        caption=caption,
        label=label,
        row_header="Method",
        groups=tuple(_group_label(env) for env in envs),
        subcolumns=SUBCOLUMNS,
        rows=tuple(rows),
        notes=notes,
    )


GAIN_KEYS = ("return", "return_episode_1")
"""The adaptation gain reads the scored episode's return and the first (prior-belief) episode's."""


def build_adaptation_gain(
    frame: pd.DataFrame,
    envs: Sequence[str] | None = None,
    method_order: Sequence[str] = PAPER_METHOD_ORDER,
    decimals: int = 2,
    final_window: int = 1,
) -> Table:
    """Every method's adaptation gain per env and split: the scored episode's return minus the first
    episode's (acting on the prior belief, before any context), mean ± SE over seeds. Positive: the
    method used what it collected. A memoryless method's gain is the episodes' noise. ``final_window``:
    as `build_table1`'s."""
    envs = _select_envs(frame, envs)
    frame = frame[frame["env"].isin(envs)]
    row_keys = _row_order(frame, method_order)
    rows = []
    for method, variant in row_keys:
        cells = []
        for env in envs:
            runs = frame[(frame["method"] == method) & (frame["variant"] == variant) & (frame["env"] == env)]
            for split in SPLITS:
                scored, first = (runs[metric_key(split, key)] for key in GAIN_KEYS)
                gain = (scored - first).dropna().to_numpy(dtype=float)  # [S]
                if gain.size == 0:
                    cells.append(Cell(MISSING))
                    continue
                mean, se = mean_and_se(gain)
                cells.append(Cell(cell_text(mean, se, gain.size, decimals), float(mean)))
        rows.append(Row(method_label(method, variant), tuple(cells)))
    return Table(
        caption="Adaptation gain: return of the scored meta-test episode minus the return of the first episode"
        f" (prior belief, no context yet){final_words(final_window)}, mean ± standard error over seeds"
        f" (n=1: one seed); {MISSING}: no run or no first-episode return.",
        label="tab:adaptation",
        row_header="Method",
        groups=tuple(_group_label(env) for env in envs),
        subcolumns=SUBCOLUMNS,
        rows=tuple(rows),
        notes=(REVEALED_NOTE,) if set(envs) & GOAL_REVEALED_ENVS else (),
    )


def _interval_text(point: float, low: float, high: float, decimals: int) -> str:
    return f"{point:.{decimals}f} [{low:.{decimals}f}, {high:.{decimals}f}]"


AGGREGATE_REFERENCE: tuple[str, str] = ("metacard", DEFAULT_VARIANT)
"""The (method, variant) whose probability of improving on each row the aggregate gives."""


def build_aggregate(
    frame: pd.DataFrame,
    envs: Sequence[str] | None = None,
    method_order: Sequence[str] = PAPER_METHOD_ORDER,
    reference: tuple[str, str] = AGGREGATE_REFERENCE,
    reps: int = 2000,
    alpha: float = 0.05,
    seed: int = 0,
    decimals: int = 2,
    final_window: int = 1,
) -> Table:
    """Aggregate over envs: per (method, variant), the IQM over its [seeds, envs] score
    matrix with a stratified-bootstrap (1 - alpha) CI, and the probability that
    ``reference`` improves on it, with its CI, for Train and Test.

    All envs must share one score. Returns of several envs get no IQM (raw returns of different tasks are not
    comparable without normalisation), only the probability of improvement, which ranks runs within each task
    and so pools tasks of any scale; it needs ``reference`` runs. A row's matrix holds the seeds it finished on
    every env; a note names the runs it left out, and a row with no such seed shows ``MISSING`` with a note
    saying why. Without ``reference`` runs the probability columns are left out.
    ``final_window``: as in `build_table1` (for the caption; ``frame`` already holds the scores).
    """
    envs = _select_envs(frame, envs)
    frame = frame[frame["env"].isin(envs)]
    spec = _aggregate_score(frame, envs)
    require_unique_cells(frame)
    row_keys = ordered_rows(zip(frame["method"], frame["variant"], strict=True), method_order)
    with_reference = reference in row_keys
    pooled_returns = spec.metric == "return" and len(envs) > 1
    if pooled_returns and not with_reference:
        raise ReportInputError(
            f"returns of {envs} are not comparable across envs: an aggregate of several needs"
            f" {method_label(*reference)} runs for the probability of improvement (or aggregate one env at a time)"
        )
    matrices, notes = _score_matrices(frame, envs, spec, row_keys)
    columns = [] if pooled_returns else _iqm_columns(matrices, row_keys, reps, alpha, seed, decimals)
    groups = [] if pooled_returns else [f"IQM {spec.unit}"]
    if with_reference:
        columns += _improvement_columns(matrices, row_keys, reference, reps, alpha, seed, decimals)
        groups.append(f"P({method_label(*reference)} > row)")
    rows = tuple(
        Row(method_label(method, variant), tuple(column[r] for column in columns))
        for r, (method, variant) in enumerate(row_keys)
    )
    caption = _aggregate_caption(envs, reps, alpha, seed, decimals, final_window)
    if pooled_returns:
        caption = _pooled_returns_caption(envs, reference, reps, alpha, seed, final_window)
    return Table(
        caption=caption,
        label="tab:aggregate-" + "-".join(envs),
        row_header="Method",
        groups=tuple(groups),
        subcolumns=SUBCOLUMNS,
        rows=rows,
        notes=tuple(notes),
    )


Matrices = dict[tuple[str, str, str], np.ndarray]
"""Score matrices [S, T] (seeds × envs, scaled for display) by (method, variant, split)."""


def _aggregate_score(frame: pd.DataFrame, envs: Sequence[str]) -> ScoreSpec:
    """The one score of ``envs``; raises where they are scored differently, or are several return-scored envs."""
    specs = set(env_scores(frame, envs).values())
    if len(specs) != 1:
        raise ReportInputError(f"envs {envs} are scored differently; aggregate one suite at a time")
    (spec,) = specs
    return spec


def _score_matrices(
    frame: pd.DataFrame, envs: Sequence[str], spec: ScoreSpec, row_keys: Sequence[tuple[str, str]]
) -> tuple[Matrices, list[str]]:
    """Every row's score matrix per split, over the seeds it finished on every env (`_common_seeds`), and a
    note per row and split whose matrix left runs out or is empty (one note per row where both splits say the
    same)."""
    matrices: Matrices = {}
    notes = []
    for method, variant in row_keys:
        said = {}  # split -> what its score matrix left out, or why there is none
        for split in SPLITS:
            metric = metric_key(split, spec.metric)
            try:
                matrix = score_matrix(frame, method, envs, metric, variant)
            except ReportInputError as error:
                seeds, left_out = _common_seeds(frame, method, variant, envs, metric)
                if not seeds:
                    said[split] = str(error)
                    continue
                matrix = score_matrix(frame[frame["seed"].isin(seeds)], method, envs, metric, variant)
                listed = ", ".join(str(seed) for seed in seeds)
                said[split] = f"over seed{'s' * (len(seeds) > 1)} {listed} only, run on every env; left out: {left_out}"
            matrices[(method, variant, split)] = matrix * spec.scale
        label = method_label(method, variant)
        generic = {message.replace(f"eval/{split}/", "eval/{train,test}/") for split, message in said.items()}
        if len(said) == len(SPLITS) and len(generic) == 1:
            notes.append(f"{label}: {generic.pop()}")  # both splits say the same: one note
        else:
            notes.extend(f"{label} ({split}): {message}" for split, message in said.items())
    return matrices, notes


def _common_seeds(
    frame: pd.DataFrame, method: str, variant: str, envs: Sequence[str], metric: str
) -> tuple[list[int], str]:
    """The seeds of (method, variant) with a finished ``metric`` on every env of ``envs``, and its other runs
    (``"<env>/seed <k>, ..."``), which a complete [seeds, envs] matrix must leave out. Stratified bootstrap
    and IQM need the same seeds on every env (rliable's score matrix); a campaign that runs seed 0 everywhere
    first and seed 1 on some envs aggregates over seed 0."""
    rows = frame[(frame["method"] == method) & (frame["variant"] == variant) & frame["env"].isin(envs)]
    rows = rows.dropna(subset=[metric])
    per_env = [set(rows.loc[rows["env"] == env, "seed"]) for env in envs]
    seeds = sorted(set.intersection(*per_env)) if per_env else []
    others = rows[~rows["seed"].isin(seeds)].sort_values(["env", "seed"])
    return seeds, ", ".join(f"{env}/seed {seed}" for env, seed in zip(others["env"], others["seed"], strict=True))


def _iqm_columns(
    matrices: Matrices, row_keys: Sequence[tuple[str, str]], reps: int, alpha: float, seed: int, decimals: int
) -> list[list[Cell]]:
    """One column per split: each row's IQM with its stratified-bootstrap CI, the best meta-RL row in bold
    (`_mark_meta_rl`)."""
    columns = []
    for split in SPLITS:
        column = []
        for method, variant in row_keys:
            matrix = matrices.get((method, variant, split))
            if matrix is None:
                column.append(Cell(MISSING))
                continue
            point = iqm(matrix)
            if matrix.shape[0] == 1:  # one seed a task: every resample is the matrix itself
                column.append(Cell(f"{point:.{decimals}f} (n=1)", point))
                continue
            low, high = stratified_bootstrap_ci(matrix, iqm, reps, alpha, seed)
            column.append(Cell(_interval_text(point, low, high, decimals), point))
        columns.append(_mark_meta_rl(column, row_keys, decimals))
    return columns


def _improvement_columns(
    matrices: Matrices,
    row_keys: Sequence[tuple[str, str]],
    reference: tuple[str, str],
    reps: int,
    alpha: float,
    seed: int,
    decimals: int,
) -> list[list[Cell]]:
    """One column per split: the probability that ``reference`` improves on each row, with its CI
    (``MISSING`` in the reference's own row and where either matrix is incomplete)."""
    columns = []
    for split in SPLITS:
        x = matrices.get((*reference, split))
        column = []
        for method, variant in row_keys:
            y = matrices.get((method, variant, split))
            if x is None or y is None or (method, variant) == reference:
                column.append(Cell(MISSING))
                continue
            point = probability_of_improvement(x, y)
            if x.shape[0] == 1 and y.shape[0] == 1:  # one seed each: a zero-width interval would claim certainty
                column.append(Cell(f"{point:.{decimals}f} (n=1)"))
                continue
            low, high = probability_of_improvement_ci(x, y, reps, alpha, seed)
            column.append(Cell(_interval_text(point, low, high, decimals)))
        columns.append(column)
    return columns


def _pooled_returns_caption(
    envs: Sequence[str], reference: tuple[str, str], reps: int, alpha: float, seed: int, final_window: int = 1
) -> str:
    confidence = f"{100 * (1 - alpha):g}%"
    return (
        f"Probability of improvement over {', '.join(env_label(env) for env in envs)}{final_words(final_window)}:"
        f" per task, the chance that a {method_label(*reference)} run's final return beats the row's (ties count"
        " half), averaged over the tasks (rliable); it ranks runs within each task, so tasks of any return scale"
        " pool, while an IQM of raw returns would not (no IQM column). With one seed a task it is the share of"
        f" tasks {method_label(*reference)} wins, shown (n=1); else with a {confidence} stratified-bootstrap"
        f" percentile CI ({reps} resamples, seed {seed})."
    )


def _aggregate_caption(
    envs: Sequence[str], reps: int, alpha: float, seed: int, decimals: int, final_window: int = 1
) -> str:
    confidence = f"{100 * (1 - alpha):g}%"
    return (
        f"Aggregate over {', '.join(env_label(env) for env in envs)}{final_words(final_window)}: interquartile"
        " mean over seeds × envs "
        f"and probability of improvement (rliable), each with a {confidence} stratified-bootstrap "
        f"percentile CI ({reps} resamples, seed {seed}; none where the score matrices hold one seed, marked"
        f" (n=1): every resample would be the same); {tie_rule(decimals).replace('mean', 'IQM')}."
    )
