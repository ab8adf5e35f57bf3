"""How often the ablation table's 95 % intervals hold the true difference, at the seed counts of a CPU study.

    python bench/interval_coverage.py [--trials N] [--reps R] [--seed S] [--tables ablation aggregate]

Simulates ``trials`` ablations per (seed count n, data shape): paired per-seed differences (one seed fixes
both arms) and two independent arms, and prints, for each interval the ablation table can draw
(``reports.stats``: percentile bootstrap of the mean over seeds, Student t for paired differences, Welch t
for independent arms), the fraction of trials whose interval contains the true difference of means, and
the median width. Data shapes: normal; a skewed one (log-normal, σ = 1, the spread of a learning run's
final return over seeds); and a bounded success rate (the mean over 10 test tasks of Bernoulli(0.3)).
A well-calibrated 95 % interval covers 0.95. Figures are printed, never asserted.

A second table does the same for ``aggregate.md``'s interval: the 95 % stratified-bootstrap percentile
interval of the IQM over an [n seeds, m envs] score matrix (``reports.stats.stratified_bootstrap_ci``),
against the population IQM (the IQM of a very large sample of the same envs, equal weight per env).
Envs: m = 8 (ML1's Table 1 row, success over 10 test tasks with per-env success probabilities spread
from 0.1 to 0.9, or normal scores with per-env means spread over 2 σ) and m = 1 (a return-scored suite,
which is aggregated one env at a time).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

try:
    from reports.stats import difference_of_means_ci, iqm, stratified_bootstrap_ci, t_interval, welch_interval
except ModuleNotFoundError:  # run from a checkout without an installed package
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from reports.stats import difference_of_means_ci, iqm, stratified_bootstrap_ci, t_interval, welch_interval

Draw = Callable[[np.random.Generator, int], np.ndarray]
SHAPES: dict[str, tuple[Draw, float]] = {  # name -> (draw n values, their true mean)
    "normal": (lambda rng, n: rng.normal(0.0, 1.0, n), 0.0),
    "log-normal": (lambda rng, n: rng.lognormal(0.0, 1.0, n), float(np.exp(0.5))),
    "success of 10 tasks": (lambda rng, n: rng.binomial(10, 0.3, n) / 10.0, 0.3),
}

MatrixDraw = Callable[[np.random.Generator, int], np.ndarray]  # n seeds -> [n, m] scores
SUCCESS_P = np.linspace(0.1, 0.9, 8)
ENV_MEANS = np.linspace(-1.0, 1.0, 8)
AGGREGATES: dict[str, MatrixDraw] = {
    "success, 8 envs": lambda rng, n: rng.binomial(10, SUCCESS_P, (n, 8)) / 10.0,
    "normal, 8 envs": lambda rng, n: rng.normal(ENV_MEANS, 1.0, (n, 8)),
    "log-normal, 1 env": lambda rng, n: rng.lognormal(0.0, 1.0, (n, 1)),
}


def coverage(intervals: list[tuple[float, float]], truth: float) -> tuple[float, float]:
    lows, highs = np.array(intervals).T
    return float(np.mean((lows <= truth) & (truth <= highs))), float(np.median(highs - lows))


def ablation_table(args: argparse.Namespace, rng: np.random.Generator) -> None:
    print(f"{args.trials} simulated ablations per row, 95 % intervals; coverage (median width)")
    print(f"{'data':<20} {'n':>3}  {'paired bootstrap':>18} {'paired t':>16}  {'indep. bootstrap':>18} {'Welch t':>16}")
    for name, (draw, mean) in SHAPES.items():
        for n in args.seeds:
            paired_boot, paired_t, indep_boot, welch = [], [], [], []
            for trial in range(args.trials):
                diffs = draw(rng, n) - mean  # paired differences of true mean 0
                paired_boot.append(stratified_bootstrap_ci(diffs[:, None], np.mean, args.reps, seed=trial))
                _, low, high = t_interval(diffs[:, None])
                paired_t.append((float(low[0]), float(high[0])))
                x, y = draw(rng, n), draw(rng, n)  # two arms of one distribution: true difference 0
                indep_boot.append(difference_of_means_ci(x, y, args.reps, seed=trial))
                welch.append(welch_interval(x, y))
            cells = [coverage(c, 0.0) for c in (paired_boot, paired_t, indep_boot, welch)]
            text = [f"{cov:.3f} ({width:5.2f})" for cov, width in cells]
            print(f"{name:<20} {n:>3}  {text[0]:>18} {text[1]:>16}  {text[2]:>18} {text[3]:>16}")


def aggregate_table(args: argparse.Namespace, rng: np.random.Generator) -> None:
    print(f"{args.trials} simulated aggregates per row: IQM over [n seeds, m envs], 95 % stratified bootstrap")
    print(f"{'data':<20} {'n':>3}  {'coverage (width)':>18}")
    for name, draw_matrix in AGGREGATES.items():
        truth = iqm(draw_matrix(rng, 200_000))  # the population IQM, to well under the intervals' widths
        for n in args.seeds:
            intervals = [
                stratified_bootstrap_ci(draw_matrix(rng, n), iqm, args.reps, seed=trial) for trial in range(args.trials)
            ]
            cov, width = coverage(intervals, truth)
            print(f"{name:<20} {n:>3}  {f'{cov:.3f} ({width:5.2f})':>18}")


TABLES = {"ablation": ablation_table, "aggregate": aggregate_table}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=1000)
    parser.add_argument("--reps", type=int, default=2000, help="bootstrap resamples, as the table's default")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--seeds", type=int, nargs="+", default=[2, 3, 5, 10], help="seed counts n to simulate")
    parser.add_argument("--tables", nargs="+", choices=list(TABLES), default=list(TABLES))
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    for k, name in enumerate(args.tables):
        if k:
            print()  # a blank line between tables
        TABLES[name](args, rng)


if __name__ == "__main__":
    main()
