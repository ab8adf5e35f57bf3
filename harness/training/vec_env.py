"""E single-task environments stepped together, each on its own task, with the harness's horizon."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from harness.suites.base import MetaEnv, Task


@dataclass(frozen=True)
class VecStep:
    """One step of all slots: arrays [E, *]; inactive slots hold zeros and ``active`` False."""

    next_obs: np.ndarray
    rew: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    success: np.ndarray
    diagnostics: list[Mapping[str, float]]
    """Per slot, the suite's step diagnostics (empty for inactive slots)."""


class VecMetaEnv:
    """Slots of `MetaEnv`s. Episodes end on termination or at ``horizon`` steps (truncation)."""

    def __init__(self, envs: list[MetaEnv], horizon: int) -> None:
        self.envs = envs
        self.horizon = horizon
        self.obs_dim = envs[0].obs_dim
        self.act_dim = envs[0].act_dim
        self.t = np.zeros(len(envs), np.int64)

    @property
    def num_envs(self) -> int:
        return len(self.envs)

    def set_tasks(self, tasks: list[Task]) -> None:
        if len(tasks) > len(self.envs):
            raise ValueError(f"{len(tasks)} tasks for {len(self.envs)} env slots")
        for env, task in zip(self.envs, tasks):
            env.set_task(task)

    def reset(self, slot: int, seed: int) -> np.ndarray:
        self.t[slot] = 0
        return np.asarray(self.envs[slot].reset(seed), np.float32)

    def step(self, actions: np.ndarray, active: np.ndarray) -> VecStep:
        e = len(active)
        out = VecStep(
            np.zeros((e, self.obs_dim), np.float32),
            np.zeros(e, np.float32),
            np.zeros(e, bool),
            np.zeros(e, bool),
            np.zeros(e, np.float32),
            [{} for _ in range(e)],
        )
        for slot in np.flatnonzero(active):
            r = self.envs[slot].step(actions[slot])
            self.t[slot] += 1
            out.next_obs[slot] = r.obs
            out.rew[slot] = r.reward
            out.terminated[slot] = r.terminated
            out.truncated[slot] = (r.truncated or self.t[slot] >= self.horizon) and not r.terminated
            out.success[slot] = r.success
            out.diagnostics[slot] = r.diagnostics
        return out

    def close(self) -> None:
        for env in self.envs:
            env.close()
