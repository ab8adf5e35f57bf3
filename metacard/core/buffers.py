"""Per-task replay storage on the run's device: one ring buffer per task, so tasks can never mix.

All tasks share one tensor ``[tasks, allocated, F]`` on the device, a transition packed whole in a
row of F = O + A + 1 + O + 1 floats (obs, act, rew, next_obs, terminated), so a sample never
crosses an episode boundary and a meta-batch is one gather: a gradient step copies nothing
between host and device (docs/device.md). Storage grows on demand (doubling, for all tasks together)
up to ``capacity`` per task: PEARL's 1e6 per task would need tens of GB preallocated for 50 ML1
goals. Sizes and write positions are kept on the host too, so no decision here reads the device.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from metacard.core.types import TransitionBatch

FIELDS = ("obs", "act", "rew", "next_obs", "terminated")


class MultiTaskReplay:
    """A ring buffer of transitions per task index, stored on ``device``."""

    def __init__(
        self, num_tasks: int, obs_dim: int, act_dim: int, capacity: int, device: torch.device | str = "cpu"
    ) -> None:
        self.capacity = capacity
        self.device = torch.device(device)
        self.widths = (obs_dim, act_dim, 1, obs_dim, 1)  # FIELDS, in order
        self.storage = torch.zeros((num_tasks, 0, sum(self.widths)), device=self.device)
        self.sizes = np.zeros(num_tasks, np.int64)
        self.ptrs = np.zeros(num_tasks, np.int64)
        self._sizes_on_device = torch.zeros(num_tasks, dtype=torch.long, device=self.device)

    @property
    def num_tasks(self) -> int:
        return len(self.sizes)

    def size(self, task_id: int) -> int:
        return int(self.sizes[task_id])

    def _pack(self, batch: dict[str, np.ndarray]) -> np.ndarray:
        n = batch["obs"].shape[0]
        cols = [np.asarray(batch[k], np.float32).reshape(n, w) for k, w in zip(FIELDS, self.widths, strict=True)]
        return np.concatenate(cols, axis=1)

    def _grow(self, needed: int) -> None:
        allocated = self.storage.shape[1]
        if needed <= allocated or allocated == self.capacity:
            return
        new = min(self.capacity, max(needed, 2 * allocated, 1024))
        grown = torch.zeros((self.num_tasks, new, self.storage.shape[2]), device=self.device)
        grown[:, :allocated] = self.storage
        self.storage = grown

    def add(self, task_id: int, batch: dict[str, np.ndarray]) -> None:
        """Append n transitions given as [n, *] arrays to one task."""
        self.add_many([task_id], [batch])

    def add_many(self, task_ids: list[int], batches: list[dict[str, np.ndarray]]) -> None:
        """Append each batch to its task, with one host→device copy for all of them."""
        packed = [self._pack(b) for b in batches]
        if not packed:
            return
        rows = torch.as_tensor(np.concatenate(packed), device=self.device)
        needed = {int(t): int(self.sizes[t]) for t in task_ids}
        for t, p in zip(task_ids, packed, strict=True):  # a task may come more than once (drawn with replacement)
            needed[int(t)] += len(p)
        self._grow(min(self.capacity, max(needed.values())))
        start = 0
        for t, p in zip(task_ids, packed, strict=True):
            self._write(int(t), rows[start : start + len(p)])
            start += len(p)
        self._sizes_on_device.copy_(torch.from_numpy(self.sizes))

    def _write(self, t: int, rows: Tensor) -> None:
        """As if the rows were written one by one into the ring: more than fit leave only the newest."""
        total, cap = len(rows), self.capacity
        rows = rows[-cap:]
        n, ptr = len(rows), (int(self.ptrs[t]) + total - len(rows)) % cap
        first = min(n, cap - ptr)  # up to the end of the ring, then from its start
        self.storage[t, ptr : ptr + first] = rows[:first]
        self.storage[t, : n - first] = rows[first:]
        self.ptrs[t] = (int(self.ptrs[t]) + total) % cap
        self.sizes[t] = min(cap, int(self.sizes[t]) + total)

    def clear(self, task_id: int) -> None:
        self.sizes[task_id] = 0
        self.ptrs[task_id] = 0
        self._sizes_on_device[task_id] = 0

    def sample(self, task_ids: np.ndarray | Tensor, n: int, generator: torch.Generator) -> TransitionBatch:
        """n transitions from each listed task, uniformly with replacement: [T, n, *], row t from task
        ``task_ids[t]`` only. Host ids are checked for empty tasks one by one; device ids (drawn on the
        device, unreadable without a sync) require every task to hold data."""
        if isinstance(task_ids, Tensor):
            empty = np.flatnonzero(self.sizes == 0)
        else:
            empty = [int(t) for t in task_ids if self.sizes[int(t)] == 0]
        if len(empty):
            raise ValueError(f"cannot sample from an empty task buffer (task {int(empty[0])})")
        ids = torch.as_tensor(task_ids, dtype=torch.long, device=self.device)
        # uniform in [0, size) per task: a 62-bit draw modulo the size (bias below 1e-12)
        draw = torch.randint(0, 2**62, (len(ids), n), generator=generator, device=self.device)
        rows = self.storage[ids[:, None], draw % self._sizes_on_device[ids][:, None]]  # [T, n, F]
        return TransitionBatch(*rows.split(self.widths, dim=-1))

    def rows(self, task_id: int) -> dict[str, np.ndarray]:
        """One task's stored transitions as host arrays [size, *] in storage order (for inspection)."""
        stored = self.storage[task_id, : self.size(task_id)].cpu()
        return {k: v.numpy() for k, v in zip(FIELDS, stored.split(self.widths, dim=-1), strict=True)}

    def state_dict(self) -> dict[str, Any]:
        return {
            "sizes": self.sizes.copy(),
            "ptrs": self.ptrs.copy(),
            "rows": [self.storage[t, : self.size(t)].cpu().clone() for t in range(self.num_tasks)],
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        sizes = np.asarray(state["sizes"], np.int64)
        if len(sizes) != self.num_tasks or any(len(r) != s for r, s in zip(state["rows"], sizes, strict=True)):
            raise ValueError(f"replay state for {len(sizes)} tasks does not fit {self.num_tasks} tasks")
        self.storage = torch.zeros((self.num_tasks, int(sizes.max(initial=0)), sum(self.widths)), device=self.device)
        for t, r in enumerate(state["rows"]):
            self.storage[t, : len(r)] = r.to(self.device)
        self.sizes, self.ptrs = sizes.copy(), np.asarray(state["ptrs"], np.int64).copy()
        self._sizes_on_device.copy_(torch.from_numpy(self.sizes))
