"""SFC (Han & Wu, arXiv 2207.14723, 2022) on the shared contract, as far as it is known.

No code or hyperparameters are public (../shared/reference/algorithms.md §6). What is known is
the idea, in the MetaCARD paper's words: successor features decouple dynamics and rewards *in
the representation space only* -- they train the context encoder -- while the policy is
evaluated by an ordinary SAC critic. (MetaCARD also puts ψᵀw into the policy's critic; that is
the difference.) Every choice below is ours and is documented in docs/methods/sfc.md.

PEARL (`metacard.core.pearl`: its encoder, policy, Q, V, V̄ and their losses) plus:
- features φ(s, a, s') ∈ R^D and reward weights w(z) ∈ R^D with r ≈ φᵀw (reward regression L_r);
- successor features ψ(s, a, z) ∈ R^D with a Polyak target ψ̄, TD-trained with φ as the cumulant (L_ψ);
- the encoder learns from β_r L_r + β_ψ L_ψ (summed over the batch's transitions) + the KL; PEARL's
  Q loss reaches it only with ``critic_trains_encoder``.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from metacard.core.acting import SetEncoderAgent
from metacard.core.config import check
from metacard.core.method import SAC_FAMILY_BUDGETS, MethodSpec, next_obs_for_dynamics
from metacard.core.nets import MLP
from metacard.core.pearl import (
    NETWORKS,
    PEARLConfig,
    actor_step,
    critic_losses,
    load_sac_state,
    sac_optimizers,
    sac_state,
    soft_value_networks,
)
from metacard.core.routing import parameters, routed_step
from metacard.core.sac import bellman_target, soft_update
from metacard.core.types import TrainBatch

SF_NETS = ("phi", "w", "psi")
"""The successor-feature networks trained by gradient (ψ̄ follows ψ by Polyak averaging)."""


@dataclass(frozen=True)
class SFCConfig(PEARLConfig):
    """PEARL's blocks (same defaults) and the successor-feature part; none of it is published."""

    feature_dim: int = 32
    """D: size of φ, w(z) and ψ."""
    reward_weight: float = 1.0
    """β_r: weight of the reward regression L_r (summed over the batch's transitions) in the encoder loss."""
    sf_weight: float = 1.0
    """β_ψ: weight of the successor-feature TD loss L_ψ (summed over the batch's transitions) in the encoder loss."""
    critic_trains_encoder: bool = False
    """Also let PEARL's Q (Bellman) loss train the encoder. False (ours): z is learnt from the SF
    decomposition and the KL alone, and the SAC critic only reads it."""

    def __post_init__(self) -> None:
        check(self.feature_dim >= 1, f"feature_dim must be >= 1, got {self.feature_dim}")
        check(self.reward_weight >= 0, f"reward_weight must be >= 0, got {self.reward_weight}")
        check(self.sf_weight >= 0, f"sf_weight must be >= 0, got {self.sf_weight}")
        check(
            self.reward_weight + self.sf_weight > 0 or self.critic_trains_encoder,
            "reward_weight and sf_weight are both 0 without critic_trains_encoder: the encoder would learn"
            " from the KL alone",
        )


@dataclass(frozen=True)
class SFCFeatureLosses:
    # every field is per seed [K]
    r: Tensor  # L_r = mean(½ (r − φ(s, a, s')ᵀ w(z))²): trains φ, w and (via w(z)) the encoder
    psi: Tensor  # L_ψ = mean_{B, D}((ψ(s, a, z) − y)²), y = φ + (1 − d) γ ψ̄(s', a', z̄): trains ψ and the encoder
    encoder: Tensor  # KL + T·B·(β_r L_r + β_ψ L_ψ) (+ the Q loss with critic_trains_encoder)


def reward_regression_loss(phi: Tensor, w: Tensor, rew: Tensor) -> Tensor:
    """L_r = mean(½ (r − φᵀw)²) per seed [(K,)]; phi, w [(K,) B, D], rew [(K,) B, 1]."""
    return 0.5 * (rew - (phi * w).sum(-1, keepdim=True)).pow(2).mean((-2, -1))


def sf_td_target(phi: Tensor, terminated: Tensor, psi_next: Tensor, discount: float) -> Tensor:
    """y = φ(s, a, s') + (1 − d) γ ψ̄(s', a', z̄) [(K,) B, D]: the Bellman target with φ as the (unscaled) reward."""
    return bellman_target(phi, terminated, psi_next, 1.0, discount)


def sf_td_loss(psi: Tensor, target: Tensor) -> Tensor:
    """L_ψ = mean over transitions and features of (ψ − y)² per seed [(K,)]; psi, target [(K,) B, D] (target
    carries no gradient)."""
    return (psi - target).pow(2).mean((-2, -1))


class SFCAgent(SetEncoderAgent):
    def __init__(self, cfg: SFCConfig, obs_dim: int, act_dim: int, generator: torch.Generator) -> None:
        self.cfg = cfg
        # PEARL's networks, then the successor-feature ones (this order fixes every network's initial weights)
        self.init_acting(cfg.encoder, cfg.data.spec(), cfg.net.hidden, obs_dim, act_dim, generator)
        self.qf, self.vf, self.target_vf, self.temperature = soft_value_networks(obs_dim, act_dim, cfg, self.on_device)
        z, h, d = cfg.encoder.latent_dim, cfg.net.hidden, cfg.feature_dim
        # φ and w meet in a product: rlkit's ±3e-3 last layers would start both at the saddle φᵀw ≈ 0
        product_init = 1.0 / math.sqrt(h[-1])
        self.phi = self.on_device(MLP(2 * obs_dim + act_dim, h, d, last_init=product_init))
        self.w = self.on_device(MLP(z, h, d, last_init=product_init))
        self.psi = self.on_device(MLP(obs_dim + act_dim + z, h, d))
        self.target_psi = copy.deepcopy(self.psi).requires_grad_(False)
        self.build_optimizers()

    def networks(self) -> dict[str, nn.Module]:
        return {n: getattr(self, n) for n in (*NETWORKS, *SF_NETS, "target_psi")}

    def build_optimizers(self) -> None:
        lr = self.cfg.net.lr
        sf = {n: torch.optim.Adam(getattr(self, n).parameters(), lr=lr) for n in SF_NETS}
        self.optimizers = {**sac_optimizers(self.networks(), self.cfg), **sf}

    def feature_losses(self, batch: TrainBatch, z: Tensor, q_loss: Tensor, kl: Tensor) -> SFCFeatureLosses:
        """L_r, L_ψ and the encoder loss [K], on the z per RL transition [K, T*B, Z] that PEARL's critic used."""
        cfg = self.cfg
        rl = batch.rl.flat()  # [K, T*B, *]
        z_bar = z.detach()
        phi = self.phi(torch.cat([rl.obs, rl.act, rl.next_obs], -1))  # [K, T*B, D]
        l_r = reward_regression_loss(phi, self.w(z), rl.rew)
        with torch.no_grad():  # ψ of the current policy: a' ~ π(s', z̄), cumulant φ without gradient
            a_next = self.policy(torch.cat([rl.next_obs, z_bar], -1), generators=self.generators).action
            psi_next = self.target_psi(torch.cat([rl.next_obs, a_next, z_bar], -1))
            y = sf_td_target(phi, rl.terminated, psi_next, cfg.sac.discount)
        l_psi = sf_td_loss(self.psi(torch.cat([rl.obs, rl.act, z], -1)), y)  # z kept: the SF error trains q(z|c)
        # Summed over the T·B transitions, as PEARL's KL is summed over tasks (an ELBO's scale: with
        # means, the KL alone shapes q(z|c) and the posterior collapses to the prior)
        encoder = kl + rl.obs.shape[-2] * (cfg.reward_weight * l_r + cfg.sf_weight * l_psi)
        if cfg.critic_trains_encoder:
            encoder = encoder + q_loss
        return SFCFeatureLosses(l_r, l_psi, encoder)

    def update(self, batch: TrainBatch) -> dict[str, Tensor]:
        # PEARL's step with the encoder's loss replaced: one z for every loss; the encoder, Q, φ,
        # w and ψ step together, each on its own loss; then PEARL's V, target-V, policy (and temperature) steps.
        critic, z = critic_losses(self, batch)
        feat = self.feature_losses(batch, z, critic.q, critic.kl)
        # critic.q reaches only Q, L_r only φ and w, L_ψ only ψ; the encoder gets feat.encoder alone
        opt = self.optimizers
        routed_step(
            [opt[n] for n in ("qf", *SF_NETS, "encoder")],
            [
                (critic.q + feat.r + feat.psi, parameters(self.qf, self.phi, self.w, self.psi)),
                (feat.encoder, parameters(self.encoder)),
            ],
        )
        soft_update(self.target_psi, self.psi, self.cfg.sac.tau)
        actor = actor_step(self, batch.rl.flat().obs, z.detach(), self.cfg.sac, self.generators)
        stats = {
            "loss/r": feat.r,
            "loss/sf": feat.psi,
            "loss/encoder": feat.encoder,
            "loss/q": critic.q,
            "loss/kl": critic.kl,
            "loss/v": actor.v,
            "loss/policy": actor.policy,
            "q_mean": critic.q_mean,
            "log_pi_mean": actor.log_pi_mean,
            "alpha": self.temperature.value,
            **critic.encoder_stats,
        }
        return {k: v.detach() for k, v in stats.items()}  # on the device, as PEARL's

    def state_dict(self) -> dict[str, Any]:
        return sac_state(self.networks(), self.optimizers, self.generators)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        load_sac_state(self.networks(), self.optimizers, self.generators, state)


METHOD = MethodSpec(
    name="sfc",
    config_cls=SFCConfig,
    build=SFCAgent,
    variants={"default": {}, "critic-trains-encoder": {"critic_trains_encoder": True}},
    budget_overrides=SAC_FAMILY_BUDGETS,
    for_task_family=next_obs_for_dynamics,
)
