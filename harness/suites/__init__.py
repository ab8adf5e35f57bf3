"""Task suites by harness name: ``make_suite("door-close", seed=0)``.

Names are the lower-case, hyphenated names of the paper's tasks plus the toy
``point-robot`` family. Building a suite imports its simulator lazily, so the toy
suite works without MuJoCo or Meta-World installed.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

from harness.suites.base import MetaEnv, StepResult, SuiteInfo, SuiteOptions, Task, TaskSuite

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
observation shows, so a memoryless policy cannot know it and only task inference can (`harness.suites.inference`,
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
