"""MetaCARD (Wang, Li, Zhang, Wang, AAAI 2024) on the shared contract.

Paper: ../shared/seeds/000_1d3090884bfc863e.txt (Eqs. 2–15, Algorithm 1); every open choice
is documented in docs/methods/metacard.md. Acting is PEARL's (`SetEncoderAgent`); the value
side is `ContextAwareCritic` (Q = ψᵀw) and the losses are `metacard.losses`. Every network and
tensor has a leading seed axis K (`metacard.core.seeds`); K = 1 is the ordinary run.
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from metacard.config import BETA_MAX, MetaCARDConfig
from metacard.core.acting import SetEncoderAgent
from metacard.core.device import restore_generators
from metacard.core.method import SAC_FAMILY_BUDGETS, MethodSpec, TaskChanges
from metacard.core.routing import routed_step
from metacard.core.sac import policy_loss, repeat_per_task, sac_temperature, soft_update
from metacard.core.types import TrainBatch
from metacard.critic import ContextAwareCritic
from metacard.losses import (
    auxiliary_loss,
    card_loss,
    critic_loss,
    csf_target,
    dynamics_loss,
    encoder_loss,
    min_q,
    q_target,
    q_values,
    reduce_kl,
    reward_loss,
    reward_q_target,
)

GRAD_TERMS = ("log_p_q", "kl", "card_r", "card_psi")
"""The terms of Eq. 15 whose gradient norms on the encoder are diagnostics: −log p(Q), α KL, β·(L_CARD's two terms)."""


@dataclass(frozen=True)
class MetaCARDLosses:
    """Every loss of one gradient step, before any backward pass (one value per seed [K])."""

    r: Tensor  # Eq. 5
    aux: Tensor  # Eq. 8 (0 without phi_uses_z)
    dynamics: Tensor  # Eq. 9: trains φ, w, f, h
    critic: Tensor  # Eq. 11: trains ψ
    actor: Tensor  # Eq. 13: trains π
    temperature: Tensor  # SAC v2 entropy tuning: trains log α_SAC
    card: Tensor  # Eq. 14 (card_r + card_psi)
    card_r: Tensor  # L_CARD's reward term: L_r ("paper") or L_r / c² ("scale_free")
    card_psi: Tensor  # L_CARD's ψ term: Σ_j E|ψ_j − ψ̂|₁ ("paper") or Σ_j E|(ψ_j − ψ̂)ᵀw(z̄)| / c ("scale_free")
    kl: Tensor  # α Σ_tasks (or mean_tasks, `kl_reduction`) KL(q(z|c) ‖ N(0, I))
    encoder: Tensor  # Eq. 15: −log p(Q) + α KL + β L_CARD, trains the encoder only
    log_p_q: Tensor  # −log p(Q) of Eq. 15: a Q-space Bellman error with z kept (see encoder_critic_target)
    q_mean: Tensor
    log_pi_mean: Tensor
    stats: dict[str, Tensor]  # detached diagnostics [K] (docs/methods/metacard.md, "Logged metrics")


class MetaCARDAgent(SetEncoderAgent):
    def __init__(self, cfg: MetaCARDConfig, obs_dim: int, act_dim: int, generator: torch.Generator) -> None:
        self.cfg = cfg
        self.init_acting(cfg.encoder, cfg.data.spec(), cfg.net.hidden, obs_dim, act_dim, generator)
        z, h = cfg.encoder.latent_dim, cfg.net.hidden
        self.critic = self.on_device(ContextAwareCritic(obs_dim, act_dim, z, cfg.feature_dim, h, cfg.phi_uses_z))
        self._temperature = self.on_device(sac_temperature(cfg.sac, act_dim))
        self.build_optimizers()
        self.num_updates = 0  # drives `diagnostics_every`
        # the last measured [K, len(GRAD_TERMS)], held between measurements
        self.encoder_grad_norms = torch.zeros(self.num_seeds, len(GRAD_TERMS), device=self.device)

    def networks(self) -> dict[str, nn.Module]:
        return {"encoder": self.encoder, "policy": self.policy, "critic": self.critic, "temperature": self._temperature}

    def build_optimizers(self) -> None:
        # one Adam over every trained group (Adam is per-parameter, so this equals one optimiser per
        # network) with the fused kernel (~3x faster on CPU); ψ̄ only moves by Polyak averaging
        cfg = self.cfg
        self.optimizer = torch.optim.Adam(
            [
                {"params": params, "lr": cfg.sac.temperature_lr if name == "temperature" else cfg.net.lr, "name": name}
                for name, params in self.param_groups().items()
                if name != "psi_target" and (name != "temperature" or cfg.sac.learn_temperature)
            ],
            fused=True,
        )

    def merge_seeds(self, others: list[MetaCARDAgent]) -> MetaCARDAgent:
        """`SetEncoderAgent.merge_seeds`, the held encoder gradient norms stacked along the seed axis too."""
        norms = torch.cat([a.encoder_grad_norms for a in (self, *others)])
        super().merge_seeds(others)
        self.encoder_grad_norms = norms
        return self

    @property
    def log_alpha(self) -> nn.Parameter:
        """log α_SAC [K] (read through the module: `merge_seeds` replaces the parameter)."""
        return self._temperature.log_alpha

    def param_groups(self) -> dict[str, list[nn.Parameter]]:
        """Parameters by the paper's names: encoder g, policy π, φ, w, f, h, ψ, ψ̄ and log α_SAC."""
        groups = {"encoder": list(self.encoder.parameters()), "policy": list(self.policy.parameters())}
        groups.update({name: list(m.parameters()) for name, m in self.critic.groups().items()})
        groups["temperature"] = [self.log_alpha]
        return groups

    @property
    def temperature(self) -> Tensor:
        """α_SAC per seed [K], without gradient."""
        return self._temperature.value

    def losses(self, batch: TrainBatch) -> MetaCARDLosses:
        """All losses on one batch with one z per task (Alg. 1 line 9); nothing is stepped."""
        cfg, sac, critic = self.cfg, self.cfg.sac, self.critic
        n = self.data_spec.batch_size
        belief, z_task = self.encode(batch.context)  # [K, T, Z], reparameterised
        rl = batch.rl.flat()  # [K, T*B, *]
        z = repeat_per_task(z_task, n)  # [K, T*B, Z]
        z_bar = z.detach()  # the paper's z̄
        w = repeat_per_task(critic.reward_weights(z_task), n)  # w(z) [K, T*B, D], computed once per task
        w_bar = w.detach()  # w(z̄) as a fixed weight vector in targets and the actor's Q

        # Eqs. 5–9: reward weights and features
        if critic.phi_uses_z:
            obs_both, z_both = torch.cat([rl.obs, rl.next_obs], -2), torch.cat([z, z], -2)  # s and s' in one forward
            phi_obs, phi_next = critic.state_features(obs_both, z_both).chunk(2, dim=-2)
            phi_next_pred = critic.predict_next_features(phi_obs, rl.act)
            l_aux = auxiliary_loss(phi_next_pred, phi_next, critic.predict_action(phi_obs, phi_next), rl.act)
        else:  # the paper's φ(s, a, s') for reward-only families, trained by L_r alone
            phi_next = critic.transition_features(rl.obs, rl.act, rl.next_obs)
            l_aux = rl.rew.new_zeros(self.num_seeds)
        l_r = reward_loss(phi_next, w, sac.reward_scale * rl.rew)  # r is the scaled reward throughout
        l_dyn = dynamics_loss(l_r, l_aux, cfg.lam)

        # Eq. 10: the CSF target, a' ~ π(s', z̄), target ψ̄; no gradient reaches anything
        temperature = self._temperature.weight  # α_SAC [K, 1, 1] (not the α of Eq. 15)
        with torch.no_grad():
            pi_next = self.policy(torch.cat([rl.next_obs, z_bar], -1), generators=self.generators)
            psi_next = critic.target_psi(rl.next_obs, pi_next.action, z_bar)  # [K, 2, T*B, D]
            psi_hat = csf_target(phi_next.detach(), rl.terminated, psi_next, w_bar, sac.discount)
            soft = (1.0 - rl.terminated) * sac.discount * temperature * pi_next.log_prob if cfg.entropy_backup else None
            y = q_target(psi_hat, w_bar, soft)  # [K, T*B, 1]
            y_r = reward_q_target(sac.reward_scale * rl.rew, rl.terminated, psi_next, w_bar, sac.discount)

        # Eq. 11: z (not z̄) inside ψ_j(s, a, z)ᵀ w(z), so a Bellman error of this Q can train g_η
        psi = critic.psi(rl.obs, rl.act, z)  # [K, 2, T*B, D]
        q_pred = q_values(psi, w)
        l_critic = critic_loss(q_pred, y)
        # −log p(Q) of Eq. 15: Eq. 11's target holds no reward beyond the model's own φᵀw(z̄), so the
        # default ("reward") scores Q against the observed reward, as PEARL's log p(Q) does
        l_q = critic_loss(q_pred, y_r) if cfg.encoder_critic_target == "reward" else l_critic
        # Eq. 14
        l_card = card_loss(l_r, psi, psi_hat, cfg.card_form, w_bar, sac.reward_scale)

        # Eqs. 12–13: the actor sees z̄ and Q = min_j ψ_j(s, ã, z̄)ᵀ w(z̄)
        pi = self.policy(torch.cat([rl.obs, z_bar], -1), generators=self.generators)
        q_new = min_q(critic.psi(rl.obs, pi.action, z_bar), w_bar)
        l_actor = policy_loss(pi, q_new, temperature, sac.policy_mean_reg, sac.policy_std_reg)  # Eq. 13
        l_temp = self._temperature.loss(pi.log_prob)

        # Eq. 15
        bottleneck = cfg.encoder.information_bottleneck
        kl_per_task = belief.kl_to_standard_normal() if bottleneck else z_task.new_zeros(z_task.shape[:-1])  # [K, T]
        kl = cfg.encoder.kl_weight * reduce_kl(kl_per_task, cfg.kl_reduction)
        l_enc = encoder_loss(l_q, kl_per_task, l_card.total, cfg.encoder.kl_weight, cfg.beta, cfg.kl_reduction)
        stats = {**(belief.diagnostics() if bottleneck else {}), **_psi_error_split(psi.detach(), psi_hat, w_bar)}
        return MetaCARDLosses(
            r=l_r,
            aux=l_aux,
            dynamics=l_dyn,
            critic=l_critic,
            actor=l_actor,
            temperature=l_temp,
            card=l_card.total,
            card_r=l_card.r,
            card_psi=l_card.psi,
            kl=kl,
            encoder=l_enc,
            log_p_q=l_q,
            q_mean=q_pred.mean((-3, -2, -1)).detach(),
            log_pi_mean=pi.log_prob.mean((-2, -1)).detach(),
            stats=stats,
        )

    def effective_weights(self) -> dict[str, float]:
        """α and λ in the run's units (docs/methods/metacard.md, "Logged metrics"); constants of the config."""
        cfg = self.cfg
        c2 = cfg.sac.reward_scale**2
        per_task = cfg.encoder.kl_weight * (self.data_spec.meta_batch if cfg.kl_reduction == "sum" else 1)
        lam = cfg.lam if cfg.phi_uses_z else 0.0  # inert without φ(s', z): L_aux does not exist
        return {
            "weight/alpha_per_task": per_task,
            "weight/alpha_per_task_env_units": per_task / c2,
            "weight/lambda_env_units": lam / c2,
        }

    def update(self, batch: TrainBatch) -> dict[str, Tensor | float]:
        """One gradient step, Algorithm 1 lines 9–14. Every loss is computed on the same z and the
        same parameters, each is back-propagated into its own networks only, then all step."""
        losses = self.losses(batch)  # line 9: z ~ g_η(z | c), and every loss below on it
        every = self.cfg.diagnostics_every
        if every and self.num_updates % every == 0:  # before the step: the graph holds pre-step parameters
            self.encoder_grad_norms = self._encoder_grad_norms(losses)
        groups = self.param_groups()

        def params(*names: str) -> list[nn.Parameter]:  # absent groups (f and h without φ(s, z)) are skipped
            return [p for n in names if n in groups for p in groups[n]]

        routed_step(
            [self.optimizer],
            [
                (losses.dynamics, params("phi", "w", "forward", "inverse")),  # lines 10–11 (w: ∇L_r only)
                (losses.critic, params("psi")),  # line 12
                (losses.actor + losses.temperature, params("policy", "temperature")),  # line 13 (disjoint)
                (losses.encoder, params("encoder")),  # line 14
            ],
        )
        soft_update(self.critic.psi_target, self.critic.psi_net, self.cfg.sac.tau)  # footnote 1
        self.num_updates += 1
        named = {
            "loss/r": losses.r,
            "loss/aux": losses.aux,
            "loss/dynamics": losses.dynamics,
            "loss/critic": losses.critic,
            "loss/actor": losses.actor,
            "loss/card": losses.card,
            "loss/card_r": losses.card_r,
            "loss/card_psi": losses.card_psi,
            "loss/kl": losses.kl,
            "loss/encoder": losses.encoder,
            "loss/log_p_q": losses.log_p_q,
            "loss/temperature": losses.temperature,
            "alpha": self.temperature,
            "q_mean": losses.q_mean,
            "log_pi_mean": losses.log_pi_mean,
            **losses.stats,
        }
        if every:
            named |= {f"grad/encoder/{t}": self.encoder_grad_norms[:, i] for i, t in enumerate(GRAD_TERMS)}
        # [K] device tensors: the loop sums them and fetches once per iteration (docs/device.md)
        return {k: v.detach() for k, v in named.items()} | self.effective_weights()

    def _encoder_grad_norms(self, losses: MetaCARDLosses) -> Tensor:
        """‖∇_η term‖₂ over each seed's encoder parameters for each of `GRAD_TERMS`, as they enter Eq. 15
        (α and β included; 0 for a term not in the graph, e.g. β = 0) [K, 4]."""
        params = [p for p in self.encoder.parameters() if p.requires_grad]
        beta = self.cfg.beta
        terms = (losses.log_p_q, losses.kl, beta * losses.card_r, beta * losses.card_psi)
        in_loss = (True, True, beta > 0, beta > 0)  # β = 0 leaves L_CARD out of Eq. 15 (encoder_loss)
        norms = []
        for term, used in zip(terms, in_loss):
            if not (used and term.requires_grad):
                norms.append(term.new_zeros(self.num_seeds))
                continue
            # seeds share no parameters: seed k's slice of ∇(Σ_k term_k) is the gradient of its own term
            grads = torch.autograd.grad(term.sum(), params, retain_graph=True, allow_unused=True)
            squares = [g.pow(2).flatten(1).sum(-1) for g in grads if g is not None]  # [K] each
            norms.append(torch.stack(squares).sum(0).sqrt())
        return torch.stack(norms, dim=-1).detach()

    def state_dict(self) -> dict[str, Any]:
        nets = {n: getattr(self, n).state_dict() for n in ("encoder", "policy", "critic")}
        return {
            "nets": nets,
            "log_alpha": self.log_alpha.detach().clone(),
            "optimizer": self.optimizer.state_dict(),
            "generators": [g.get_state() for g in self.generators],
            "num_updates": self.num_updates,
            "encoder_grad_norms": self.encoder_grad_norms.clone(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for n, s in state["nets"].items():
            getattr(self, n).load_state_dict(s)
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        # Adam adopts same-dtype state tensors as they are: copy so two agents never share moments
        self.optimizer.load_state_dict(copy.deepcopy(state["optimizer"]))
        restore_generators(self.generators, state["generators"])
        self.num_updates = int(state.get("num_updates", 0))  # older checkpoints: diagnostics restart
        norms = state.get("encoder_grad_norms", torch.zeros(self.num_seeds, len(GRAD_TERMS)))
        self.encoder_grad_norms = norms.to(self.device, copy=True)


def _psi_error_split(psi: Tensor, psi_hat: Tensor, w_bar: Tensor) -> dict[str, Tensor]:
    """|ψ_j − ψ̂| split into its component along the unit vector of w(z̄) and the rest (L2 norms,
    mean over heads and transitions, per seed [K]): Eq. 11 trains ψ only along w, so only the first is fitted."""
    with torch.no_grad():
        err = psi - psi_hat.unsqueeze(-3)  # [K, H, T*B, D]
        unit = (w_bar / w_bar.norm(dim=-1, keepdim=True).clamp_min(1e-12)).unsqueeze(-3)  # [K, 1, T*B, D]
        along = (err * unit).sum(-1, keepdim=True)  # [K, H, T*B, 1]
        rest = (err - along * unit).norm(dim=-1)  # [K, H, T*B]
        return {"card/psi_err_along_w": along.abs().mean((-3, -2, -1)), "card/psi_err_orth_w": rest.mean((-2, -1))}


def for_task_family(cfg: MetaCARDConfig, changes: TaskChanges) -> MetaCARDConfig:
    """Reward-only families take the paper's permission (after Eq. 9: "we *can* substitute") to use
    φ(s, a, s') without z, f or h (variant ``full`` declines it); dynamics changes need φ(s', z) and
    the forward/inverse models. s' is always in the context (Eq. 2)."""
    return dataclasses.replace(cfg, phi_uses_z=False) if changes == "reward" else cfg


METHOD = MethodSpec(
    name="metacard",
    config_cls=MetaCARDConfig,
    build=MetaCARDAgent,
    variants={
        "default": {},
        "no-lcard": {"beta": 0.0},  # Fig. 7
        "full": {"phi_uses_z": True},  # φ(s', z) with f and h on every family, so λ acts on reward-only ones too
        "scale-free": {"card_form": "scale_free"},
        "strong-lcard": {"beta": BETA_MAX},  # L_CARD at the config's cap, 100x the paper's β: does it help at all?
    },
    budget_overrides=SAC_FAMILY_BUDGETS,
    for_task_family=for_task_family,
)
