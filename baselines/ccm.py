"""CCM (Fu et al., AAAI 2021) on the shared contract.

Reference: TJU-DRL-LAB/self-supervised-rl@ece9562, RL_with_Environment_Representation/ccm
(`rlkit/torch/sac/agent.py` compute_logits / explore_reward, `sac.py` _pre_take_step /
_take_step / _take_step_exp, `rlkit/core/rl_algorithm.py`); ../shared/reference/algorithms.md §5;
docs/methods/ccm.md lists every deviation.

PEARL (`metacard.core.pearl`: its encoder, policy, Q, V, V̄ and their losses) plus:
- a contrastive context encoder: InfoNCE over the tasks of the meta-batch between the online
  encoder's z of one context draw and a momentum (Polyak) key encoder's z of a second, independent
  draw of the same task, with CURL's bilinear score zₐᵀ W z_k; preceded by ``pretrain_steps``
  contrastive-only updates (the first calls of ``update``);
- an exploration agent (`ExplorationSAC`: PEARL's SAC again, on [s, z_prev]) trained on r + r_int, where
  r_int = CE(z_prev) − CE(z_new) is the drop of the contrastive loss that one transition brings;
  it acts for the first ``explore_episodes`` episodes after every ``reset``.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, TypeVar

import numpy as np
import torch
from torch import Tensor, nn

from metacard.core.acting import SetEncoderAgent, acting_networks
from metacard.core.config import EncoderConfig, NetConfig, SACConfig, check
from metacard.core.encoders import context_features
from metacard.core.method import SAC_FAMILY_BUDGETS, MethodSpec
from metacard.core.pearl import (
    NETWORKS,
    PEARLConfig,
    actor_step,
    critic_losses,
    kl_term,
    load_sac_state,
    sac_optimizers,
    sac_state,
    soft_value_networks,
    twin_q_loss,
)
from metacard.core.routing import parameters, routed_step
from metacard.core.sac import soft_update
from metacard.core.seeds import randint
from metacard.core.types import TrainBatch, TransitionBatch


@dataclass(frozen=True)
class CCMConfig(PEARLConfig):
    """PEARL's blocks with CCM's defaults (ccm/configs/default.py), and CCM's own fields."""

    net: NetConfig = field(default_factory=lambda: NetConfig(hidden=(300, 300)))
    """Policy, Q and V widths of both agents (CCM: 2 × 300)."""
    encoder: EncoderConfig = field(
        default_factory=lambda: EncoderConfig(
            latent_dim=7, hidden=(400, 400, 400), information_bottleneck=False, use_next_obs=True
        )
    )
    """CCM: latent 7, encoder 3 × 400, deterministic z (no bottleneck), (s, a, r, s') transitions."""
    sac: SACConfig = field(default_factory=lambda: SACConfig(reward_scale=10.0))
    contrastive_weight: float = 10.0
    """Weight of the InfoNCE loss (hard-coded 10 in the official code)."""
    key_encoder_tau: float = 0.005
    """Polyak rate of the momentum key encoder (official encoder_tau)."""
    pretrain_steps: int = 80_000
    """Contrastive-only updates before RL training (official num_pretrain_steps_per_itr, at iteration 0)."""
    contrastive_updates: Literal["always", "pretrain-only"] = "always"
    """When InfoNCE trains the encoder and W: "always" (pre-training, then beside the Q loss in every
    RL update, as the CCM paper describes) or "pretrain-only" (what the released code does: its
    ``_take_step`` zeroes the InfoNCE gradient before any optimiser steps; the paper budget).
    docs/methods/ccm.md argues the default."""
    explore_episodes: int = 2
    """Episodes after each ``reset`` acted by the exploration policy (official meta_episode_len; keep it
    <= the protocol's exploration episodes, 2 for MuJoCo and the toy suites, 3 for ML1)."""
    intrinsic_weight: float = 1.0
    """The exploration agent's reward is r + intrinsic_weight · r_int (official: 1, hard-coded)."""

    def __post_init__(self) -> None:
        check(self.contrastive_weight >= 0, f"contrastive_weight must be >= 0, got {self.contrastive_weight}")
        check(0 < self.key_encoder_tau <= 1, f"key_encoder_tau must be in (0, 1], got {self.key_encoder_tau}")
        check(self.pretrain_steps >= 0, f"pretrain_steps must be >= 0, got {self.pretrain_steps}")
        check(
            self.contrastive_updates in ("always", "pretrain-only"),
            f"contrastive_updates must be always or pretrain-only, got {self.contrastive_updates!r}",
        )
        check(self.explore_episodes >= 0, f"explore_episodes must be >= 0, got {self.explore_episodes}")
        check(self.intrinsic_weight >= 0, f"intrinsic_weight must be >= 0, got {self.intrinsic_weight}")


# ---- the contrastive score, as pure functions ---------------------------------------------------


def bilinear_logits(z_a: Tensor, z_k: Tensor, w: Tensor) -> Tensor:
    """CURL's score zₐᵀ W z_k against every key, minus the row max, per seed:
    z_a [K, ..., Z], z_k [K, T, Z] (T keys), w [K, Z, Z] -> [K, ..., T]."""
    rows = z_a.reshape(z_a.shape[0], -1, z_a.shape[-1])  # [K, M, Z]
    logits = (rows @ w @ z_k.mT).reshape(*z_a.shape[:-1], z_k.shape[-2])
    return logits - logits.max(dim=-1, keepdim=True).values  # for stability; cross-entropy is shift-invariant


def own_task_cross_entropy(logits: Tensor) -> Tensor:
    """−log softmax(logits)[own task] for logits [K, T, ..., T] whose row t belongs to task t: [K, T, ...]."""
    t = logits.shape[1]
    own = torch.arange(t, device=logits.device).view(1, t, *([1] * (logits.dim() - 2)))
    return -logits.log_softmax(dim=-1).gather(-1, own.expand(*logits.shape[:-1], 1)).squeeze(-1)


def info_nce(logits: Tensor) -> Tensor:
    """InfoNCE over tasks per seed [K]: mean cross-entropy of [K, T, T] logits with the diagonal as labels."""
    return own_task_cross_entropy(logits).mean(-1)


def information_gain(score: nn.Module, z_prev: Tensor, z_new: Tensor, keys: Tensor) -> Tensor:
    """r_int = CE(z_prev) − CE(z_new) [K, T, ...]: the drop in the contrastive loss of task t's row
    (official `explore_reward`); z_prev, z_new [K, T, ..., Z], keys [K, T, Z] (task t's key is row t)."""
    return own_task_cross_entropy(score(z_prev, keys)) - own_task_cross_entropy(score(z_new, keys))


class BilinearScore(nn.Module):
    """The learnable W of zₐᵀ W z_k per seed [K, Z, Z], initialised U(0, 1) as in the official code."""

    def __init__(self, latent_dim: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.rand(latent_dim, latent_dim)[None])  # one seed; merge_seeds stacks

    def forward(self, z_a: Tensor, z_k: Tensor) -> Tensor:
        return bilinear_logits(z_a, z_k, self.weight)


@dataclass(frozen=True)
class CCMContrastiveLosses:
    # every field is per seed [K]
    nce: Tensor  # contrastive_weight · InfoNCE(zₐ(c), z_k(c')): trains the encoder and W
    accuracy: Tensor  # fraction of tasks whose own key scores highest, for logging


@dataclass(frozen=True)
class IntrinsicReward:
    """What the exploration agent trains on, recomputed at update time for the RL batch [K, T*B, *]."""

    z_prev: Tensor  # [K, T*B, Z] posterior mean of a context prefix of the task (the exploration policy's input)
    z_new: Tensor  # [K, T*B, Z] the same prefix plus the transition
    r_int: Tensor  # [K, T*B, 1] CE(z_prev) − CE(z_new) against the key encoder's z of every task


M = TypeVar("M", bound=nn.Module)


class ExplorationSAC:
    """CCM's exploration agent (official qf1_exp, qf2_exp, vf_exp, policy_exp): PEARL's SAC on [s, z_prev],
    reading z from CCM's encoder and never training it; it draws from CCM's training streams."""

    def __init__(self, cfg: CCMConfig, obs_dim: int, act_dim: int, on_device: Callable[[M], M]) -> None:
        self.cfg = cfg
        # built as a PEARL agent is: its q(z | c) is drawn and dropped (z is CCM's), which keeps the initial
        # weights of every network built after it, and so the numbers of every CCM run
        _, policy = acting_networks(cfg.encoder, cfg.net.hidden, obs_dim, act_dim)
        self.policy = on_device(policy)
        self.qf, self.vf, self.target_vf, self.temperature = soft_value_networks(obs_dim, act_dim, cfg, on_device)
        self.build_optimizers()

    def networks(self) -> dict[str, nn.Module]:
        return {n: getattr(self, n) for n in NETWORKS if n != "encoder"}

    def build_optimizers(self) -> None:
        self.optimizers = sac_optimizers(self.networks(), self.cfg)


class CCMAgent(SetEncoderAgent):
    def __init__(self, cfg: CCMConfig, obs_dim: int, act_dim: int, generator: torch.Generator) -> None:
        self.cfg = cfg
        # PEARL's networks, the key encoder, W, then the exploration agent (this order fixes every initial weight)
        spec = cfg.data.spec(num_context_draws=2)  # CCM's positive pairs
        self.init_acting(cfg.encoder, spec, cfg.net.hidden, obs_dim, act_dim, generator)
        self.qf, self.vf, self.target_vf, self.temperature = soft_value_networks(obs_dim, act_dim, cfg, self.on_device)
        self.key_encoder = copy.deepcopy(self.encoder).requires_grad_(False)
        self.score = self.on_device(BilinearScore(cfg.encoder.latent_dim))
        self.explorer = ExplorationSAC(cfg, obs_dim, act_dim, self.on_device)
        self.build_optimizers()
        self.num_updates = 0  # every seed steps together: one count for all

    # ---- the seed axis --------------------------------------------------------------------------
    def networks(self) -> dict[str, nn.Module]:
        """PEARL's, the key encoder, W and the explorer's own networks (``explorer.*``; its z is ours)."""
        own = {n: getattr(self, n) for n in (*NETWORKS, "key_encoder", "score")}
        return {**own, **{f"explorer.{n}": m for n, m in self.explorer.networks().items()}}

    def build_optimizers(self) -> None:
        score = torch.optim.Adam(self.score.parameters(), lr=self.cfg.net.lr)
        self.optimizers = {**sac_optimizers(self.networks(), self.cfg), "score": score}
        self.explorer.build_optimizers()

    # ---- acting: the exploration policy for the first explore_episodes episodes ----------------
    def reset(self, num_envs: int, generator: torch.Generator | Sequence[torch.Generator]) -> None:
        super().reset(num_envs, generator)
        self._episodes = np.zeros(num_envs, np.int64)
        # running product-of-Gaussians statistics of the online context (Σ precision, Σ precision · mean), [K, E, Z]
        self._precision = torch.zeros(*self.z.shape, device=self.device)
        self._weighted_mean = torch.zeros(*self.z.shape, device=self.device)

    def exploring(self) -> np.ndarray:
        """[K*E] bool: slots acting with the exploration policy."""
        return self._episodes < self.cfg.explore_episodes

    def exploration_z(self) -> Tensor:
        """z_prev [K, E, Z]: the posterior mean of each slot's online context so far (the prior mean 0 when empty)."""
        return torch.where(self._precision > 0, self._weighted_mean / self._precision.clamp_min(1e-12), 0.0)

    def act(self, obs: np.ndarray, deterministic: bool, active: np.ndarray | None = None) -> np.ndarray:
        action = super().act(obs, deterministic, active)
        explore = self.exploring()
        if explore.any():
            # seed k draws exploration noise exactly where it would alone: when it acts (some slot active)
            # and some slot of it explores; otherwise its exploration actions are unused and draw nothing
            rngs = self.drawing_rngs(explore, active)
            with torch.no_grad():
                obs_t = torch.as_tensor(obs, dtype=torch.float32, device=self.device).reshape(*self.z.shape[:2], -1)
                x = torch.cat([obs_t, self.exploration_z()], dim=-1)
                a_exp = self.explorer.policy.act(x, deterministic, rngs).flatten(0, 1).cpu().numpy()
            action = np.where(explore[:, None], a_exp, action)
        return action

    def observe(
        self, obs: np.ndarray, act: np.ndarray, rew: np.ndarray, next_obs: np.ndarray, active: np.ndarray
    ) -> None:
        super().observe(obs, act, rew, next_obs, active)
        slots = np.flatnonzero(active & self.exploring())
        if len(slots):  # z_prev changes with every transition (official: the context is re-encoded each step)
            # every slot's row through its seed's encoder in one call [K, E, C] (zeros where nothing is added)
            rows = np.zeros((len(self._context), len(self._context[slots[0]][-1])), np.float32)
            rows[slots] = np.stack([self._context[s][-1] for s in slots])
            seed, slot = (torch.as_tensor(i, device=self.device) for i in np.divmod(slots, self._slots_per_seed))
            with torch.no_grad():
                mean, precision = self.row_factors(
                    torch.as_tensor(rows, device=self.device).reshape(*self.z.shape[:2], -1)
                )
            self._precision[seed, slot] += precision[seed, slot]
            self._weighted_mean[seed, slot] += (precision * mean)[seed, slot]

    def end_episode(self, slots: np.ndarray, infer: bool) -> None:
        super().end_episode(slots, infer)
        self._episodes[slots] += 1

    def condition(self, slots: np.ndarray, context: TransitionBatch) -> None:
        # The harness conditions only in its posterior collection phases, which exist to train the
        # exploitation policy on posterior z: those slots stop exploring.
        super().condition(slots, context)
        self._episodes[slots] = np.maximum(self._episodes[slots], self.cfg.explore_episodes)

    def row_factors(self, rows: Tensor) -> tuple[Tensor, Tensor]:
        """Per-transition Gaussian factors (mean, precision) [K, ..., Z] of encoder rows [K, ..., C].

        The posterior of a set is Σ precision · mean / Σ precision (product of Gaussians; without the
        bottleneck every precision is 1, which gives the deterministic encoder's average).
        """
        belief = self.encoder.infer(rows.reshape(rows.shape[0], -1, 1, rows.shape[-1]))  # each row a set of one
        precision = belief.var.reciprocal() if self.cfg.encoder.information_bottleneck else torch.ones_like(belief.var)
        shape = (*rows.shape[:-1], self.latent_dim)
        return belief.mean.view(shape), precision.view(shape)

    # ---- losses ---------------------------------------------------------------------------------
    def keys(self, batch: TrainBatch) -> Tensor:
        """The momentum encoder's posterior means [K, T, Z] of the second context draw (keys carry no gradient)."""
        assert batch.context_extra is not None, "CCM needs two context draws (DataSpec.num_context_draws=2)"
        with torch.no_grad():
            return self.key_encoder.infer(context_features(batch.context_extra, self.use_next_obs)).mean

    def contrastive_losses(self, z_anchor: Tensor, keys: Tensor) -> CCMContrastiveLosses:
        """Positives: the two context draws of one task; negatives: the other tasks of the seed's meta-batch.
        z_anchor, keys [K, T, Z]."""
        logits = self.score(z_anchor, keys)  # [K, T, T]
        own = torch.arange(logits.shape[-1], device=logits.device)
        accuracy = (logits.argmax(-1) == own).float().mean(-1)
        return CCMContrastiveLosses(self.cfg.contrastive_weight * info_nce(logits), accuracy)

    def prefix_latents(self, context_rows: Tensor, new_rows: Tensor, k: Tensor) -> tuple[Tensor, Tensor]:
        """Posterior means of the first k[t, b] context transitions of task t, without and with new row b.

        context_rows [K, T, N, C], new_rows [K, T, B, C], k [K, T, B] in 0..N -> z_prev, z_new [K, T, B, Z]
        (z_prev is the prior mean 0 where k = 0).
        """
        mean_c, prec_c = self.row_factors(context_rows)  # [K, T, N, Z]
        mean_x, prec_x = self.row_factors(new_rows)  # [K, T, B, Z]
        zero = torch.zeros_like(prec_c[..., :1, :])
        prec_prefix = torch.cat([zero, prec_c.cumsum(-2)], -2)  # [K, T, N+1, Z]: entry k sums the first k rows
        wmean_prefix = torch.cat([zero, (prec_c * mean_c).cumsum(-2)], -2)
        index = k.unsqueeze(-1).expand(*k.shape, self.latent_dim)
        prec_k, wmean_k = prec_prefix.gather(-2, index), wmean_prefix.gather(-2, index)  # [K, T, B, Z]
        z_prev = torch.where(prec_k > 0, wmean_k / prec_k.clamp_min(1e-12), 0.0)
        z_new = (wmean_k + prec_x * mean_x) / (prec_k + prec_x)
        return z_prev, z_new

    @torch.no_grad()
    def intrinsic_reward(self, batch: TrainBatch, keys: Tensor) -> IntrinsicReward:
        """r_int for every RL transition, against a random-length prefix of its task's context.

        The buffers keep only env rewards, so the official per-step reward of the exploration rollout
        is recomputed here: z_prev encodes the first k ~ U{0..N−1} context transitions of the task,
        z_new the same k plus the RL transition (`prefix_latents`); r_int is the information gain
        against the key encoder's z of the meta-batch's tasks (``keys`` [K, T, Z]); k is drawn per seed.
        """
        (t, n), b = batch.context.obs.shape[-3:-1], batch.rl.obs.shape[-2]
        k = randint(n, (t, b), self.generators, self.device)  # [K, T, B]
        # fp32 even under bf16 autocast: r_int is a difference of two nearly equal cross-entropies
        # that bf16's 8-bit mantissa rounds to 0, and z_prev must match the fp32 one acting computes
        with torch.autocast(self.device.type, enabled=False):
            z_prev, z_new = self.prefix_latents(
                context_features(batch.context, self.use_next_obs), context_features(batch.rl, self.use_next_obs), k
            )
            r_int = information_gain(self.score, z_prev, z_new, keys.float())  # [K, T, B]
        return IntrinsicReward(z_prev.flatten(-3, -2), z_new.flatten(-3, -2), r_int.flatten(-2, -1).unsqueeze(-1))

    def exploration_q_loss(self, batch: TrainBatch, ir: IntrinsicReward) -> Tensor:
        """Σ_j mean((Q_exp,j(s, a, z_prev) − y)²) per seed [K], y = scale·(r + λ r_int) + (1 − d)·γ·V̄_exp(s', z_new)."""
        ex, rl = self.explorer, batch.rl.flat()
        r_explore = rl.rew + self.cfg.intrinsic_weight * ir.r_int  # r_int carries no gradient
        return twin_q_loss(ex.qf, ex.target_vf, rl, r_explore, ir.z_prev, ir.z_new, self.cfg.sac)[0]

    # ---- one gradient step ----------------------------------------------------------------------
    def update(self, batch: TrainBatch) -> dict[str, Tensor | float]:
        self.num_updates += 1
        if self.num_updates <= self.cfg.pretrain_steps:
            return self._pretrain_step(batch)
        keys = self.keys(batch)
        ir = self.intrinsic_reward(batch, keys)  # with the parameters every other loss of this step sees
        # exploitation agent: PEARL's step, the encoder also trained by the contrastive loss
        critic, z = critic_losses(self, batch)
        con = self.contrastive_losses(z[:, :: self.data_spec.batch_size], keys)  # one z per task, as critic's
        opt, sac = self.optimizers, self.cfg.sac
        if self.cfg.contrastive_updates == "always":
            loss, trained = critic.q + critic.kl + con.nce, ("encoder", "qf", "score")
        else:  # released code: after pre-training InfoNCE is only computed (logged), W stays fixed
            loss, trained = critic.q + critic.kl, ("encoder", "qf")
        routed_step([opt[n] for n in trained], [(loss, parameters(*(getattr(self, n) for n in trained)))])
        soft_update(self.key_encoder, self.encoder, self.cfg.key_encoder_tau)
        obs = batch.rl.flat().obs
        actor = actor_step(self, obs, z.detach(), sac, self.generators)
        # exploration agent: PEARL's SAC on [s, z_prev] with reward r + λ r_int
        q_exp = self.exploration_q_loss(batch, ir)
        routed_step([self.explorer.optimizers["qf"]], [(q_exp, self.explorer.qf.parameters())])
        actor_exp = actor_step(self.explorer, obs, ir.z_prev, sac, self.generators)
        stats = {
            "loss/q": critic.q,
            "loss/kl": critic.kl,
            "loss/contrastive": con.nce,
            "loss/v": actor.v,
            "loss/policy": actor.policy,
            "q_mean": critic.q_mean,
            "log_pi_mean": actor.log_pi_mean,
            "alpha": self.temperature.value,
            **critic.encoder_stats,
            "contrastive_accuracy": con.accuracy,
            "explore/loss/q": q_exp,
            "explore/loss/v": actor_exp.v,
            "explore/loss/policy": actor_exp.policy,
            "explore/log_pi_mean": actor_exp.log_pi_mean,
            "explore/alpha": self.explorer.temperature.value,
            "explore/intrinsic_reward": ir.r_int.mean((-2, -1)),
        }
        # [K] on the device, as PEARL's; the phase is known on the host (the same for every seed)
        return {**{k: v.detach() for k, v in stats.items()}, "phase/pretrain": 0.0}

    def _pretrain_step(self, batch: TrainBatch) -> dict[str, Tensor | float]:
        """Contrastive-only update (official `_pre_take_step`): InfoNCE, plus kl_weight/10 · KL with the bottleneck."""
        belief, z_task = self.encode(batch.context)
        con = self.contrastive_losses(z_task, self.keys(batch))
        kl = kl_term(belief, self.cfg.encoder, self.cfg.encoder.kl_weight / 10)
        opt = self.optimizers
        routed_step([opt["encoder"], opt["score"]], [(con.nce + kl, parameters(self.encoder, self.score))])
        soft_update(self.key_encoder, self.encoder, self.cfg.key_encoder_tau)
        return {
            "loss/contrastive": con.nce.detach(),
            "loss/kl": kl.detach(),
            "contrastive_accuracy": con.accuracy,
            "phase/pretrain": 1.0,
        }

    # ---- checkpointing --------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        own = {n: m for n, m in self.networks().items() if not n.startswith("explorer.")}
        explorer = sac_state(self.explorer.networks(), self.explorer.optimizers, self.generators)
        return {
            **sac_state(own, self.optimizers, self.generators),
            "explorer": explorer,
            "num_updates": self.num_updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        state = dict(state)
        explorer = state.pop("explorer")
        load_sac_state(self.explorer.networks(), self.explorer.optimizers, self.generators, explorer)
        self.num_updates = int(state.pop("num_updates"))
        load_sac_state(self.networks(), self.optimizers, self.generators, state)


PRETRAIN_STEPS = {"smoke": 5, "small": 1000, "paper": 80_000}
"""Contrastive pre-training per budget: ~8 % of the run's updates, the official 80k of 1M at paper size."""

METHOD = MethodSpec(
    name="ccm",
    config_cls=CCMConfig,
    build=CCMAgent,
    budget_overrides={b: {**o, "pretrain_steps": PRETRAIN_STEPS[b]} for b, o in SAC_FAMILY_BUDGETS.items()},
)
