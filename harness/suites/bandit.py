"""A two-armed Bernoulli meta-bandit: the smallest task family where adapting pays.

Pure numpy. Each task has a good arm (left in exactly half of each split's tasks) paying 1 with probability
p ~ U(0.7, 0.9) and a bad arm paying with probability 1 − p. The action is continuous,
its first component's sign picks the arm (< 0: left). The observation is a constant [0.0]:
only the rewards tell the arms apart, so any policy that does not adapt scores about the mean
of the two arms (0.5 per step, up to the sampling of p), while one that finds the good arm within an episode and keeps
pulling it approaches p. Meant for fast learning-signal tests of recurrent methods (RL²,
variBAD), in the spirit of Duan et al.'s (2016) bandit experiments.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from harness.suites.base import Split, StepResult, SuiteInfo, SuiteOptions, Task

GOOD_ARM_RANGE = (0.7, 0.9)
"""Success probability of the good arm; the bad arm pays with 1 − p."""
NUM_TRAIN, NUM_TEST = 40, 10
DEFAULT_HORIZON = 20
"""Pulls per episode (the harness's toy default)."""


@dataclass(frozen=True)
class BanditTask:
    """Payload: success probabilities of the (left, right) arms."""

    probs: tuple[float, float]


class TwoArmedBanditEnv:
    """obs = [0.0] (float32), action in [-1, 1]^1 (sign picks the arm), reward ∈ {0, 1}; never terminates."""

    obs_dim = 1
    act_dim = 1

    def __init__(self) -> None:
        self._task: BanditTask | None = None
        self._rng = np.random.default_rng(0)

    def set_task(self, task: Task) -> None:
        self._task = task.payload

    def reset(self, seed: int) -> np.ndarray:
        """``seed`` drives the reward draws of the episode."""
        if self._task is None:
            raise RuntimeError("set_task must be called before reset")
        self._rng = np.random.default_rng(seed)
        return np.zeros(1, np.float32)

    def step(self, action: np.ndarray) -> StepResult:
        assert self._task is not None
        arm = 0 if float(action[0]) < 0.0 else 1
        reward = float(self._rng.random() < self._task.probs[arm])
        good = self._task.probs[arm] >= self._task.probs[1 - arm]
        return StepResult(np.zeros(1, np.float32), reward, False, False, 1.0 if good else 0.0)

    def close(self) -> None:
        pass


class TwoArmedBanditSuite:
    """``two-armed-bandit``: 40 train / 10 test tasks; ``success`` marks a pull of the good arm."""

    has_success = True

    def __init__(self, name: str, seed: int, options: SuiteOptions) -> None:
        if name != "two-armed-bandit":
            raise ValueError(f"TwoArmedBanditSuite does not provide {name!r}")
        rng = np.random.default_rng(seed)
        self.info = SuiteInfo(
            env=name, suite="toy", horizon=options.horizon or DEFAULT_HORIZON, metric="return", changes="reward"
        )
        self.train_tasks = self._sample(name, "train", NUM_TRAIN, rng)
        self.test_tasks = self._sample(name, "test", NUM_TEST, rng)

    @staticmethod
    def _sample(name: str, split: Split, n: int, rng: np.random.Generator) -> list[Task]:
        good = rng.uniform(*GOOD_ARM_RANGE, size=n)
        right = rng.permutation(np.arange(n) % 2 == 1)  # exactly half the tasks favour each arm
        tasks = []
        for i in range(n):
            probs = (1.0 - good[i], good[i]) if right[i] else (good[i], 1.0 - good[i])
            params = (("p_left", float(probs[0])), ("p_right", float(probs[1])))
            tasks.append(Task(name, split, i, params, BanditTask(probs=(float(probs[0]), float(probs[1])))))
        return tasks

    def make_env(self) -> TwoArmedBanditEnv:
        return TwoArmedBanditEnv()
