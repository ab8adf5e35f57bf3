"""Per-task replay storage: one ring buffer per task, so tasks can never mix.

A transition is stored whole (obs, act, rew, next_obs, terminated), so a sample never
crosses an episode boundary. Storage grows on demand up to ``capacity`` per task
(PEARL's 1e6 per task would need tens of GB preallocated for 50 ML1 goals).
"""

from __future__ import annotations

from typing import Any

import numpy as np

FIELDS = ("obs", "act", "rew", "next_obs", "terminated")


class TaskReplay:
    """A ring buffer of transitions for one task."""

    def __init__(self, obs_dim: int, act_dim: int, capacity: int) -> None:
        self.capacity = capacity
        self.dims = {"obs": obs_dim, "act": act_dim, "rew": 1, "next_obs": obs_dim, "terminated": 1}
        self.data = {k: np.zeros((0, d), np.float32) for k, d in self.dims.items()}
        self.size = 0
        self.ptr = 0

    def _grow(self, needed: int) -> None:
        allocated = self.data["obs"].shape[0]
        if needed <= allocated or allocated == self.capacity:
            return
        new = min(self.capacity, max(needed, 2 * allocated, 1024))
        for k, v in self.data.items():
            grown = np.zeros((new, self.dims[k]), np.float32)
            grown[:allocated] = v
            self.data[k] = grown

    def add(self, batch: dict[str, np.ndarray]) -> None:
        """Append n transitions given as [n, *] arrays."""
        n = batch["obs"].shape[0]
        self._grow(min(self.capacity, self.size + n))
        idx = (self.ptr + np.arange(n)) % self.capacity
        for k in FIELDS:
            self.data[k][idx] = np.asarray(batch[k], np.float32).reshape(n, self.dims[k])
        self.ptr = int((self.ptr + n) % self.capacity)
        self.size = min(self.capacity, self.size + n)

    def sample(self, n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """n transitions uniformly with replacement: [n, *] arrays."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty task buffer")
        idx = rng.integers(0, self.size, n)
        return {k: self.data[k][idx] for k in FIELDS}

    def clear(self) -> None:
        self.size = 0
        self.ptr = 0

    def state_dict(self) -> dict[str, Any]:
        return {"size": self.size, "ptr": self.ptr, **{k: v[: self.size].copy() for k, v in self.data.items()}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.size, self.ptr = int(state["size"]), int(state["ptr"])
        self.data = {k: np.asarray(state[k], np.float32) for k in FIELDS}


class MultiTaskReplay:
    """One `TaskReplay` per task index."""

    def __init__(self, num_tasks: int, obs_dim: int, act_dim: int, capacity: int) -> None:
        self.tasks = [TaskReplay(obs_dim, act_dim, capacity) for _ in range(num_tasks)]

    def add(self, task_id: int, batch: dict[str, np.ndarray]) -> None:
        self.tasks[task_id].add(batch)

    def clear(self, task_id: int) -> None:
        self.tasks[task_id].clear()

    def size(self, task_id: int) -> int:
        return self.tasks[task_id].size

    def sample(self, task_ids: np.ndarray, n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """n transitions from each listed task: [T, n, *] arrays, row t from task ``task_ids[t]`` only."""
        draws = [self.tasks[int(t)].sample(n, rng) for t in task_ids]
        return {k: np.stack([d[k] for d in draws]) for k in FIELDS}

    def state_dict(self) -> dict[str, Any]:
        return {"tasks": [t.state_dict() for t in self.tasks]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for task, s in zip(self.tasks, state["tasks"], strict=True):
            task.load_state_dict(s)
