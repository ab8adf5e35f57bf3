"""Batch types shared by every method and the harness.

Shape symbols, used throughout the project:
    K  seeds trained together (the leading axis of every tensor of an update; `metacard.core.seeds`)
    T  tasks in a meta-batch            N  context transitions per task
    B  RL transitions per task          E  environments (task slots) in flight
    O  observation dim   A  action dim  Z  latent dim   D  successor-feature dim
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch
from torch import Tensor

from metacard.core import seeds
from metacard.core.seeds import Generators


@dataclass(frozen=True)
class TransitionBatch:
    """Transitions grouped by task: every tensor is [T, N, *], or [K, T, N, *] with a seed axis."""

    obs: Tensor  # [T, N, O]
    act: Tensor  # [T, N, A]
    rew: Tensor  # [T, N, 1]
    next_obs: Tensor  # [T, N, O]
    terminated: Tensor  # [T, N, 1]; 1.0 where next_obs is a true terminal state (no bootstrap)

    @property
    def num_tasks(self) -> int:
        return self.obs.shape[-3]

    @property
    def size(self) -> int:
        return self.obs.shape[-2]

    def flat(self) -> TransitionBatch:
        """Merge the task and transition axes: [(K,) T, N, *] -> [(K,) T*N, *]."""
        return TransitionBatch(**{f.name: getattr(self, f.name).flatten(-3, -2) for f in fields(self)})

    @staticmethod
    def cat(batches: list[TransitionBatch]) -> TransitionBatch:
        """Batches of tasks [T_i, N, *] -> one batch [ΣT_i, N, *], in order."""
        return TransitionBatch(
            **{f.name: torch.cat([getattr(b, f.name) for b in batches]) for f in fields(TransitionBatch)}
        )

    @staticmethod
    def stack(batches: list[TransitionBatch]) -> TransitionBatch:
        """One batch per seed [T, N, *] -> [K, T, N, *]."""
        return TransitionBatch(
            **{f.name: torch.stack([getattr(b, f.name) for b in batches]) for f in fields(TransitionBatch)}
        )

    @staticmethod
    def from_numpy(arrays: dict[str, np.ndarray]) -> TransitionBatch:
        return TransitionBatch(**{k: torch.as_tensor(v, dtype=torch.float32) for k, v in arrays.items()})


@dataclass(frozen=True)
class TrainBatch:
    """What one gradient step of a SAC-family method consumes.

    ``context`` is drawn from the per-task encoder buffers, ``rl`` independently from the
    per-task RL buffers of the same tasks (PEARL, §1.6); ``context_extra`` is a second,
    independent context draw for methods that ask for it (CCM's positive pairs).
    """

    task_ids: Tensor  # [K, T] indices into the train-task list (long, on the batch's device)
    context: TransitionBatch  # [K, T, N, *]
    rl: TransitionBatch  # [K, T, B, *]
    context_extra: TransitionBatch | None = None  # [K, T, N, *]

    @staticmethod
    def stack(batches: list[TrainBatch]) -> TrainBatch:
        """One batch per seed, each without a seed axis, -> one batch [K, ...] (seed k = ``batches[k]``)."""
        extra = [b.context_extra for b in batches]
        return TrainBatch(
            torch.stack([b.task_ids for b in batches]),
            TransitionBatch.stack([b.context for b in batches]),
            TransitionBatch.stack([b.rl for b in batches]),
            None if extra[0] is None else TransitionBatch.stack(extra),  # type: ignore[arg-type]
        )


@dataclass(frozen=True)
class Belief:
    """A diagonal Gaussian posterior over the latent context, one per seed and task slot."""

    mean: Tensor  # [K, T, Z]
    var: Tensor  # [K, T, Z]

    def sample(self, generators: Generators) -> Tensor:
        """Reparameterised sample z ~ N(mean, var) [K, T, Z], differentiable in mean and var; row k
        drawn from ``generators[k]``."""
        eps = seeds.randn(self.mean.shape[1:], generators, self.mean.dtype, self.mean.device)
        return self.mean + self.var.sqrt() * eps

    def kl_to_standard_normal(self) -> Tensor:
        """KL(N(mean, var) || N(0, I)) per task, summed over latent dims: [(K,) T]."""
        return 0.5 * (self.var + self.mean.pow(2) - 1.0 - self.var.log()).sum(-1)

    @torch.no_grad()
    def diagnostics(self) -> dict[str, Tensor]:
        """Per seed [(K,)]: ``kl``, the unweighted mean over tasks of KL(q(z|c) ‖ N(0, I));
        ``posterior_std_mean``, the mean σ."""
        return {"kl": self.kl_to_standard_normal().mean(-1), "posterior_std_mean": self.var.sqrt().mean((-2, -1))}


@dataclass(frozen=True)
class DataSpec:
    """What a method asks the harness to sample for each gradient step."""

    meta_batch: int
    """Tasks per gradient step (T), drawn with replacement from the train tasks."""
    batch_size: int
    """RL transitions per task (B)."""
    context_size: int
    """Context transitions per task (N), drawn with replacement from the encoder buffer."""
    num_context_draws: int = 1
    """2 for methods that contrast two independent context draws of one task (CCM)."""
