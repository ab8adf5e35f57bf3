"""The off-policy meta-training schedule (PEARL §1.5), shared by every SAC-family method."""

from __future__ import annotations

from dataclasses import dataclass

from metacard.core.config import check


@dataclass(frozen=True)
class OffPolicySchedule:
    num_iterations: int = 500
    num_initial_steps: int = 2000
    """Per train task, collected at iteration 0 with z from the prior (RL and encoder buffers)."""
    num_tasks_sample: int = 5
    """Train tasks (drawn with replacement) that receive new data each iteration."""
    num_steps_prior: int = 400
    """Per sampled task, z from the prior: RL and encoder buffers (the encoder buffer is cleared first)."""
    num_steps_posterior: int = 0
    """Per sampled task, z from the encoder-buffer posterior: RL and encoder buffers."""
    num_extra_rl_steps_posterior: int = 400
    """Per sampled task, z from the encoder-buffer posterior: RL buffer only."""
    num_train_steps_per_itr: int = 2000
    """Gradient steps per iteration."""
    eval_every: int = 1
    """Iterations between meta-test evaluations (the last iteration is always evaluated)."""
    checkpoint_every: int = 1
    """Iterations between checkpoints (the last iteration always checkpoints)."""
    replay_capacity: int = 1_000_000
    """Transitions per task in each buffer (PEARL: 1e6)."""

    def __post_init__(self) -> None:
        for name in ("num_iterations", "num_tasks_sample", "eval_every", "checkpoint_every", "replay_capacity"):
            check(getattr(self, name) >= 1, f"schedule.{name} must be >= 1, got {getattr(self, name)}")
        for name in (
            "num_initial_steps",
            "num_steps_prior",
            "num_steps_posterior",
            "num_extra_rl_steps_posterior",
            "num_train_steps_per_itr",
        ):
            check(getattr(self, name) >= 0, f"schedule.{name} must be >= 0, got {getattr(self, name)}")
        check(
            self.num_initial_steps + self.num_steps_prior + self.num_steps_posterior > 0,
            "schedule: the encoder buffer would stay empty (initial, prior and posterior steps are all 0)",
        )

    @property
    def steps_per_iteration(self) -> int:
        return self.num_tasks_sample * (
            self.num_steps_prior + self.num_steps_posterior + self.num_extra_rl_steps_posterior
        )
