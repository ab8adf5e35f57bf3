"""What `harness.run` needs from a training loop; one implementation per method family."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from harness.protocol import EvalResult


@dataclass
class IterationLog:
    iteration: int
    env_steps: int
    metrics: dict[str, float]
    """Everything to log at step ``env_steps``: ``train/*``, ``eval/{train,test}/*``, ``time/*``."""
    evals: dict[str, EvalResult]
    """Meta-test results by split ("train", "test"), empty when this iteration did not evaluate."""


class Trainer(Protocol):
    iteration: int
    """Completed iterations."""
    env_steps: int
    """Training env steps so far (meta-test steps are not counted, as in oyster)."""

    def run_iteration(self, clock: Callable[[], float]) -> IterationLog: ...

    def total_env_steps(self) -> int: ...

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...

    def close(self) -> None: ...


def make_trainer(cfg: Any, suite: Any, agent: Any) -> Trainer:
    """The loop of the method's family: off-policy (SAC family) or on-policy (recurrent PPO family)."""
    from harness.registry import get_method

    if get_method(cfg.method).family == "on-policy":
        from harness.onpolicy import OnPolicyTrainer

        return OnPolicyTrainer(cfg, suite, agent)
    from harness.offpolicy import OffPolicyTrainer

    return OffPolicyTrainer(cfg, suite, agent)
