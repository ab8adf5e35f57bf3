"""The acting half of every set-encoder agent (PEARL, MetaCARD, SFC, CCM).

It keeps, per task slot, the online context and the latent z the policy acts with, and
implements the `MetaAgent` acting calls. Methods subclass it and add ``update``.
"""

from __future__ import annotations

from typing import TypeVar

import numpy as np
import torch
from torch import Tensor, nn

from metacard.core.config import EncoderConfig
from metacard.core.encoders import ProductOfGaussiansEncoder, context_dim, context_features
from metacard.core.nets import TanhGaussianPolicy
from metacard.core.types import Belief, DataSpec, TransitionBatch

M = TypeVar("M", bound=nn.Module)


class SetEncoderAgent:
    """Batched acting for E slots with z ~ q(z | online context) held fixed within an episode."""

    encoder: ProductOfGaussiansEncoder
    policy: TanhGaussianPolicy
    use_next_obs: bool
    generator: torch.Generator
    """Training stream (z samples inside ``update``); acting draws come from ``reset``'s generator."""
    device: torch.device
    """The training generator's device: every network, optimiser state and tensor of the agent lives there."""

    def init_acting(
        self,
        encoder: EncoderConfig,
        data: DataSpec,
        hidden: tuple[int, ...],
        obs_dim: int,
        act_dim: int,
        generator: torch.Generator,
    ) -> None:
        """Build the acting half every set-encoder method shares: q(z | c) and π(a | s, z)."""
        self.latent_dim = encoder.latent_dim
        self.data_spec = data
        self.use_next_obs = encoder.use_next_obs
        self.generator = generator
        self.device = generator.device
        self.encoder = self.on_device(
            ProductOfGaussiansEncoder(
                context_dim(obs_dim, act_dim, self.use_next_obs),
                encoder.latent_dim,
                encoder.hidden,
                encoder.information_bottleneck,
            )
        )
        self.policy = self.on_device(TanhGaussianPolicy(obs_dim + encoder.latent_dim, hidden, act_dim))

    def on_device(self, module: M) -> M:
        """A network initialised on the CPU (the same weights on every device), moved to the agent's device."""
        return module.to(self.device)

    def reset(self, num_envs: int, generator: torch.Generator) -> None:
        self._act_rng = generator
        self._context: list[list[np.ndarray]] = [[] for _ in range(num_envs)]
        self.z = self.encoder.prior(num_envs).sample(generator)  # [E, Z]

    def act(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        with torch.inference_mode():
            x = torch.cat([torch.as_tensor(obs, dtype=torch.float32, device=self.device), self.z], dim=-1)
            return self.policy.act(x, deterministic=deterministic, generator=self._act_rng).cpu().numpy()

    def observe(
        self, obs: np.ndarray, act: np.ndarray, rew: np.ndarray, next_obs: np.ndarray, active: np.ndarray
    ) -> None:
        parts = [obs, act, np.asarray(rew, np.float32).reshape(-1, 1)]
        if self.use_next_obs:
            parts.append(next_obs)
        rows = np.concatenate(parts, axis=-1).astype(np.float32)
        for slot in np.flatnonzero(active):
            self._context[slot].append(rows[slot])

    def _online_belief(self, slot: int) -> Belief:
        rows = self._context[slot]
        if not rows:
            return self.encoder.prior(1)
        with torch.no_grad():
            return self.encoder.infer(torch.as_tensor(np.stack(rows), device=self.device)[None])

    def end_episode(self, slots: np.ndarray, infer: bool) -> None:
        for slot in slots:
            belief = self._online_belief(int(slot)) if infer else self.encoder.prior(1)
            self.z[int(slot)] = belief.sample(self._act_rng)[0]

    def condition(self, slots: np.ndarray, context: TransitionBatch) -> None:
        with torch.no_grad():
            belief = self.encoder.infer(context_features(context, self.use_next_obs))
            self.z[torch.as_tensor(slots, dtype=torch.long, device=self.device)] = belief.sample(self._act_rng)

    def belief_mean(self) -> np.ndarray:
        return torch.cat([self._online_belief(s).mean for s in range(len(self._context))]).cpu().numpy()

    def encode(self, context: TransitionBatch) -> tuple[Belief, Tensor]:
        """Training-time posterior [T, Z] and one reparameterised z per task [T, Z]."""
        belief = self.encoder.infer(context_features(context, self.use_next_obs))
        return belief, belief.sample(self.generator)
