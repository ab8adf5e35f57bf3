"""Task suites by harness name: ``make_suite("door-close", seed=0)``.

Names are the lower-case, hyphenated names of the paper's tasks plus the toy
``point-robot`` family. Building a suite imports its simulator lazily, so the toy
suite works without MuJoCo or Meta-World installed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

from harness.suites.base import MetaEnv, StepResult, SuiteInfo, Task, TaskSuite

ML1_ENVS = (
    "door-unlock",
    "faucet-close",
    "door-close",
    "button-press",
    "plate-slide",
    "door-lock",
    "handle-press",
    "plate-slide-back",
)
ML1_CONTROL_ENVS = ("reach", "push")
"""ML1 positive controls, not in the paper's Table 1: the goal is drawn independently of every object the
observation shows, so a memoryless policy cannot know it and only task inference can (`harness.inference`,
docs/environments.md). ``reach`` is the canonical ML1 task (MetaCURE's configs are written for it)."""
ML1_TASKS = ML1_ENVS + ML1_CONTROL_ENVS
"""Every ML1 task the harness builds: the paper's eight, then the controls."""
MUJOCO_ENVS = (
    "half-cheetah-dir",
    "ant-goal",
    "half-cheetah-mass",
    "walker-rand-params",
    "half-cheetah-dir-mass",
    "half-cheetah-dir-damp",
)
TOY_ENVS = ("point-robot", "point-robot-wind", "two-armed-bandit")
ALL_ENVS = ML1_TASKS + MUJOCO_ENVS + TOY_ENVS

_DYNAMICS = ("half-cheetah-mass", "walker-rand-params", "point-robot-wind")
_BOTH = ("half-cheetah-dir-mass", "half-cheetah-dir-damp")


def suite_kind(name: str) -> Literal["metaworld-ml1", "mujoco", "toy"]:
    """Which suite an env belongs to, without building it."""
    check_env(name)
    return "metaworld-ml1" if name in ML1_TASKS else "mujoco" if name in MUJOCO_ENVS else "toy"


def task_changes(name: str) -> Literal["reward", "dynamics", "both"]:
    """What varies between the tasks of ``name``, without building it."""
    check_env(name)
    return "dynamics" if name in _DYNAMICS else "both" if name in _BOTH else "reward"


def check_env(name: str) -> None:
    if name not in ALL_ENVS:
        from harness.catalog import unknown

        raise ValueError(unknown("env", name, ALL_ENVS))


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


def _builder(name: str) -> Callable[[str, int, SuiteOptions], TaskSuite]:
    if name in ML1_TASKS:
        from harness.suites.metaworld_ml1 import ML1Suite

        return ML1Suite
    if name in MUJOCO_ENVS:
        from harness.suites.mujoco import MujocoSuite

        return MujocoSuite
    if name == "two-armed-bandit":
        from harness.suites.bandit import TwoArmedBanditSuite

        return TwoArmedBanditSuite
    from harness.suites.toy import PointRobotSuite

    return PointRobotSuite


def make_suite(name: str, seed: int, options: SuiteOptions | None = None) -> TaskSuite:
    """Build the suite ``name`` with its task lists drawn deterministically from ``seed``."""
    check_env(name)
    options = options or SuiteOptions()
    suite = _builder(name)(name, seed, options)
    if options.observe_task and name not in ML1_TASKS:
        from harness.suites.observed import TaskObservedSuite

        return TaskObservedSuite(suite)
    return suite


__all__ = [
    "ALL_ENVS",
    "ML1_CONTROL_ENVS",
    "ML1_ENVS",
    "ML1_TASKS",
    "MUJOCO_ENVS",
    "TOY_ENVS",
    "MetaEnv",
    "StepResult",
    "SuiteInfo",
    "SuiteOptions",
    "Task",
    "TaskSuite",
    "check_env",
    "make_suite",
    "suite_kind",
    "task_changes",
]
