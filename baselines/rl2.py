"""RL² (Duan et al. 2016; Wang et al. 2016): a recurrent policy trained by PPO on whole trials.

References (../shared/reference/algorithms.md §4, docs/methods/rl2.md): the GRU reads
(s_t, a_{t−1}, r_{t−1}, d_t) with d_t = 1 on the first step of the 2nd, 3rd, ... episode of a
trial; the hidden state is zeroed only when the task changes (``reset``) and carried across the
episodes of a trial; the trial is one long episode for GAE (garage ``RL2``). Networks follow the
RL² configs of variBAD's repository: separate ReLU embeddings of state (32), action (16) and
reward (16), a 128-unit GRU, and the RL loss backpropagated through the GRU (end to end).

The policy is a diagonal Gaussian with a state-independent log-std; the env receives
clip(u, −1, 1) and PPO's ratios use the density of the unclipped sample u.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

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
    ppo_update,
    prepare_trials,
    previous_step,
    sample_action,
    set_learning_rate,
    slot_index,
    step_to_device,
    take_trials,
)
from baselines.recurrent import DiagGaussianHead, RunningMeanStd, SeedGRU, TanhMLP, seed_linear
from metacard.core.config import check
from metacard.core.device import restore_generators
from metacard.core.method import MethodSpec
from metacard.core.protocols import NO_REPLAY, TrialBatch
from metacard.core.seeds import acting_generators, merge_modules, slots_by_seed
from metacard.core.types import TrainBatch, TransitionBatch


@dataclass(frozen=True)
class RL2Config:
    ppo: PPOConfig = field(default_factory=PPOConfig)
    """variBAD-repo RL², cheetah-dir: lr 7e-4, clip 0.1, γ 0.97, λ 0.9, entropy 0.01, grad clip 0.5."""
    hidden_size: int = 128
    """GRU width; the hidden state is the agent's belief (``latent_dim``)."""
    state_embed: int = 32
    """ReLU embedding of (normalised s_t, d_t)."""
    action_embed: int = 16
    """ReLU embedding of a_{t−1}."""
    reward_embed: int = 16
    """ReLU embedding of r_{t−1} (raw reward)."""
    head_hidden: tuple[int, ...] = (128,)
    """tanh layers of the actor and of the critic on top of the GRU output (variBAD-repo RL²: [128])."""
    init_std: float = 1.0
    """Initial policy std (variBAD: 1.0)."""
    normalize_obs: bool = True
    """Standardise s_t with running statistics before the embedding (variBAD norm_state_for_policy)."""

    def __post_init__(self) -> None:
        for name in ("hidden_size", "state_embed", "action_embed", "reward_embed"):
            check(getattr(self, name) >= 1, f"{name} must be >= 1, got {getattr(self, name)}")
        check(all(h >= 1 for h in self.head_hidden), f"head_hidden must be positive widths, got {self.head_hidden}")
        check(self.init_std > 0, f"init_std must be > 0, got {self.init_std}")


class RL2Net(nn.Module):
    """GRU over embedded (s_t ⊕ d_t, a_{t−1}, r_{t−1}); actor and critic heads on its output h_t.
    Every layer has a leading seed axis (`baselines.recurrent`): inputs [K, *, ·], ``seed`` picks one."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: RL2Config) -> None:
        super().__init__()
        self.state_embed = seed_linear(obs_dim + 1, cfg.state_embed)
        self.action_embed = seed_linear(act_dim, cfg.action_embed)
        self.reward_embed = seed_linear(1, cfg.reward_embed)
        self.gru = SeedGRU(cfg.state_embed + cfg.action_embed + cfg.reward_embed, cfg.hidden_size)
        self.actor = TanhMLP(cfg.hidden_size, cfg.head_hidden)
        self.pi = DiagGaussianHead(cfg.head_hidden[-1], act_dim, cfg.init_std)
        self.critic = TanhMLP(cfg.hidden_size, cfg.head_hidden, 1)

    def inputs(
        self, obs: Tensor, new_episode: Tensor, prev_act: Tensor, prev_rew: Tensor, seed: int | None = None
    ) -> Tensor:
        """[K, *, O], [K, *, 1], [K, *, A], [K, *, 1] -> GRU input [K, *, I]."""
        return torch.cat(
            [
                F.relu(self.state_embed(torch.cat([obs, new_episode], -1), seed)),
                F.relu(self.action_embed(prev_act, seed)),
                F.relu(self.reward_embed(prev_rew, seed)),
            ],
            -1,
        )

    def heads(self, h: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """h [K, *, H] -> (mean [K, *, A], log_std [K, *, A], value [K, *])."""
        mean, log_std = self.pi(self.actor(h))
        return mean, log_std, self.critic(h).squeeze(-1)


class RL2Agent:
    """Implements `metacard.core.protocols.OnPolicyAgent`; the belief is the GRU state.

    With K seeds (`merge_seeds`, docs/seeds.md) the slots are seed-major (slot ``k * E + e`` is slot e
    of seed k): one batched GRU step acts for all of them, with seed k's networks, normalisers and
    acting generator. Everything lives on ``device``, the training generators' (docs/device.md): the
    network is initialised on the CPU (the same weights on every device) and moved there."""

    def __init__(self, cfg: RL2Config, obs_dim: int, act_dim: int, generator: torch.Generator) -> None:
        self.cfg = cfg
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.latent_dim = cfg.hidden_size
        self.data_spec = NO_REPLAY
        self.generators = [generator]
        """Training streams, one per seed (minibatch shuffling); acting draws come from ``reset``'s."""
        self.device = generator.device
        self.net = RL2Net(obs_dim, act_dim, cfg).to(self.device)
        self.obs_rms = RunningMeanStd(obs_dim, self.device)
        self.ret_rms = RunningMeanStd(1, self.device)
        self.build_optimizers()
        self.recorder = RawActionRecorder()
        self.num_ppo_updates = 0
        """PPO updates done (the learning-rate annealing's k)."""
        self.reset(1, torch.Generator(self.device).manual_seed(0))

    @property
    def num_seeds(self) -> int:
        return len(self.generators)

    def build_optimizers(self) -> None:
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=self.cfg.ppo.lr, eps=self.cfg.ppo.adam_eps)

    def merge_seeds(self, others: list[RL2Agent]) -> RL2Agent:
        """This agent and ``others`` (each one seed, built alike, untrained) as one agent of K seeds."""
        merge_modules([self.net, *(o.net for o in others)])
        self.obs_rms.merge([o.obs_rms for o in others])
        self.ret_rms.merge([o.ret_rms for o in others])
        self.generators = [g for a in (self, *others) for g in a.generators]
        self.build_optimizers()
        return self

    # ---- acting -------------------------------------------------------------------------------
    def _norm_obs(self, obs: Tensor, seed: int | None = None) -> Tensor:
        return self.obs_rms.normalize(obs, seed=seed) if self.cfg.normalize_obs else obs

    def reset(self, num_envs: int, generator: torch.Generator | Sequence[torch.Generator]) -> None:
        """A new task in every slot: a new trial, so the GRU state and previous-step inputs are zeroed."""
        self._act_rngs = acting_generators(generator, num_envs, self.num_seeds)
        k, e = self.num_seeds, num_envs // self.num_seeds
        self.h = torch.zeros(k, e, self.cfg.hidden_size, device=self.device)
        self.prev_act = torch.zeros(k, e, self.act_dim, device=self.device)
        self.prev_rew = torch.zeros(k, e, 1, device=self.device)
        self.new_episode = torch.zeros(k, e, 1, device=self.device)
        self._pending: tuple[Tensor, np.ndarray] | None = None
        self.recorder.reset(num_envs)

    def act(self, obs: np.ndarray, deterministic: bool, active: np.ndarray | None = None) -> np.ndarray:
        with torch.no_grad():
            o = torch.as_tensor(obs, dtype=torch.float32, device=self.device).view(*self.h.shape[:2], -1)
            x = self.net.inputs(self._norm_obs(o), self.new_episode, self.prev_act, self.prev_rew)
            h = self.net.gru.step(x, self.h)
            mean, log_std, _ = self.net.heads(h)
            rngs = drawing_generators(self._act_rngs, active)
            raw, act = host_actions(sample_action(mean, log_std, deterministic, rngs))
        self._pending = (h, raw)  # committed by ``observe`` for the slots that really stepped
        return act

    def observe(
        self, obs: np.ndarray, act: np.ndarray, rew: np.ndarray, next_obs: np.ndarray, active: np.ndarray
    ) -> None:
        if self._pending is None:
            raise RuntimeError("observe() without a preceding act()")
        h, u = self._pending
        self._pending = None
        act_t, rew_t, on = step_to_device(self.device, self.num_seeds, act, rew, active)  # one copy for all slots
        on = on > 0.5  # [K, E, 1]; torch.where, not boolean indexing, which would sync on CUDA
        self.h = torch.where(on, h, self.h)
        self.prev_act = torch.where(on, act_t, self.prev_act)
        self.prev_rew = torch.where(on, rew_t, self.prev_rew)
        self.new_episode = self.new_episode.masked_fill(on, 0.0)
        self.recorder.record(u, active)

    def end_episode(self, slots: np.ndarray, infer: bool) -> None:
        """The trial goes on: the GRU state is kept whatever ``infer`` says; the next input carries d = 1."""
        mark_episode_start(self.new_episode, slots)

    def condition(self, slots: np.ndarray, context: TransitionBatch) -> None:
        """Replace the state of ``slots`` by the GRU state after reading ``context`` [n, N, *] as one episode,
        each slot with its seed's networks."""
        for k, positions, seed_rows in slots_by_seed(slots, self.h.shape[1]):
            mine = slot_index(self.device, positions)
            obs, act, rew = (x[mine][None] for x in (context.obs, context.act, context.rew))  # [1, n, N, *]
            with torch.no_grad():
                prev_act = F.pad(act[:, :, :-1], (0, 0, 1, 0))
                prev_rew = F.pad(rew[:, :, :-1], (0, 0, 1, 0))
                x = self.net.inputs(self._norm_obs(obs, k), torch.zeros_like(rew), prev_act, prev_rew, k)
                h_last = self.net.gru.unroll(x, seed=k)[1][0]
            rows = slot_index(self.device, seed_rows)
            self.h[k, rows] = h_last
            self.prev_act[k, rows] = act[0, :, -1]
            self.prev_rew[k, rows] = rew[0, :, -1]
            self.new_episode[k, rows] = 1.0

    def belief_mean(self) -> np.ndarray:
        return self.h.flatten(0, 1).cpu().numpy().copy()

    def raw_actions(self) -> list[np.ndarray]:
        return self.recorder.per_slot()

    # ---- learning -----------------------------------------------------------------------------
    def sequence_inputs(self, trials: TrialBatch) -> Tensor:
        """GRU inputs of whole trials [K, E, L, I], exactly as ``act`` built them step by step."""
        prev_act, prev_rew, new_episode = previous_step(trials)
        return self.net.inputs(self._norm_obs(trials.obs), new_episode, prev_act, prev_rew)

    def policy_terms(self, x: Tensor, raw_act: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """(log π(u_t | h_t), entropy, V(h_t)), each [K, n, L], with gradients through the GRU."""
        mean, log_std, value = self.net.heads(self.net.gru.unroll(x)[0])
        return gaussian_log_prob(raw_act, mean, log_std), gaussian_entropy(log_std), value

    def learn(self, trials: TrialBatch, num_epochs: int, num_minibatches: int) -> dict[str, Tensor | float]:
        """PPO on ``trials`` [K, E, L] (on ``device``), each seed on its own; [K] tensor statistics, nothing
        read back to the host."""
        with torch.no_grad():  # the behaviour policy: the parameters that collected the trials
            old_log_prob, _, old_values = self.policy_terms(self.sequence_inputs(trials), trials.raw_act)
        data = prepare_trials(trials.rew, old_values, old_log_prob, trials.mask, self.ret_rms, self.cfg.ppo)

        def evaluate(index: Tensor) -> tuple[Tensor, Tensor, Tensor]:
            # recompute the embeddings with the graph: PPO trains embeddings, GRU and heads end to end
            return self.policy_terms(self.sequence_inputs(trials.take(index)), take_trials(trials.raw_act, index))

        lr = learning_rate(self.cfg.ppo, self.num_ppo_updates)
        set_learning_rate(self.optimizer, lr)  # one optimiser: embeddings, GRU and heads anneal together
        stats: dict[str, Tensor | float] = {}
        stats |= ppo_update(
            evaluate,
            list(self.net.parameters()),
            self.optimizer,
            data,
            self.cfg.ppo,
            num_epochs,
            num_minibatches,
            self.generators,
        )
        # observation statistics move only after the update, so collection and the PPO ratios saw the same ones
        if self.cfg.normalize_obs:
            self.obs_rms.update(trials.obs, trials.mask)
        self.num_ppo_updates += 1
        stats["policy_std"] = self.net.pi.log_std.detach().exp().mean(-1)
        stats["lr"] = lr
        return stats

    def update(self, batch: TrainBatch) -> dict[str, Tensor | float]:
        raise TypeError(
            "RL² learns from whole trials: use learn(TrialBatch, ...) (harness.training.onpolicy.OnPolicyTrainer)"
        )

    # ---- checkpointing ------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "nets": {"net": self.net.state_dict()},
            "optimizers": {"net": self.optimizer.state_dict()},
            "normalizers": {"obs": self.obs_rms.state_dict(), "ret": self.ret_rms.state_dict()},
            "generators": [g.get_state() for g in self.generators],
            "num_ppo_updates": self.num_ppo_updates,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Accepts CPU tensors (checkpoints load onto the CPU): each goes to the agent's device."""
        self.num_ppo_updates = int(state.get("num_ppo_updates", 0))
        self.net.load_state_dict(state["nets"]["net"])
        self.optimizer.load_state_dict(state["optimizers"]["net"])
        self.obs_rms.load_state_dict(state["normalizers"]["obs"])
        self.ret_rms.load_state_dict(state["normalizers"]["ret"])
        restore_generators(self.generators, state["generators"])


RL2_BUDGETS = {
    "smoke": {"hidden_size": 16, "state_embed": 8, "action_embed": 4, "reward_embed": 4, "head_hidden": (16,)},
    "small": {"hidden_size": 64, "head_hidden": (64,)},
    "paper": {},
}
"""Widths per budget; the paper budget keeps variBAD-repo RL²'s (GRU 128, embeddings 32/16/16, heads [128])."""


METHOD = MethodSpec(
    name="rl2",
    config_cls=RL2Config,
    build=RL2Agent,
    family="on-policy",
    budget_overrides=RL2_BUDGETS,
)
