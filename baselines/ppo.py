"""The PPO core shared by RL² and variBAD: GAE, the clipped losses, one update routine, and the
acting pieces both recurrent agents need (sampling, trial inputs); their networks and running
normalisers are in `baselines.recurrent`.

References (../shared/reference/algorithms.md §3.5, §4): variBAD's ``algorithms/ppo.py`` (clipped
surrogate; Huber value loss clipped to the same range, halved, times the value coefficient;
entropy bonus; advantages normalised over the whole batch; gradient-norm clip 0.5) and its GAE
with "proper time limits" (a time-limit cut bootstraps, a true terminal does not).

Shapes: K seeds (docs/seeds.md) of B sequences (trials) of T steps; per-step scalars are [K, B, T],
vectors [K, B, T, *]. Trials are zero-padded to the longest one; ``mask`` is 1.0 on real steps. The
math (`gae`, `ppo_losses`, `normalize`, ...) reduces over the last two dims, so it is the same for any
leading dims: [K, B, T] gives one value per seed [K], and no statistic mixes two seeds.

Device (docs/device.md): everything here works on its inputs' device and reads nothing back to
the host; the statistics of an update are [K] tensors, one value per seed. Nothing in an update has a data-dependent
shape: the running statistics weight samples by the mask instead of selecting them.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from baselines.recurrent import RunningMeanStd, clip_grad_norms
from metacard.core import seeds
from metacard.core.config import check
from metacard.core.protocols import TrialBatch


@dataclass(frozen=True)
class PPOConfig:
    lr: float = 7e-4
    """Adam learning rate of the networks PPO trains (variBAD and its RL², cheetah-dir: 7e-4)."""
    adam_eps: float = 1e-8
    clip: float = 0.1
    """ε: the surrogate ratio is clipped to [1 − ε, 1 + ε]; also the value-clipping range (variBAD: 0.1)."""
    value_loss: Literal["huber", "mse"] = "huber"
    """Per-step value error: smooth-L1 as in variBAD, or squared error."""
    clip_value: bool = True
    """Also penalise V_old + clip(V − V_old, ±ε) and take the larger loss (variBAD, OpenAI baselines)."""
    value_coef: float = 0.5
    entropy_coef: float = 0.01
    max_grad_norm: float = 0.5
    """Gradient-norm clip over all parameters PPO steps."""
    discount: float = 0.97
    """γ (variBAD MuJoCo: 0.97)."""
    gae_lambda: float = 0.9
    """λ of GAE (variBAD: 0.9)."""
    normalize_advantages: bool = True
    """Standardise advantages over the whole batch of trials (masked), once per update."""
    normalize_rewards: bool = True
    """Divide rewards (for PPO only) by the running std of the per-trial discounted return (VecNormalize)."""
    reward_clip: float = 10.0
    """Normalised rewards are clipped to ±this (VecNormalize's default)."""
    lr_anneal_updates: int | None = None
    """Decay the learning rate linearly to 0 over this many PPO updates, lr_k = lr · (1 − k / this)
    for update k = 0, 1, … (variBAD's ``policy_anneal_lr``, a LambdaLR stepped once per update);
    None keeps it constant. The paper budget sets it to the schedule's iterations where the reference anneals."""

    def __post_init__(self) -> None:
        check(0 < self.lr < 1, f"ppo.lr must be in (0, 1), got {self.lr}")
        check(self.adam_eps > 0, f"ppo.adam_eps must be > 0, got {self.adam_eps}")
        check(0 < self.clip < 1, f"ppo.clip must be in (0, 1), got {self.clip}")
        check(self.value_loss in ("huber", "mse"), f"ppo.value_loss must be huber or mse, got {self.value_loss!r}")
        check(self.value_coef >= 0, f"ppo.value_coef must be >= 0, got {self.value_coef}")
        check(self.entropy_coef >= 0, f"ppo.entropy_coef must be >= 0, got {self.entropy_coef}")
        check(self.max_grad_norm > 0, f"ppo.max_grad_norm must be > 0, got {self.max_grad_norm}")
        check(0 <= self.discount <= 1, f"ppo.discount must be in [0, 1], got {self.discount}")
        check(0 <= self.gae_lambda <= 1, f"ppo.gae_lambda must be in [0, 1], got {self.gae_lambda}")
        check(self.reward_clip > 0, f"ppo.reward_clip must be > 0, got {self.reward_clip}")
        n = self.lr_anneal_updates
        check(n is None or n >= 1, f"ppo.lr_anneal_updates must be None or >= 1, got {n}")


def learning_rate(cfg: PPOConfig, num_updates_done: int) -> float:
    """The Adam learning rate of PPO update ``num_updates_done`` (0-based): constant, or linearly annealed."""
    if cfg.lr_anneal_updates is None:
        return cfg.lr
    return cfg.lr * max(0.0, 1.0 - num_updates_done / cfg.lr_anneal_updates)


def set_learning_rate(optimizer: torch.optim.Optimizer, lr: float) -> None:
    for group in optimizer.param_groups:
        group["lr"] = lr


# ---- the math ---------------------------------------------------------------------------------


def masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``x`` [..., B, T] over the entries where ``mask`` (same shape) is 1: [...]."""
    return (x * mask).sum((-2, -1)) / mask.sum((-2, -1)).clamp_min(1.0)


def _per_trial_dims(x: Tensor) -> Tensor:
    """A [...] statistic broadcastable against [..., B, T]."""
    return x[..., None, None]


@dataclass(frozen=True)
class Advantages:
    advantages: Tensor  # [..., B, T] GAE(γ, λ)
    returns: Tensor  # [..., B, T] value targets: advantages + values (the λ-returns)


def gae(
    rewards: Tensor,
    values: Tensor,
    terminated: Tensor,
    truncated: Tensor,
    bootstrap: Tensor,
    discount: float,
    gae_lambda: float,
) -> Advantages:
    """Generalised advantage estimation (Schulman et al. 2016, Eq. 16) on [..., B, T] sequences.

    The value of the state after step t is taken as
      * 0 where ``terminated[t]`` (s_{t+1} is a true terminal state: nothing to bootstrap);
      * ``bootstrap[t]`` = V(s_{t+1}) where ``truncated[t]`` (a time limit cut the episode) and at
        the last step t = T − 1 (the sequence itself was cut);
      * ``values[t + 1]`` otherwise (the next step of the same sequence).
    The λ-trace stops at every terminated or truncated step, so no advantage leaks across an
    episode boundary. Termination wins where both flags are set.
    """
    term, trunc = terminated.bool(), truncated.bool() & ~terminated.bool()
    next_values = torch.cat([values[..., 1:], bootstrap[..., -1:]], dim=-1)
    next_values = torch.where(trunc, bootstrap, next_values)
    next_values = torch.where(term, torch.zeros_like(next_values), next_values)
    deltas = rewards + discount * next_values - values
    carry = discount * gae_lambda * (~(term | trunc)).to(rewards.dtype)
    advantages = torch.zeros_like(rewards)
    running = torch.zeros_like(rewards[..., 0])
    for t in reversed(range(rewards.shape[-1])):  # a reverse scan, once per update (not per epoch)
        running = deltas[..., t] + carry[..., t] * running
        advantages[..., t] = running
    return Advantages(advantages, advantages + values)


@dataclass(frozen=True)
class PPOLosses:
    policy: Tensor  # −E[min(ρ·Â, clip(ρ, 1 − ε, 1 + ε)·Â)], ρ = π(u|h) / π_old(u|h)
    value: Tensor  # ½·E[max(ℓ(V, R), ℓ(V_old + clip(V − V_old, ±ε), R))] (no max without clip_value)
    entropy: Tensor  # E[H(π(·|h))]
    approx_kl: Tensor  # E[(ρ − 1) − log ρ], an unbiased estimate of KL(π_old ‖ π)
    clip_fraction: Tensor  # fraction of steps with |ρ − 1| > ε

    def total(self, cfg: PPOConfig) -> Tensor:
        return self.policy + cfg.value_coef * self.value - cfg.entropy_coef * self.entropy


def ppo_losses(
    log_prob: Tensor,
    old_log_prob: Tensor,
    advantages: Tensor,
    values: Tensor,
    old_values: Tensor,
    returns: Tensor,
    entropy: Tensor,
    mask: Tensor,
    cfg: PPOConfig,
) -> PPOLosses:
    """The PPO-clip terms (Schulman et al. 2017, Eq. 7 and 9), masked means over the [..., B, T] steps: [...]."""
    log_ratio = log_prob - old_log_prob
    ratio = log_ratio.exp()
    surrogate = torch.min(ratio * advantages, ratio.clamp(1.0 - cfg.clip, 1.0 + cfg.clip) * advantages)
    err = F.smooth_l1_loss if cfg.value_loss == "huber" else F.mse_loss
    value_err = err(values, returns, reduction="none")
    if cfg.clip_value:
        clipped = old_values + (values - old_values).clamp(-cfg.clip, cfg.clip)
        value_err = torch.max(value_err, err(clipped, returns, reduction="none"))
    with torch.no_grad():
        approx_kl = masked_mean((ratio - 1.0) - log_ratio, mask)
        clip_fraction = masked_mean(((ratio - 1.0).abs() > cfg.clip).to(ratio.dtype), mask)
    return PPOLosses(
        policy=-masked_mean(surrogate, mask),
        value=0.5 * masked_mean(value_err, mask),
        entropy=masked_mean(entropy, mask),
        approx_kl=approx_kl,
        clip_fraction=clip_fraction,
    )


def normalize(x: Tensor, mask: Tensor) -> Tensor:
    """Standardise ``x`` with the mean and std of its masked entries (padding stays whatever it was × 1/std)."""
    mean = _per_trial_dims(masked_mean(x, mask))
    var = _per_trial_dims(masked_mean((x - mean).pow(2), mask))
    return (x - mean) / (var.sqrt() + 1e-8)


def explained_variance(values: Tensor, returns: Tensor, mask: Tensor) -> Tensor:
    """1 − Var(R − V) / Var(R) over real steps ([...] of [..., B, T]); 1 is a perfect critic, ≤ 0 no better
    than a constant, NaN where the returns do not vary."""
    var_r = masked_mean((returns - _per_trial_dims(masked_mean(returns, mask))).pow(2), mask)
    res = returns - values
    var_res = masked_mean((res - _per_trial_dims(masked_mean(res, mask))).pow(2), mask)
    return torch.where(var_r > 0, 1.0 - var_res / var_r, torch.full_like(var_r, float("nan")))


def scale_rewards(rewards: Tensor, mask: Tensor, rms: RunningMeanStd, cfg: PPOConfig) -> Tensor:
    """VecNormalize-style reward scaling for PPO, per seed: update seed k's running variance of the
    discounted return ret_t = γ·ret_{t−1} + r_t (zero at each trial start) with its real steps, then
    return r / std(ret), clipped. ``rewards``, ``mask`` [K, B, T]."""
    if not cfg.normalize_rewards:
        return rewards
    ret = torch.zeros_like(rewards[..., 0])
    rets = torch.zeros_like(rewards)
    for t in range(rewards.shape[-1]):  # a forward scan, once per update
        ret = cfg.discount * ret + rewards[..., t]
        rets[..., t] = ret
    rms.update(rets[..., None], mask)
    scale = (rms.var[:, 0] + 1e-8).sqrt().to(rewards.dtype)  # [K] tensors, not floats: no sync
    return (rewards / _per_trial_dims(scale)).clamp(-cfg.reward_clip, cfg.reward_clip)


# ---- trials as sequences --------------------------------------------------------------------------


def trial_last_step(mask: Tensor) -> Tensor:
    """[..., B, T] 1.0 at the last real step of each trial."""
    after = F.pad(mask[..., 1:], (0, 1))
    return mask * (1.0 - after)


def previous_step(trials: TrialBatch) -> tuple[Tensor, Tensor, Tensor]:
    """What a recurrent agent knows at step t besides s_t: (a_{t−1} [..., T, A], r_{t−1} [..., T, 1],
    new_episode_t [..., T, 1]), zero at t = 0; new_episode_t = 1 where step t opens the 2nd, 3rd, ...
    episode of the trial (the previous step ended an episode)."""
    prev_act = F.pad(trials.act[..., :-1, :], (0, 0, 1, 0))
    prev_rew = F.pad(trials.rew[..., :-1], (1, 0)).unsqueeze(-1)
    new_episode = F.pad(trials.episode_end[..., :-1], (1, 0)).unsqueeze(-1)
    return prev_act, prev_rew, new_episode


@dataclass(frozen=True)
class PPOData:
    """Everything one PPO update needs besides the networks: all [K, B, T]."""

    old_log_prob: Tensor
    old_values: Tensor
    advantages: Tensor
    returns: Tensor
    mask: Tensor


def prepare_trials(
    rewards: Tensor,
    values: Tensor,
    old_log_prob: Tensor,
    mask: Tensor,
    rms: RunningMeanStd,
    cfg: PPOConfig,
) -> PPOData:
    """Advantages and value targets for whole trials, each one long episode of the BAMDP.

    Episode boundaries inside a trial are not boundaries for GAE (RL², garage
    ``_concatenate_episodes``; variBAD's ``done`` is the BAMDP's): returns and advantages flow
    across them. The trial's last step is terminal: the meta-objective is the return of a
    fixed number of episodes, nothing follows it. Every input is [K, B, T]; each seed is its own.
    """
    scaled = scale_rewards(rewards, mask, rms, cfg) * mask
    values = values * mask
    end = trial_last_step(mask)
    adv = gae(scaled, values, end, torch.zeros_like(end), torch.zeros_like(values), cfg.discount, cfg.gae_lambda)
    advantages = normalize(adv.advantages, mask) if cfg.normalize_advantages else adv.advantages
    return PPOData(old_log_prob, values, advantages * mask, adv.returns * mask, mask)


Evaluate = Callable[[Tensor], tuple[Tensor, Tensor, Tensor]]
"""Trial indices [K, n] (seed k's trials ``index[k]``) -> (log π(u_t | ·), entropy, V), each [K, n, T], under
the current parameters."""


def take_trials(x: Tensor, index: Tensor) -> Tensor:
    """Seed k's trials ``index[k]``: x [K, B, *], index [K, n] -> [K, n, *]."""
    return x[torch.arange(x.shape[0], device=x.device)[:, None], index]


def ppo_update(
    evaluate: Evaluate,
    params: list[nn.Parameter],
    optimizer: torch.optim.Optimizer,
    data: PPOData,
    cfg: PPOConfig,
    num_epochs: int,
    num_minibatches: int,
    generators: Sequence[torch.Generator],
) -> dict[str, Tensor]:
    """``num_epochs`` passes over the trials in ``num_minibatches`` shuffled minibatches of whole
    trials (recurrent PPO keeps sequences intact); one Adam step per minibatch on ``params`` only.

    Seeds step together and stay apart: seed k shuffles with ``generators[k]``, its loss is its own
    (the sum over seeds is what is differentiated, so each gets its own gradient) and its gradients
    are clipped on their own norm (`clip_grad_norms`). ``params`` are [K, ...] (`baselines.recurrent`).

    Returns the means over the minibatch steps as [K] tensors, with no host sync (docs/device.md); they
    are summed in float64, which is exactly what summing Python floats did before."""
    num_trials = data.mask.shape[1]
    check(1 <= num_minibatches <= num_trials, f"{num_minibatches} minibatches for {num_trials} trials")
    sums: dict[str, Tensor] = {}
    steps = 0
    for _ in range(num_epochs):
        order = torch.stack([torch.randperm(num_trials, generator=g, device=g.device) for g in generators])
        for index in order.chunk(num_minibatches, dim=1):
            log_prob, entropy, values = evaluate(index)
            losses = ppo_losses(
                log_prob,
                take_trials(data.old_log_prob, index),
                take_trials(data.advantages, index),
                values,
                take_trials(data.old_values, index),
                take_trials(data.returns, index),
                entropy,
                take_trials(data.mask, index),
                cfg,
            )
            optimizer.zero_grad()
            losses.total(cfg).sum().backward(inputs=params)  # only the networks PPO owns receive gradients
            grad_norm = clip_grad_norms(params, cfg.max_grad_norm)
            optimizer.step()
            step = {
                "loss/policy": losses.policy,
                "loss/value": losses.value,
                "entropy": losses.entropy,
                "approx_kl": losses.approx_kl,
                "clip_fraction": losses.clip_fraction,
                "grad_norm": grad_norm,
            }
            for k, v in step.items():
                v = v.detach().double()
                sums[k] = sums[k] + v if k in sums else v
            steps += 1
    out = {k: v / max(steps, 1) for k, v in sums.items()}
    out["explained_variance"] = explained_variance(data.old_values, data.returns, data.mask)
    return out


# ---- acting pieces ----------------------------------------------------------------------------


def gaussian_log_prob(u: Tensor, mean: Tensor, log_std: Tensor) -> Tensor:
    """log N(u; mean, σ²) summed over the action dim: [..., A] -> [...]."""
    return (-0.5 * ((u - mean) / log_std.exp()).pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


def gaussian_entropy(log_std: Tensor) -> Tensor:
    """Entropy of N(·, σ²) summed over the action dim: [..., A] -> [...]."""
    return (log_std + 0.5 * math.log(2 * math.pi * math.e)).sum(-1)


def sample_action(
    mean: Tensor, log_std: Tensor, deterministic: bool, generators: Sequence[torch.Generator | None]
) -> Tensor:
    """u = mean (deterministic) or mean + σ·ε for [K, E, A], seed k's ε ~ N(0, I) drawn from ``generators[k]``
    (zeros, and no draw, for a seed given None: `metacard.core.seeds.randn`)."""
    if deterministic:
        return mean
    return mean + log_std.exp() * seeds.randn(mean.shape[1:], generators, mean.dtype, mean.device)


def drawing_generators(
    generators: Sequence[torch.Generator], active: np.ndarray | None
) -> list[torch.Generator | None]:
    """Each seed's acting generator, or None for a seed none of whose slots (``active`` [K·E], seed-major) is
    active: as in a lone run, all of a seed's slots draw while any of them steps, and none once all are done."""
    if active is None:
        return list(generators)
    drawing = np.asarray(active).reshape(len(generators), -1).any(axis=1)
    return [g if on else None for g, on in zip(generators, drawing, strict=True)]


def host_actions(u: Tensor) -> tuple[np.ndarray, np.ndarray]:
    """The raw samples u [K, E, A] fetched to the host in one copy as [K·E, A] (seed-major slots), and the
    actions the envs execute, clip(u, −1, 1) (computed there: the same numbers as clamping on the device)."""
    raw = u.flatten(0, 1).cpu().numpy()
    return raw, np.clip(raw, -1.0, 1.0)


def step_to_device(device: torch.device, num_seeds: int, *arrays: np.ndarray) -> tuple[Tensor, ...]:
    """Per-slot arrays of one env step ([K·E] or [K·E, d_i], seed-major slots) as float32 tensors
    [K, E, d_i] on ``device``, moved in one host→device copy (concatenated on the host, split on the device)."""
    parts = [np.asarray(a, np.float32).reshape(len(a), -1) for a in arrays]
    both = torch.as_tensor(np.concatenate(parts, axis=1), device=device)
    both = both.view(num_seeds, -1, both.shape[1])
    return tuple(both.split([p.shape[1] for p in parts], dim=2))


def slot_index(device: torch.device, slots: np.ndarray) -> Tensor:
    """Flat (seed-major) slot numbers as an int64 index tensor on ``device``."""
    return torch.as_tensor(np.asarray(slots, np.int64), device=device)


def mark_episode_start(new_episode: Tensor, slots: np.ndarray) -> None:
    """In place: the next input of ``slots`` carries d = 1, a new episode of the same trial (``new_episode``
    [K, E, 1])."""
    new_episode.view(-1, 1)[slot_index(new_episode.device, slots)] = 1.0


class RawActionRecorder:
    """Per slot, the raw Gaussian samples u of every observed (active) step since ``reset``, kept on the
    host: ``act`` fetches u (one copy per step) and clips it there, so recording costs no second copy."""

    def reset(self, num_envs: int) -> None:
        self.num_envs = num_envs
        self._steps: list[tuple[np.ndarray, np.ndarray]] = []

    def record(self, u: np.ndarray, active: np.ndarray) -> None:
        self._steps.append((np.array(u, np.float32), np.asarray(active, bool).copy()))

    def per_slot(self) -> list[np.ndarray]:
        if not self._steps:
            return [np.zeros((0, 0), np.float32) for _ in range(self.num_envs)]
        u = np.stack([s[0] for s in self._steps])  # [steps, E, A]
        active = np.stack([s[1] for s in self._steps])  # [steps, E]
        return [u[active[:, e], e].astype(np.float32) for e in range(self.num_envs)]
