"""The PPO core shared by RL² and variBAD: GAE, the clipped losses, one update routine, and the
acting pieces both recurrent agents need (Gaussian head, running normalisers, trial inputs).

References (../shared/reference/algorithms.md §3.5, §4): variBAD's ``algorithms/ppo.py`` (clipped
surrogate; Huber value loss clipped to the same range, halved, times the value coefficient;
entropy bonus; advantages normalised over the whole batch; gradient-norm clip 0.5) and its GAE
with "proper time limits" (a time-limit cut bootstraps, a true terminal does not).

Shapes: B sequences (trials) of T steps; per-step scalars are [B, T], vectors [B, T, *].
Trials are zero-padded to the longest one; ``mask`` [B, T] is 1.0 on real steps.

Device (docs/device.md): everything here works on its inputs' device and reads nothing back to
the host; the statistics of an update are 0-dim tensors. The one data-dependent shape of an
update is the set of real steps (`real_rows`), found once per ``learn``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from metacard.core.config import check
from metacard.core.protocols import TrialBatch

LOG_STD_MIN = math.log(1e-6)  # variBAD's minimum policy std
LOG_STD_MAX = 2.0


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
    """Mean of ``x`` over the entries where ``mask`` is 1 (same shape)."""
    return (x * mask).sum() / mask.sum().clamp_min(1.0)


@dataclass(frozen=True)
class Advantages:
    advantages: Tensor  # [B, T] GAE(γ, λ)
    returns: Tensor  # [B, T] value targets: advantages + values (the λ-returns)


def gae(
    rewards: Tensor,
    values: Tensor,
    terminated: Tensor,
    truncated: Tensor,
    bootstrap: Tensor,
    discount: float,
    gae_lambda: float,
) -> Advantages:
    """Generalised advantage estimation (Schulman et al. 2016, Eq. 16) on [B, T] sequences.

    The value of the state after step t is taken as
      * 0 where ``terminated[t]`` (s_{t+1} is a true terminal state: nothing to bootstrap);
      * ``bootstrap[t]`` = V(s_{t+1}) where ``truncated[t]`` (a time limit cut the episode) and at
        the last step t = T − 1 (the sequence itself was cut);
      * ``values[t + 1]`` otherwise (the next step of the same sequence).
    The λ-trace stops at every terminated or truncated step, so no advantage leaks across an
    episode boundary. Termination wins where both flags are set.
    """
    term, trunc = terminated.bool(), truncated.bool() & ~terminated.bool()
    next_values = torch.cat([values[:, 1:], bootstrap[:, -1:]], dim=1)
    next_values = torch.where(trunc, bootstrap, next_values)
    next_values = torch.where(term, torch.zeros_like(next_values), next_values)
    deltas = rewards + discount * next_values - values
    carry = discount * gae_lambda * (~(term | trunc)).to(rewards.dtype)
    advantages = torch.zeros_like(rewards)
    running = torch.zeros_like(rewards[:, 0])
    for t in reversed(range(rewards.shape[1])):  # a reverse scan, once per update (not per epoch)
        running = deltas[:, t] + carry[:, t] * running
        advantages[:, t] = running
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
    """The PPO-clip terms (Schulman et al. 2017, Eq. 7 and 9), masked means over [B, T] steps."""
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
    mean = masked_mean(x, mask)
    var = masked_mean((x - mean).pow(2), mask)
    return (x - mean) / (var.sqrt() + 1e-8)


def explained_variance(values: Tensor, returns: Tensor, mask: Tensor) -> Tensor:
    """1 − Var(R − V) / Var(R) over real steps (0-dim); 1 is a perfect critic, ≤ 0 no better than a
    constant, NaN where the returns do not vary."""
    var_r = masked_mean((returns - masked_mean(returns, mask)).pow(2), mask)
    res = returns - values
    var_res = masked_mean((res - masked_mean(res, mask)).pow(2), mask)
    return torch.where(var_r > 0, 1.0 - var_res / var_r, torch.full_like(var_r, float("nan")))


def real_rows(mask: Tensor) -> Tensor:
    """Flat indices [n] of the real steps of ``mask`` [B, T], in row-major order: ``x.flatten(0, 1)[rows]``
    is ``x[mask.bool()]``. Its length is data-dependent, so on CUDA this is a host sync: call it once
    per ``learn`` and reuse it (``rows.numel()`` is then the number of real steps, known on the host)."""
    return mask.flatten().nonzero().squeeze(1)


# ---- running statistics ------------------------------------------------------------------------


class RunningMeanStd:
    """Running mean and variance of [N, D] samples (Chan et al.'s parallel update), in float64 on ``device``;
    the sample count is a host float (it depends only on shapes)."""

    def __init__(self, dim: int, device: torch.device | str = "cpu") -> None:
        self.device = torch.device(device)
        self.mean = torch.zeros(dim, dtype=torch.float64, device=self.device)
        self.var = torch.ones(dim, dtype=torch.float64, device=self.device)
        self.count = 1e-4  # as in OpenAI baselines: the first batch almost replaces the (0, 1) init
        self._refresh()

    def _refresh(self) -> None:
        # float32 copies, so normalising at every acting step costs two ops
        self._mean32 = self.mean.float()
        self._std32 = (self.var + 1e-8).sqrt().float()

    def update(self, x: Tensor) -> None:
        x = x.reshape(-1, self.mean.shape[0]).to(torch.float64)
        if x.shape[0] == 0:
            return
        batch_mean, batch_var, n = x.mean(0), x.var(0, unbiased=False), x.shape[0]
        delta = batch_mean - self.mean
        total = self.count + n
        m2 = self.var * self.count + batch_var * n + delta.pow(2) * self.count * n / total
        self.mean = self.mean + delta * n / total
        self.var = m2 / total
        self.count = total
        self._refresh()

    def normalize(self, x: Tensor, clip: float = 10.0) -> Tensor:
        """(x − mean) / sqrt(var + 1e-8) for float32 x, clipped to ±clip."""
        return ((x - self._mean32) / self._std32).clamp(-clip, clip)

    def state_dict(self) -> dict[str, Any]:
        return {"mean": self.mean.clone(), "var": self.var.clone(), "count": self.count}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        # checkpoints load onto the CPU: the statistics go back to the normaliser's device
        self.mean, self.var = state["mean"].to(self.device, copy=True), state["var"].to(self.device, copy=True)
        self.count = float(state["count"])
        self._refresh()


def scale_rewards(
    rewards: Tensor, mask: Tensor, rms: RunningMeanStd, cfg: PPOConfig, rows: Tensor | None = None
) -> Tensor:
    """VecNormalize-style reward scaling for PPO: update the running variance of the discounted
    return ret_t = γ·ret_{t−1} + r_t (zero at each trial start), then return r / std(ret), clipped.
    ``rows``: `real_rows` of ``mask``, if the caller already has them."""
    if not cfg.normalize_rewards:
        return rewards
    ret = torch.zeros_like(rewards[:, 0])
    rets = torch.zeros_like(rewards)
    for t in range(rewards.shape[1]):  # a forward scan, once per update
        ret = cfg.discount * ret + rewards[:, t]
        rets[:, t] = ret
    rows = real_rows(mask) if rows is None else rows
    rms.update(rets.flatten()[rows].reshape(-1, 1))
    scale = (rms.var[0] + 1e-8).sqrt()  # a 0-dim tensor, not a float: no sync (the same numbers on the CPU)
    return (rewards / scale).clamp(-cfg.reward_clip, cfg.reward_clip)


# ---- trials as sequences --------------------------------------------------------------------------


def trial_last_step(mask: Tensor) -> Tensor:
    """[B, T] 1.0 at the last real step of each trial."""
    after = F.pad(mask[:, 1:], (0, 1))
    return mask * (1.0 - after)


def previous_step(trials: TrialBatch) -> tuple[Tensor, Tensor, Tensor]:
    """What a recurrent agent knows at step t besides s_t: (a_{t−1} [B, T, A], r_{t−1} [B, T, 1],
    new_episode_t [B, T, 1]), zero at t = 0; new_episode_t = 1 where step t opens the 2nd, 3rd, ...
    episode of the trial (the previous step ended an episode)."""
    prev_act = F.pad(trials.act[:, :-1], (0, 0, 1, 0))
    prev_rew = F.pad(trials.rew[:, :-1], (1, 0)).unsqueeze(-1)
    new_episode = F.pad(trials.episode_end[:, :-1], (1, 0)).unsqueeze(-1)
    return prev_act, prev_rew, new_episode


@dataclass(frozen=True)
class PPOData:
    """Everything one PPO update needs besides the networks: all [B, T]."""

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
    rows: Tensor | None = None,
) -> PPOData:
    """Advantages and value targets for whole trials, each one long episode of the BAMDP.

    Episode boundaries inside a trial are not boundaries for GAE (RL², garage
    ``_concatenate_episodes``; variBAD's ``done`` is the BAMDP's): returns and advantages flow
    across them. The trial's last step is terminal: the meta-objective is the return of a
    fixed number of episodes, nothing follows it. ``rows``: `real_rows` of ``mask``, if known.
    """
    scaled = scale_rewards(rewards, mask, rms, cfg, rows) * mask
    values = values * mask
    end = trial_last_step(mask)
    adv = gae(scaled, values, end, torch.zeros_like(end), torch.zeros_like(values), cfg.discount, cfg.gae_lambda)
    advantages = normalize(adv.advantages, mask) if cfg.normalize_advantages else adv.advantages
    return PPOData(old_log_prob, values, advantages * mask, adv.returns * mask, mask)


Evaluate = Callable[[Tensor], tuple[Tensor, Tensor, Tensor]]
"""Trial indices [n] -> (log π(u_t | ·) [n, T], entropy [n, T], V [n, T]) under the current parameters."""


def ppo_update(
    evaluate: Evaluate,
    params: list[nn.Parameter],
    optimizer: torch.optim.Optimizer,
    data: PPOData,
    cfg: PPOConfig,
    num_epochs: int,
    num_minibatches: int,
    generator: torch.Generator,
) -> dict[str, Tensor]:
    """``num_epochs`` passes over the trials in ``num_minibatches`` shuffled minibatches of whole
    trials (recurrent PPO keeps sequences intact); one Adam step per minibatch on ``params`` only.

    Returns the means over the minibatch steps as 0-dim tensors, with no host sync (issue #10); they
    are summed in float64, which is exactly what summing Python floats did before."""
    num_trials = data.mask.shape[0]
    check(1 <= num_minibatches <= num_trials, f"{num_minibatches} minibatches for {num_trials} trials")
    sums: dict[str, Tensor] = {}
    steps = 0
    for _ in range(num_epochs):
        for index in torch.randperm(num_trials, generator=generator, device=generator.device).chunk(num_minibatches):
            log_prob, entropy, values = evaluate(index)
            losses = ppo_losses(
                log_prob,
                data.old_log_prob[index],
                data.advantages[index],
                values,
                data.old_values[index],
                data.returns[index],
                entropy,
                data.mask[index],
                cfg,
            )
            optimizer.zero_grad()
            losses.total(cfg).backward(inputs=params)  # only the networks PPO owns receive gradients
            grad_norm = nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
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


def tanh_mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int | None = None, out_gain: float = 1.0) -> nn.Sequential:
    """Linear+tanh layers (orthogonal init, gain √2, zero bias), then an optional linear output (gain ``out_gain``)."""
    layers: list[nn.Module] = []
    dims = (in_dim, *hidden)
    for a, b in zip(dims[:-1], dims[1:]):
        layers += [_orthogonal(nn.Linear(a, b), math.sqrt(2.0)), nn.Tanh()]
    if out_dim is not None:
        layers.append(_orthogonal(nn.Linear(dims[-1], out_dim), out_gain))
    return nn.Sequential(*layers)


def _orthogonal(layer: nn.Linear, gain: float) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


def gru_step(gru: nn.GRU, x: Tensor, h: Tensor) -> Tensor:
    """One step of a 1-layer ``gru`` for E slots, [E, I], [E, H] -> [E, H]: the cell with the
    module's own weights (a third of the cost of a length-1 ``gru`` call); ``gru`` over whole
    sequences computes the same function."""
    return torch.gru_cell(x, h, gru.weight_ih_l0, gru.weight_hh_l0, gru.bias_ih_l0, gru.bias_hh_l0)


def init_gru(gru: nn.GRU) -> nn.GRU:
    """Orthogonal weights and zero biases (variBAD's encoder)."""
    for name, p in gru.named_parameters():
        if "weight" in name:
            nn.init.orthogonal_(p)
        else:
            nn.init.zeros_(p)
    return gru


class DiagGaussianHead(nn.Module):
    """π(u | features) = N(mean(features), diag(σ²)) with a state-independent learnable log σ
    (variBAD, garage). The env receives clip(u, −1, 1); PPO's ratios use the density of u."""

    def __init__(self, in_dim: int, act_dim: int, init_std: float) -> None:
        super().__init__()
        self.mean = _orthogonal(nn.Linear(in_dim, act_dim), 0.01)
        self.log_std = nn.Parameter(torch.full((act_dim,), math.log(init_std)))

    def forward(self, features: Tensor) -> tuple[Tensor, Tensor]:
        mean = self.mean(features)
        return mean, self.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX).expand_as(mean)


def gaussian_log_prob(u: Tensor, mean: Tensor, log_std: Tensor) -> Tensor:
    """log N(u; mean, σ²) summed over the action dim: [..., A] -> [...]."""
    return (-0.5 * ((u - mean) / log_std.exp()).pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)


def gaussian_entropy(log_std: Tensor) -> Tensor:
    """Entropy of N(·, σ²) summed over the action dim: [..., A] -> [...]."""
    return (log_std + 0.5 * math.log(2 * math.pi * math.e)).sum(-1)


def sample_action(mean: Tensor, log_std: Tensor, deterministic: bool, generator: torch.Generator) -> Tensor:
    """u = mean (deterministic) or mean + σ·ε, ε ~ N(0, I) drawn from ``generator``."""
    if deterministic:
        return mean
    return mean + log_std.exp() * torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)


def host_actions(u: Tensor) -> tuple[np.ndarray, np.ndarray]:
    """The raw samples u [E, A] fetched to the host in one copy, and the actions the envs execute,
    clip(u, −1, 1) (computed there: the same numbers as clamping on the device)."""
    raw = u.cpu().numpy()
    return raw, np.clip(raw, -1.0, 1.0)


def step_to_device(device: torch.device, *arrays: np.ndarray) -> tuple[Tensor, ...]:
    """Per-slot arrays of one env step ([E] or [E, d_i]) as float32 tensors [E, d_i] on ``device``,
    moved in one host→device copy (concatenated on the host, split on the device)."""
    parts = [np.asarray(a, np.float32).reshape(len(a), -1) for a in arrays]
    both = torch.as_tensor(np.concatenate(parts, axis=1), device=device)
    return tuple(both.split([p.shape[1] for p in parts], dim=1))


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
