"""Batch types shared by every method and the harness.

Shape symbols, used throughout the project:
    T  tasks in a meta-batch            N  context transitions per task
    B  RL transitions per task          E  environments (task slots) in flight
    O  observation dim   A  action dim  Z  latent dim   D  successor-feature dim
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch
from torch import Tensor


@dataclass(frozen=True)
class TransitionBatch:
    """Transitions grouped by task: every tensor is [T, N, *]."""

    obs: Tensor  # [T, N, O]
    act: Tensor  # [T, N, A]
    rew: Tensor  # [T, N, 1]
    next_obs: Tensor  # [T, N, O]
    terminated: Tensor  # [T, N, 1]; 1.0 where next_obs is a true terminal state (no bootstrap)

    @property
    def num_tasks(self) -> int:
        return self.obs.shape[0]

    @property
    def size(self) -> int:
        return self.obs.shape[1]

    def flat(self) -> TransitionBatch:
        """Merge the task and transition axes: [T, N, *] -> [T*N, *]."""
        return TransitionBatch(**{f.name: getattr(self, f.name).flatten(0, 1) for f in fields(self)})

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

    task_ids: Tensor  # [T] indices into the train-task list (long, on the batch's device)
    context: TransitionBatch  # [T, N, *]
    rl: TransitionBatch  # [T, B, *]
    context_extra: TransitionBatch | None = None  # [T, N, *]


@dataclass(frozen=True)
class Belief:
    """A diagonal Gaussian posterior over the latent context, one per task slot."""

    mean: Tensor  # [T, Z]
    var: Tensor  # [T, Z]

    def sample(self, generator: torch.Generator | None = None) -> Tensor:
        """Reparameterised sample z ~ N(mean, var), differentiable in mean and var."""
        eps = torch.randn(self.mean.shape, generator=generator, dtype=self.mean.dtype, device=self.mean.device)
        return self.mean + self.var.sqrt() * eps

    def kl_to_standard_normal(self) -> Tensor:
        """KL(N(mean, var) || N(0, I)) per task, summed over latent dims: [T]."""
        return 0.5 * (self.var + self.mean.pow(2) - 1.0 - self.var.log()).sum(-1)

    @torch.no_grad()
    def diagnostics(self) -> dict[str, Tensor]:
        """``kl``: unweighted mean over tasks of KL(q(z|c) ‖ N(0, I)); ``posterior_std_mean``: mean σ."""
        return {"kl": self.kl_to_standard_normal().mean(), "posterior_std_mean": self.var.sqrt().mean()}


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
