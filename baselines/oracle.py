"""``oracle``: memoryless SAC that observes the true task: an upper reference for task inference only where the
observation hides the task (``harness envs --inference``); on ML1 tasks whose goal the observation reveals, it
sees nothing `sac` cannot read.

The `sac` row's agent on observations that carry the task (``suite.observe_task``): on ML1
Meta-World's own goal slice ``obs[-3:]`` is filled in (fully observable mode), elsewhere the
task's parameters are appended to the observation (docs/methods/sac.md).
"""

from __future__ import annotations

from metacard.core.method import SAC_FAMILY_BUDGETS, MethodSpec
from metacard.core.pearl import MemorylessConfig, PEARLAgent

METHOD = MethodSpec(
    name="oracle",
    config_cls=MemorylessConfig,
    build=PEARLAgent,
    budget_overrides=SAC_FAMILY_BUDGETS,
    suite_overrides={"observe_task": True},
)
