"""PEARL (Rakelly et al., ICML 2019) on the shared contract.

Reference: katerakelly/oyster@44e20fd, `rlkit/torch/sac/sac.py::_take_step` and
`rlkit/torch/sac/agent.py` (see ../shared/reference/algorithms.md §1–2, docs/methods/pearl.md).
SAC v1 as in oyster: twin Q, a state-value network V with a Polyak target, α = 1 with
reward scaling; ``sac.learn_temperature`` swaps in SAC v2's tuned α (a documented deviation).
The encoder learns from the Q (Bellman) loss and the KL term only.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor, nn

from metacard.core.acting import SetEncoderAgent
from metacard.core.config import DataConfig, EncoderConfig, NetConfig, SACConfig
from metacard.core.device import restore_generators
from metacard.core.method import SAC_FAMILY_BUDGETS, MethodSpec, next_obs_for_dynamics
from metacard.core.nets import MLP, EnsembleMLP
from metacard.core.sac import Temperature, bellman_target, policy_loss, repeat_per_task, soft_update
from metacard.core.types import TrainBatch


@dataclass(frozen=True)
class PEARLConfig:
    net: NetConfig = field(default_factory=NetConfig)
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    sac: SACConfig = field(default_factory=SACConfig)
    data: DataConfig = field(default_factory=DataConfig)


@dataclass(frozen=True)
class PEARLCriticLosses:
    # every field is per seed [K]
    q: Tensor  # Σ_j mean((Q_j(s, a, z) − y)²), y = scale·r + (1 − d)·γ·V̄(s', z)
    kl: Tensor  # kl_weight · Σ_tasks KL(q(z|c) ‖ N(0, I))
    q_mean: Tensor  # mean Q prediction, for logging
    encoder_stats: dict[str, Tensor]  # Belief.diagnostics() (none for a deterministic encoder)


@dataclass(frozen=True)
class PEARLActorLosses:
    # every field is per seed [K]
    v: Tensor  # mean((V(s, z̄) − [min_j Q_j(s, ã, z̄) − α log π(ã|s, z̄)])²)
    policy: Tensor  # mean(α log π(ã|s, z̄) − min_j Q_j(s, ã, z̄)) + rlkit regularisers
    temperature: Tensor  # SAC v2 temperature loss (0 with oyster's fixed α = 1)
    log_pi_mean: Tensor


class PEARLAgent(SetEncoderAgent):
    def __init__(self, cfg: PEARLConfig, obs_dim: int, act_dim: int, generator: torch.Generator) -> None:
        self.cfg = cfg
        self.init_acting(cfg.encoder, cfg.data.spec(), cfg.net.hidden, obs_dim, act_dim, generator)
        z, h = cfg.encoder.latent_dim, cfg.net.hidden
        self.qf = self.on_device(EnsembleMLP(2, obs_dim + act_dim + z, h, 1))
        self.vf = self.on_device(MLP(obs_dim + z, h, 1))
        self.target_vf = copy.deepcopy(self.vf).requires_grad_(False)
        sac = cfg.sac
        target_entropy = -float(act_dim) if sac.target_entropy is None else sac.target_entropy
        self.temperature = self.on_device(Temperature(sac.init_temperature, sac.learn_temperature, target_entropy))
        PEARLAgent.build_optimizers(self)  # PEARL's own: subclasses build theirs once their networks exist

    def networks(self) -> dict[str, nn.Module]:
        names = ("encoder", "policy", "qf", "vf", "target_vf", "temperature")
        return {n: getattr(self, n) for n in names}

    def build_optimizers(self) -> None:
        lr, sac = self.cfg.net.lr, self.cfg.sac
        self.optimizers = {
            name: torch.optim.Adam(getattr(self, name).parameters(), lr=lr)
            for name in ("encoder", "policy", "qf", "vf")
        }
        if sac.learn_temperature:
            self.optimizers["temperature"] = torch.optim.Adam(self.temperature.parameters(), lr=sac.temperature_lr)

    def critic_losses(self, batch: TrainBatch) -> tuple[PEARLCriticLosses, Tensor]:
        """Q and KL losses, and z per RL transition [K, T*B, Z] (reparameterised, not detached)."""
        sac = self.cfg.sac
        belief, z_task = self.encode(batch.context)
        rl = batch.rl.flat()  # [K, T*B, *]
        z = repeat_per_task(z_task, self.data_spec.batch_size)
        q_pred = self.qf(torch.cat([rl.obs, rl.act, z], -1))  # [K, 2, T*B, 1]; z kept: the Bellman error trains q(z|c)
        with torch.no_grad():
            v_next = self.target_vf(torch.cat([rl.next_obs, z], -1))
            y = bellman_target(rl.rew, rl.terminated, v_next, sac.reward_scale, sac.discount)
        q_loss = (q_pred - y.unsqueeze(-3)).pow(2).mean(dim=(-2, -1)).sum(-1)
        kl = (
            self.cfg.encoder.kl_weight * belief.kl_to_standard_normal().sum(-1)
            if self.cfg.encoder.information_bottleneck
            else torch.zeros(self.num_seeds, device=self.device)
        )
        stats = belief.diagnostics() if self.cfg.encoder.information_bottleneck else {}
        return PEARLCriticLosses(q_loss, kl, q_pred.mean((-3, -2, -1)).detach(), stats), z

    def actor_losses(self, obs: Tensor, z_bar: Tensor) -> PEARLActorLosses:
        """V and policy losses on z̄ = z detached: the encoder gets nothing from them (oyster agent.py)."""
        sac = self.cfg.sac
        obs_z = torch.cat([obs, z_bar], -1)
        pi = self.policy(obs_z, generators=self.generators)
        q_new = self.qf(torch.cat([obs, pi.action, z_bar], -1)).min(dim=-3).values  # [K, T*B, 1]
        alpha = self.temperature.weight
        v_loss = (self.vf(obs_z) - (q_new - alpha * pi.log_prob).detach()).pow(2).mean((-2, -1))
        pol = policy_loss(pi, q_new, alpha, sac.policy_mean_reg, sac.policy_std_reg)
        log_pi_mean = pi.log_prob.mean((-2, -1)).detach()
        return PEARLActorLosses(v_loss, pol, self.temperature.loss(pi.log_prob), log_pi_mean)

    def update(self, batch: TrainBatch) -> dict[str, Tensor]:
        # oyster's order: the encoder and Q step on (KL + Q loss); then V, its target and the
        # policy step, with the new-action Q values taken from the just-updated Q networks.
        critic, z = self.critic_losses(batch)
        self._step(("encoder", "qf"), critic.q + critic.kl)
        actor = self.actor_step(batch.rl.flat().obs, z.detach())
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

    def actor_step(self, obs: Tensor, z_bar: Tensor) -> PEARLActorLosses:
        """The second half of ``update``: the V step, the target-V update, the policy step and (SAC v2
        only) the temperature step, in oyster's order. SFC and CCM reuse it."""
        actor = self.actor_losses(obs, z_bar)
        self._step(("vf",), actor.v)
        soft_update(self.target_vf, self.vf, self.cfg.sac.tau)
        self._step(("policy",), actor.policy)
        if self.temperature.learn:
            self._step(("temperature",), actor.temperature)
        return actor

    def _step(self, names: tuple[str, ...], loss: Tensor) -> None:
        """One optimiser step of the named networks on a per-seed loss [K]: the sum gives each seed its own gradient."""
        params = [p for n in names for p in getattr(self, n).parameters()]
        for n in names:
            self.optimizers[n].zero_grad()
        loss.sum().backward(inputs=params)  # only the stepped networks receive gradients
        for n in names:
            self.optimizers[n].step()

    def state_dict(self) -> dict[str, Any]:
        nets = {n: net.state_dict() for n, net in self.networks().items()}
        opts = {n: o.state_dict() for n, o in self.optimizers.items()}
        return {"nets": nets, "optimizers": opts, "generators": [g.get_state() for g in self.generators]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from a state on any device (checkpoints load onto the CPU): module and Adam states are
        copied to the parameters' device, the generator is set or, from another device type, reseeded."""
        for n, s in state["nets"].items():
            getattr(self, n).load_state_dict(s)
        for n, s in state["optimizers"].items():
            self.optimizers[n].load_state_dict(copy.deepcopy(s))  # Adam would alias the source's moment tensors
        restore_generators(self.generators, state["generators"])


METHOD = MethodSpec(
    name="pearl",
    config_cls=PEARLConfig,
    build=PEARLAgent,
    budget_overrides=SAC_FAMILY_BUDGETS,
    for_task_family=next_obs_for_dynamics,
)
