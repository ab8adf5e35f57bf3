"""Suites whose observations carry the true task: the `oracle` reference row's view.

``TaskObservedSuite`` wraps any suite; its envs append the current task's parameters
(`Task.params`, e.g. the goal direction, velocity or mass scales) to every observation.
Meta-World ML1 does not need it: its envs fill their own goal slice (`ML1Env`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from harness.suites.base import MetaEnv, StepResult, Task, TaskSuite


class TaskObservedEnv:
    """``obs`` → ``[obs, task parameters]`` for the task last set."""

    def __init__(self, env: MetaEnv, num_params: int) -> None:
        self._env = env
        self.obs_dim = env.obs_dim + num_params
        self.act_dim = env.act_dim
        self._task = np.zeros(num_params, np.float32)

    def set_task(self, task: Task) -> None:
        self._env.set_task(task)
        self._task = np.asarray([v for _, v in task.params], np.float32)

    def reset(self, seed: int) -> np.ndarray:
        return np.concatenate([self._env.reset(seed), self._task])

    def step(self, action: np.ndarray) -> StepResult:
        r = self._env.step(action)
        return dataclasses.replace(r, obs=np.concatenate([r.obs, self._task]))

    def close(self) -> None:
        self._env.close()


class TaskObservedSuite:
    """The wrapped suite's tasks and info; its envs observe the task."""

    def __init__(self, suite: TaskSuite) -> None:
        self._suite = suite
        self.info = suite.info
        self.has_success = suite.has_success  # observing the task changes no step's success
        self.train_tasks = suite.train_tasks
        self.test_tasks = suite.test_tasks
        self._num_params = len(suite.train_tasks[0].params)

    def make_env(self) -> TaskObservedEnv:
        return TaskObservedEnv(self._suite.make_env(), self._num_params)
