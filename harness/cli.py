"""``harness`` console script: ``harness run``, ``harness tune``, ``harness study``, ``harness list``.

Every expected failure (bad names or values, unreachable tracking store, corrupt
checkpoint) prints one line on stderr and exits with code 2; finished results are never touched.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any, NoReturn

from harness.catalog import BUDGETS, METHOD_VARIANTS

STUDIES = ("paper_table", "ablation", "tsne")  # harness.studies.study.STUDY_NAMES, without its imports at parse time


def _parse_set(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set expects key=value, got {item!r}")
        out[key.strip()] = value.strip()
    return out


class _Parser(argparse.ArgumentParser):
    """Usage errors in one line plus a pointer to ``--help`` (argparse prints the whole usage; exit 2 either way).
    Subcommand parsers are of this class too (``add_subparsers`` uses the parent's class)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"harness: error: {message} (see {self.prog} --help)\n")


class _Formatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Every help text ends with its default; the examples epilog keeps its lines.

    argparse's own defaults formatter also prints "(default: None)" and "(default: False)", which say
    nothing, and "[0]" for lists; those defaults are spelled out in the help text instead.
    """

    def _get_help_string(self, action: argparse.Action) -> str | None:
        help_text = action.help or ""
        unsaid = action.default is None or action.default is False or action.default == []
        if "(default" in help_text or unsaid or action.default is argparse.SUPPRESS:
            return help_text
        return super()._get_help_string(action)

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        # descriptions are wrapped; the examples epilog (lines starting with two spaces) is kept as written
        if "\n  " in text:
            return super()._fill_text(text, width, indent)
        return argparse.HelpFormatter._fill_text(self, text, width, indent)


class _Version(argparse.Action):
    """``harness --version``: the installed package's version and the checkout's git commit (computed
    only when asked: a git call and the MLflow import are not worth paying on every command)."""

    def __init__(self, option_strings: list[str], dest: str, **kwargs: Any) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, **kwargs)

    def __call__(self, parser: argparse.ArgumentParser, *_: Any) -> NoReturn:
        print(version_line())  # on stdout, as argparse's own version action
        parser.exit(0)


def version_line() -> str:
    from importlib.metadata import PackageNotFoundError, version

    from harness.store.provenance import git_sha

    try:
        installed = version(PACKAGE)
    except PackageNotFoundError:
        installed = "unknown (not installed)"
    return f"harness ({PACKAGE}) {installed}, git {git_sha()}"


PACKAGE = "metacard-bench"


def _add_progress(p: argparse.ArgumentParser, what: str) -> None:
    # one convention for run, study and tune: on when a person watches (stderr is a terminal)
    p.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help=f"{what} on stderr (default: on when stderr is a terminal)",
    )


def _progress(args: argparse.Namespace) -> bool:
    return sys.stderr.isatty() if args.progress is None else bool(args.progress)


def _choices(values: Any) -> str:
    return ", ".join(values)


def _help_texts() -> dict[str, str]:
    """Help for the flags that name registered things, from the registries themselves."""
    from harness.suites import ML1_CONTROL_ENVS, ML1_ENVS, MUJOCO_ENVS, TOY_ENVS

    several = "; ".join(f"{m}: {_choices(v)}" for m, v in METHOD_VARIANTS.items() if len(v) > 1)
    return {
        "method": f"one of: {_choices(METHOD_VARIANTS)}",
        "env": f"Meta-World ML1: {_choices(ML1_ENVS)}; ML1 controls: {_choices(ML1_CONTROL_ENVS)};"
        f" MuJoCo: {_choices(MUJOCO_ENVS)}; toys: {_choices(TOY_ENVS)}",
        "budget": f"one of: {_choices(BUDGETS)}",
        "variant": f"{several}; every other method: default",
    }


RUN_EXAMPLES = """examples:
  harness run --method metacard --env door-close --seed 0 --budget smoke
  harness run --method pearl --env point-robot --set schedule.num_iterations=10 --set algo.encoder.kl_weight=0.5
  harness run --method metacard --env button-press --seeds 0 1 2 --budget small --device auto  # one batched agent
  harness run --method metacard --env door-close --variant no-lcard --tracking-uri http://localhost:5000
  harness run --method rl2 --env half-cheetah-dir --budget paper --print-config > config.json
  harness run --method varibad --env half-cheetah-dir --budget paper --dry-run   # totals, no training"""
TUNE_EXAMPLES = """examples:
  harness tune --env point-robot --seeds 0 1 --trials 30 --set schedule.num_iterations=20
  harness tune --env door-close --seeds 0 1 2 --trials 30 --budget small --device auto --trial-seeds
  harness tune --env door-close button-press --trials 20 --budget small --workers 2
  harness tune --env point-robot --trials 10 --space alpha=1e-2:1:log beta=off --export-best point-robot"""
STUDY_EXAMPLES = """examples:
  harness study paper_table --budget small --seeds 0 1 --methods pearl metacard --envs door-close button-press
  harness study paper_table --suite mujoco --workers 2
  harness study paper_table --seeds 0 1 2 --device cpu --batch-seeds   # one job per cell's seeds
  harness study ablation --variants default no-lcard full
  harness study tsne --tsne-trials 20 --scheduler tcp://host:8786"""


def _parser() -> argparse.ArgumentParser:
    texts = _help_texts()
    p = _Parser(
        prog="harness",
        description="metacard-bench: meta-RL runs tracked in MLflow",
        epilog="examples:\n  harness list\n  harness run --method metacard --env door-close --budget smoke\n"
        "  harness run --help",
        formatter_class=_Formatter,
    )
    p.add_argument("--version", action=_Version, help="print the package version and git commit, then exit")
    sub = p.add_subparsers(dest="command", required=True, metavar="{run,tune,study,list,envs,reproduce,embed}")
    _add_run_parser(sub, texts)
    _add_tune_parser(sub, texts)
    _add_study_parser(sub, texts)
    _add_reproduce_parser(sub)
    _add_embed_parser(sub)
    _add_list_parsers(sub)
    return p


def _add_run_parser(sub: Any, texts: dict[str, str]) -> None:
    """``run``: one method on one env (or a seed batch), resumable; ``--print-config``/``--dry-run`` build nothing."""
    r = sub.add_parser(
        "run",
        help="train and meta-test one method on one env",
        description="Train and meta-test one method on one env, tracked as one MLflow run; rerunning the"
        " same command resumes it from its last checkpoint or reuses it if it finished.",
        epilog=RUN_EXAMPLES,
        formatter_class=_Formatter,
    )
    r.add_argument("--method", required=True, help=texts["method"])
    r.add_argument("--env", required=True, help=texts["env"])
    which = r.add_mutually_exclusive_group()
    which.add_argument("--seed", type=int, default=0, help="root seed of every random stream")
    which.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=None,
        metavar="SEED",
        help="train these seeds together in one process as one batched agent, each its own MLflow run,"
        " config hash and checkpoint (every method, docs/seeds.md) (default: none, --seed alone)",
    )
    r.add_argument("--budget", default="smoke", help=texts["budget"])
    r.add_argument("--variant", default="default", help=f"a variant of the method ({texts['variant']})")
    r.add_argument(
        "--preset",
        default=None,
        metavar="NAME",
        help="apply a preset's overrides (presets/NAME.json or a path, e.g. from harness tune --export-best)"
        " before --set (default: none)",
    )
    r.add_argument("--presets-dir", type=Path, default=None, help="where named presets live (default: ./presets)")
    _add_set(r, "override a config value, e.g. algo.encoder.kl_weight=0.5 or schedule.num_iterations=10")
    _add_store(r, "metacard-bench")
    r.add_argument("--checkpoint-dir", type=Path, default=Path("checkpoints"), help="checkpoints and run locks")
    _add_results(r, "the run ends (or is found finished)")
    r.add_argument("--threads", type=int, default=1, help="torch threads for this run")
    _add_device(r, "this run")
    r.add_argument(
        "--fresh", action="store_true", help="ignore an existing checkpoint or finished run; start a new run"
    )
    _add_progress(r, "a status line and a progress bar")
    shown = r.add_mutually_exclusive_group()
    shown.add_argument(
        "--print-config",
        action="store_true",
        help="print the resolved config as one JSON document (config_hash inside) and exit; nothing is built,"
        " no store is touched",
    )
    shown.add_argument(
        "--dry-run",
        action="store_true",
        help="print the --print-config document, then the schedule's total env and gradient steps; train nothing",
    )


def _add_list_parsers(sub: Any) -> None:
    """``list`` and ``envs``: what the harness has, printed; nothing is trained."""
    sub.add_parser(
        "list",
        help="list methods (with their variants), envs and budgets",
        description="List the registered methods with their variants, the envs by suite, and the budgets.",
        epilog="examples:\n  harness list",
        formatter_class=_Formatter,
    )
    e = sub.add_parser(
        "envs",
        help="list the envs by suite; --inference: how much of each task the first observation reveals",
        description="List the envs by suite. With --inference, measure on each ML1 and MuJoCo env how much of"
        " its task parameter the first observation reveals and, on the hidden-goal ML1 tasks, the one-point share"
        " (what one fixed end point scores without inference; harness.suites.inference, docs/environments.md).",
        epilog="examples:\n  harness envs\n  harness envs --inference",
        formatter_class=_Formatter,
    )
    e.add_argument(
        "--inference",
        action="store_true",
        help="print the measured table (30 train tasks per env at seed 0; about a minute) instead of the names",
    )


def _add_device(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument(
        "--device",
        default="cpu",
        metavar="{auto,cpu,cuda,cuda:N}",
        help=f"where {what} trains; auto: the first CUDA device, else the CPU; not part of the config hash,"
        " so a run resumes on another device (docs/device.md)",
    )
    p.add_argument(
        "--precision",
        default="fp32",
        choices=("fp32", "bf16"),  # metacard.core.device.PRECISIONS, without importing torch at parse time
        help="bf16: autocast of the SAC-family updates (fp32 master weights); part of the config hash",
    )


def _add_results(p: argparse.ArgumentParser, when: str) -> None:
    p.add_argument(
        "--results",
        type=Path,
        default=None,
        metavar="DIR",
        help=f"when {when}, write its results file into the dataset at DIR"
        " (DIR/<budget>/<env>/<method>/seed<k>.json, as python -m reports export --out DIR); a file holding"
        " other values is left as it is, with an error (docs/results-data.md) (default: none)",
    )


def _add_set(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=f"{what}; repeatable")


def _add_store(p: argparse.ArgumentParser, experiment: str | None, experiment_help: str = "MLflow experiment") -> None:
    p.add_argument(
        "--tracking-uri",
        default=None,
        metavar="URI",
        help="MLflow store: sqlite:///path/mlflow.db or http://host:port"
        " (default: $MLFLOW_TRACKING_URI, else sqlite:///./mlflow.db)",
    )
    p.add_argument("--experiment", default=experiment, help=experiment_help)


def _add_tune_parser(sub: Any, texts: dict[str, str]) -> None:
    t = sub.add_parser(
        "tune",
        help="Optuna search of MetaCARD's lambda, alpha, beta (docs/tuning.md)",
        description="Optuna search of MetaCARD's lambda, alpha, beta; every trial's runs are MLflow runs nested"
        " under the study's parent run; rerunning the command adds trials to the same study.",
        epilog=TUNE_EXAMPLES,
        formatter_class=_Formatter,
    )
    t.add_argument("--method", default="metacard", help=texts["method"])
    t.add_argument("--env", nargs="+", required=True, help=f"one or several tasks of one suite ({texts['env']})")
    t.add_argument("--trials", type=int, required=True, help="trials this command adds to the study")
    t.add_argument("--budget", default="smoke", help=texts["budget"])
    t.add_argument("--seeds", type=int, nargs="+", default=[0], help="seeds run per trial and task (default: 0)")
    t.add_argument("--variant", default="default", help=f"a variant of the method ({texts['variant']})")
    t.add_argument(
        "--space",
        nargs="+",
        default=[],
        metavar="NAME=RANGE",
        help="NAME=LOW:HIGH[:log], NAME=VALUE (fixed) or NAME=off for lambda, alpha, beta"
        " (default: lambda=0:1 alpha=1e-3:10:log beta=1e-4:1:log)",
    )
    _add_set(t, "fixed override for every run")
    t.add_argument("--storage", default=None, help="Optuna RDB URL (default: sqlite:///optuna.db in the cwd)")
    t.add_argument("--study-name", default=None, help="Optuna study name (default: METHOD-ENVS-BUDGET)")
    t.add_argument("--workers", type=int, default=1, help="local worker processes, one torch thread each")
    t.add_argument("--sampler-seed", type=int, default=0, help="TPE seed")
    t.add_argument("--startup-trials", type=int, default=10, help="random trials before TPE")
    t.add_argument("--pruner", default="median", help="median, hyperband, halving or none")
    t.add_argument(
        "--pruner-startup-trials", type=int, default=5, help="median pruner: completed trials before pruning"
    )
    t.add_argument("--pruner-warmup", type=float, default=0.25, help="fraction of a trial's evaluations never pruned")
    _add_store(t, "metacard-tune")
    t.add_argument(
        "--export-best", default=None, metavar="NAME", help="write the best parameters as preset NAME (default: none)"
    )
    t.add_argument("--presets-dir", type=Path, default=None, help="where --export-best writes (default: ./presets)")
    _add_device(t, "every trial's runs")
    t.add_argument(
        "--trial-seeds",
        action="store_true",
        help="train the --seeds of one trial and task together in one process as one batched agent instead of"
        " one after another; same objective, not part of the study's identity (docs/tuning.md) (default: off)",
    )
    _add_progress(t, "a progress bar per run")


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from harness.store.provenance import SOURCE_ENV

    # MLflow's Source of every run this command creates, in this process and its workers
    before = os.environ.get(SOURCE_ENV)
    os.environ[SOURCE_ENV] = " ".join(["harness", args.command] + ([args.study] if args.command == "study" else []))
    try:
        return _dispatch(args)
    except KeyboardInterrupt:
        again = "continue the study" if args.command == "tune" else "resume from the last checkpoint"
        print(f"harness: interrupted; rerun the same command to {again}", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `harness list | head`: the reader left; say nothing more on the closed pipe
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except Exception as e:  # noqa: BLE001 - the CLI turns every expected failure into one line
        from mlflow.exceptions import MlflowException

        from harness.run import RunBusyError
        from harness.store.checkpoint import CheckpointError
        from harness.store.tracking import TrackingError

        if isinstance(e, (ValueError, TrackingError, CheckpointError, RunBusyError)):
            print(f"harness: error: {e}", file=sys.stderr)
            return 2
        if isinstance(e, MlflowException):  # e.g. the store failed mid-run: its message, not a traceback
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            print(f"harness: error: MLflow tracking store: {first}", file=sys.stderr)
            return 2
        raise
    finally:
        if before is None:
            os.environ.pop(SOURCE_ENV, None)
        else:
            os.environ[SOURCE_ENV] = before


def _add_file_parser(sub: Any, name: str, help_text: str, description: str, example: str) -> argparse.ArgumentParser:
    """A subcommand whose first argument is one results file."""
    p = sub.add_parser(
        name, help=help_text, description=description, epilog=f"examples:\n  {example}", formatter_class=_Formatter
    )
    p.add_argument("file", type=Path, help="a results file (results/<budget>/<env>/<method>/seed<k>.json)")
    return p


def _add_reproduce_parser(sub: Any) -> None:
    p = _add_file_parser(
        sub,
        "reproduce",
        "rerun a results file's exact config and compare it with the reference, evaluation by evaluation",
        "Rerun the run a results file records (the file is the only input) for its first N evaluations,"
        " in memory, and print per evaluation and metric the reference value, the rerun's and their difference."
        " Exit 0 when identical or within the stated tolerance, 1 when different, 2 on bad input.",
        "harness reproduce results/small/reach/sac/seed0.json --evals 1",
    )
    p.add_argument("--evals", type=int, default=1, help="how many of the reference's evaluations to rerun")
    p.add_argument("--device", default="cpu", help="cpu, auto, cuda or cuda:N")


def _reproduce(args: argparse.Namespace) -> int:
    from harness.reproduce import (
        DIFFERENT,
        IDENTICAL,
        NOT_LOGGED,
        compare,
        config_of,
        host_differences,
        report,
        rerun_evaluations,
    )
    from harness.studies.report import read_record

    record = read_record(args.file)
    available = len(record["evaluations"]["env_steps"])
    if not 1 <= args.evals <= available:
        raise ValueError(f"--evals must be in [1, {available}] for {args.file} ({available} evaluations)")
    cfg = config_of(record)
    print(f"harness: rerunning {record['command']} (config {cfg.config_hash}), {args.evals} evaluation(s)",
          file=sys.stderr)  # fmt: skip
    comparisons = compare(record, rerun_evaluations(cfg, args.evals, args.device))
    verdict = report(record, comparisons, print)
    diffs = host_differences(record)
    where = f" (this machine differs: {'; '.join(diffs)})" if diffs else " (same CPU model and library versions)"
    wrong = sorted({f"{c.metric} at evaluation {c.evaluation}" for c in comparisons if c.verdict == DIFFERENT})
    named = f": {', '.join(wrong[:4])}{' …' if len(wrong) > 4 else ''}" if wrong else ""
    tol = "" if verdict == IDENTICAL else " (relative tolerance 1e-6)"
    dropped = sorted({c.metric for c in comparisons if c.verdict == NOT_LOGGED})
    if dropped:
        print(f"{NOT_LOGGED} (compared nowhere): {', '.join(dropped)}")
    print(f"{verdict}{tol}{named}{where}")
    return 1 if verdict == DIFFERENT else 0


def _add_embed_parser(sub: Any) -> None:
    p = _add_file_parser(
        sub,
        "embed",
        "add Fig. 6's latents (several trials per test task) to a results file, from the run's store",
        "Embed the finished run a results file records again from its checkpoint, several trials per test task,"
        " as the tsne study does; log latents_tsne.npz to the run in its store and rewrite the file's"
        " latents_tsne field. Every other field must match the store's run, else nothing is written."
        " Exit 0 when written, 2 on bad input.",
        "harness embed results/small/plate-slide/pearl/seed0.json --tracking-uri sqlite:///mlflow.db --trials 5",
    )
    p.add_argument("--tracking-uri", required=True, help="the MLflow store the run was tracked in")
    p.add_argument("--trials", type=int, help="latents per task (default: the tsne study's for the budget)")
    p.add_argument("--tasks", type=int, default=10, help="how many test tasks, the first ones")


def _embed(args: argparse.Namespace) -> int:
    from harness.studies.embed import EmbedRequest, embed_record

    for name, value in (("--trials", args.trials), ("--tasks", args.tasks)):
        if value is not None and value < 1:
            raise ValueError(f"{name} must be at least 1, got {value}")
    record = embed_record(EmbedRequest(args.file, args.tracking_uri, args.trials, args.tasks))
    field = record["latents_tsne"]
    print(f"{args.file}: latents_tsne of {field['trials']} trials × {field['tasks']} test tasks from run"
          f" {record['source']['run_id']}")  # fmt: skip
    return 0


def _dispatch(args: argparse.Namespace) -> int:
    if args.command == "reproduce":
        return _reproduce(args)
    if args.command == "embed":
        return _embed(args)
    if args.command == "list":
        print(_list())
        return 0
    if args.command == "envs":
        from harness.suites.inference import inference_table, measure_all

        if args.inference:
            print(inference_table(measure_all()))
        else:
            names = _list()  # its envs section, without the methods and budgets
            print(names[names.index("envs:") : names.index("\nbudgets:")])
        return 0
    from harness.store.tracking import check_uri, default_tracking_uri

    # a malformed store URI is one line before anything is resolved, built or opened
    uri = args.tracking_uri or default_tracking_uri()
    check_uri(uri)
    if args.command == "tune":
        return _tune(args)
    if args.command == "study":
        return _study(args)
    from harness.config.run_config import resolve
    from harness.run import RunOptions, run_seeds

    overrides: dict[str, Any] = {}
    if args.preset:
        from harness.config.presets import load_preset

        overrides = load_preset(args.preset, args.presets_dir, method=args.method)
    overrides.update(_parse_set(args.set))
    seeds = args.seeds if args.seeds is not None else [args.seed]
    cfgs = [
        resolve(args.method, args.env, seed, args.budget, args.variant, overrides, args.threads, args.precision)
        for seed in seeds
    ]
    if args.print_config or args.dry_run:
        for cfg in cfgs:
            print(config_document(cfg) if args.print_config else _dry_run(cfg))
        return 0
    opts = RunOptions(uri, args.experiment, args.checkpoint_dir, args.fresh, _progress(args), device=args.device)
    rc = 0
    for cfg, out in zip(cfgs, run_seeds(cfgs, opts), strict=True):
        prefix = "" if len(cfgs) == 1 else f"seed {cfg.seed}: "
        if out.status == "reused":
            print(
                f"{prefix}already finished: MLflow run {out.run_id} (same config hash {cfg.config_hash});"
                " --fresh reruns it"
            )
        else:
            _print_finished(prefix, cfg, out, opts.tracking_uri)
        if args.results is not None and not _publish(prefix, opts.tracking_uri, out.run_id, args.results):
            rc = 2
    return rc


def _print_finished(prefix: str, cfg: Any, out: Any, uri: str) -> None:
    """A finished run's last evaluation metrics and its end-of-run hints."""
    summary = {k: v for k, v in out.metrics.items() if k.startswith("eval/") and "episode" not in k}
    print(f"{prefix}finished: MLflow run {out.run_id} in {uri}")
    for k, v in sorted(summary.items()):
        print(f"  {k} = {v:.4f}")
    for hint in _hints(uri, out.run_id, out.metrics, cfg):
        smoke = cfg.budget == "smoke"
        expected = "; expected at the smoke budget, which only checks that everything runs" if smoke else ""
        print(f"{prefix}hint: {hint} (docs/metrics.md, Diagnostics{expected})")


def _publish(prefix: str, uri: str, run_id: str, root: Path) -> bool:
    """Export the finished run into the results dataset at ``root``; False (after one line on stderr) where the
    file there holds other values, which stays as it was."""
    from harness.studies.report import publish_run

    try:
        path, status = publish_run(uri, run_id, root)
    except ValueError as exc:
        print(f"harness: error: {prefix}results: {exc} (the run is kept in the store)", file=sys.stderr)
        return False
    print(f"{prefix}results: {status} {path}")
    return True


def _hints(uri: str, run_id: str, metrics: dict[str, float], cfg: Any) -> list[str]:
    """The end-of-run hints (`reports.hints.run_hints`, docs/metrics.md, Diagnostics) from the run's last metrics,
    its history in the store and its config."""
    import dataclasses

    from harness.store.tracking import metric_history
    from harness.studies.report import run_hints

    return run_hints(metrics, lambda key: metric_history(uri, run_id, key), dataclasses.asdict(cfg))


def _list() -> str:
    """``harness list``: methods with their variants, envs by suite, budgets."""
    from harness.suites import ML1_CONTROL_ENVS, ML1_ENVS, MUJOCO_ENVS, TOY_ENVS

    width = max(map(len, METHOD_VARIANTS))
    lines = ["methods (variants):"]
    lines += [f"  {m:<{width}}  {' '.join(variants)}" for m, variants in METHOD_VARIANTS.items()]
    lines += ["envs:", f"  Meta-World ML1: {' '.join(ML1_ENVS)}"]
    lines += [f"  ML1 controls (goal hidden from a memoryless policy): {' '.join(ML1_CONTROL_ENVS)}"]
    lines += [f"  MuJoCo: {' '.join(MUJOCO_ENVS)}"]
    lines += [f"  toys: {' '.join(TOY_ENVS)}", f"budgets: {' '.join(BUDGETS)}"]
    return "\n".join(lines)


def config_document(cfg: Any) -> str:
    """``--print-config``: the resolved config as one JSON object, with ``config_hash`` (the hash of the
    canonical JSON of every other key, `metacard.core.config.json_hash`) added at the top level."""
    import json

    from metacard.core.config import to_json

    return json.dumps({**json.loads(to_json(cfg)), "config_hash": cfg.config_hash}, indent=2, sort_keys=True)


def _dry_run(cfg: Any) -> str:
    """The `config_document`, then the run's totals (suite built for its train-task count)."""
    from harness.suites import make_suite

    sch = cfg.schedule
    num_train = len(make_suite(cfg.env, cfg.seed, cfg.suite).train_tasks)
    lines = [
        config_document(cfg),
        f"total env steps: {sch.total_env_steps(num_train, cfg.horizon):,}"
        f" ({num_train} train tasks, horizon {cfg.horizon})",
        f"total gradient steps: {sch.total_grad_steps():,}",
    ]
    if hasattr(sch, "num_epochs"):
        lines.append(f"PPO passes per iteration: {sch.num_epochs} epochs x {sch.num_minibatches} minibatches")
    return "\n".join(lines)


def _tune(args: argparse.Namespace) -> int:
    from harness.studies.tune import StudyOptions, TuneSpec, parse_space, tune

    spec = TuneSpec(
        args.method,
        tuple(args.env),
        tuple(args.seeds),
        args.budget,
        args.variant,
        parse_space(args.space),
        _parse_set(args.set),
        args.precision,
    )
    opts = StudyOptions(
        trials=args.trials,
        storage=args.storage,
        study_name=args.study_name,
        workers=args.workers,
        sampler_seed=args.sampler_seed,
        startup_trials=args.startup_trials,
        pruner=args.pruner,
        pruner_startup_trials=args.pruner_startup_trials,
        pruner_warmup=args.pruner_warmup,
        tracking_uri=args.tracking_uri,
        experiment=args.experiment,
        export_best=args.export_best,
        presets_dir=args.presets_dir,
        progress=_progress(args),
        device=args.device,
        trial_seeds=args.trial_seeds,
    )
    res = tune(spec, opts)
    states = ", ".join(f"{n.lower()} {c}" for n, c in res.states.items()) or "no trials"
    print(f"study {res.study_name} in {res.storage}: {states}")
    if res.best_trial is not None:
        params = ", ".join(f"{k}={v:.4g}" for k, v in res.best_params.items())
        print(f"  best trial {res.best_trial}: {spec.metric} = {res.best_value:.4f} ({params})")
    print(f"  MLflow parent run {res.parent_run_id} in {res.tracking_uri}")
    if res.preset is not None:
        print(f"  preset written to {res.preset} (harness run --preset {res.preset.stem})")
    if res.failed_workers:
        workers = ", ".join(map(str, res.failed_workers))
        print(f"harness: error: worker(s) {workers} failed; see their output above", file=sys.stderr)
        return 1
    return 0


def _add_study_parser(sub: Any, texts: dict[str, str]) -> None:
    s = sub.add_parser(
        "study",
        help="run (or reuse) a study's grid, then render its tables and figures",
        description="Run (or reuse) a study's grid of runs in parallel, then render its tables and figures"
        " and log them to the study's report run (docs/studies.md).",
        epilog=STUDY_EXAMPLES,
        formatter_class=_Formatter,
    )
    s.add_argument(
        "study",
        choices=STUDIES,
        help="paper_table: Table 1 and curves; ablation: MetaCARD with and without L_CARD (Fig. 7);"
        " tsne: latent contexts on plate-slide (Fig. 6)",
    )
    s.add_argument("--budget", default="smoke", help=texts["budget"])
    s.add_argument("--seeds", type=int, nargs="+", default=None, help="(default: 0 1 2; tsne: 0)")
    s.add_argument(
        "--methods",
        nargs="+",
        default=None,
        help=f"each {texts['method']} (default: paper_table every one; ablation metacard; tsne metacard pearl sfc ccm)",
    )
    s.add_argument("--envs", nargs="+", default=None, help=f"{texts['env']} (default: the suite's; tsne: plate-slide)")
    s.add_argument(
        "--variants",
        nargs="+",
        default=None,
        help=f"method variants of every cell ({texts['variant']}) (default: ablation default no-lcard; else default)",
    )
    s.add_argument("--suite", default="ml1", choices=("ml1", "mujoco"), help="paper_table/ablation tasks")
    s.add_argument("--workers", type=int, default=None, help="local worker processes (default: one per core)")
    s.add_argument(
        "--scheduler",
        default=None,
        metavar="tcp://HOST:PORT",
        help="run the cells on this Dask cluster (default: local processes)",
    )
    _add_store(s, None, "MLflow experiment (default: paper-table-ml1, paper-table-mujoco or ablation)")
    s.add_argument("--checkpoint-dir", type=Path, default=Path("checkpoints"), help="checkpoints and run locks")
    s.add_argument("--out", type=Path, default=None, help="rendered files (default: reports/out/<study>)")
    _add_results(s, "a cell ends (or is found finished)")
    _add_set(s, "override for every cell")
    s.add_argument("--fresh", action="store_true", help="retrain every cell even if an identical run finished")
    s.add_argument(
        "--tsne-trials",
        type=int,
        default=None,
        help="tsne: protocol trials (points) per test task (default: 2 at smoke, else 20)",
    )
    _add_device(s, "every cell")
    s.add_argument(
        "--batch-seeds",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="train the seeds of each cell together in one worker as one batched agent, each its"
        " own MLflow run and checkpoint (as harness run --seeds) (default: on when --device is a CUDA device)",
    )
    _add_progress(s, "a line per finished cell and per t-SNE run")


def _study(args: argparse.Namespace) -> int:
    from harness.studies.executors import ExecutorError
    from harness.studies.study import StudyOptions, format_summary, run_study

    opts = StudyOptions(
        budget=args.budget,
        seeds=tuple(args.seeds) if args.seeds else None,
        methods=tuple(args.methods) if args.methods else None,
        envs=tuple(args.envs) if args.envs else None,
        variants=tuple(args.variants) if args.variants else None,
        suite=args.suite,
        workers=args.workers,
        scheduler=args.scheduler,
        tracking_uri=args.tracking_uri,
        experiment=args.experiment,
        checkpoint_dir=args.checkpoint_dir,
        out_dir=args.out,
        overrides=_parse_set(args.set),
        fresh=args.fresh,
        tsne_trials=args.tsne_trials,
        progress=_progress(args),
        device=args.device,
        precision=args.precision,
        batch_seeds=args.batch_seeds,
        results_dir=args.results,
    )
    try:
        result = run_study(args.study, opts)
    except ExecutorError as e:
        print(f"harness: error: {e}", file=sys.stderr)
        return 2
    print(format_summary(result))
    return 0 if result.ok else 1


if __name__ == "__main__":
    sys.exit(main())
