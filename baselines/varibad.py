"""variBAD (Zintgraf et al., ICLR 2020): a recurrent VAE belief and a PPO policy on (state, belief).

Reference: lmzintgraf/varibad (../shared/reference/algorithms.md §3, docs/methods/varibad.md).
* Encoder q(m | τ_{:t}): GRU over embedded (a_t, s_{t+1} ⊕ d_t, r_t) with Gaussian heads
  (μ, log σ²); the prior q_0 is the heads on a zero hidden state (learned). The state is zeroed
  at ``reset`` (new task) and carried across the episodes of a trial.
* Decoders: reward p(r | s, a, s', m) always; state p(s' | s, a, m) where dynamics change.
* ELBO on a buffer of recent trials: for each (subsampled) t, one sample m_t ~ q_t decodes the
  (subsampled) transitions of the *whole* trial; KL(q_t ‖ q_{t−1}) with q_{−1} = N(0, I).
* Policy: PPO on (normalised s_t, normalised (μ_t, log σ²_t)); the belief is computed without a
  graph, so no policy gradient reaches the encoder (``rlloss_through_encoder=False``). The VAE
  steps after each PPO update, on raw rewards; PPO sees normalised rewards.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from baselines.ppo import (
    PPOConfig,
    RawActionRecorder,
    drawing_generators,
    gaussian_entropy,
    gaussian_log_prob,
    host_actions,
    learning_rate,
    mark_episode_start,
    masked_mean,
    ppo_update,
    prepare_trials,
    previous_step,
    sample_action,
    set_learning_rate,
    slot_index,
    step_to_device,
    take_trials,
)
from baselines.recurrent import DiagGaussianHead, RunningMeanStd, SeedGRU, TanhMLP, clip_grad_norms, seed_linear
from metacard.core import seeds
from metacard.core.buffers import TrialBuffer, load_buffer_states, stack_buffer_states, stack_trials
from metacard.core.config import check
from metacard.core.device import restore_generators
from metacard.core.method import MethodSpec, TaskChanges
from metacard.core.nets import MLP
from metacard.core.protocols import NO_REPLAY, TrialBatch
from metacard.core.seeds import acting_generators, merge_modules, slots_by_seed
from metacard.core.types import TrainBatch, TransitionBatch


@dataclass(frozen=True)
class VariBADConfig:
    ppo: PPOConfig = field(default_factory=PPOConfig)
    """variBAD cheetah-dir: lr 7e-4, clip 0.1, γ 0.97, λ 0.9, entropy 0.01, Huber value loss, grad clip 0.5."""
    latent_dim: int = 5
    """Size of m (cheetah-dir, cheetah-vel, ant-dir: 5; ant-goal, walker: 10)."""
    encoder_hidden: int = 128
    """GRU width of the encoder."""
    state_embed: int = 32
    """ReLU embedding of states, in the encoder and (own weights) in each decoder."""
    action_embed: int = 16
    reward_embed: int = 16
    policy_hidden: tuple[int, ...] = (128, 128)
    """tanh layers of the actor tower and of the critic tower."""
    policy_embed: int = 64
    """tanh embeddings of the state and of the belief (μ, log σ²) at the policy's input."""
    init_std: float = 1.0
    normalize_obs: bool = True
    """Running standardisation of s_t for the policy (norm_state_for_policy); the VAE sees raw states."""
    normalize_latent: bool = True
    """Running standardisation of (μ, log σ²) for the policy (norm_latent_for_policy)."""
    decode_reward: bool = True
    decode_state: bool = False
    """Switched on for task families whose dynamics change (`for_task_family`)."""
    reward_decoder_hidden: tuple[int, ...] = (64, 32)
    state_decoder_hidden: tuple[int, ...] = (64, 32)
    kl_weight: float = 0.1
    kl_reduction: Literal["mean", "sum"] = "mean"
    """How K is reduced over the trials of a VAE batch: "sum" as the reference (``vae.py``
    ``compute_loss``: ``kl_loss.sum(dim=0).mean()``, the paper budget) or "mean", like R and S
    (the smaller budgets: with "sum" the KL's weight grows with ``vae_batch_trials``)."""
    reward_loss_coef: float = 1.0
    state_loss_coef: float = 1.0
    lr_vae: float = 1e-3
    vae_max_grad_norm: float = 1.0
    """Gradient-norm clip, applied to the encoder and to the decoders separately."""
    vae_buffer_trials: int = 10_000
    """The VAE trains on the most recent this-many trials."""
    vae_batch_trials: int = 10
    """Trials per VAE step."""
    num_vae_updates: int = 1
    """VAE steps after each PPO update."""
    tbptt_steps: int | None = 50
    """Truncated BPTT in the VAE update: the GRU state is detached every this-many steps (None: full)."""
    subsample_elbos: int | None = 50
    """ELBO terms t drawn per trial (None: all T + 1)."""
    subsample_decodes: int | None = 50
    """Transitions decoded per ELBO term (None: all T)."""
    precollect_frames: int = 5000
    """No PPO or VAE update until this many env steps have been collected."""

    def __post_init__(self) -> None:
        for name in ("latent_dim", "encoder_hidden", "state_embed", "action_embed", "reward_embed", "policy_embed"):
            check(getattr(self, name) >= 1, f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("policy_hidden", "reward_decoder_hidden", "state_decoder_hidden"):
            check(all(h >= 1 for h in getattr(self, name)), f"{name} must be positive widths")
        check(len(self.policy_hidden) >= 1, "policy_hidden needs at least one layer")
        check(self.decode_reward or self.decode_state, "variBAD needs a reward or a state decoder")
        check(self.kl_weight >= 0, f"kl_weight must be >= 0, got {self.kl_weight}")
        check(self.kl_reduction in ("mean", "sum"), f"kl_reduction must be mean or sum, got {self.kl_reduction!r}")
        check(0 < self.lr_vae < 1, f"lr_vae must be in (0, 1), got {self.lr_vae}")
        check(self.vae_max_grad_norm > 0, f"vae_max_grad_norm must be > 0, got {self.vae_max_grad_norm}")
        check(self.vae_buffer_trials >= 1, f"vae_buffer_trials must be >= 1, got {self.vae_buffer_trials}")
        check(self.vae_batch_trials >= 1, f"vae_batch_trials must be >= 1, got {self.vae_batch_trials}")
        check(self.num_vae_updates >= 0, f"num_vae_updates must be >= 0, got {self.num_vae_updates}")
        for name in ("tbptt_steps", "subsample_elbos", "subsample_decodes"):
            v = getattr(self, name)
            check(v is None or v >= 1, f"{name} must be None or >= 1, got {v}")
        check(self.precollect_frames >= 0, f"precollect_frames must be >= 0, got {self.precollect_frames}")
        check(self.init_std > 0, f"init_std must be > 0, got {self.init_std}")


# ---- networks -------------------------------------------------------------------------------------


class RecurrentEncoder(nn.Module):
    """q(m | τ_{:t}) = N(μ(h_t), diag exp(log σ²(h_t))), h_t = GRU(h_{t−1}, embed(a_{t−1}, s_t ⊕ d, r_{t−1})).
    Every layer has a leading seed axis (`baselines.recurrent`): inputs [K, *, ·], ``seed`` picks one."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: VariBADConfig) -> None:
        super().__init__()
        self.hidden_size = cfg.encoder_hidden
        self.state_embed = seed_linear(obs_dim + 1, cfg.state_embed)
        self.action_embed = seed_linear(act_dim, cfg.action_embed)
        self.reward_embed = seed_linear(1, cfg.reward_embed)
        self.gru = SeedGRU(cfg.state_embed + cfg.action_embed + cfg.reward_embed, cfg.encoder_hidden)
        self.mu = seed_linear(cfg.encoder_hidden, cfg.latent_dim)
        self.logvar = seed_linear(cfg.encoder_hidden, cfg.latent_dim)

    def inputs(
        self, act: Tensor, next_obs: Tensor, rew: Tensor, new_episode: Tensor, seed: int | None = None
    ) -> Tensor:
        """One transition per step: [K, *, A], [K, *, O], [K, *, 1], [K, *, 1] -> GRU input [K, *, I]."""
        return torch.cat(
            [
                F.relu(self.action_embed(act, seed)),
                F.relu(self.state_embed(torch.cat([next_obs, new_episode], -1), seed)),
                F.relu(self.reward_embed(rew, seed)),
            ],
            -1,
        )

    def trial_inputs(self, trials: TrialBatch) -> Tensor:
        """GRU inputs of whole trials [K, E, L, I], as ``observe`` built them step by step."""
        _, _, new_episode = previous_step(trials)  # transition t opens a new episode where step t does
        return self.inputs(trials.act, trials.next_obs, trials.rew.unsqueeze(-1), new_episode)

    def unroll(self, x: Tensor, tbptt_steps: int | None = None, seed: int | None = None) -> Tensor:
        """h_1..h_T [K, n, T, H] from h_0 = 0; the state is detached every ``tbptt_steps`` steps."""
        if tbptt_steps is None or tbptt_steps >= x.shape[2]:
            return self.gru.unroll(x, seed=seed)[0]
        outs, h = [], None
        for start in range(0, x.shape[2], tbptt_steps):  # chunks of the unroll, not single steps
            out, h = self.gru.unroll(x[:, :, start : start + tbptt_steps], None if h is None else h.detach(), seed)
            outs.append(out)
        return torch.cat(outs, 2)

    def posterior(self, h: Tensor) -> tuple[Tensor, Tensor]:
        """(μ, log σ²) [K, *, Z] of the belief held in h [K, *, H]; h = 0 gives the learned prior q_0."""
        return self.mu(h), self.logvar(h)

    def posteriors(self, trials: TrialBatch, tbptt_steps: int | None = None) -> tuple[Tensor, Tensor]:
        """q_0 (prior), q_1, ..., q_L for whole trials: (μ, log σ²) [K, E, L + 1, Z]."""
        h = self.unroll(self.trial_inputs(trials), tbptt_steps)
        h = torch.cat([torch.zeros_like(h[:, :, :1]), h], 2)
        return self.posterior(h)


class RewardDecoder(nn.Module):
    """p(r_{t+1} | s_t, a_t, s_{t+1}, m): ReLU MLP on m ⊕ embed(s') ⊕ embed(a) ⊕ embed(s); MSE."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: VariBADConfig) -> None:
        super().__init__()
        self.next_state_embed = seed_linear(obs_dim, cfg.state_embed)
        self.action_embed = seed_linear(act_dim, cfg.action_embed)
        self.state_embed = seed_linear(obs_dim, cfg.state_embed)
        self.net = MLP(cfg.latent_dim + 2 * cfg.state_embed + cfg.action_embed, cfg.reward_decoder_hidden, 1)

    def forward(self, m: Tensor, obs: Tensor, act: Tensor, next_obs: Tensor) -> Tensor:
        """[K, *, ·] -> r̂ [K, *]."""
        x = [F.relu(self.next_state_embed(next_obs)), F.relu(self.action_embed(act)), F.relu(self.state_embed(obs))]
        return self.net(torch.cat([m, *x], -1)).squeeze(-1)


class StateDecoder(nn.Module):
    """p(s_{t+1} | s_t, a_t, m): ReLU MLP on m ⊕ embed(s) ⊕ embed(a); MSE."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: VariBADConfig) -> None:
        super().__init__()
        self.state_embed = seed_linear(obs_dim, cfg.state_embed)
        self.action_embed = seed_linear(act_dim, cfg.action_embed)
        self.net = MLP(cfg.latent_dim + cfg.state_embed + cfg.action_embed, cfg.state_decoder_hidden, obs_dim)

    def forward(self, m: Tensor, obs: Tensor, act: Tensor) -> Tensor:
        """[K, *, ·] -> ŝ' [K, *, O]."""
        return self.net(torch.cat([m, F.relu(self.state_embed(obs)), F.relu(self.action_embed(act))], -1))


class BeliefPolicy(nn.Module):
    """π(u | s, μ, log σ²) and V(s, μ, log σ²): shared tanh embeddings, separate actor and critic towers."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: VariBADConfig) -> None:
        super().__init__()
        self.state_embed = TanhMLP(obs_dim, (cfg.policy_embed,))
        self.latent_embed = TanhMLP(2 * cfg.latent_dim, (cfg.policy_embed,))
        self.actor = TanhMLP(2 * cfg.policy_embed, cfg.policy_hidden)
        self.pi = DiagGaussianHead(cfg.policy_hidden[-1], act_dim, cfg.init_std)
        self.critic = TanhMLP(2 * cfg.policy_embed, cfg.policy_hidden, 1)

    def forward(self, obs: Tensor, latent: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """obs [K, *, O], latent [K, *, 2Z] -> (mean [K, *, A], log_std [K, *, A], value [K, *])."""
        x = torch.cat([self.state_embed(obs), self.latent_embed(latent)], -1)
        mean, log_std = self.pi(self.actor(x))
        return mean, log_std, self.critic(x).squeeze(-1)


# ---- the ELBO ---------------------------------------------------------------------------------------


def gaussian_kl(mu_q: Tensor, logvar_q: Tensor, mu_p: Tensor, logvar_p: Tensor) -> Tensor:
    """KL(N(μ_q, σ_q²) ‖ N(μ_p, σ_p²)) for diagonal Gaussians, summed over the last dim."""
    return 0.5 * (
        logvar_p - logvar_q - 1.0 + (logvar_q - logvar_p).exp() + (mu_q - mu_p).pow(2) * (-logvar_p).exp()
    ).sum(-1)


def kl_to_previous(mu: Tensor, logvar: Tensor) -> Tensor:
    """KL(q_t ‖ q_{t−1}) for t = 0..T, with q_{−1} = N(0, I): [..., T + 1, Z] -> [..., T + 1]."""
    prev_mu = F.pad(mu[..., :-1, :], (0, 0, 1, 0))
    prev_logvar = F.pad(logvar[..., :-1, :], (0, 0, 1, 0))
    return gaussian_kl(mu, logvar, prev_mu, prev_logvar)


def subsample(valid: Tensor, k: int | None, generators: Sequence[torch.Generator]) -> tuple[Tensor, Tensor]:
    """Up to ``k`` indices per row, uniformly without replacement among the valid entries.

    ``valid`` [S, n, J] (1.0 / 0.0), seed s drawing from ``generators[s]``. Returns (index [S, n, k'] long,
    weight [S, n, k'] float) with k' = min(k, J); weight is 0.0 on filler picks in rows with fewer than k
    valid entries. ``k = None`` (or k ≥ J) takes every entry, weighted by ``valid``.
    """
    size = valid.shape[-1]
    if k is None or k >= size:
        return torch.arange(size, device=valid.device).expand(valid.shape), valid
    # valid entries outrank all others
    scores = seeds.rand(valid.shape[1:], generators, valid.device) + 2.0 * valid
    index = scores.topk(k, dim=-1).indices
    return index, valid.gather(-1, index)


def take(x: Tensor, index: Tensor) -> Tensor:
    """Steps ``index`` [S, n, k] of each sequence in ``x`` [S, n, J, *] -> [S, n, k, *]."""
    s, n = x.shape[:2]
    seed = torch.arange(s, device=x.device)[:, None, None]
    return x[seed, torch.arange(n, device=x.device)[None, :, None], index]


@dataclass(frozen=True)
class ELBOTerms:
    """The negative ELBO of a batch of trials per seed [K], by term; each a mean over trials of sums over (t, j)."""

    reward: Tensor  # Σ_t Σ_j (r̂(s_j, a_j, s'_j, m_t) − r_j)², m_t ~ q_t
    state: Tensor  # Σ_t Σ_j mean_dims (ŝ'(s_j, a_j, m_t) − s'_j)²
    kl: Tensor  # Σ_t KL(q_t ‖ q_{t−1}), summed over trials instead with kl_reduction="sum"

    def total(self, cfg: VariBADConfig) -> Tensor:
        return cfg.reward_loss_coef * self.reward + cfg.state_loss_coef * self.state + cfg.kl_weight * self.kl


# ---- the agent ---------------------------------------------------------------------------------------


class VariBADAgent:
    """Implements `metacard.core.protocols.OnPolicyAgent`; the belief is the encoder's posterior mean.

    With K seeds (`merge_seeds`, docs/seeds.md) the slots are seed-major and every network, normaliser,
    VAE buffer (one `TrialBuffer` per seed) and stream is each seed's own. Everything lives on
    ``device``, the training generators' (docs/device.md): the networks are initialised on the CPU (the
    same weights on every device) and moved there; so are the VAE buffers."""

    def __init__(self, cfg: VariBADConfig, obs_dim: int, act_dim: int, generator: torch.Generator) -> None:
        self.cfg = cfg
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.latent_dim = cfg.latent_dim
        self.data_spec = NO_REPLAY
        self.generators = [generator]
        """Training streams, one per seed (minibatches, VAE batches, ELBO subsamples and samples); acting
        uses ``reset``'s."""
        self.device = generator.device
        self.encoder = RecurrentEncoder(obs_dim, act_dim, cfg)
        self.reward_decoder = RewardDecoder(obs_dim, act_dim, cfg) if cfg.decode_reward else None
        self.state_decoder = StateDecoder(obs_dim, act_dim, cfg) if cfg.decode_state else None
        self.policy = BeliefPolicy(obs_dim, act_dim, cfg)
        for net in self._nets().values():  # initialised on the CPU above: the same weights on every device
            net.to(self.device)
        self.build_optimizers()
        self.obs_rms = RunningMeanStd(obs_dim, self.device)
        self.latent_rms = RunningMeanStd(2 * cfg.latent_dim, self.device)
        self.ret_rms = RunningMeanStd(1, self.device)
        self.buffers = [TrialBuffer(cfg.vae_buffer_trials, self.device)]
        self.recorder = RawActionRecorder()
        self.num_ppo_updates = 0
        """PPO updates done (the learning-rate annealing's k; pre-collection iterations do not count)."""
        self._precollected = False
        self.reset(1, torch.Generator(self.device).manual_seed(0))

    @property
    def num_seeds(self) -> int:
        return len(self.generators)

    def build_optimizers(self) -> None:
        cfg = self.cfg
        self.policy_optimizer = torch.optim.Adam(self.policy.parameters(), lr=cfg.ppo.lr, eps=cfg.ppo.adam_eps)
        self.vae_optimizer = torch.optim.Adam([*self.encoder.parameters(), *self._decoder_params()], lr=cfg.lr_vae)

    def merge_seeds(self, others: list[VariBADAgent]) -> VariBADAgent:
        """This agent and ``others`` (each one seed, built alike, untrained) as one agent of K seeds."""
        for name, net in self._nets().items():
            merge_modules([net, *(o._nets()[name] for o in others)])
        for name in ("obs_rms", "latent_rms", "ret_rms"):
            getattr(self, name).merge([getattr(o, name) for o in others])
        self.buffers = [b for a in (self, *others) for b in a.buffers]
        self.generators = [g for a in (self, *others) for g in a.generators]
        self.build_optimizers()
        self.reset(self.num_seeds, self.generators)
        return self

    def _decoder_params(self) -> list[nn.Parameter]:
        return [p for d in (self.reward_decoder, self.state_decoder) if d is not None for p in d.parameters()]

    def _nets(self) -> dict[str, nn.Module]:
        nets = {"encoder": self.encoder, "policy": self.policy}
        if self.reward_decoder is not None:
            nets["reward_decoder"] = self.reward_decoder
        if self.state_decoder is not None:
            nets["state_decoder"] = self.state_decoder
        return nets

    def policy_inputs(self, obs: Tensor, mu: Tensor, logvar: Tensor) -> tuple[Tensor, Tensor]:
        """Normalised state [K, *, O] and belief [K, *, 2Z] as the policy sees them."""
        latent = torch.cat([mu, logvar], -1)
        obs = self.obs_rms.normalize(obs) if self.cfg.normalize_obs else obs
        latent = self.latent_rms.normalize(latent) if self.cfg.normalize_latent else latent
        return obs, latent

    # ---- acting -------------------------------------------------------------------------------
    def reset(self, num_envs: int, generator: torch.Generator | Sequence[torch.Generator]) -> None:
        """New tasks: the encoder state is zeroed, so every slot's belief is the learned prior q_0."""
        self._act_rngs = acting_generators(generator, num_envs, self.num_seeds)
        k, e = self.num_seeds, num_envs // self.num_seeds
        self.h = torch.zeros(k, e, self.cfg.encoder_hidden, device=self.device)
        with torch.no_grad():
            self.mu, self.logvar = self.encoder.posterior(self.h)
        self.new_episode = torch.zeros(k, e, 1, device=self.device)
        self._pending: np.ndarray | None = None
        self.recorder.reset(num_envs)

    def act(self, obs: np.ndarray, deterministic: bool, active: np.ndarray | None = None) -> np.ndarray:
        with torch.no_grad():
            o = torch.as_tensor(obs, dtype=torch.float32, device=self.device).view(*self.h.shape[:2], -1)
            mean, log_std, _ = self.policy(*self.policy_inputs(o, self.mu, self.logvar))
            rngs = drawing_generators(self._act_rngs, active)
            self._pending, act = host_actions(sample_action(mean, log_std, deterministic, rngs))
        return act

    def observe(
        self, obs: np.ndarray, act: np.ndarray, rew: np.ndarray, next_obs: np.ndarray, active: np.ndarray
    ) -> None:
        """The belief update: one encoder step on (a_t, s_{t+1}, r_t) for the slots that stepped."""
        if self._pending is None:
            raise RuntimeError("observe() without a preceding act()")
        act_t, next_obs_t, rew_t, on = step_to_device(self.device, self.num_seeds, act, next_obs, rew, active)
        on = on > 0.5  # [K, E, 1]; torch.where, not boolean indexing, which would sync on CUDA
        with torch.no_grad():
            x = self.encoder.inputs(act_t, next_obs_t, rew_t, self.new_episode)
            self.h = torch.where(on, self.encoder.gru.step(x, self.h), self.h)
            self.mu, self.logvar = self.encoder.posterior(self.h)
        self.new_episode = self.new_episode.masked_fill(on, 0.0)
        self.recorder.record(self._pending, active)
        self._pending = None

    def end_episode(self, slots: np.ndarray, infer: bool) -> None:
        """The trial goes on: the belief is kept whatever ``infer`` says; the next transition carries d = 1."""
        mark_episode_start(self.new_episode, slots)

    def condition(self, slots: np.ndarray, context: TransitionBatch) -> None:
        """Replace the belief of ``slots`` by the posterior after encoding ``context`` [n, N, *] from the prior,
        each slot with its seed's encoder."""
        for k, positions, rows in slots_by_seed(slots, self.h.shape[1]):
            mine = slot_index(self.device, positions)
            act, next_obs, rew = (x[mine][None] for x in (context.act, context.next_obs, context.rew))
            with torch.no_grad():
                x = self.encoder.inputs(act, next_obs, rew, torch.zeros_like(rew), k)
                self.h[k, slot_index(self.device, rows)] = self.encoder.unroll(x, seed=k)[0, :, -1]
        mark_episode_start(self.new_episode, slots)
        with torch.no_grad():
            self.mu, self.logvar = self.encoder.posterior(self.h)

    def belief_mean(self) -> np.ndarray:
        return self.mu.flatten(0, 1).cpu().numpy().copy()

    def raw_actions(self) -> list[np.ndarray]:
        return self.recorder.per_slot()

    # ---- the VAE ------------------------------------------------------------------------------
    def vae_losses(self, trials: TrialBatch) -> ELBOTerms:
        """The ELBO terms of ``trials`` [K, n, L] (raw rewards) per seed, differentiable in the encoder and
        decoders."""
        cfg = self.cfg
        mu, logvar = self.encoder.posteriors(trials, cfg.tbptt_steps)  # [K, n, T + 1, Z]
        k, n = mu.shape[:2]
        elbo_index, elbo_weight = subsample(F.pad(trials.mask, (1, 0), value=1.0), cfg.subsample_elbos, self.generators)
        dec_index, dec_weight = subsample(trials.mask, cfg.subsample_decodes, self.generators)
        mu_t, logvar_t = take(mu, elbo_index), take(logvar, elbo_index)  # [K, n, Ke, Z]
        m = mu_t + (0.5 * logvar_t).exp() * seeds.randn(mu_t.shape[1:], self.generators, mu_t.dtype, mu_t.device)
        ke, kd = elbo_index.shape[-1], dec_index.shape[-1]

        def grid(x: Tensor) -> Tensor:  # [K, n, Kd, *] -> [K, n, Ke, Kd, *]: every m_t decodes every target
            return x.unsqueeze(2).expand(k, n, ke, *x.shape[2:])

        obs, act, next_obs = (grid(take(x, dec_index)) for x in (trials.obs, trials.act, trials.next_obs))
        m_grid = m.unsqueeze(3).expand(k, n, ke, kd, m.shape[-1])
        weight = elbo_weight.unsqueeze(3) * dec_weight.unsqueeze(2)  # [K, n, Ke, Kd]
        reward = state = mu.new_zeros(k)
        if self.reward_decoder is not None:
            err = (self.reward_decoder(m_grid, obs, act, next_obs) - grid(take(trials.rew, dec_index))).pow(2)
            reward = (weight * err).sum((2, 3)).mean(1)
        if self.state_decoder is not None:
            err = (self.state_decoder(m_grid, obs, act) - next_obs).pow(2).mean(-1)
            state = (weight * err).sum((2, 3)).mean(1)
        kl_per_trial = (take(kl_to_previous(mu, logvar), elbo_index) * elbo_weight).sum(-1)  # [K, n]
        kl = kl_per_trial.sum(-1) if cfg.kl_reduction == "sum" else kl_per_trial.mean(-1)
        return ELBOTerms(reward, state, kl)

    def vae_step(self) -> dict[str, Tensor]:
        n = self.cfg.vae_batch_trials
        batch = stack_trials([b.sample(n, g) for b, g in zip(self.buffers, self.generators, strict=True)])
        terms = self.vae_losses(batch)
        params = [*self.encoder.parameters(), *self._decoder_params()]
        self.vae_optimizer.zero_grad()
        terms.total(self.cfg).sum().backward(inputs=params)  # the seeds' sum: each gets its own gradient
        enc = clip_grad_norms(list(self.encoder.parameters()), self.cfg.vae_max_grad_norm)
        dec = clip_grad_norms(self._decoder_params(), self.cfg.vae_max_grad_norm)
        self.vae_optimizer.step()
        return {
            "vae/loss_reward": terms.reward.detach(),
            "vae/loss_state": terms.state.detach(),
            "vae/kl": terms.kl.detach(),
            "vae/grad_norm_encoder": enc,
            "vae/grad_norm_decoders": dec,
        }

    # ---- PPO ----------------------------------------------------------------------------------
    def learn(self, trials: TrialBatch, num_epochs: int, num_minibatches: int) -> dict[str, Tensor | float]:
        """PPO then VAE steps on ``trials`` [K, E, L] (on ``device``), each seed on its own; [K] tensor
        statistics (the buffer size, the learning rate: floats), nothing read back to the host once
        pre-collection is over."""
        for k, buffer in enumerate(self.buffers):
            buffer.add(trials.seed(k))
        stats: dict[str, Tensor | float] = {"vae/buffer_trials": float(len(self.buffers[0]))}
        if not self.precollected():
            return stats
        with torch.no_grad():  # the belief is an input: no policy gradient reaches the encoder
            mu, logvar = self.encoder.posteriors(trials)
            mu, logvar = mu[:, :, :-1], logvar[:, :, :-1]  # q_t is what the policy saw at step t
            obs, latent = self.policy_inputs(trials.obs, mu, logvar)
            mean, log_std, old_values = self.policy(obs, latent)
            old_log_prob = gaussian_log_prob(trials.raw_act, mean, log_std)
        data = prepare_trials(trials.rew, old_values, old_log_prob, trials.mask, self.ret_rms, self.cfg.ppo)

        def evaluate(index: Tensor) -> tuple[Tensor, Tensor, Tensor]:
            mean, log_std, values = self.policy(take_trials(obs, index), take_trials(latent, index))
            return (
                gaussian_log_prob(take_trials(trials.raw_act, index), mean, log_std),
                gaussian_entropy(log_std),
                values,
            )

        lr = learning_rate(self.cfg.ppo, self.num_ppo_updates)
        set_learning_rate(self.policy_optimizer, lr)  # the policy's only, as variBAD's lr_scheduler_policy
        self.num_ppo_updates += 1
        stats["lr"] = lr
        stats.update(
            ppo_update(
                evaluate,
                list(self.policy.parameters()),
                self.policy_optimizer,
                data,
                self.cfg.ppo,
                num_epochs,
                num_minibatches,
                self.generators,
            )
        )
        vae = [self.vae_step() for _ in range(self.cfg.num_vae_updates)]
        for key in vae[0] if vae else ():
            total = vae[0][key].double()
            for v in vae[1:]:  # summed in float64, in order: what np.mean of the floats gave before
                total = total + v[key].double()
            stats[key] = total / len(vae)
        if self.cfg.normalize_obs:  # statistics move after the update: collection and PPO saw the same ones
            self.obs_rms.update(trials.obs, trials.mask)
        if self.cfg.normalize_latent:
            self.latent_rms.update(torch.cat([mu, logvar], -1), trials.mask)
        stats["policy_std"] = self.policy.pi.log_std.detach().exp().mean(-1)
        stats["belief_logvar_mean"] = masked_mean(logvar.mean(-1), trials.mask)
        return stats

    def precollected(self) -> bool:
        """Whether every seed's VAE buffer holds ``precollect_frames`` steps. Seeds step together, so PPO
        starts when the last seed gets there (the same iteration unless episodes end early). Read from the
        device until it is true, then remembered (a resumed agent reads once more)."""
        if not self._precollected:
            need = self.cfg.precollect_frames
            self._precollected = need == 0 or int(torch.stack([b.frames_added for b in self.buffers]).min()) >= need
        return self._precollected

    def update(self, batch: TrainBatch) -> dict[str, Tensor | float]:
        raise TypeError(
            "variBAD learns from whole trials: use learn(TrialBatch, ...) (harness.training.onpolicy.OnPolicyTrainer)"
        )

    # ---- checkpointing ------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "nets": {k: m.state_dict() for k, m in self._nets().items()},
            "optimizers": {"policy": self.policy_optimizer.state_dict(), "vae": self.vae_optimizer.state_dict()},
            "normalizers": {
                "obs": self.obs_rms.state_dict(),
                "latent": self.latent_rms.state_dict(),
                "ret": self.ret_rms.state_dict(),
            },
            "buffer": stack_buffer_states(self.buffers),
            "generators": [g.get_state() for g in self.generators],
            "num_ppo_updates": self.num_ppo_updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Accepts CPU tensors (checkpoints load onto the CPU): each goes to the agent's device."""
        for k, m in self._nets().items():
            m.load_state_dict(state["nets"][k])
        self.policy_optimizer.load_state_dict(state["optimizers"]["policy"])
        self.vae_optimizer.load_state_dict(state["optimizers"]["vae"])
        self.obs_rms.load_state_dict(state["normalizers"]["obs"])
        self.latent_rms.load_state_dict(state["normalizers"]["latent"])
        self.ret_rms.load_state_dict(state["normalizers"]["ret"])
        load_buffer_states(self.buffers, state["buffer"])
        self._precollected = False
        restore_generators(self.generators, state["generators"])
        self.num_ppo_updates = int(state.get("num_ppo_updates", 0))


def decode_state_for_dynamics(cfg: VariBADConfig, changes: TaskChanges) -> VariBADConfig:
    """Where dynamics change, the belief must also explain s': add the state decoder (variBAD walker)."""
    return cfg if changes == "reward" else dataclasses.replace(cfg, decode_state=True)


VARIBAD_BUDGETS = {
    "smoke": {
        "encoder_hidden": 16,
        "state_embed": 8,
        "action_embed": 4,
        "reward_embed": 4,
        "policy_hidden": (16, 16),
        "policy_embed": 16,
        "reward_decoder_hidden": (16,),
        "state_decoder_hidden": (16,),
        "vae_buffer_trials": 100,
        "subsample_elbos": 16,
        "subsample_decodes": 16,
        "precollect_frames": 0,
    },
    "small": {
        "encoder_hidden": 64,
        "policy_hidden": (64, 64),
        "policy_embed": 32,
        "vae_buffer_trials": 1000,
        "num_vae_updates": 4,
        "precollect_frames": 0,
    },
    "paper": {},
}
"""Widths and VAE budget per budget; the paper budget keeps variBAD cheetah-dir's values."""


METHOD = MethodSpec(
    name="varibad",
    config_cls=VariBADConfig,
    build=VariBADAgent,
    family="on-policy",
    budget_overrides=VARIBAD_BUDGETS,
    for_task_family=decode_state_for_dynamics,
)
