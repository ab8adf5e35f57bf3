"""The ablation table beside Fig. 7: each variant of one method against its default, per env.

Rows are the method's variants, the default first; per env a Train and a Test column. The default's
cell is its final score (mean ± SE over seeds), every other variant's the difference of means
``variant − default`` with a percentile bootstrap interval over seeds (paired on the seeds both arms
ran, else each arm resampled within itself, ``stats.difference_of_means_ci``), so a
reader sees at once whether a component's effect is distinguishable from seed noise.
``score="gain"`` tabulates the adaptation gain instead: the scored episode's return minus the first
(prior-belief) episode's, which moves when inference changes the behaviour even where the final score
barely does. Input: a ``collect.load_runs`` frame filtered to one budget/study.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np
import pandas as pd

from reports.collect import metric_key
from reports.labels import (
    DEFAULT_VARIANT,
    PAPER_ENV_ORDER,
    SPLITS,
    ScoreSpec,
    env_label,
    method_label,
    ordered,
    ordered_rows,
)
from reports.render import MISSING, Cell, Row, Table
from reports.stats import difference_of_means_ci, mean_and_se, require_unique_cells, stratified_bootstrap_ci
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


def _difference(
    default: pd.Series, arm: pd.Series, reps: int, alpha: float, seed: int
) -> tuple[float, float, float, int]:
    """``variant − default`` with its bootstrap interval, and the number of seeds it was paired on (0: not).

    On the seeds both arms ran (two or more), one seed fixed both runs' initial weights, tasks and random
    streams (common random numbers), so the per-seed differences over those seeds are resampled; seeds
    only one arm ran are left out. With fewer than two common seeds each arm is resampled within itself."""
    common = arm.index.intersection(default.index)
    if len(common) > 1:
        diffs = (arm[common] - default[common]).to_numpy()  # [common seeds]
        low, high = stratified_bootstrap_ci(diffs[:, None], np.mean, reps, alpha, seed)
        return float(diffs.mean()), low, high, len(common)
    low, high = difference_of_means_ci(default.to_numpy(), arm.to_numpy(), reps, alpha, seed)
    return float(arm.mean() - default.mean()), low, high, 0


def build_ablation(
    frame: pd.DataFrame,
    method: str = "metacard",
    envs: Sequence[str] | None = None,
    reps: int = 2000,
    alpha: float = 0.05,
    seed: int = 0,
    decimals: int = 2,
    score: Score = "final",
) -> Table:
    """The ablation table of ``method`` on ``envs`` (default: ``ablation_envs``) for ``score``.

    A variant without runs on an env, or a split no run of an arm logged, shows ``MISSING``."""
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
                    delta, low, high, paired_on = _difference(default, arm, reps, alpha, seed)
                    pairing.setdefault(variant, set()).add(paired_on)
                    text = f"{delta:+.{decimals}f} [{low:+.{decimals}f}, {high:+.{decimals}f}]"
                    column.append(Cell(text, delta))
                else:
                    column.append(Cell(MISSING))
            columns.append(column)
    rows = tuple(
        Row(method_label(method, variant), tuple(column[r] for column in columns)) for r, variant in enumerate(variants)
    )
    units = [GAIN_UNIT] if score == "gain" else sorted({specs[env].unit for env in envs})
    confidence = f"{100 * (1 - alpha):g}%"
    caption = (
        f"Ablation of {method_label(method)}: meta-test {' / '.join(units)} at the end of training, default "
        f"(mean ± SE over seeds), and for each variant the difference of means variant − default with a "
        f"{confidence} percentile bootstrap interval ({reps} resamples, seed {seed}): of the per-seed "
        f"differences on the seeds both arms ran (a seed fixes initial weights, tasks and random streams in "
        f"both), else of each arm within itself; an interval that excludes 0 is an effect seed noise does "
        f"not explain; {MISSING}: no run."
    )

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
