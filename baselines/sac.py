"""``sac``: memoryless SAC, the reference row of what a method gets without task inference.

PEARL's agent and update (`metacard.core.pearl`) with z of size 0 (`MemorylessConfig`): no context
reaches the policy or the critic, so the same SAC v1 core (twin Q, V with a Polyak target, the
budget's temperature) learns one policy for all tasks. On most ML1 tasks the varying object
position is in the observation, so this row tells which tasks need adaptation at all
(docs/methods/sac.md).
"""

from __future__ import annotations

from metacard.core.method import SAC_FAMILY_BUDGETS, MethodSpec
from metacard.core.pearl import MemorylessConfig, PEARLAgent

METHOD = MethodSpec(
    name="sac",
    config_cls=MemorylessConfig,
    build=PEARLAgent,
    budget_overrides=SAC_FAMILY_BUDGETS,
)
