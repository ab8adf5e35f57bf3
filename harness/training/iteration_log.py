"""What a training loop reports after each iteration, for `harness.run` to log and checkpoint."""

from __future__ import annotations

from dataclasses import dataclass

from harness.training.protocol import EvalResult


@dataclass
class IterationLog:
    iteration: int
    env_steps: int
    metrics: dict[str, float]
    """Everything to log at step ``env_steps``: ``train/*``, ``eval/{train,test}/*``, ``time/*``."""
    evals: dict[str, EvalResult]
    """Meta-test results by split ("train", "test"), empty when this iteration did not evaluate."""
