"""``harness reproduce FILE``: rerun a results record's exact config and compare it, evaluation by evaluation.

The record (`reports.results`) is the only input: its config is rebuilt (the budget's config, then every value
the record holds applied on top) and must hash to the record's ``config_hash``. The run trains in memory, with
the same loop, seeds and torch settings as ``harness run``, for the record's first N evaluations; no store or
checkpoint is touched. Each evaluation's metrics are compared with the reference's: identical (every value equal
to the bit), within `TOLERANCE` (relative), or different. The SAC-family runs are bit-identical on the same CPU
model and library versions; where those differ, the verdict says so instead of reading as a bug.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from harness.config.run_config import RunConfig, resolve
from harness.store.provenance import provenance
from metacard.core.config import flatten

TOLERANCE = 1e-6
"""Relative difference under which two values count as the same result computed in another order."""
IDENTICAL, CLOSE, DIFFERENT = "identical", "within tolerance", "different"
NOT_LOGGED = "not logged by this code"
TABLE_METRICS = ("eval/train/success_rate", "eval/test/success_rate", "eval/train/return", "eval/test/return")
"""What Table 1 and the curves read. A record's other metric that this code no longer logs (a diagnostic dropped
as constant on a task, say) is reported as `NOT_LOGGED`, not as a difference; one of these missing is different."""


class ReproduceError(ValueError):
    """The record cannot be rerun by this code (its config no longer resolves to its hash)."""


def _leaves(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in tree.items():
        if isinstance(value, Mapping):
            out.update(_leaves(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


TOP_LEVEL = ("method", "env", "seed", "budget", "variant", "threads", "precision")


def config_of(record: Mapping[str, Any]) -> RunConfig:
    """The `RunConfig` a record ran: its budget's config with every stored value applied (``--set`` included)."""
    stored = record["config"]
    base = resolve(**{key: stored[key] for key in TOP_LEVEL if key in stored})
    current = flatten(base)
    overrides = {
        key: value
        for key, value in _leaves({k: v for k, v in stored.items() if k not in TOP_LEVEL}).items()
        if key not in current or current[key] != (tuple(value) if isinstance(value, list) else value)
    }
    try:
        cfg = resolve(**{key: stored[key] for key in TOP_LEVEL if key in stored}, overrides=overrides)
    except ValueError as error:
        raise ReproduceError(f"this code cannot set the record's config: {error}") from None
    if cfg.config_hash != record["config_hash"]:
        missing = sorted(set(current) - set(_leaves(stored)))
        extra = f"; keys this code has and the record lacks: {', '.join(missing[:5])}" if missing else ""
        raise ReproduceError(
            f"this code resolves the record's config to hash {cfg.config_hash}, not {record['config_hash']}"
            f" (the config's fields changed since commit {record.get('git_sha') or 'unknown'}){extra}"
        )
    return cfg


@dataclass(frozen=True)
class Comparison:
    evaluation: int
    env_steps: int
    metric: str
    reference: float | None
    rerun: float | None

    @property
    def verdict(self) -> str:
        a, b = self.reference, self.rerun
        if a is not None and b is None and self.metric not in TABLE_METRICS:
            return NOT_LOGGED
        if a is None or b is None:
            return IDENTICAL if a is b else DIFFERENT
        if a == b or (math.isnan(a) and math.isnan(b)):
            return IDENTICAL
        scale = max(abs(a), abs(b), 1e-12)
        return CLOSE if abs(a - b) / scale <= TOLERANCE else DIFFERENT


def rerun_evaluations(cfg: RunConfig, n: int, device: str = "cpu") -> list[tuple[int, dict[str, float]]]:
    """(env steps, metrics) of the first ``n`` evaluations of ``cfg``, trained as ``harness run`` trains it."""
    from harness.run import build_trainer, configure_torch
    from metacard.core.device import resolve_device

    dev = resolve_device(device)
    configure_torch(cfg, dev)
    trainer = build_trainer([cfg], dev)
    found: list[tuple[int, dict[str, float]]] = []
    try:
        while len(found) < n and trainer.iteration < cfg.schedule.num_iterations:
            (log,) = trainer.run_iteration(time.perf_counter)
            if log.evals:
                found.append((log.env_steps, dict(log.metrics)))
    finally:
        trainer.close()
    return found


def compare(record: Mapping[str, Any], reruns: list[tuple[int, dict[str, float]]]) -> list[Comparison]:
    """One `Comparison` per (evaluation, stored metric) of the evaluations rerun; env steps count as a metric."""
    columns = record["evaluations"]
    out = []
    for k, (steps, metrics) in enumerate(reruns):
        ref_steps = columns["env_steps"][k]
        out.append(Comparison(k + 1, ref_steps, "env_steps", float(ref_steps), float(steps)))
        for key, values in columns["metrics"].items():
            out.append(Comparison(k + 1, ref_steps, key, values[k], metrics.get(key)))
    return out


def host_differences(record: Mapping[str, Any]) -> list[str]:
    """Where this machine differs from the record's: CPU model and library versions."""
    here = provenance()
    diffs = []
    cpu = (record.get("host") or {}).get("cpu_model")
    if cpu != here["host.cpu_model"]:
        diffs.append(f"CPU model {cpu!r} there, {here['host.cpu_model']!r} here")
    for name, version in sorted((record.get("versions") or {}).items()):
        mine = here.get(f"version.{name}")
        if mine != version:
            diffs.append(f"{name} {version} there, {mine} here")
    return diffs


def report(record: Mapping[str, Any], comparisons: list[Comparison], echo: Callable[[str], None]) -> str:
    """Print the per-evaluation table and return the overall verdict."""
    echo(f"{'eval':>4}  {'env steps':>9}  {'metric':<38} {'reference':>14} {'rerun':>14} {'difference':>11}")
    for c in comparisons:
        ref = "—" if c.reference is None else f"{c.reference:.6g}"
        new = "—" if c.rerun is None else f"{c.rerun:.6g}"
        diff = "" if c.reference is None or c.rerun is None else f"{c.rerun - c.reference:+.3g}"
        mark = {IDENTICAL: "", DIFFERENT: "  <-", NOT_LOGGED: "  (not logged)"}.get(c.verdict, "  ~")
        echo(f"{c.evaluation:>4}  {c.env_steps:>9}  {c.metric:<38} {ref:>14} {new:>14} {diff:>11}{mark}")
    verdicts = {c.verdict for c in comparisons}
    return DIFFERENT if DIFFERENT in verdicts else CLOSE if CLOSE in verdicts else IDENTICAL
