"""One run, as data: `RunConfig`, resolved from (method, env, seed, budget, variant, overrides)."""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass
from typing import Any

from harness.catalog import unknown
from harness.config.budgets import (
    algo_overrides_for,
    check_budget,
    paper_values,
    protocol_for,
    schedule_for,
    suite_options_for,
)
from harness.config.protocol import ProtocolConfig
from harness.config.registry import get_method
from harness.suites import SuiteOptions, suite_kind, task_changes
from metacard.core.config import check, flatten, json_hash, to_json, with_overrides
from metacard.core.device import PRECISIONS

DEFAULT_HORIZON = {"metaworld-ml1": 150, "mujoco": 200, "toy": 20}


@dataclass(frozen=True)
class RunConfig:
    method: str
    env: str
    seed: int
    budget: str
    variant: str
    algo: Any
    """The method's own config dataclass (e.g. `PEARLConfig`)."""
    schedule: Any
    """The loop's schedule: `OffPolicySchedule` for the SAC family, the on-policy loop's own otherwise."""
    protocol: ProtocolConfig
    suite: SuiteOptions
    threads: int = 1
    """torch intra-op threads for this run (one per run; run seeds in parallel processes)."""
    precision: str = "fp32"
    """fp32, or bf16 autocast of the SAC-family updates (docs/device.md); it changes the numbers, so it is
    in the config hash, while the device (`harness.run.RunOptions.device`) is not."""

    def __post_init__(self) -> None:
        check(self.seed >= 0, f"seed must be >= 0, got {self.seed}")
        check(1 <= self.threads <= 256, f"threads must be in [1, 256], got {self.threads}")
        check(self.precision in PRECISIONS, f"unknown precision {self.precision!r}; valid: {', '.join(PRECISIONS)}")
        check(
            self.precision == "fp32" or get_method(self.method).family == "off-policy",
            f"precision {self.precision} is for the SAC-family updates; {self.method} (on-policy PPO) runs in fp32",
        )

    @property
    def horizon(self) -> int:
        return self.suite.horizon or DEFAULT_HORIZON[suite_kind(self.env)]

    @property
    def config_hash(self) -> str:
        return json_hash(to_json(self))

    @property
    def cell_key(self) -> str:
        """The canonical JSON of the config with its seed set to 0: equal exactly for the seeds of one cell,
        the configs that can train together as one batched agent (docs/seeds.md)."""
        return to_json(dataclasses.replace(self, seed=0))

    def params(self) -> dict[str, Any]:
        """Flattened config for MLflow params."""
        return {k: str(v) for k, v in flatten(self).items()}


def resolve(
    method: str,
    env: str,
    seed: int = 0,
    budget: str = "smoke",
    variant: str = "default",
    overrides: dict[str, Any] | None = None,
    threads: int = 1,
    precision: str = "fp32",
) -> RunConfig:
    """Build the full config of one run; every bad value raises ``ValueError`` with a one-line reason."""
    spec = get_method(method)
    kind = suite_kind(env)
    check_budget(budget)
    check(variant in spec.variants, unknown("variant", variant, spec.variants, f" for {method}"))
    algo = spec.for_task_family(spec.config_cls(), task_changes(env))
    algo = with_overrides(algo, dict(spec.budget_overrides.get(budget, {})))
    horizon = DEFAULT_HORIZON[kind]
    rows = paper_values(method, spec.family, kind, env, horizon) if budget == "paper" else ()
    algo = with_overrides(algo, algo_overrides_for(method, spec.family, kind, env, budget, horizon))
    algo = with_overrides(algo, dict(spec.variants[variant]))
    cfg = RunConfig(
        method=method,
        env=env,
        seed=seed,
        budget=budget,
        variant=variant,
        algo=algo,
        schedule=schedule_for(method, spec.family, kind, env, budget, horizon),
        protocol=protocol_for(kind, budget, rows),
        suite=with_overrides(suite_options_for(budget, rows), dict(spec.suite_overrides)),
        threads=threads,
        precision=precision,
    )
    cfg = with_overrides(cfg, overrides or {})
    if kind == "metaworld-ml1" and cfg.suite.ml1_reward_version == "v1":
        from harness.suites.metaworld_ml1 import V1_REWARD_WARNING

        print(f"harness: warning: {V1_REWARD_WARNING}", file=sys.stderr)
    if (
        cfg.suite.horizon is not None
        and cfg.suite.horizon != horizon
        and not (overrides or {}).keys() & {f"schedule.{f.name}" for f in dataclasses.fields(cfg.schedule)}
    ):
        # a new horizon rescales the per-episode step counts of the budget, unless the user set them
        new = schedule_for(method, spec.family, kind, env, budget, cfg.suite.horizon)
        cfg = dataclasses.replace(cfg, schedule=new)
    return cfg
