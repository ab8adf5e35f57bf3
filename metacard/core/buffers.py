"""Replay storage on the run's device: per-task transitions (SAC family) and whole trials (variBAD's VAE).

`MultiTaskReplay`: one ring buffer per task, so tasks can never mix.

All tasks share one tensor ``[tasks, allocated, F]`` on the device, a transition packed whole in a
row of F = O + A + 1 + O + 1 floats (obs, act, rew, next_obs, terminated), so a sample never
crosses an episode boundary and a meta-batch is one gather: a gradient step copies nothing
between host and device (docs/device.md). Storage grows on demand (doubling, for all tasks together)
up to ``capacity`` per task: PEARL's 1e6 per task would need tens of GB preallocated for 50 ML1
goals. Sizes and write positions are kept on the host too, so no decision here reads the device.

`TrialBuffer`: one seed's most recent trials, each a `TrialBatch` row [L, *] zero-padded after its end;
`stack_buffer_states` / `load_buffer_states` checkpoint the K seeds' buffers as one state with a seed axis,
`stack_trials` pads the seeds' sampled batches into one [K, n, L, *].
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor
from torch.nn import functional as F

from metacard.core.protocols import TrialBatch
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


class TrialBuffer:
    """One seed's VAE buffer: the most recent ``capacity`` trials (FIFO) as device tensors [rows, L, *], L the
    longest trial added so far (zero after each trial's end), with their lengths [rows] (long). Trials go in
    and come out as one seed's `TrialBatch` ([1, n, L, *]).

    Rows are allocated as trials arrive (doubling, up to ``capacity``). Trials go in as ring slices and
    batches come out by indexing with a device permutation: adding and sampling read nothing back to
    the host, so a sampled batch is padded to L rather than to its own longest trial (the same batch
    wherever all trials have the same length: no early terminations).
    """

    FIELDS = tuple(f.name for f in dataclasses.fields(TrialBatch) if f.name != "mask")

    def __init__(self, capacity: int, device: torch.device | str = "cpu") -> None:
        self.capacity = capacity
        self.device = torch.device(device)
        self.storage: dict[str, Tensor] = {}
        self.lengths = torch.zeros(0, dtype=torch.long, device=self.device)
        self.size = 0  # trials held
        self.next = 0  # slot the next trial overwrites once full
        self.frames_added = torch.zeros((), dtype=torch.long, device=self.device)
        """Real steps added so far, on the device (adding reads nothing back)."""

    def __len__(self) -> int:
        return self.size

    @property
    def max_length(self) -> int:
        """L: the longest trial added so far (0 when empty)."""
        return next(iter(self.storage.values())).shape[1] if self.storage else 0

    def _reserve(self, rows: int, like: TrialBatch) -> None:
        """Room for ``rows`` trials as long as those of ``like``, keeping what is stored."""
        have_rows, have_length, length = self.lengths.shape[0], self.max_length, like.mask.shape[-1]
        if rows <= have_rows and length <= have_length:
            return
        new_rows = have_rows if rows <= have_rows else min(self.capacity, max(rows, 2 * have_rows))
        new_length = max(length, have_length)
        storage = {}
        for f in self.FIELDS:
            x = getattr(like, f)
            storage[f] = torch.zeros(new_rows, new_length, *x.shape[3:], dtype=x.dtype, device=self.device)
            if f in self.storage:
                storage[f][:have_rows, :have_length] = self.storage[f]
        self.storage = storage
        lengths = torch.zeros(new_rows, dtype=torch.long, device=self.device)
        lengths[:have_rows] = self.lengths
        self.lengths = lengths

    def add(self, batch: TrialBatch) -> None:
        """The trials of one seed's ``batch`` [1, E, L]."""
        e = batch.num_trials
        keep = min(e, self.capacity)  # trials the batch itself pushes out never enter
        self._reserve(min(self.capacity, self.size + keep), batch)
        first, start = e - keep, (self.next + e - keep) % self.capacity
        mask = batch.mask[0, first:]
        for f in self.FIELDS:
            x = getattr(batch, f)[0, first:]
            self._put(self.storage[f], start, x * (mask if x.dim() == 2 else mask.unsqueeze(-1)))  # zero padding
        self._put(self.lengths, start, mask.sum(1).long())
        self.size = min(self.capacity, self.size + e)
        self.next = (self.next + e) % self.capacity
        self.frames_added = self.frames_added + batch.mask.sum().long()

    def _put(self, dest: Tensor, start: int, x: Tensor) -> None:
        """Rows ``start``, ``start + 1``, … (mod capacity) of ``dest`` := ``x`` (zero after its length):
        at most two slice copies, no index tensor."""
        head = min(x.shape[0], self.capacity - start)
        for first, part in ((start, x[:head]), (0, x[head:])):
            if part.shape[0] == 0:
                continue
            rows = dest[first : first + part.shape[0]]
            if dest.dim() == 1:
                rows.copy_(part)
            else:
                rows[:, : part.shape[1]] = part
                rows[:, part.shape[1] :] = 0.0

    def sample(self, num_trials: int, generator: torch.Generator) -> TrialBatch:
        """``num_trials`` distinct trials (all of them if fewer are stored), padded to ``max_length``: [1, n, L]."""
        picks = torch.randperm(self.size, generator=generator, device=self.device)[:num_trials]
        fields = {f: self.storage[f][picks][None] for f in self.FIELDS}
        steps = torch.arange(self.max_length, device=self.device)
        return TrialBatch(**fields, mask=(steps < self.lengths[picks].unsqueeze(1)).float()[None])

    def state_dict(self) -> dict[str, Any]:
        return {
            "storage": {f: t[: self.size] for f, t in self.storage.items()},
            "lengths": self.lengths[: self.size],
            "next": self.next,
            "frames_added": self.frames_added.clone(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Accepts CPU tensors (checkpoints load onto the CPU)."""
        self.storage = {f: t.to(self.device, copy=True) for f, t in state["storage"].items()}
        self.lengths = state["lengths"].to(self.device, copy=True)
        self.size = self.lengths.shape[0]
        self.next = int(state["next"])
        self.frames_added = torch.as_tensor(state["frames_added"], dtype=torch.long).to(self.device, copy=True)


def stack_buffer_states(buffers: Sequence[TrialBuffer]) -> dict[str, Any]:
    """The seeds' buffer states with a leading seed axis (what `metacard.core.seeds.split_state` slices):
    storage zero-padded to the longest seed's L, each seed's own L kept in ``max_length`` [K]."""
    states = [b.state_dict() for b in buffers]
    longest = max(b.max_length for b in buffers)

    def pad(x: Tensor) -> Tensor:  # [n, L_k, *] -> [n, longest, *]
        return F.pad(x, (0, 0) * (x.dim() - 2) + (0, longest - x.shape[1]))

    fields = states[0]["storage"].keys()
    return {
        "storage": {f: torch.stack([pad(st["storage"][f]) for st in states]) for f in fields},
        "lengths": torch.stack([st["lengths"] for st in states]),
        "max_length": torch.as_tensor([b.max_length for b in buffers]),
        "frames_added": torch.stack([st["frames_added"] for st in states]),
        "next": states[0]["next"],  # every seed adds as many trials per iteration
    }


def load_buffer_states(buffers: Sequence[TrialBuffer], state: dict[str, Any]) -> None:
    """The inverse of `stack_buffer_states`: seed k's buffer is exactly the one it checkpointed."""
    for k, b in enumerate(buffers):
        length = int(state["max_length"][k])
        b.load_state_dict(
            {
                "storage": {f: t[k, :, :length] for f, t in state["storage"].items()},
                "lengths": state["lengths"][k],
                "next": state["next"],
                "frames_added": state["frames_added"][k],
            }
        )


def stack_trials(batches: Sequence[TrialBatch]) -> TrialBatch:
    """The seeds' batches [1, n, L_k, *] as one [K, n, L, *], zero-padded to the longest L (mask 0 there)."""
    longest = max(b.mask.shape[-1] for b in batches)

    def pad(x: Tensor) -> Tensor:
        return F.pad(x, (0, 0) * (x.dim() - 3) + (0, longest - x.shape[2]))

    return TrialBatch(*(torch.cat([pad(getattr(b, f)) for b in batches]) for f in TrialBatch.__dataclass_fields__))
