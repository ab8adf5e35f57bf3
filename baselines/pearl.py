"""PEARL (Rakelly et al., ICML 2019) on the shared contract: the `pearl` row.

Reference: katerakelly/oyster@44e20fd (see ../shared/reference/algorithms.md §1–2, docs/methods/pearl.md).
The agent, its config and its update read top to bottom in `metacard.core.pearl`: PEARL's SAC v1 on a
set encoder is shared, whole, by the memoryless `sac` and `oracle` rows (baselines/sac.py,
baselines/oracle.py), and SFC and CCM compose its parts, so it lives in the core, which every method
imports, rather than in a method module, which none imports.
"""

from __future__ import annotations

from metacard.core.method import SAC_FAMILY_BUDGETS, MethodSpec, next_obs_for_dynamics
from metacard.core.pearl import PEARLAgent, PEARLConfig

METHOD = MethodSpec(
    name="pearl",
    config_cls=PEARLConfig,
    build=PEARLAgent,
    budget_overrides=SAC_FAMILY_BUDGETS,
    for_task_family=next_obs_for_dynamics,
)
