"""The acting half of every set-encoder agent (PEARL, MetaCARD, SFC, CCM).

It keeps, per task slot, the online context and the latent z the policy acts with, and
implements the `MetaAgent` acting calls. Methods subclass it (this class alone: the learning side is
composed from `metacard.core.pearl`, `metacard.core.sac` and `metacard.core.routing`) and add ``update``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TypeVar

import numpy as np
import torch
from torch import Tensor, nn

from metacard.core.config import EncoderConfig
from metacard.core.encoders import ProductOfGaussiansEncoder, context_dim, context_features
from metacard.core.nets import TanhGaussianPolicy
from metacard.core.seeds import acting_generators, merge_modules, slots_by_seed
from metacard.core.types import Belief, DataSpec, TransitionBatch

M = TypeVar("M", bound=nn.Module)
A = TypeVar("A", bound="SetEncoderAgent")


def acting_networks(
    encoder: EncoderConfig, hidden: tuple[int, ...], obs_dim: int, act_dim: int
) -> tuple[ProductOfGaussiansEncoder, TanhGaussianPolicy]:
    """q(z | c) and π(a | s, z) for one seed, on the CPU, initialised in this order (which fixes their weights)."""
    net = ProductOfGaussiansEncoder(
        context_dim(obs_dim, act_dim, encoder.use_next_obs),
        encoder.latent_dim,
        encoder.hidden,
        encoder.information_bottleneck,
    )
    return net, TanhGaussianPolicy(obs_dim + encoder.latent_dim, hidden, act_dim)


class SetEncoderAgent:
    """Batched acting for E slots with z ~ q(z | online context) held fixed within an episode.

    With K seeds (`merge_seeds`) the slots are seed-major: slot ``k * E + e`` is slot e of seed k,
    acted on by seed k's networks with draws from seed k's acting generator.
    """

    encoder: ProductOfGaussiansEncoder
    policy: TanhGaussianPolicy
    use_next_obs: bool
    generators: list[torch.Generator]
    """Training streams, one per seed (z samples inside ``update``); acting draws come from ``reset``'s."""
    device: torch.device
    """The training generators' device: every network, optimiser state and tensor of the agent lives there."""

    def init_acting(
        self,
        encoder: EncoderConfig,
        data: DataSpec,
        hidden: tuple[int, ...],
        obs_dim: int,
        act_dim: int,
        generator: torch.Generator,
    ) -> None:
        """Build the acting half every set-encoder method shares: q(z | c) and π(a | s, z), for one seed."""
        self.latent_dim = encoder.latent_dim
        self.data_spec = data
        self.use_next_obs = encoder.use_next_obs
        self.generators = [generator]
        self.device = generator.device
        encoder_net, policy = acting_networks(encoder, hidden, obs_dim, act_dim)
        self.encoder, self.policy = self.on_device(encoder_net), self.on_device(policy)

    @property
    def num_seeds(self) -> int:
        return len(self.generators)

    def on_device(self, module: M) -> M:
        """A network initialised on the CPU (the same weights on every device), moved to the agent's device."""
        return module.to(self.device)

    # ---- the seed axis ------------------------------------------------------------------------
    def networks(self) -> dict[str, nn.Module]:
        """Every network of the agent by name (checkpointed, and stacked by `merge_seeds`)."""
        raise NotImplementedError

    def build_optimizers(self) -> None:
        """(Re)create the optimisers on the networks' current parameters."""
        raise NotImplementedError

    def merge_seeds(self: A, others: list[A]) -> A:
        """This agent and ``others`` (each one seed, built alike) as one agent of K seeds, in that order."""
        for name, net in self.networks().items():
            merge_modules([net, *(o.networks()[name] for o in others)])
        self.generators = [g for a in (self, *others) for g in a.generators]
        self.build_optimizers()
        return self

    # ---- acting -------------------------------------------------------------------------------
    def reset(self, num_envs: int, generator: torch.Generator | Sequence[torch.Generator]) -> None:
        self._act_rngs = acting_generators(generator, num_envs, self.num_seeds)
        self._slots_per_seed = num_envs // self.num_seeds
        self._context: list[list[np.ndarray]] = [[] for _ in range(num_envs)]
        self.z = self.encoder.prior(self._slots_per_seed).sample(self._act_rngs)  # [K, E, Z]

    def act(self, obs: np.ndarray, deterministic: bool, active: np.ndarray | None = None) -> np.ndarray:
        """Actions for all K × E slots in one policy call; a seed with no ``active`` slot draws no noise."""
        rngs = self.drawing_rngs(active)
        with torch.inference_mode():
            o = torch.as_tensor(obs, dtype=torch.float32, device=self.device).reshape(*self.z.shape[:2], -1)
            a = self.policy.act(torch.cat([o, self.z], dim=-1), deterministic=deterministic, generators=rngs)
            return a.flatten(0, 1).cpu().numpy()

    def drawing_rngs(self, *slot_masks: np.ndarray | None) -> list[torch.Generator | None]:
        """Each seed's acting generator if, for every mask [K × E] given, some slot of the seed is set, else
        None (the seed draws nothing: its stream advances as in a lone run, where those draws never happen)."""
        drawing = np.ones(self.num_seeds, bool)
        for mask in slot_masks:
            if mask is not None:
                drawing &= np.asarray(mask).reshape(self.num_seeds, -1).any(axis=1)
        return [g if on else None for g, on in zip(self._act_rngs, drawing, strict=True)]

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
        """Slot's posterior under its seed's encoder [1, 1, Z] (the prior where its context is empty)."""
        rows = self._context[slot]
        if not rows:
            return self.encoder.prior(1, num_seeds=1)
        with torch.no_grad():
            x = torch.as_tensor(np.stack(rows), device=self.device)[None, None]
            return self.encoder.infer(x, seed=slot // self._slots_per_seed)

    def end_episode(self, slots: np.ndarray, infer: bool) -> None:
        for slot in slots:
            k, e = divmod(int(slot), self._slots_per_seed)
            belief = self._online_belief(int(slot)) if infer else self.encoder.prior(1, num_seeds=1)
            self.z[k, e] = belief.sample([self._act_rngs[k]])[0, 0]

    def condition(self, slots: np.ndarray, context: TransitionBatch) -> None:
        features = context_features(context, self.use_next_obs)  # [S, N, C]
        with torch.no_grad():
            for k, mine, rows in slots_by_seed(slots, self._slots_per_seed):
                belief = self.encoder.infer(features[torch.as_tensor(mine, device=self.device)][None], seed=k)
                self.z[k, torch.as_tensor(rows, device=self.device)] = belief.sample([self._act_rngs[k]])[0]

    def belief_mean(self) -> np.ndarray:
        return torch.cat([self._online_belief(s).mean[0] for s in range(len(self._context))]).cpu().numpy()

    def encode(self, context: TransitionBatch) -> tuple[Belief, Tensor]:
        """Training-time posterior [K, T, Z] and one reparameterised z per seed and task [K, T, Z]."""
        belief = self.encoder.infer(context_features(context, self.use_next_obs))
        return belief, belief.sample(self.generators)
