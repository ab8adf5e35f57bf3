"""``harness`` console script: ``harness run``, ``harness list``.

Every expected failure (bad names or values, unreachable tracking store, corrupt
checkpoint) prints one line on stderr and exits with code 2; finished results are never touched.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from harness.budgets import BUDGETS


def _parse_set(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set expects key=value, got {item!r}")
        out[key.strip()] = value.strip()
    return out


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="harness", description="metacard-bench: meta-RL runs tracked in MLflow")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="train and meta-test one method on one env")
    r.add_argument("--method", required=True)
    r.add_argument("--env", required=True)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--budget", default="smoke", help=f"one of {', '.join(BUDGETS)} (default smoke)")
    r.add_argument("--variant", default="default", help="a method variant, e.g. no-lcard for metacard")
    r.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value, e.g. algo.encoder.kl_weight=0.5 or schedule.num_iterations=10",
    )
    r.add_argument(
        "--tracking-uri", default=None, help="MLflow store (default: $MLFLOW_TRACKING_URI, else sqlite:///./mlflow.db)"
    )
    r.add_argument("--experiment", default="metacard-bench")
    r.add_argument("--checkpoint-dir", type=Path, default=Path("checkpoints"))
    r.add_argument("--threads", type=int, default=1, help="torch threads for this run (default 1)")
    r.add_argument(
        "--fresh", action="store_true", help="ignore an existing checkpoint or finished run; start a new run"
    )
    r.add_argument("--no-progress", action="store_true")
    sub.add_parser("list", help="list methods, envs and budgets")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        return _dispatch(args)
    except KeyboardInterrupt:
        print("harness: interrupted; rerun the same command to resume from the last checkpoint", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - the CLI turns every expected failure into one line
        from harness.checkpoint import CheckpointError
        from harness.tracking import TrackingError

        if isinstance(e, (ValueError, TrackingError, CheckpointError)):
            print(f"harness: error: {e}", file=sys.stderr)
            return 2
        raise


def _dispatch(args: argparse.Namespace) -> int:
    from harness.registry import method_names
    from harness.suites import ALL_ENVS

    if args.command == "list":
        print("methods:", " ".join(method_names()))
        print("envs:   ", " ".join(ALL_ENVS))
        print("budgets:", " ".join(BUDGETS))
        return 0
    from harness.config import resolve
    from harness.run import RunOptions, run
    from harness.tracking import default_tracking_uri

    cfg = resolve(args.method, args.env, args.seed, args.budget, args.variant, _parse_set(args.set), args.threads)
    opts = RunOptions(
        args.tracking_uri or default_tracking_uri(),
        args.experiment,
        args.checkpoint_dir,
        args.fresh,
        not args.no_progress,
    )
    out = run(cfg, opts)
    if out.status == "reused":
        print(f"already finished: MLflow run {out.run_id} (same config hash {cfg.config_hash}); --fresh reruns it")
    else:
        summary = {k: v for k, v in out.metrics.items() if k.startswith("eval/") and "episode" not in k}
        print(f"finished: MLflow run {out.run_id} in {opts.tracking_uri}")
        for k, v in sorted(summary.items()):
            print(f"  {k} = {v:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
