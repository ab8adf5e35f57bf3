"""The shared method contract: what every method offers and all the harness relies on.

Methods implement `MetaAgent`; SAC-family methods build it from a `ContextEncoder`
and a `Critic` (or `SuccessorFeatureCritic`). The harness never computes a loss and
methods never touch environments, trackers or files.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor

from metacard.core.types import Belief, DataSpec, TrainBatch, TransitionBatch


class ContextEncoder(Protocol):
    """q(z | c): a belief over the latent context from a set of transitions."""

    latent_dim: int

    def prior(self, num_tasks: int) -> Belief:
        """The prior belief p(z) for ``num_tasks`` task slots."""

    def infer(self, context: Tensor) -> Belief:
        """Posterior from context features [T, N, C]; differentiable (training)."""


class Critic(Protocol):
    """SAC-family critic: ``q(obs, act, z) -> [heads, B, 1]``."""

    num_heads: int

    def q(self, obs: Tensor, act: Tensor, z: Tensor) -> Tensor: ...


class SuccessorFeatureCritic(Critic, Protocol):
    """A critic factored as Q = ψᵀw: ``q == (psi * reward_weights).sum(-1, keepdim=True)``."""

    feature_dim: int

    def psi(self, obs: Tensor, act: Tensor, z: Tensor) -> Tensor:
        """Successor features [heads, B, D]."""

    def reward_weights(self, z: Tensor) -> Tensor:
        """Reward weights w(z) [B, D]."""


@runtime_checkable
class MetaAgent(Protocol):
    """All the harness needs from a method.

    Acting works on E task slots at once (one batched forward per step). The agent keeps,
    per slot, the online context collected so far and the latent z it acts with; a slot's
    z only changes at ``reset``, ``end_episode`` and ``condition``.
    """

    latent_dim: int
    data_spec: DataSpec

    def reset(self, num_envs: int, generator: torch.Generator) -> None:
        """New tasks in all E slots: empty online context, z sampled from the prior.

        Every acting draw (z samples, action noise) until the next ``reset`` comes from
        ``generator``, so evaluation and collection use their own streams.
        """

    def act(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        """Actions [E, A] in [-1, 1] for observations [E, O]."""

    def observe(
        self,
        obs: np.ndarray,
        act: np.ndarray,
        rew: np.ndarray,
        next_obs: np.ndarray,
        active: np.ndarray,
    ) -> None:
        """Append one transition per active slot ([E, *] arrays, ``active`` [E] bool) to the online context."""

    def end_episode(self, slots: np.ndarray, infer: bool) -> None:
        """An episode ended in ``slots``: resample z, from the posterior of the online context if ``infer``."""

    def condition(self, slots: np.ndarray, context: TransitionBatch) -> None:
        """Sample z for ``slots`` from the posterior of an explicit context [len(slots), N, *]."""

    def belief_mean(self) -> np.ndarray:
        """Posterior means [E, Z] of the online context (the prior mean where it is empty)."""

    def update(self, batch: TrainBatch) -> dict[str, float]:
        """One gradient step; returns named scalar statistics (losses, Q means, ...)."""

    def state_dict(self) -> dict[str, Any]:
        """Networks, optimisers and generator states: enough to resume bit-identically."""

    def load_state_dict(self, state: dict[str, Any]) -> None: ...
