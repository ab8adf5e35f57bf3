"""SAC pieces shared by the SAC-family methods, as pure functions (Haarnoja et al. 2018).

Tensors may carry a leading seed axis K (`metacard.core.seeds`): every loss reduces over its
sample axes only and returns one value per seed ([K], or a scalar without the axis).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from metacard.core.config import SACConfig
from metacard.core.nets import PolicyOutput


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """Polyak averaging: θ_target ← (1 − τ) θ_target + τ θ."""
    for t, s in zip(target.parameters(), source.parameters(), strict=True):
        t.lerp_(s, tau)


def bellman_target(rew: Tensor, terminated: Tensor, next_value: Tensor, reward_scale: float, discount: float) -> Tensor:
    """y = reward_scale · r + (1 − done) · γ · V'(s'); truncation is not a terminal state. [(K,) B, 1]"""
    return reward_scale * rew + (1.0 - terminated) * discount * next_value


def policy_loss(
    pi: PolicyOutput, q_new: Tensor, temperature: Tensor | float, mean_reg: float, std_reg: float
) -> Tensor:
    """E[α log π(ã|s) − Q(s, ã)] plus rlkit's mean and log-std regularisers (PEARL §2), per seed.

    ``pi`` and q_new [(K,) B, *]; ``temperature`` a float or α broadcastable to [(K,) B, 1]."""
    reg = mean_reg * pi.mean.pow(2).mean((-2, -1)) + std_reg * pi.log_std.pow(2).mean((-2, -1))
    return (temperature * pi.log_prob - q_new).mean((-2, -1)) + reg


def temperature_loss(log_alpha: Tensor, log_prob: Tensor, target_entropy: float) -> Tensor:
    """Automatic entropy tuning (SAC v2): −log α · E[log π + H̄] per seed, gradient only to log α [(K,)]."""
    return -(log_alpha * (log_prob.detach() + target_entropy).mean((-2, -1)))


def repeat_per_task(z: Tensor, batch_size: int) -> Tensor:
    """One z per task [(K,) T, Z] -> one per RL transition [(K,) T*B, Z] (task-major, matching ``flat()``)."""
    return z.repeat_interleave(batch_size, dim=-2)


class Temperature(nn.Module):
    """α_SAC = exp(log α) per seed [K]: fixed, or tuned towards an entropy target (SAC v2) when ``learn`` is set."""

    def __init__(self, init: float, learn: bool, target_entropy: float) -> None:
        super().__init__()
        self.learn = learn
        self.target_entropy = target_entropy
        self.log_alpha = nn.Parameter(torch.tensor([math.log(init)]), requires_grad=learn)

    @property
    def value(self) -> Tensor:
        """α_SAC per seed [K] without gradient (for logging)."""
        return self.log_alpha.detach().exp()

    @property
    def weight(self) -> Tensor:
        """α_SAC [K, 1, 1] without gradient, to scale per-transition terms [K, B, 1] in the losses."""
        return self.value[:, None, None]

    def loss(self, log_prob: Tensor) -> Tensor:
        """The temperature loss per seed [K], or 0 when α_SAC is fixed; log_prob [K, B, 1]."""
        if not self.learn:
            return log_prob.new_zeros(log_prob.shape[0])
        return temperature_loss(self.log_alpha, log_prob, self.target_entropy)


def sac_temperature(sac: SACConfig, act_dim: int) -> Temperature:
    """The config's α_SAC for a [act_dim] action space; the entropy target defaults to −|A| (Haarnoja et al. 2018b)."""
    target_entropy = -float(act_dim) if sac.target_entropy is None else sac.target_entropy
    return Temperature(sac.init_temperature, sac.learn_temperature, target_entropy)
