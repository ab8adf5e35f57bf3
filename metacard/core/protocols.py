"""The shared method contract: what every method offers and all the harness relies on.

Methods implement `MetaAgent`; SAC-family methods build it from a `ContextEncoder`
and a `Critic` (or `SuccessorFeatureCritic`). The harness never computes a loss and
methods never touch environments, trackers or files.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor

from metacard.core.types import Belief, DataSpec, TrainBatch, TransitionBatch


class ContextEncoder(Protocol):
    """q(z | c): a belief over the latent context from a set of transitions."""

    latent_dim: int

    def prior(self, num_tasks: int, num_seeds: int | None = None) -> Belief:
        """The prior belief p(z) [K, T, Z] for ``num_tasks`` task slots of each seed."""

    def infer(self, context: Tensor, seed: int | None = None) -> Belief:
        """Posterior [K, T, Z] from context features [K, T, N, C] (or one seed's [1, T, N, C]); differentiable."""


class Critic(Protocol):
    """SAC-family critic: ``q(obs, act, z) -> [K, heads, B, 1]``."""

    num_heads: int

    def q(self, obs: Tensor, act: Tensor, z: Tensor) -> Tensor: ...


class SuccessorFeatureCritic(Critic, Protocol):
    """A critic factored as Q = ψᵀw: ``q == (psi * reward_weights.unsqueeze(-3)).sum(-1, keepdim=True)``."""

    feature_dim: int

    def psi(self, obs: Tensor, act: Tensor, z: Tensor) -> Tensor:
        """Successor features [K, heads, B, D]."""

    def reward_weights(self, z: Tensor) -> Tensor:
        """Reward weights w(z) [K, B, D]."""


@runtime_checkable
class MetaAgent(Protocol):
    """All the harness needs from a method.

    Acting works on E task slots at once (one batched forward per step). The agent keeps,
    per slot, the online context collected so far and the latent z it acts with; a slot's
    z only changes at ``reset``, ``end_episode`` and ``condition``.
    """

    latent_dim: int
    data_spec: DataSpec
    device: torch.device
    """Where the agent's networks and tensors live: its training generator's device (docs/device.md)."""

    def reset(self, num_envs: int, generator: torch.Generator | Sequence[torch.Generator]) -> None:
        """New tasks in all E slots: empty online context, z sampled from the prior.

        Every acting draw (z samples, action noise) until the next ``reset`` comes from
        ``generator``, so evaluation and collection use their own streams. An agent of K seeds
        (`metacard.core.seeds`) takes one generator per seed and E = K × slots, seed-major.
        """

    def act(self, obs: np.ndarray, deterministic: bool, active: np.ndarray | None = None) -> np.ndarray:
        """Actions [E, A] in [-1, 1] for observations [E, O]. ``active`` [E] marks the slots whose actions
        are used: an agent of several seeds draws nothing for a seed with no active slot, so each seed's
        acting stream advances exactly as in a lone run (one-seed agents may ignore it)."""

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

    def update(self, batch: TrainBatch) -> dict[str, Tensor | float]:
        """One gradient step on a batch [K, ...] on ``device`` (K seeds, `metacard.core.seeds`); returns named
        statistics (losses, Q means, ...) as [K] tensors, or floats for config constants, without reading
        any tensor back to the host (docs/device.md); the loop fetches them once per iteration."""

    def state_dict(self) -> dict[str, Any]:
        """Networks, optimisers and generator states: enough to resume bit-identically."""

    def load_state_dict(self, state: dict[str, Any]) -> None: ...


# ---- on-policy (recurrent PPO) agents: RL², variBAD ------------------------------------------

NO_REPLAY = DataSpec(meta_batch=0, batch_size=0, context_size=0)
"""``data_spec`` of on-policy agents: they draw nothing from replay buffers (they learn from the
trials just collected, handed over whole as a `TrialBatch`)."""


@dataclass(frozen=True)
class TrialBatch:
    """The trials of one on-policy iteration, one per task slot, zero-padded to the longest.

    A trial is ``episodes_per_trial`` consecutive episodes on one task with the agent's
    recurrent state carried across them. Per-step scalars are [K, E, L]; vectors are [K, E, L, *]
    (K seeds, docs/seeds.md; E trials per seed; L = longest trial length in steps).
    """

    obs: Tensor  # [K, E, L, O] s_t
    act: Tensor  # [K, E, L, A] the action the env executed, in [-1, 1]
    raw_act: Tensor  # [K, E, L, A] the policy's Gaussian sample u_t before clipping (act = clip(u_t))
    rew: Tensor  # [K, E, L] raw env reward r_t
    next_obs: Tensor  # [K, E, L, O] s_{t+1} (the true last observation at an episode end, not the reset one)
    terminated: Tensor  # [K, E, L] 1.0 where next_obs is a true MDP terminal state
    episode_end: Tensor  # [K, E, L] 1.0 at the last step of every episode (terminated or truncated)
    mask: Tensor  # [K, E, L] 1.0 on real steps, 0.0 on the padding after a trial's end

    @property
    def num_trials(self) -> int:
        """Trials per seed."""
        return self.obs.shape[1]

    def take(self, index: Tensor) -> TrialBatch:
        """Seed k's trials ``index[k]`` ([K, n] long tensor), same layout."""
        seed = torch.arange(index.shape[0], device=index.device)[:, None]
        return TrialBatch(*(getattr(self, f)[seed, index] for f in self.__dataclass_fields__))

    def seed(self, k: int) -> TrialBatch:
        """Seed k's trials alone, keeping the seed axis ([1, E, L, *])."""
        return TrialBatch(*(getattr(self, f)[k : k + 1] for f in self.__dataclass_fields__))


@runtime_checkable
class OnPolicyAgent(MetaAgent, Protocol):
    """A recurrent agent trained by PPO on whole trials (`harness.training.onpolicy.OnPolicyTrainer`).

    Acting follows `MetaAgent`, with recurrent semantics: the belief is the recurrent state,
    zeroed only at ``reset`` (a new task, i.e. a new trial) and carried across episodes;
    ``end_episode`` marks the episode boundary and keeps the state whatever ``infer`` says.
    ``update(TrainBatch)`` does not apply (there is no replay); ``learn`` replaces it.
    """

    def raw_actions(self) -> list[np.ndarray]:
        """Per slot, the Gaussian samples u [n_s, A] behind the actions of the n_s steps observed since ``reset``."""

    def learn(self, trials: TrialBatch, num_epochs: int, num_minibatches: int) -> dict[str, Tensor | float]:
        """PPO (and, for variBAD, VAE) updates on freshly collected trials (on ``device``); named statistics
        as [K] tensors (one value per seed) or floats, with no host sync inside (docs/device.md)."""
