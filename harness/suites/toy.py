"""PEARL's 2-D point robot, in a reward-varying and a dynamics-varying flavour.

Pure numpy (no simulator), so it runs in every test and smoke run.

* ``point-robot``: goals on the upper unit half circle, angle ~ U(0, π); the goal is
  hidden from the observation. Tasks differ only in the reward.
* ``point-robot-wind``: the goal is fixed at (0, 1) and each task adds a constant wind
  to the position at every step, so tasks differ only in the dynamics and the wind
  must be inferred from (s, a, s').
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from harness.suites.base import Split, StepResult, SuiteInfo, SuiteOptions, Task

ACTION_SCALE = 0.1
"""Position change per step for a unit action (PEARL's action bound)."""
SUCCESS_RADIUS = 0.1
WIND_GOAL = (0.0, 1.0)
WIND_SPEED_RANGE = (0.02, 0.05)
"""Range of ||wind|| in position units per step."""
NUM_TRAIN, NUM_TEST = 40, 10
DEFAULT_HORIZON = 20


@dataclass(frozen=True)
class PointTask:
    """Payload of a point-robot task: goal position and per-step wind, both 2-D, position units."""

    goal: tuple[float, float]
    wind: tuple[float, float] = (0.0, 0.0)


class PointRobotEnv:
    """The point robot: obs = position [2] (float32), action in [-1, 1]^2, reward = -||pos - goal||_2.

    Positions are python floats so that ``step`` costs a few microseconds.
    """

    obs_dim = 2
    act_dim = 2

    def __init__(self) -> None:
        self._task: PointTask | None = None
        self._goal = (0.0, 0.0)
        self._wind = (0.0, 0.0)
        self._x = 0.0
        self._y = 0.0

    def set_task(self, task: Task) -> None:
        self._task = task.payload

    def reset(self, seed: int) -> np.ndarray:
        """Start at the origin; ``seed`` is unused (no reset noise)."""
        del seed
        if self._task is None:
            raise RuntimeError("set_task must be called before reset")
        self._goal = self._task.goal
        self._wind = self._task.wind
        self._x = 0.0
        self._y = 0.0
        return np.array((0.0, 0.0), dtype=np.float32)

    def step(self, action: np.ndarray) -> StepResult:
        ax = min(max(float(action[0]), -1.0), 1.0)
        ay = min(max(float(action[1]), -1.0), 1.0)
        self._x += ACTION_SCALE * ax + self._wind[0]
        self._y += ACTION_SCALE * ay + self._wind[1]
        dist = math.hypot(self._x - self._goal[0], self._y - self._goal[1])
        return StepResult(
            obs=np.array((self._x, self._y), dtype=np.float32),
            reward=-dist,
            terminated=False,
            truncated=False,
            success=1.0 if dist < SUCCESS_RADIUS else 0.0,
        )

    def close(self) -> None:
        pass


def _goal_task(env: str, split: Split, index: int, angle: float) -> Task:
    goal = (math.cos(angle), math.sin(angle))
    return Task(env, split, index, (("goal_x", goal[0]), ("goal_y", goal[1])), PointTask(goal=goal))


def _wind_task(env: str, split: Split, index: int, speed: float, angle: float) -> Task:
    wind = (speed * math.cos(angle), speed * math.sin(angle))
    params = (("wind_x", wind[0]), ("wind_y", wind[1]))
    return Task(env, split, index, params, PointTask(goal=WIND_GOAL, wind=wind))


class PointRobotSuite:
    """``point-robot`` (goal varies) or ``point-robot-wind`` (wind varies); 40 train / 10 test tasks."""

    has_success = True  # within SUCCESS_RADIUS of the goal at some step

    def __init__(self, name: str, seed: int, options: SuiteOptions) -> None:
        if name not in ("point-robot", "point-robot-wind"):
            raise ValueError(f"PointRobotSuite does not provide {name!r}")
        rng = np.random.default_rng(seed)
        wind = name == "point-robot-wind"
        self.info = SuiteInfo(
            env=name,
            suite="toy",
            horizon=options.horizon or DEFAULT_HORIZON,
            metric="return",
            changes="dynamics" if wind else "reward",
        )
        self.train_tasks = self._sample(name, "train", NUM_TRAIN, rng, wind)
        self.test_tasks = self._sample(name, "test", NUM_TEST, rng, wind)

    @staticmethod
    def _sample(name: str, split: Split, n: int, rng: np.random.Generator, wind: bool) -> list[Task]:
        if wind:
            speeds = rng.uniform(*WIND_SPEED_RANGE, size=n)
            angles = rng.uniform(0.0, 2.0 * math.pi, size=n)
            return [
                _wind_task(name, split, i, float(s), float(a))
                for i, (s, a) in enumerate(zip(speeds, angles, strict=True))
            ]
        angles = rng.uniform(0.0, math.pi, size=n)
        return [_goal_task(name, split, i, float(a)) for i, a in enumerate(angles)]

    def make_env(self) -> PointRobotEnv:
        return PointRobotEnv()
