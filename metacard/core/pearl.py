"""PEARL (Rakelly et al., ICML 2019): SAC v1 on a set encoder, as parts and as one agent.

Reference: katerakelly/oyster@44e20fd, `rlkit/torch/sac/sac.py::_take_step` and
`rlkit/torch/sac/agent.py` (see ../shared/reference/algorithms.md §1–2, docs/methods/pearl.md).
SAC v1 as in oyster: twin Q, a state-value network V with a Polyak target V̄, α_SAC = 1 with
reward scaling; ``sac.learn_temperature`` swaps in SAC v2's tuned α_SAC (a documented deviation).
The encoder learns from the Q (Bellman) loss and the KL term only.

`PEARLAgent` is the agent of the `pearl` row and, with z of size 0 (`MemorylessConfig`), of the
`sac` and `oracle` reference rows. SFC and CCM compose its parts rather than inherit it: the
networks (`soft_value_networks`, `sac_optimizers`), the losses (`critic_losses`, `twin_q_loss`,
`kl_term`, `actor_losses`), the second half of oyster's step (`actor_step`) and the checkpoint
layout (`sac_state`, `load_sac_state`). Every tensor has a leading seed axis K (`metacard.core.seeds`).
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar

import torch
from torch import Tensor, nn
from torch.optim import Optimizer

from metacard.core.acting import SetEncoderAgent
from metacard.core.config import DataConfig, EncoderConfig, NetConfig, SACConfig
from metacard.core.device import restore_generators
from metacard.core.nets import MLP, EnsembleMLP, TanhGaussianPolicy
from metacard.core.routing import parameters, routed_step
from metacard.core.sac import Temperature, bellman_target, policy_loss, repeat_per_task, sac_temperature, soft_update
from metacard.core.types import Belief, DataSpec, TrainBatch, TransitionBatch

M = TypeVar("M", bound=nn.Module)


@dataclass(frozen=True)
class PEARLConfig:
    net: NetConfig = field(default_factory=NetConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    sac: SACConfig = field(default_factory=SACConfig)
    data: DataConfig = field(default_factory=DataConfig)


@dataclass(frozen=True)
class MemorylessConfig(PEARLConfig):
    encoder: EncoderConfig = field(default_factory=lambda: EncoderConfig(latent_dim=0, information_bottleneck=False))
    """z of size 0: the encoder returns an empty belief without running its network."""


NETWORKS = ("encoder", "policy", "qf", "vf", "target_vf", "temperature")
"""PEARL's networks by name (checkpointed, and stacked by `SetEncoderAgent.merge_seeds`)."""
TRAINED = ("encoder", "policy", "qf", "vf")
"""The networks with an Adam each (α_SAC has one too when it is tuned; V̄ follows V by Polyak averaging)."""


class SoftActorCritic(Protocol):
    """What SAC v1's steps read: π, twin Q, V, V̄, α_SAC and one optimiser per trained network."""

    policy: TanhGaussianPolicy
    qf: EnsembleMLP
    vf: MLP
    target_vf: MLP
    temperature: Temperature
    optimizers: dict[str, Optimizer]


class PEARLLearner(SoftActorCritic, Protocol):
    """A set-encoder agent with PEARL's value side (PEARL, SFC, CCM): what `critic_losses` reads."""

    cfg: PEARLConfig
    data_spec: DataSpec

    def encode(self, context: TransitionBatch) -> tuple[Belief, Tensor]: ...


@dataclass(frozen=True)
class CriticLosses:
    # every field is per seed [K]
    q: Tensor  # Σ_j mean((Q_j(s, a, z) − y)²), y = scale·r + (1 − d)·γ·V̄(s', z)
    kl: Tensor  # kl_weight · Σ_tasks KL(q(z|c) ‖ N(0, I))
    q_mean: Tensor  # mean Q prediction, for logging
    encoder_stats: dict[str, Tensor]  # Belief.diagnostics() (none for a deterministic encoder)


@dataclass(frozen=True)
class ActorLosses:
    # every field is per seed [K]
    v: Tensor  # mean((V(s, z̄) − [min_j Q_j(s, ã, z̄) − α_SAC log π(ã|s, z̄)])²)
    policy: Tensor  # mean(α_SAC log π(ã|s, z̄) − min_j Q_j(s, ã, z̄)) + rlkit regularisers
    temperature: Tensor  # SAC v2 temperature loss (0 with oyster's fixed α_SAC = 1)
    log_pi_mean: Tensor


# ---- networks -------------------------------------------------------------------------------------


def soft_value_networks(
    obs_dim: int, act_dim: int, cfg: PEARLConfig, on_device: Callable[[M], M]
) -> tuple[EnsembleMLP, MLP, MLP, Temperature]:
    """Twin Q(s, a, z), V(s, z), its Polyak target V̄ and α_SAC for one seed, initialised in this order."""
    z, h = cfg.encoder.latent_dim, cfg.net.hidden
    qf = on_device(EnsembleMLP(2, obs_dim + act_dim + z, h, 1))
    vf = on_device(MLP(obs_dim + z, h, 1))
    target_vf = copy.deepcopy(vf).requires_grad_(False)
    return qf, vf, target_vf, on_device(sac_temperature(cfg.sac, act_dim))


def sac_optimizers(nets: Mapping[str, nn.Module], cfg: PEARLConfig) -> dict[str, Optimizer]:
    """An Adam for each network of `TRAINED` that ``nets`` holds, in that order, then α_SAC's when it is tuned."""
    optimizers = {n: torch.optim.Adam(nets[n].parameters(), lr=cfg.net.lr) for n in TRAINED if n in nets}
    if cfg.sac.learn_temperature:
        optimizers["temperature"] = torch.optim.Adam(nets["temperature"].parameters(), lr=cfg.sac.temperature_lr)
    return optimizers


# ---- losses ---------------------------------------------------------------------------------------


def twin_q_loss(
    qf: EnsembleMLP, target_vf: MLP, rl: TransitionBatch, rew: Tensor, z: Tensor, z_next: Tensor, sac: SACConfig
) -> tuple[Tensor, Tensor]:
    """(Σ_j mean((Q_j(s, a, z) − y)²) per seed [K], the predictions Q_j [K, 2, T*B, 1]) with the SAC v1 target
    y = scale·rew + (1 − d)·γ·V̄(s', z_next); rl [K, T*B, *], rew [K, T*B, 1], z and z_next [K, T*B, Z]."""
    q_pred = qf(torch.cat([rl.obs, rl.act, z], -1))
    with torch.no_grad():
        v_next = target_vf(torch.cat([rl.next_obs, z_next], -1))
        y = bellman_target(rew, rl.terminated, v_next, sac.reward_scale, sac.discount)
    return (q_pred - y.unsqueeze(-3)).pow(2).mean(dim=(-2, -1)).sum(-1), q_pred


def kl_term(belief: Belief, encoder: EncoderConfig, weight: float) -> Tensor:
    """weight · Σ_tasks KL(q(z|c) ‖ N(0, I)) per seed [K]; 0 for a deterministic encoder (no bottleneck)."""
    if not encoder.information_bottleneck:
        return torch.zeros(belief.mean.shape[0], device=belief.mean.device)
    return weight * belief.kl_to_standard_normal().sum(-1)


def critic_losses(agent: PEARLLearner, batch: TrainBatch) -> tuple[CriticLosses, Tensor]:
    """Q and KL losses, and z per RL transition [K, T*B, Z] (reparameterised, not detached)."""
    cfg = agent.cfg
    belief, z_task = agent.encode(batch.context)
    rl = batch.rl.flat()  # [K, T*B, *]
    z = repeat_per_task(z_task, agent.data_spec.batch_size)
    # z kept in Q(s, a, z): the Bellman error trains q(z|c)
    q, q_pred = twin_q_loss(agent.qf, agent.target_vf, rl, rl.rew, z, z, cfg.sac)
    kl = kl_term(belief, cfg.encoder, cfg.encoder.kl_weight)
    stats = belief.diagnostics() if cfg.encoder.information_bottleneck else {}
    return CriticLosses(q, kl, q_pred.mean((-3, -2, -1)).detach(), stats), z


def actor_losses(
    nets: SoftActorCritic, obs: Tensor, z_bar: Tensor, sac: SACConfig, generators: Sequence[torch.Generator]
) -> ActorLosses:
    """V and policy losses on z̄ (z detached: the encoder gets nothing from them, oyster agent.py); obs [K, T*B, O]."""
    obs_z = torch.cat([obs, z_bar], -1)
    pi = nets.policy(obs_z, generators=generators)
    q_new = nets.qf(torch.cat([obs, pi.action, z_bar], -1)).min(dim=-3).values  # [K, T*B, 1]
    temperature = nets.temperature.weight  # α_SAC [K, 1, 1]
    v_loss = (nets.vf(obs_z) - (q_new - temperature * pi.log_prob).detach()).pow(2).mean((-2, -1))
    pol = policy_loss(pi, q_new, temperature, sac.policy_mean_reg, sac.policy_std_reg)
    log_pi_mean = pi.log_prob.mean((-2, -1)).detach()
    return ActorLosses(v_loss, pol, nets.temperature.loss(pi.log_prob), log_pi_mean)


# ---- steps ----------------------------------------------------------------------------------------


def actor_step(
    nets: SoftActorCritic, obs: Tensor, z_bar: Tensor, sac: SACConfig, generators: Sequence[torch.Generator]
) -> ActorLosses:
    """The second half of oyster's step: V, the policy and (SAC v2 only) α_SAC each step on its own loss
    (disjoint networks, so one step equals oyster's three in a row), then V̄ moves towards the new V."""
    actor = actor_losses(nets, obs, z_bar, sac, generators)
    routed_step(
        [nets.optimizers[n] for n in ("vf", "policy", "temperature") if n in nets.optimizers],
        [
            (actor.v, nets.vf.parameters()),
            (actor.policy, nets.policy.parameters()),
            (actor.temperature, nets.temperature.parameters()),  # frozen with a fixed α_SAC: skipped
        ],
    )
    soft_update(nets.target_vf, nets.vf, sac.tau)
    return actor


# ---- checkpoints ----------------------------------------------------------------------------------


def sac_state(
    nets: Mapping[str, nn.Module], optimizers: Mapping[str, Optimizer], generators: Sequence[torch.Generator]
) -> dict[str, Any]:
    """The checkpointed state of a SAC-family agent: networks and optimisers by name, the training streams."""
    return {
        "nets": {n: net.state_dict() for n, net in nets.items()},
        "optimizers": {n: o.state_dict() for n, o in optimizers.items()},
        "generators": [g.get_state() for g in generators],
    }


def load_sac_state(
    nets: Mapping[str, nn.Module],
    optimizers: Mapping[str, Optimizer],
    generators: Sequence[torch.Generator],
    state: Mapping[str, Any],
) -> None:
    """Restore `sac_state` from a state on any device (checkpoints load onto the CPU): module and Adam states are
    copied to the parameters' device, the generators are set or, from another device type, reseeded."""
    for n, s in state["nets"].items():
        nets[n].load_state_dict(s)
    for n, s in state["optimizers"].items():
        optimizers[n].load_state_dict(copy.deepcopy(s))  # Adam would alias the source's moment tensors
    restore_generators(generators, state["generators"])


# ---- the agent ------------------------------------------------------------------------------------


class PEARLAgent(SetEncoderAgent):
    def __init__(self, cfg: PEARLConfig, obs_dim: int, act_dim: int, generator: torch.Generator) -> None:
        self.cfg = cfg
        self.init_acting(cfg.encoder, cfg.data.spec(), cfg.net.hidden, obs_dim, act_dim, generator)
        self.qf, self.vf, self.target_vf, self.temperature = soft_value_networks(obs_dim, act_dim, cfg, self.on_device)
        self.build_optimizers()

    def networks(self) -> dict[str, nn.Module]:
        return {n: getattr(self, n) for n in NETWORKS}

    def build_optimizers(self) -> None:
        self.optimizers = sac_optimizers(self.networks(), self.cfg)

    def update(self, batch: TrainBatch) -> dict[str, Tensor]:
        # oyster's order: the encoder and Q step on (KL + Q loss); then V, its target and the
        # policy step, with the new-action Q values taken from the just-updated Q networks.
        critic, z = critic_losses(self, batch)
        opt = self.optimizers
        routed_step([opt["encoder"], opt["qf"]], [(critic.q + critic.kl, parameters(self.encoder, self.qf))])
        actor = actor_step(self, batch.rl.flat().obs, z.detach(), self.cfg.sac, self.generators)
        # [K] tensors, left on the device: the loop fetches an iteration's sums at once (docs/device.md)
        return {
            "loss/q": critic.q.detach(),
            "loss/kl": critic.kl.detach(),
            "loss/v": actor.v.detach(),
            "loss/policy": actor.policy.detach(),
            "q_mean": critic.q_mean,
            "log_pi_mean": actor.log_pi_mean,
            "alpha": self.temperature.value,
            **critic.encoder_stats,
        }

    def state_dict(self) -> dict[str, Any]:
        return sac_state(self.networks(), self.optimizers, self.generators)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        load_sac_state(self.networks(), self.optimizers, self.generators, state)
