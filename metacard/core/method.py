"""How a method presents itself to the harness's registry (no harness import needed)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import torch

from metacard.core.protocols import MetaAgent
from metacard.core.seeding import seed_torch_init, torch_stream

TaskChanges = Literal["reward", "dynamics", "both"]


def _unchanged(cfg: Any, changes: TaskChanges) -> Any:
    return cfg


@dataclass(frozen=True)
class MethodSpec:
    name: str
    config_cls: type
    build: Callable[[Any, int, int, torch.Generator], MetaAgent]
    """(config, obs_dim, act_dim, training generator) -> agent."""
    family: Literal["off-policy", "on-policy"] = "off-policy"
    variants: Mapping[str, Mapping[str, Any]] = field(default_factory=lambda: {"default": {}})
    """Named config overrides; "default" must exist (e.g. MetaCARD's "no-lcard": β = 0)."""
    budget_overrides: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    """Network and batch sizes per budget ("paper" keeps the defaults)."""
    for_task_family: Callable[[Any, TaskChanges], Any] = _unchanged
    """Default adjustments for what varies between tasks (e.g. s' in the context for dynamics tasks)."""
    suite_overrides: Mapping[str, Any] = field(default_factory=dict)
    """Suite options the method needs, applied before the user's (the oracle's ``observe_task``)."""

    def build_seeds(self, cfg: Any, obs_dim: int, act_dim: int, seeds: Sequence[int], device: torch.device) -> Any:
        """One agent training ``seeds`` together (docs/seeds.md): each seed built exactly as a lone run builds it
        (weights from ``seed_torch_init(seed)``, training stream ``torch_stream(seed, "train")``), then merged
        along the seed axis. One seed is the ordinary agent."""
        agents = []
        for seed in seeds:
            seed_torch_init(seed)
            agents.append(self.build(cfg, obs_dim, act_dim, torch_stream(seed, "train", device)))
        return agents[0] if len(agents) == 1 else agents[0].merge_seeds(agents[1:])


SAC_FAMILY_BUDGETS: Mapping[str, Mapping[str, Any]] = {
    "smoke": {
        "net.hidden": (32, 32),
        "encoder.hidden": (32, 32),
        "data.meta_batch": 4,
        "data.batch_size": 32,
        "data.context_size": 32,
    },
    "small": {
        "net.hidden": (256, 256),
        "encoder.hidden": (128, 128),
        "data.meta_batch": 8,
        "data.batch_size": 128,
        "data.context_size": 64,
    },
    "paper": {},
}
"""Sizes shared by every SAC-family method: the paper budget keeps PEARL's (3×300, 3×200, 16×256)."""


def next_obs_for_dynamics(cfg: Any, changes: TaskChanges) -> Any:
    """PEARL puts s' in the context only where dynamics change (its rand-params configs)."""
    if changes == "reward":
        return cfg
    return dataclasses.replace(cfg, encoder=dataclasses.replace(cfg.encoder, use_next_obs=True))
