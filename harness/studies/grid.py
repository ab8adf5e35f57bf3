"""A study's grid: methods × envs × seeds × variants, expanded into cells with resolved configs.

Expansion is pure (no tracking, no files): every cell's `RunConfig` is resolved up front, so a
bad method, env, variant or override fails the whole grid with one line before anything runs.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from harness.config.run_config import RunConfig, resolve

DEFAULT_VARIANT = "default"


@dataclass(frozen=True)
class Cell:
    """One run of a grid."""

    config: RunConfig

    @property
    def method(self) -> str:
        return self.config.method

    @property
    def env(self) -> str:
        return self.config.env

    @property
    def seed(self) -> int:
        return self.config.seed

    @property
    def variant(self) -> str:
        return self.config.variant

    @property
    def name(self) -> str:
        """``"metacard door-close s0"``, with ``[variant]`` after the method unless it is the default."""
        method = self.method if self.variant == DEFAULT_VARIANT else f"{self.method}[{self.variant}]"
        return f"{method} {self.env} s{self.seed}"


def _distinct(kind: str, values: Sequence[Any]) -> tuple[Any, ...]:
    if not values:
        raise ValueError(f"the grid needs at least one {kind}")
    dupes = sorted({str(v) for v in values if list(values).count(v) > 1})
    if dupes:
        raise ValueError(f"duplicate {kind} in the grid: {', '.join(dupes)}")
    return tuple(values)


def expand(
    methods: Sequence[str],
    envs: Sequence[str],
    seeds: Sequence[int],
    budget: str = "smoke",
    variants: Sequence[str] = (DEFAULT_VARIANT,),
    overrides: Mapping[str, Any] | None = None,
    threads: int = 1,
    precision: str = "fp32",
) -> list[Cell]:
    """Cells in the order methods, then envs, then seeds, then variants (innermost).

    Every method must have every variant given (``ValueError`` otherwise, as for any bad name or
    override); ``overrides`` (dotted keys, as ``harness run --set``) apply to every cell.
    """
    methods, envs, seeds, variants = (
        _distinct(kind, values)
        for kind, values in (("method", methods), ("env", envs), ("seed", seeds), ("variant", variants))
    )
    cells = [
        Cell(resolve(method, env, seed, budget, variant, dict(overrides or {}), threads, precision))
        for method in methods
        for env in envs
        for seed in seeds
        for variant in variants
    ]
    hashes = {cell.config.config_hash for cell in cells}
    if len(hashes) != len(cells):  # e.g. a variant whose overrides change nothing: its runs would be shared
        raise ValueError("two cells of the grid resolve to the same config (same config hash)")
    return cells
