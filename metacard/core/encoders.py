"""Permutation-invariant set encoders q(z | c) (PEARL §1.2; MetaCARD Eq. 2)."""

from __future__ import annotations

import warnings

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from metacard.core.nets import MLP
from metacard.core.types import Belief, TransitionBatch

MIN_VAR = 1e-7  # PEARL clamps per-transition variances at 1e-7 before the product


def context_features(context: TransitionBatch, use_next_obs: bool) -> Tensor:
    """Per-transition encoder input [(K,) T, N, C]: (s, a, r) or (s, a, r, s')."""
    parts = [context.obs, context.act, context.rew]
    if use_next_obs:
        parts.append(context.next_obs)
    return torch.cat(parts, dim=-1)


def context_dim(obs_dim: int, act_dim: int, use_next_obs: bool) -> int:
    return obs_dim + act_dim + 1 + (obs_dim if use_next_obs else 0)


def product_of_gaussians(mu: Tensor, var: Tensor) -> Belief:
    """Combine N per-transition Gaussian factors [(K,) T, N, Z] into one diagonal Gaussian [(K,) T, Z]."""
    var = var.clamp_min(MIN_VAR)
    precision = var.reciprocal().sum(dim=-2)
    post_var = precision.reciprocal()
    post_mean = post_var * (mu / var).sum(dim=-2)
    return Belief(post_mean, post_var)


class ProductOfGaussiansEncoder(nn.Module):
    """An MLP on every transition, combined by a product of Gaussians.

    With ``information_bottleneck=False`` the encoder is deterministic: the belief mean is the
    average of per-transition outputs and its variance is zero (CCM's default).
    """

    def __init__(self, in_dim: int, latent_dim: int, hidden: tuple[int, ...], information_bottleneck: bool) -> None:
        super().__init__()
        self.latent_dim = latent_dim
        self.information_bottleneck = information_bottleneck
        out = 2 * latent_dim if information_bottleneck else latent_dim
        with warnings.catch_warnings():  # latent_dim = 0 (no inference) has an empty output layer
            warnings.filterwarnings("ignore", "Initializing zero-element tensors")
            self.net = MLP(in_dim, hidden, out)

    @property
    def device(self) -> torch.device:
        return self.net.last.weight.device

    def prior(self, num_tasks: int, num_seeds: int | None = None) -> Belief:
        """p(z) [K, T, Z]; K is the encoder's number of seeds unless given (1 for one seed's slots)."""
        k = self.net.last.weight.shape[0] if num_seeds is None else num_seeds
        z = torch.zeros(k, num_tasks, self.latent_dim, device=self.device)
        return Belief(z, torch.ones_like(z) if self.information_bottleneck else z.clone())

    def infer(self, context: Tensor, seed: int | None = None) -> Belief:
        """q(z | c) [K, T, Z] from context features [K, T, N, C]; with ``seed``, that seed's alone [1, T, Z]."""
        if self.latent_dim == 0:  # no task inference: skip the per-transition MLP
            return self.prior(context.shape[1], context.shape[0])
        out = self.net(context, seed)  # [K, T, N, 2Z] or [K, T, N, Z]
        if not self.information_bottleneck:
            mean = out.mean(dim=-2)
            return Belief(mean, torch.zeros_like(mean))
        mu, pre_var = out.split(self.latent_dim, dim=-1)
        return product_of_gaussians(mu, F.softplus(pre_var))
