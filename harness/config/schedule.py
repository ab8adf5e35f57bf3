"""What the training loops are given: the off-policy schedule (PEARL §1.5, every SAC-family method) and the
on-policy schedule (RL², variBAD).

Pure data with no harness imports, so the budget tables (`harness.config.budgets`), the run config and
both loops can all import it without importing each other.
"""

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

    def total_env_steps(self, num_train_tasks: int, horizon: int) -> int:
        """Training env steps of the whole run (collection finishes episodes, so a lower bound)."""
        return num_train_tasks * self.num_initial_steps + self.num_iterations * self.steps_per_iteration

    def total_grad_steps(self) -> int:
        """``agent.update`` calls of the whole run."""
        return self.num_iterations * self.num_train_steps_per_itr


@dataclass(frozen=True)
class OnPolicySchedule:
    num_iterations: int = 1000
    """PPO updates (one per iteration)."""
    num_tasks: int = 16
    """Train tasks per iteration, one trial each, all in parallel slots (variBAD: 16 processes).
    Drawn without replacement when there are enough train tasks, with replacement otherwise."""
    episodes_per_trial: int = 3
    """Episodes per trial with the recurrent state carried across them; match the meta-test
    protocol's exploration + scored episodes so the policy is trained on what is scored."""
    num_epochs: int = 2
    """PPO passes over the iteration's trials."""
    num_minibatches: int = 4
    """Minibatches of whole trials per epoch (recurrent PPO keeps sequences intact)."""
    eval_every: int = 25
    """Iterations between meta-test evaluations (the last iteration is always evaluated)."""
    checkpoint_every: int = 25
    """Iterations between checkpoints (the last iteration always checkpoints)."""

    def __post_init__(self) -> None:
        for name in (
            "num_iterations",
            "num_tasks",
            "episodes_per_trial",
            "num_epochs",
            "num_minibatches",
            "eval_every",
            "checkpoint_every",
        ):
            check(getattr(self, name) >= 1, f"schedule.{name} must be >= 1, got {getattr(self, name)}")
        check(
            self.num_minibatches <= self.num_tasks,
            f"schedule.num_minibatches ({self.num_minibatches}) must be <= schedule.num_tasks ({self.num_tasks}):"
            " a minibatch holds whole trials",
        )

    def total_env_steps(self, num_train_tasks: int, horizon: int) -> int:
        """Training env steps of the whole run if no episode terminates early (an upper bound)."""
        return self.num_iterations * self.num_tasks * self.episodes_per_trial * horizon

    def total_grad_steps(self) -> int:
        """PPO Adam steps of the whole run (epochs × minibatches per iteration; variBAD's VAE steps not included)."""
        return self.num_iterations * self.num_epochs * self.num_minibatches
