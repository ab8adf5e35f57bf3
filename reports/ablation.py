"""The ablation table beside Fig. 7: each variant of one method against its default, per env.

Rows are the method's variants, the default first; per env a Train and a Test column. The default's
cell is its final score (mean ± SE over seeds), every other variant's the difference of means
``variant − default`` with a 95 % interval over seeds (paired on the seeds both arms ran, else of two
independent arms), so a reader sees at once whether a component's effect is distinguishable from seed
noise. ``interval="t"`` (the default) is Student's t on the paired differences, Welch's t for
independent arms; ``"bootstrap"`` the percentile bootstrap (``stats.stratified_bootstrap_ci`` on the
differences, ``stats.difference_of_means_ci``). At the 2–5 seeds a CPU study affords the percentile
bootstrap covers far less than 95 % (`bench/interval_coverage.py` on normal data: 0.50 at 2 seeds, 0.74
at 3, 0.86 at 5; paired t 0.95 at each), so t is the default. A difference with an arm of one seed gets no
interval: ``+0.30 (n=1)``.
``score="gain"`` tabulates the adaptation gain instead: the scored episode's return minus the first
(prior-belief) episode's, which moves when inference changes the behaviour even where the final score
barely does. Input: a ``collect.load_runs`` frame filtered to one budget/study.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pandas as pd

from reports.collect import metric_key
from reports.labels import (
    DEFAULT_INTERVAL,
    DEFAULT_VARIANT,
    INTERVALS,
    PAPER_ENV_ORDER,
    SPLITS,
    Interval,
    ScoreSpec,
    env_label,
    method_label,
    ordered,
    ordered_rows,
)
from reports.render import MISSING, Cell, Row, Table
from reports.stats import (
    difference_of_means_ci,
    mean_and_se,
    require_unique_cells,
    stratified_bootstrap_ci,
    t_interval,
    welch_interval,
)
from reports.tables import SUBCOLUMNS, cell_text, env_scores

__all__ = ["ablation_envs", "build_ablation"]


def ablation_envs(frame: pd.DataFrame, method: str) -> list[str]:
    """Envs where ``method`` has runs of its default and of at least one other variant, in the
    paper's order (others after, sorted)."""
    runs = frame[frame["method"] == method]
    varied = [
        env
        for env, group in runs.groupby("env")
        if DEFAULT_VARIANT in set(group["variant"]) and group["variant"].nunique() > 1
    ]
    return ordered(varied, PAPER_ENV_ORDER)


Score = Literal["final", "gain"]
GAIN_UNIT = "adaptation gain (scored − first-episode return)"


def _arm(frame: pd.DataFrame, variant: str, env: str, spec: ScoreSpec, split: str, score: Score) -> pd.Series:
    """One variant's values on ``env`` (scored by ``spec``), indexed by seed: its final score
    (display-scaled) or its gain."""
    rows = frame[(frame["variant"] == variant) & (frame["env"] == env)].set_index("seed").sort_index()
    if score == "gain":
        gain = rows[metric_key(split, "return")] - rows[metric_key(split, "return_episode_1")]
        return gain.dropna().astype(float)
    return rows[metric_key(split, spec.metric)].dropna().astype(float) * spec.scale


@dataclass(frozen=True)
class Difference:
    """``variant − default`` and its interval (None: an arm of one seed, whose spread is unknown), with
    the number of seeds it was paired on (0: independent arms; 1: both arms ran one and the same seed)."""

    delta: float
    interval: tuple[float, float] | None
    paired_on: int


def _difference(
    default: pd.Series, arm: pd.Series, interval: Interval, reps: int, alpha: float, seed: int
) -> Difference:
    """``variant − default`` with its (1 − alpha) interval.

    On the seeds both arms ran (two or more), one seed fixed both runs' initial weights, tasks and random
    streams (common random numbers), so the interval is of the per-seed differences over those seeds; seeds
    only one arm ran are left out. With fewer than two common seeds the arms are independent samples."""
    common = arm.index.intersection(default.index)
    if len(common) > 1:
        diffs = (arm[common] - default[common]).to_numpy()[:, None]  # [common seeds, 1]
        if interval == "t":
            _, low, high = (float(v[0]) for v in t_interval(diffs, alpha))
        else:
            low, high = stratified_bootstrap_ci(diffs, np.mean, reps, alpha, seed)
        return Difference(float(diffs.mean()), (low, high), len(common))
    delta = float(arm.mean() - default.mean())
    if min(arm.size, default.size) < 2:  # no spread to draw from; one seed run by both arms is still a pair
        return Difference(delta, None, int(arm.size == default.size == len(common) == 1))
    x, y = default.to_numpy(), arm.to_numpy()
    bounds = welch_interval(x, y, alpha) if interval == "t" else difference_of_means_ci(x, y, reps, alpha, seed)
    return Difference(delta, bounds, 0)


def _difference_text(difference: Difference, decimals: int) -> str:
    if difference.interval is None:  # an arm of one seed: its spread is unknown
        return f"{difference.delta:+.{decimals}f} (n=1)"
    low, high = difference.interval
    return f"{difference.delta:+.{decimals}f} [{low:+.{decimals}f}, {high:+.{decimals}f}]"


def _caption(method: str, units: Sequence[str], interval: Interval, reps: int, alpha: float, seed: int) -> str:
    confidence = f"{100 * (1 - alpha):g}%"
    pairing = "the per-seed differences on the seeds both arms ran (a seed fixes initial weights, tasks and "
    pairing += "random streams in both)"
    if interval == "t":
        how = f"a {confidence} Student-t interval of {pairing}, else Welch's t interval"
    else:
        how = f"a {confidence} percentile bootstrap interval ({reps} resamples, seed {seed}) of {pairing}, "
        how += "else of each arm resampled within itself"
    return (
        f"Ablation of {method_label(method)}: meta-test {' / '.join(units)} at the end of training, default "
        f"(mean ± SE over seeds), and for each variant the difference of means variant − default with {how}; "
        f"an interval that excludes 0 is an effect seed noise does not explain; (n=1): an arm of one seed, no "
        f"interval; {MISSING}: no run."
    )


def build_ablation(
    frame: pd.DataFrame,
    method: str = "metacard",
    envs: Sequence[str] | None = None,
    reps: int = 2000,
    alpha: float = 0.05,
    seed: int = 0,
    decimals: int = 2,
    score: Score = "final",
    interval: Interval = DEFAULT_INTERVAL,
) -> Table:
    """The ablation table of ``method`` on ``envs`` (default: ``ablation_envs``) for ``score``, differences
    with ``interval`` intervals (``reps``/``seed``: the bootstrap's resamples and seed).

    A variant without runs on an env, or a split no run of an arm logged, shows ``MISSING``."""
    if interval not in INTERVALS:
        raise ValueError(f"interval must be one of {', '.join(INTERVALS)}, got {interval!r}")
    require_unique_cells(frame)
    envs = ablation_envs(frame, method) if envs is None else list(envs)
    frame = frame[(frame["method"] == method) & frame["env"].isin(envs)]
    specs = env_scores(frame, envs)
    variants = [variant for _, variant in ordered_rows(zip(frame["method"], frame["variant"], strict=True))]
    seeds: dict[str, set[int]] = {}
    pairing: dict[str, set[int]] = {}  # variant -> seeds paired on (0: independent arms)
    columns: list[list[Cell]] = []
    for env in envs:
        for split in SPLITS:
            default = _arm(frame, DEFAULT_VARIANT, env, specs[env], split, score)
            column = []
            for variant in variants:
                arm = _arm(frame, variant, env, specs[env], split, score)
                if arm.size:
                    seeds.setdefault(variant, set()).add(arm.size)
                if variant == DEFAULT_VARIANT and arm.size:
                    mean, se = mean_and_se(arm.to_numpy())
                    column.append(Cell(cell_text(mean, se, arm.size, decimals), mean))
                elif arm.size and default.size:
                    difference = _difference(default, arm, interval, reps, alpha, seed)
                    pairing.setdefault(variant, set()).add(difference.paired_on)
                    column.append(Cell(_difference_text(difference, decimals), difference.delta))
                else:
                    column.append(Cell(MISSING))
            columns.append(column)
    rows = tuple(
        Row(method_label(method, variant), tuple(column[r] for column in columns)) for r, variant in enumerate(variants)
    )
    units = [GAIN_UNIT] if score == "gain" else sorted({specs[env].unit for env in envs})
    caption = _caption(method, units, interval, reps, alpha, seed)

    def how(variant: str) -> str:
        kinds = [f"paired on {n}" if n else "independent" for n in sorted(pairing.get(variant, ()))]
        return f", {'/'.join(kinds)}" if kinds else ""

    counts = "; ".join(
        f"{method_label(method, v)}: {'/'.join(str(n) for n in sorted(seeds[v]))}{how(v)}"
        for v in variants
        if v in seeds
    )
    return Table(
        caption=caption,
        label=f"tab:ablation-{method}" + ("-gain" if score == "gain" else ""),
        row_header="Variant",
        groups=tuple(env_label(env) for env in envs),
        subcolumns=SUBCOLUMNS,
        rows=rows,
        notes=(f"Seeds per arm: {counts}.",) if counts else (),
    )
