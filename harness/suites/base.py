"""The task-suite contract: what the harness needs from a meta-RL task family.

A *suite* is a family of tasks (an ML1 environment with its goals, a MuJoCo task
distribution, the toy point robot). It owns a deterministic, seeded list of
train and test tasks and builds single-task environments on which any task of the
family can be set. Everything else (vectorisation, horizons, collection) is the
harness's job and lives in `harness.training.vec_env` and `harness.training.collect`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np

Split = Literal["train", "test"]
Metric = Literal["success_rate", "return"]


@dataclass(frozen=True)
class Task:
    """Identity of one task of a suite; picklable and hashable by (env, split, index)."""

    env: str
    """Suite-level environment name, e.g. ``"door-close"``."""
    split: Split
    index: int
    """Position in the suite's seeded task list of this split."""
    params: tuple[tuple[str, float], ...] = ()
    """Named task parameters (goal coordinates, mass scale, ...) for logging and t-SNE colouring."""
    payload: Any = field(default=None, compare=False, hash=False)
    """Suite-specific data needed by ``MetaEnv.set_task`` (a Meta-World task, a goal array, ...)."""

    @property
    def key(self) -> str:
        return f"{self.split}/{self.index}"


@dataclass(frozen=True)
class StepResult:
    """One environment step, Gymnasium semantics with success pulled out of ``info``."""

    obs: np.ndarray
    reward: float
    terminated: bool
    """True only for a real terminal state (no bootstrapping)."""
    truncated: bool
    """True when the env's own time limit ended the episode (bootstrapping allowed)."""
    success: float
    """1.0 if this step counts as a success (Meta-World ``info["success"]``), else 0.0."""
    diagnostics: Mapping[str, float] = field(default_factory=dict)
    """Suite-reported step quantities for diagnostics (`harness.training.diagnostics.EPISODE_REDUCTIONS`)."""


class MetaEnv(Protocol):
    """A single environment instance on which any task of its suite can be set."""

    obs_dim: int
    act_dim: int

    def set_task(self, task: Task) -> None:
        """Make ``task`` the current task; effective from the next ``reset``."""

    def reset(self, seed: int) -> np.ndarray:
        """Start an episode of the current task; ``seed`` fixes any reset noise. Returns obs [obs_dim]."""

    def step(self, action: np.ndarray) -> StepResult:
        """Apply ``action`` (in [-1, 1]^act_dim) and return the step."""

    def close(self) -> None: ...


@dataclass(frozen=True)
class SuiteInfo:
    """Static description of a suite, recorded with every run."""

    env: str
    """Harness name, e.g. ``"half-cheetah-dir"``."""
    suite: Literal["metaworld-ml1", "mujoco", "toy"]
    horizon: int
    """Episode length used by the harness (it truncates at this step count)."""
    metric: Metric
    """Headline metric of the suite: success rate for ML1, average return otherwise."""
    changes: Literal["reward", "dynamics", "both"]
    """What varies between tasks; MetaCARD's φ(s, a, s') simplification applies to "reward"."""


class TaskSuite(Protocol):
    """A seeded family of tasks. Building it is deterministic in ``seed``."""

    info: SuiteInfo
    has_success: bool
    """Whether the suite defines success (``StepResult.success`` can be 1): Meta-World ML1, the point
    robots (within 0.1 of the goal), the bandit (a pull of the good arm); not MuJoCo, whose steps
    always report 0. Where False no success rate is logged (`harness.training.protocol.eval_metrics`), since a
    chart that is 0 by construction reads as a method that never succeeds."""
    train_tasks: list[Task]
    test_tasks: list[Task]

    def make_env(self) -> MetaEnv:
        """A fresh single-task environment (no task set yet)."""


@dataclass(frozen=True)
class SuiteOptions:
    """Protocol-level knobs of a suite, recorded with every run."""

    horizon: int | None = None
    """Episode length; None takes the suite's default (150 for ML1, 200 for MuJoCo, 20 for the toy)."""
    ml1_reward: Literal["dense", "sparse"] = "dense"
    """ML1 only: Meta-World's dense reward, or MetaCURE's success-gated one (env reward on success steps, else 0)."""
    ml1_reward_version: Literal["v1", "v2"] = "v2"
    """ML1 only: Meta-World's reward functions, v2 (default and the paper budget's, in (0, 10)) or v1, the ones
    MetaCURE's July-2020 Meta-World ran, which pay nothing on most v3 success steps (docs/environments.md)."""
    ml1_num_test_tasks: int = 10
    """ML1 only: how many of the 50 held-out test goals to use (MetaCURE uses the first 10)."""
    observe_task: bool = False
    """The observation carries the true task (the `oracle` row): ML1 fills Meta-World's goal slice
    ``obs[-3:]``; the other suites append the task's parameters (`Task.params`)."""

    def __post_init__(self) -> None:
        if self.horizon is not None and not 1 <= self.horizon <= 500:
            raise ValueError(f"horizon must be in [1, 500], got {self.horizon}")
        if not 1 <= self.ml1_num_test_tasks <= 50:
            raise ValueError(f"ml1_num_test_tasks must be in [1, 50], got {self.ml1_num_test_tasks}")
