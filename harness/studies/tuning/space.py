"""The search space of ``harness tune`` and what one study optimises (``TuneSpec``), with its validation.

A study's value is the objective described in docs/tuning.md: the mean over the trial's
(env, seed) runs of each run's final meta-test evaluation, ``OBJECTIVE_METRIC`` of the suite.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

from harness.config.registry import get_method
from harness.config.run_config import resolve
from harness.suites import suite_kind

OBJECTIVE_METRIC = {"metaworld-ml1": "eval/test/success_rate", "mujoco": "eval/test/return", "toy": "eval/test/return"}


@dataclass(frozen=True)
class Range:
    """A searched parameter: uniform on [low, high], or log-uniform when ``log``."""

    low: float
    high: float
    log: bool = False
    named: bool = field(default=False, compare=False)
    """Given on the command line (an inert one is refused) rather than the default (an inert one is dropped)."""

    def describe(self) -> str:
        return f"{self.low:g}:{self.high:g}" + (":log" if self.log else "")

    def midpoint(self) -> float:
        return math.sqrt(self.low * self.high) if self.log else (self.low + self.high) / 2


@dataclass(frozen=True)
class Fixed:
    """A parameter held at one value (not searched)."""

    value: float
    named: bool = field(default=False, compare=False)

    def describe(self) -> str:
        return f"{self.value:g}"


@dataclass(frozen=True)
class SearchParam:
    config_key: str
    """The dotted config key the value goes to."""
    default: Range
    bounds: tuple[float, float]
    """Values the method accepts; a range must lie inside."""
    inert: Callable[[Any], str | None] = lambda algo: None
    """Why the parameter has no effect under a resolved method config, or None where it acts."""


def _lambda_inert(algo: Any) -> str | None:
    if getattr(algo, "phi_uses_z", True) is False:
        return "phi_uses_z = false: φ(s, a, s') is trained by L_r alone, there is no L_aux for λ to weigh"
    return None


SEARCH_PARAMS: dict[str, SearchParam] = {
    # λ of Eq. 9 (weight of L_aux in L_dynamics); the paper only says λ ∈ [0, 1]
    "lambda": SearchParam("algo.lam", Range(0.0, 1.0), (0.0, 1.0), _lambda_inert),
    # α of Eq. 15 (KL weight of the encoder), PEARL's kl_lambda = 0.1 in the middle of a log range
    "alpha": SearchParam("algo.encoder.kl_weight", Range(1e-3, 10.0, log=True), (0.0, math.inf)),
    # β of Eq. 15 (weight of L_CARD); the paper's 0.01 in the middle of a log range
    "beta": SearchParam("algo.beta", Range(1e-4, 1.0, log=True), (0.0, math.inf)),
}
Space = Mapping[str, "Range | Fixed"]


def default_space() -> dict[str, Range | Fixed]:
    return {name: p.default for name, p in SEARCH_PARAMS.items()}


def _number(name: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"--space {name}: {text!r} is not a number") from None
    if not math.isfinite(value):
        raise ValueError(f"--space {name}: {text!r} is not a finite number")
    return value


def parse_space(items: list[str]) -> dict[str, Range | Fixed]:
    """``["lambda=0:1", "alpha=1e-3:10:log", "beta=0.01"]`` -> the search space; unnamed parameters keep
    their default range. ``NAME=LOW:HIGH[:log]`` searches, ``NAME=VALUE`` fixes, ``NAME=off`` leaves the
    method's own value. Bad input raises one line."""
    space = default_space()
    seen: set[str] = set()
    for item in items:
        name, sep, value = (s.strip() for s in item.partition("="))
        if not sep or not name or not value:
            raise ValueError(f"--space expects NAME=LOW:HIGH[:log], NAME=VALUE or NAME=off, got {item!r}")
        if name not in SEARCH_PARAMS:
            raise ValueError(f"unknown search parameter {name!r} in --space; valid: {', '.join(SEARCH_PARAMS)}")
        if name in seen:
            raise ValueError(f"--space names {name!r} twice")
        seen.add(name)
        if value == "off":  # e.g. PEARL has no λ or β
            del space[name]
            continue
        parts = value.split(":")
        lo_ok, hi_ok = SEARCH_PARAMS[name].bounds
        if len(parts) == 1:
            v = _number(name, parts[0])
            if not lo_ok <= v <= hi_ok:
                raise ValueError(f"--space {name}: value must lie in [{lo_ok:g}, {hi_ok:g}], got {v:g}")
            space[name] = Fixed(v, named=True)
            continue
        if len(parts) not in (2, 3) or (len(parts) == 3 and parts[2] not in ("log", "linear")):
            raise ValueError(f"--space expects NAME=LOW:HIGH[:log], NAME=VALUE or NAME=off, got {item!r}")
        low, high = _number(name, parts[0]), _number(name, parts[1])
        log = len(parts) == 3 and parts[2] == "log"
        if low >= high:
            raise ValueError(f"--space {name}: low must be < high, got {low:g}:{high:g}")
        if log and low <= 0:
            raise ValueError(f"--space {name}: a log range needs low > 0, got {low:g}:{high:g}")
        if low < lo_ok or high > hi_ok:
            raise ValueError(f"--space {name}: range must lie in [{lo_ok:g}, {hi_ok:g}], got {low:g}:{high:g}")
        space[name] = Range(low, high, log, named=True)
    return space


@dataclass(frozen=True)
class TuneSpec:
    """What a study optimises: the method, the (env, seed) runs of one trial, and the search space."""

    method: str
    envs: tuple[str, ...]
    seeds: tuple[int, ...] = (0,)
    budget: str = "smoke"
    variant: str = "default"
    space: Space = field(default_factory=default_space)
    overrides: Mapping[str, Any] = field(default_factory=dict)
    """Fixed dotted overrides (``--set``) applied to every run, before the trial's parameters."""
    precision: str = "fp32"
    """Of every run (docs/device.md); part of the runs' config hashes."""

    @property
    def kind(self) -> str:
        return suite_kind(self.envs[0])

    @property
    def metric(self) -> str:
        return OBJECTIVE_METRIC[self.kind]

    @property
    def searched(self) -> dict[str, Range]:
        return {n: r for n, r in self.space.items() if isinstance(r, Range)}

    def param_overrides(self, params: Mapping[str, float]) -> dict[str, float]:
        """Dotted overrides of the fixed parameters and the trial's ``params`` (Optuna names)."""
        values = {n: v.value for n, v in self.space.items() if isinstance(v, Fixed)} | dict(params)
        return {SEARCH_PARAMS[n].config_key: float(v) for n, v in values.items()}

    def run_overrides(self, params: Mapping[str, float]) -> dict[str, Any]:
        return {**self.overrides, **self.param_overrides(params)}

    def config(self, env: str, seed: int, params: Mapping[str, float]) -> Any:
        """The `RunConfig` of one run of a trial with ``params``."""
        return resolve(
            self.method, env, seed, self.budget, self.variant, self.run_overrides(params), precision=self.precision
        )

    def signature(self) -> dict[str, Any]:
        """What must not change between the commands working on one study."""
        return {
            "method": self.method,
            "envs": list(self.envs),
            "seeds": list(self.seeds),
            "budget": self.budget,
            "variant": self.variant,
            "space": {n: r.describe() for n, r in sorted(self.space.items())},
            "set": {k: str(v) for k, v in sorted(self.overrides.items())},
            "metric": self.metric,
            # fp32 studies keep the signature they had before precision existed
            **({"precision": self.precision} if self.precision != "fp32" else {}),
        }

    def default_study_name(self) -> str:
        variant = "" if self.variant == "default" else f"-{self.variant}"
        precision = "" if self.precision == "fp32" else f"-{self.precision}"
        return f"{self.method}{variant}-{'+'.join(self.envs)}-{self.budget}{precision}"


# ---------------------------------------------------------------- validation


def validate(spec: TuneSpec) -> int:
    """Refuse a spec that cannot run (one line each) before anything is created; return the
    number of evaluations of one trial (what the pruner's steps count)."""
    get_method(spec.method)
    if not spec.envs:
        raise ValueError("--env needs at least one task")
    for what, values in (("--env", spec.envs), ("--seeds", spec.seeds)):
        dup = sorted({str(v) for v in values if list(values).count(v) > 1})
        if dup:
            raise ValueError(f"{what} lists {', '.join(dup)} more than once")
    kinds = {e: suite_kind(e) for e in spec.envs}
    if len({OBJECTIVE_METRIC[k] for k in kinds.values()}) > 1:
        raise ValueError(
            "--env mixes Meta-World ML1 tasks (objective: success rate) with MuJoCo/toy tasks (objective: return);"
            " tune them in separate studies"
        )
    if not spec.seeds:
        raise ValueError("--seeds needs at least one seed")
    for name in spec.space:
        key = SEARCH_PARAMS[name].config_key
        if key in spec.overrides:
            raise ValueError(f"--set {key} conflicts with search parameter {name!r}; fix it with --space {name}=VALUE")
    mid = {n: r.midpoint() for n, r in spec.searched.items()}
    evals = 0
    for env in spec.envs:
        for seed in spec.seeds:
            cfg = _resolve_explained(spec, env, seed, mid)
            evals += _num_evaluations(cfg.schedule)
    for name, r in spec.searched.items():
        for end, value in (("low", r.low), ("high", r.high)):
            try:
                spec.config(spec.envs[0], spec.seeds[0], mid | {name: value})
            except ValueError as e:
                raise ValueError(f"--space {name}: {end} end {value:g} is refused by the config: {e}") from None
    return evals


def drop_inert(spec: TuneSpec) -> tuple[TuneSpec, list[str]]:
    """Refuse a parameter named in ``--space`` that has no effect on any run of the study (one line),
    drop such a parameter of the default space; returns the spec and one note per dropped parameter."""
    values = {n: (r.midpoint() if isinstance(r, Range) else r.value) for n, r in spec.space.items()}
    kept, notes = dict(spec.space), []
    for name, entry in spec.space.items():
        param = SEARCH_PARAMS[name]
        reasons = {param.inert(_resolve_explained(spec, env, spec.seeds[0], values).algo) for env in spec.envs}
        if None in reasons:
            continue  # it acts on at least one task of the study
        why = "; ".join(sorted(str(r) for r in reasons))
        where = f"{spec.method} {'/'.join(spec.envs)} (variant {spec.variant})"
        if entry.named:
            raise ValueError(
                f"--space {name}: {param.config_key} has no effect on {where}: {why}; drop it (--space {name}=off)"
                " or use a config where it acts (e.g. --variant full)"
            )
        del kept[name]
        notes.append(f"not searching {name} ({param.config_key}): it has no effect on {where}: {why}")
    return replace(spec, space=kept), notes


def _resolve_explained(spec: TuneSpec, env: str, seed: int, params: Mapping[str, float]) -> Any:
    try:
        return spec.config(env, seed, params)
    except ValueError as e:
        for name in spec.space:
            key = SEARCH_PARAMS[name].config_key
            if f"'{key}'" in str(e):
                raise ValueError(
                    f"search parameter {name!r} ({key}) does not apply to {spec.method} (drop it with --space"
                    f" {name}=off): {e}"
                ) from None
        raise


def _num_evaluations(schedule: Any) -> int:
    """Evaluations of one run: every ``eval_every`` iterations, and always after the last one."""
    n, every = schedule.num_iterations, getattr(schedule, "eval_every", 1)
    return n // every + (n % every != 0)
