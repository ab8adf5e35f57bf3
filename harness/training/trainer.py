"""What `harness.run` needs from a training loop, and the loop of each method family.

The loops (`harness.training.offpolicy`, `harness.training.onpolicy`) import only the schedules and the run config,
never this module, so the import graph has no cycle: trainer -> loops -> config -> budgets -> schedule.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Protocol

from harness.config.registry import get_method
from harness.training.iteration_log import IterationLog
from harness.training.offpolicy import OffPolicyTrainer
from harness.training.onpolicy import OnPolicyTrainer

__all__ = ["IterationLog", "Trainer", "make_trainer"]


class Trainer(Protocol):
    """A training loop of K seeds in lockstep (K = 1 for an ordinary run)."""

    num_seeds: int
    iteration: int
    """Completed iterations (the same for every seed)."""

    def run_iteration(self, clock: Callable[[], float]) -> list[IterationLog]:
        """One iteration of every seed: one log per seed, in seed order."""

    def total_env_steps(self) -> int:
        """Training env steps of one seed's whole run."""

    def state_dicts(self) -> list[dict[str, Any]]:
        """One checkpointable state per seed, each what that seed alone would save."""

    def load_state_dicts(self, states: Sequence[dict[str, Any]]) -> None: ...

    def close(self) -> None: ...


TRAINERS: dict[str, type] = {"off-policy": OffPolicyTrainer, "on-policy": OnPolicyTrainer}
"""The loop of each method family (`MethodSpec.family`)."""


def make_trainer(cfgs: Sequence[Any], suites: Sequence[Any], agent: Any) -> Trainer:
    """The loop of the method's family for seeds ``cfgs`` (one config and suite per seed, in the agent's
    seed order): off-policy (SAC family) or on-policy (recurrent PPO family), each for any K."""
    trainer: Trainer = TRAINERS[get_method(cfgs[0].method).family](cfgs, suites, agent)
    return trainer
