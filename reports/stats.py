"""Statistics over seeds and tasks: mean ± standard error (the paper), and rliable's
interquartile mean, stratified-bootstrap confidence intervals and probability of
improvement (Agarwal et al. 2021), reimplemented with numpy/scipy because rliable 1.2
does not import with pandas 3.

Shapes: a *score matrix* is [R, T] (R runs = seeds, T tasks = envs). Bootstraps draw from
their own ``np.random.default_rng(seed)``, so the same call gives the same interval.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import pandas as pd
from numpy.typing import ArrayLike
from scipy import stats as scipy_stats

from reports.errors import ReportInputError
from reports.labels import DEFAULT_VARIANT

CELL_KEYS: tuple[str, ...] = ("method", "variant", "env", "seed")
"""A cell of a results table holds one run; a frame over several budgets or studies must be
filtered first."""

Statistic = Callable[[np.ndarray], float]
"""Maps a score matrix [R, T] to one number."""


def mean_and_se(x: ArrayLike) -> tuple[float, float]:
    """Mean and standard error of the mean of x [n]: ``std(ddof=1) / sqrt(n)``.

    With one value the spread is unknown; SE is returned as 0.0, so read n with it (Table 1
    prints such a cell as ``mean (n=1)``, never ``± 0.00``). Raises ValueError on an empty input.
    """
    values = np.asarray(x, dtype=float).ravel()
    if values.size == 0:
        raise ValueError("mean_and_se of an empty array")
    if values.size == 1:
        return float(values[0]), 0.0
    return float(values.mean()), float(values.std(ddof=1) / np.sqrt(values.size))


def t_interval(x: ArrayLike, alpha: float = 0.05) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and two-sided Student-t (1 - alpha) interval over axis 0 of x [n, P].

    Returns (mean, low, high), each [P]. With n = 1 the interval collapses onto the mean.
    """
    values = np.asarray(x, dtype=float)
    mean = values.mean(axis=0)
    n = values.shape[0]
    if n == 1:
        return mean, mean.copy(), mean.copy()
    half_width = scipy_stats.t.ppf(1 - alpha / 2, df=n - 1) * values.std(axis=0, ddof=1) / np.sqrt(n)
    return mean, mean - half_width, mean + half_width


def iqm(scores: ArrayLike) -> float:
    """Interquartile mean over all entries of scores (any shape, e.g. [R, T]): the mean of
    the middle 50 % after dropping ``int(0.25 n)`` values at each end (rliable's IQM)."""
    return float(scipy_stats.trim_mean(np.asarray(scores, dtype=float), 0.25, axis=None))


def _iqm_of_each(resamples: np.ndarray) -> np.ndarray:
    """`iqm` of each resample [reps, ...] in one call: [reps]. Equal to the loop over resamples, bit for bit
    (each row is partitioned and averaged as `iqm` does its one flattened array), and ~100x faster, which is
    what makes a results page with a few thousand bootstrap draws per cell render in seconds."""
    return scipy_stats.trim_mean(resamples.reshape(resamples.shape[0], -1), 0.25, axis=1)


BATCHED: dict[Statistic, Callable[[np.ndarray], np.ndarray]] = {iqm: _iqm_of_each}
"""A statistic's version over a stack of resamples [reps, R, T] -> [reps]; one not listed is looped."""


def _stratified_resamples(score_matrix: np.ndarray, reps: int, rng: np.random.Generator) -> np.ndarray:
    """reps resamples [reps, R, T] of score_matrix [R, T]: within each task (column), R runs
    drawn with replacement, independently across tasks (rliable's stratified bootstrap)."""
    n_runs, n_tasks = score_matrix.shape
    rows = rng.integers(0, n_runs, size=(reps, n_runs, n_tasks))  # [reps, R, T]
    return score_matrix[rows, np.arange(n_tasks)]


def _percentile_interval(estimates: np.ndarray, alpha: float) -> tuple[float, float]:
    low, high = np.percentile(estimates, [100 * alpha / 2, 100 * (1 - alpha / 2)])
    return float(low), float(high)


def _as_score_matrix(x: ArrayLike) -> np.ndarray:
    matrix = np.asarray(x, dtype=float)
    if matrix.ndim != 2 or 0 in matrix.shape:
        raise ValueError(f"expected a non-empty score matrix [runs, tasks], got shape {matrix.shape}")
    return matrix


def stratified_bootstrap_ci(
    score_matrix: ArrayLike,
    statistic: Statistic = iqm,
    reps: int = 2000,
    alpha: float = 0.05,
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile (1 - alpha) interval of ``statistic`` over ``reps`` stratified-bootstrap
    resamples of score_matrix [R, T] (runs resampled within each task). Returns (low, high)."""
    matrix = _as_score_matrix(score_matrix)
    resamples = _stratified_resamples(matrix, reps, np.random.default_rng(seed))
    batched = BATCHED.get(statistic)
    estimates = batched(resamples) if batched else np.array([statistic(sample) for sample in resamples])
    return _percentile_interval(estimates, alpha)


def probability_of_improvement(x: ArrayLike, y: ArrayLike) -> float:
    """P(X > Y) of x [Rx, T] over y [Ry, T], averaged over the T tasks (rliable):
    per task, the Mann-Whitney count ``(#{x_i > y_j} + 0.5 #{x_i = y_j}) / (Rx Ry)``."""
    x_matrix, y_matrix = _as_score_matrix(x), _as_score_matrix(y)
    if x_matrix.shape[1] != y_matrix.shape[1]:
        raise ValueError(f"x and y cover different task counts: {x_matrix.shape[1]} vs {y_matrix.shape[1]}")
    return _probability_of_improvement(x_matrix, y_matrix)


def _probability_of_improvement(x: np.ndarray, y: np.ndarray) -> float:
    return float(_probabilities_of_improvement(x[None], y[None])[0])


def _probabilities_of_improvement(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) of each pair of stacked matrices x [B, Rx, T], y [B, Ry, T]: [B]."""
    pairs_x, pairs_y = x[:, :, None, :], y[:, None, :, :]  # [B, Rx, 1, T] vs [B, 1, Ry, T]
    wins = (pairs_x > pairs_y).mean(axis=(1, 2)) + 0.5 * (pairs_x == pairs_y).mean(axis=(1, 2))  # [B, T]
    return wins.mean(axis=1)


def probability_of_improvement_ci(
    x: ArrayLike, y: ArrayLike, reps: int = 2000, alpha: float = 0.05, seed: int = 0
) -> tuple[float, float]:
    """Percentile (1 - alpha) interval of ``probability_of_improvement(x, y)``; x [Rx, T] and
    y [Ry, T] are each stratified-resampled, independently of each other (rliable's
    ``StratifiedIndependentBootstrap``). Returns (low, high)."""
    probability_of_improvement(x, y)  # validates shapes
    rng = np.random.default_rng(seed)
    x_resamples = _stratified_resamples(_as_score_matrix(x), reps, rng)
    y_resamples = _stratified_resamples(_as_score_matrix(y), reps, rng)
    return _percentile_interval(_probabilities_of_improvement(x_resamples, y_resamples), alpha)


def difference_of_means_ci(
    x: ArrayLike, y: ArrayLike, reps: int = 2000, alpha: float = 0.05, seed: int = 0
) -> tuple[float, float]:
    """Percentile (1 - alpha) interval of ``mean(y) - mean(x)`` for two independent arms x [Rx]
    and y [Ry] (seeds of two variants): each arm resampled with replacement within itself, x's
    draws first, from one ``default_rng(seed)``. Returns (low, high)."""
    xs, ys = (np.asarray(a, dtype=float).ravel() for a in (x, y))
    if xs.size == 0 or ys.size == 0:
        raise ValueError(f"difference_of_means_ci needs both arms non-empty, got {xs.size} and {ys.size} values")
    rng = np.random.default_rng(seed)
    x_means = xs[rng.integers(0, xs.size, size=(reps, xs.size))].mean(axis=1)  # [reps]
    y_means = ys[rng.integers(0, ys.size, size=(reps, ys.size))].mean(axis=1)
    return _percentile_interval(y_means - x_means, alpha)


def welch_interval(x: ArrayLike, y: ArrayLike, alpha: float = 0.05) -> tuple[float, float]:
    """Welch's two-sided (1 - alpha) t interval of ``mean(y) - mean(x)`` for independent arms x [Rx] and
    y [Ry], each of two or more values: standard error ``sqrt(s_x²/Rx + s_y²/Ry)``, Welch–Satterthwaite
    degrees of freedom. Returns (low, high); both arms constant gives the point."""
    xs, ys = (np.asarray(a, dtype=float).ravel() for a in (x, y))
    if xs.size < 2 or ys.size < 2:
        raise ValueError(f"welch_interval needs two or more values per arm, got {xs.size} and {ys.size}")
    vx, vy = xs.var(ddof=1) / xs.size, ys.var(ddof=1) / ys.size  # squared standard errors
    delta = float(ys.mean() - xs.mean())
    if vx + vy == 0:
        return delta, delta
    df = (vx + vy) ** 2 / (vx**2 / (xs.size - 1) + vy**2 / (ys.size - 1))
    half_width = float(scipy_stats.t.ppf(1 - alpha / 2, df) * np.sqrt(vx + vy))
    return delta - half_width, delta + half_width


def require_unique_cells(frame: pd.DataFrame) -> None:
    """Raise ``ReportInputError`` if a (method, variant, env, seed) cell holds several runs,
    e.g. two budgets or two studies in one frame."""
    counts = frame.groupby(list(CELL_KEYS)).size()
    duplicates = counts[counts > 1]
    if len(duplicates):
        shown = ", ".join(
            f"{method}/{variant}/{env}/seed {seed} ({count} runs)"
            for (method, variant, env, seed), count in duplicates.head(5).items()
        )
        more = f" and {len(duplicates) - 5} more" if len(duplicates) > 5 else ""
        raise ReportInputError(
            f"duplicate runs for {shown}{more}; select one budget (--budget) or experiment (--experiment)"
        )


def score_matrix(
    frame: pd.DataFrame,
    method: str,
    tasks: Sequence[str],
    metric: str,
    variant: str = DEFAULT_VARIANT,
) -> np.ndarray:
    """Score matrix [S, T] of one (method, variant) from a ``load_runs`` frame: row s is the
    s-th smallest seed, column t is ``tasks[t]``, entries the ``metric`` column (e.g.
    ``eval/test/success_rate``), unscaled.

    Raises ``ReportInputError`` (a ValueError) on a duplicate (method, variant, env, seed)
    cell, on a missing one (a seed run on one task but not another, a task with no runs,
    a NaN metric), and if no run matches at all.
    """
    rows = frame[(frame["method"] == method) & (frame["variant"] == variant) & frame["env"].isin(tasks)]
    rows = rows.dropna(subset=[metric])
    if rows.empty:
        raise ReportInputError(f"no runs with {metric} for {method}/{variant} on {', '.join(tasks)}")
    require_unique_cells(rows)
    table = rows.pivot(index="seed", columns="env", values=metric).reindex(columns=list(tasks))  # [S, T]
    missing = [f"{env}/seed {seed}" for seed in table.index for env in tasks if np.isnan(table.loc[seed, env])]
    if missing:
        shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
        raise ReportInputError(f"{method}/{variant} has no finished run with {metric} for {shown}")
    return table.sort_index().to_numpy(dtype=float)
