"""``python -m reports``: tables, figures and t-SNE from an MLflow store.

    python -m reports table --tracking-uri URI [--experiment NAME ...] [--out DIR]
        [--budget B] [--methods M ...] [--envs E ...] [--include-unfinished]
        [--kind {run,trial,report} ...] [--reps N] [--bootstrap-seed S] [--interval {t,bootstrap}]
    python -m reports tsne --tracking-uri URI --env ENV [--experiment NAME ...] [--out DIR]
        [--budget B] [--methods M ...] [--variant V] [--split {train,test,all}]
        [--seed S] [--random-state R] [--include-unfinished] [--kind ...]

Prints the written files, one per line, on stdout; notes (a duplicate run resolved to the
latest FINISHED one) go to stderr as ``reports: note: ...``. Bad input (unreachable store,
unknown experiment, no matching runs, runs of different configurations in one cell)
prints one line on stderr and exits 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from reports.errors import ReportInputError
from reports.labels import DEFAULT_INTERVAL, INTERVALS, KINDS

EXIT_BAD_INPUT = 2


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m reports", description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest="command", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--tracking-uri", required=True, help="e.g. sqlite:///mlflow.db or http://host:5000")
    common.add_argument("--experiment", action="append", dest="experiments", metavar="NAME",
                        help="experiment to read (repeatable; default: all)")  # fmt: skip
    common.add_argument("--out", type=Path, default=Path("reports/out"), help="output folder")
    common.add_argument("--budget", help="only runs with this budget tag (smoke, small, paper)")
    common.add_argument("--methods", nargs="+", metavar="M", help="only these method tags")
    common.add_argument("--include-unfinished", action="store_true", help="also read runs not FINISHED")
    common.add_argument("--kind", action="append", dest="kinds", choices=KINDS,
                        help="run kinds to read (repeatable; default: run, i.e. no tuning trials)")  # fmt: skip

    table = commands.add_parser("table", parents=[common], help="Table 1, aggregate table, curves, ablation")
    table.add_argument("--envs", nargs="+", metavar="E", help="only these env tags, in this column order")
    table.add_argument("--reps", type=int, default=2000, help="bootstrap resamples")
    table.add_argument("--bootstrap-seed", type=int, default=0)
    table.add_argument("--interval", choices=INTERVALS, default=DEFAULT_INTERVAL,
                       help="ablation.md's intervals of variant − default: Student/Welch t (default: calibrated at "
                            "2-5 seeds) or percentile bootstrap (bench/interval_coverage.py)")  # fmt: skip

    tsne = commands.add_parser("tsne", parents=[common], help="t-SNE of latents.npz artifacts (Fig. 6)")
    tsne.add_argument("--env", required=True, help="env tag, e.g. faucet-close")
    tsne.add_argument("--variant", default="default")
    tsne.add_argument("--split", choices=("train", "test", "all"), default="test")
    tsne.add_argument("--seed", type=int, help="run seed to draw (default: each method's smallest)")
    tsne.add_argument("--random-state", type=int, default=0, help="t-SNE and probe-fold seed")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit code (0, or 2 on bad input)."""
    args = _parser().parse_args(argv)
    from reports.pipeline import render_all, render_tsne  # after argument errors: mlflow imports slowly

    try:
        if args.command == "table":
            written = render_all(
                args.tracking_uri, args.out, args.experiments, args.budget, args.methods, args.envs,
                args.include_unfinished, reps=args.reps, seed=args.bootstrap_seed, kinds=args.kinds or ["run"],
                interval=args.interval,
            )  # fmt: skip
        else:
            written = render_tsne(
                args.tracking_uri, args.out, args.env, args.experiments, args.budget, args.methods,
                args.variant, args.split, args.seed, args.random_state, args.include_unfinished,
                kinds=args.kinds or ["run"],
            )  # fmt: skip
    except ReportInputError as error:
        print(f"reports: error: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    for path in written.values():
        print(path)
    return 0
