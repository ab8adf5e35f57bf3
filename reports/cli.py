"""``python -m reports``: tables, figures and t-SNE from an MLflow store or the results dataset.

    python -m reports table (--tracking-uri URI | --results DIR ...) [--experiment NAME ...] [--out DIR]
        [--budget B] [--methods M ...] [--envs E ...] [--include-unfinished]
        [--kind {run,trial,report} ...] [--reps N] [--bootstrap-seed S] [--interval {t,bootstrap}]
    python -m reports tsne (--tracking-uri URI | --results DIR ...) --env ENV [--experiment NAME ...] [--out DIR]
        [--budget B] [--methods M ...] [--variant V] [--split {train,test,all}]
        [--seed S] [--random-state R] [--include-unfinished] [--kind ...]
    python -m reports export --tracking-uri URI [--experiment NAME ...] [--budget B] [--out results] [--force]
    python -m reports import DIR_OR_FILE ... --tracking-uri URI [--experiment NAME]
    python -m reports page [--results results] [--out docs/results.md] [--check]

``--tracking-uri`` and ``--results`` together read both (a new method beside the published rows).
``export`` writes one file per FINISHED run into the dataset (docs/results-data.md); ``import`` loads
dataset files into any MLflow store as ordinary runs tagged ``source=results``.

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
    common.add_argument("--tracking-uri", help="e.g. sqlite:///mlflow.db or http://host:5000")
    common.add_argument("--results", action="append", type=Path, metavar="DIR",
                        help="results dataset folder or file (repeatable), e.g. results/small")  # fmt: skip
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
    table.add_argument("--final-window", type=int, default=1, metavar="K",
                       help="each run's final score is the mean of its last K evaluations (default 1: the last, "
                            "the paper's final score); every table and its caption use it")  # fmt: skip
    table.add_argument("--interval", choices=INTERVALS, default=DEFAULT_INTERVAL,
                       help="ablation.md's intervals of variant − default: Student/Welch t (default: calibrated at "
                            "2-5 seeds) or percentile bootstrap (bench/interval_coverage.py)")  # fmt: skip

    tsne = commands.add_parser("tsne", parents=[common], help="t-SNE of latents.npz artifacts (Fig. 6)")
    tsne.add_argument("--env", required=True, help="env tag, e.g. faucet-close")
    tsne.add_argument("--variant", default="default")
    tsne.add_argument("--split", choices=("train", "test", "all"), default="test")
    tsne.add_argument("--seed", type=int, help="run seed to draw (default: each method's smallest)")
    tsne.add_argument("--random-state", type=int, default=0, help="t-SNE and probe-fold seed")

    export = commands.add_parser("export", help="FINISHED runs of a store -> one results file each")
    export.add_argument("--tracking-uri", required=True, help="e.g. sqlite:///mlflow.db or http://host:5000")
    export.add_argument("--experiment", action="append", dest="experiments", metavar="NAME",
                        help="experiment to read (repeatable; default: all)")  # fmt: skip
    export.add_argument("--budget", help="only runs with this budget tag")
    export.add_argument("--out", type=Path, default=Path("results"), help="dataset root (default: results)")
    export.add_argument("--force", action="store_true", help="replace files that hold other values")

    page = commands.add_parser("page", help="docs/results.md from the results dataset")
    page.add_argument("--results", type=Path, default=Path("results"), help="dataset root (default: results)")
    page.add_argument("--out", type=Path, default=Path("docs/results.md"), help="page to write")
    page.add_argument("--check", action="store_true", help="write nothing; exit 1 if the page differs from the data")

    imp = commands.add_parser("import", help="results files -> MLflow runs tagged source=results")
    imp.add_argument("paths", nargs="+", type=Path, metavar="DIR_OR_FILE")
    imp.add_argument("--tracking-uri", required=True, help="e.g. sqlite:///mlflow.db or http://host:5000")
    imp.add_argument("--experiment", default="results", help="experiment to create the runs in (default: results)")
    return parser


def _exchange(args: argparse.Namespace) -> int:
    from reports.exchange import export_runs, import_records
    from reports.pipeline import print_note
    from reports.results import load_records

    if args.command == "page":
        from reports.page import render_page

        text = render_page(args.results)
        if args.check:
            same = args.out.is_file() and args.out.read_text(encoding="utf-8") == text
            print(
                f"{args.out} {'matches' if same else 'differs from'} {args.results}/; nox -s results_page rewrites it"
            )
            return 0 if same else 1
        args.out.write_text(text, encoding="utf-8")
        print(args.out)
        return 0
    if args.command == "export":
        for done in export_runs(args.tracking_uri, args.out, args.experiments, args.budget, args.force):
            print(f"{done.status}\t{done.path}")
        return 0
    files = load_records(args.paths)  # every file checked before anything is imported
    ids = import_records(files, args.tracking_uri, args.experiment, Path.cwd(), notify=print_note)
    print(f"imported {len(ids)} run(s) into experiment {args.experiment!r} of {args.tracking_uri}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit code (0, or 2 on bad input)."""
    parser = _parser()
    args = parser.parse_args(argv)
    if args.command in ("table", "tsne") and args.tracking_uri is None and not args.results:
        parser.error(f"{args.command} needs --tracking-uri, --results or both")
    from reports.pipeline import render_all, render_tsne  # after argument errors: mlflow imports slowly
    from reports.sources import make_source

    try:
        if args.command in ("export", "import", "page"):
            return _exchange(args)
        source = make_source(args.tracking_uri, args.results, args.experiments, args.include_unfinished,
                             args.kinds or ["run"])  # fmt: skip
        if args.command == "table":
            written = render_all(
                source, args.out, args.experiments, args.budget, args.methods, args.envs,
                args.include_unfinished, reps=args.reps, seed=args.bootstrap_seed, kinds=args.kinds or ["run"],
                interval=args.interval, final_window=args.final_window,
            )  # fmt: skip
        else:
            written = render_tsne(
                source, args.out, args.env, args.experiments, args.budget, args.methods,
                args.variant, args.split, args.seed, args.random_state, args.include_unfinished,
                kinds=args.kinds or ["run"],
            )  # fmt: skip
    except ReportInputError as error:
        print(f"reports: error: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT
    for path in written.values():
        print(path)
    return 0
