"""Networks and running statistics of the recurrent PPO agents (RL², variBAD), with a leading seed axis.

As the SAC family's (`metacard.core.nets`, docs/seeds.md), every parameter is ``[K, ...]`` and every
input ``[K, *, in]``; each block is built for one seed from an initialised torch module, so a lone
run's weights are the reference initialisation, and `metacard.core.seeds.merge_modules` stacks seeds.

The GRU of K seeds is one GRU whose weights are block-diagonal per gate (seed k's block reads seed k's
inputs and hidden units only): the fused torch kernels (cuDNN on CUDA) run all seeds at once and the
off-diagonal blocks, constant zeros, receive no gradient. It costs K² times one seed's matmul FLOPs,
which is nothing at the widths of these agents (K = 1 is exactly today's GRU).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor, nn

from metacard.core.nets import SeedLinear

LOG_STD_MIN = math.log(1e-6)  # variBAD's minimum policy std
LOG_STD_MAX = 2.0


def orthogonal(layer: nn.Linear, gain: float) -> nn.Linear:
    """Orthogonal weights (``gain``) and zero biases, in place."""
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


def seed_linear(in_dim: int, out_dim: int, init: Callable[[nn.Linear], Any] | None = None) -> SeedLinear:
    """One seed's affine layer, initialised as ``nn.Linear`` (then ``init``) would be."""
    layer = nn.Linear(in_dim, out_dim)
    if init is not None:
        init(layer)
    return SeedLinear.from_linear(layer)


class TanhMLP(nn.Module):
    """Linear+tanh layers (orthogonal init, gain √2, zero bias), then an optional linear output (gain
    ``out_gain``): [K, *, in] -> [K, *, out]."""

    def __init__(self, in_dim: int, hidden: tuple[int, ...], out_dim: int | None = None, out_gain: float = 1.0):
        super().__init__()
        dims = (in_dim, *hidden)
        self.hidden = nn.ModuleList(
            seed_linear(a, b, lambda layer: orthogonal(layer, math.sqrt(2.0))) for a, b in zip(dims[:-1], dims[1:])
        )
        self.out = (
            None if out_dim is None else seed_linear(dims[-1], out_dim, lambda layer: orthogonal(layer, out_gain))
        )

    def forward(self, x: Tensor, seed: int | None = None) -> Tensor:
        for layer in self.hidden:
            x = torch.tanh(layer(x, seed))
        return x if self.out is None else self.out(x, seed)


class SeedGRU(nn.Module):
    """A 1-layer GRU per seed (orthogonal weights, zero biases: variBAD's encoder init):
    weight_ih [K, 3H, I], weight_hh [K, 3H, H], biases [K, 3H], in torch's gate order (r, z, n)."""

    def __init__(self, input_size: int, hidden_size: int) -> None:
        super().__init__()
        gru = nn.GRU(input_size, hidden_size, batch_first=True)
        for name, p in gru.named_parameters():
            nn.init.orthogonal_(p) if "weight" in name else nn.init.zeros_(p)
        self.hidden_size = hidden_size
        self.weight_ih = nn.Parameter(gru.weight_ih_l0.detach()[None].clone())
        self.weight_hh = nn.Parameter(gru.weight_hh_l0.detach()[None].clone())
        self.bias_ih = nn.Parameter(gru.bias_ih_l0.detach()[None].clone())
        self.bias_hh = nn.Parameter(gru.bias_hh_l0.detach()[None].clone())

    def _weights(self, seed: int | None) -> list[Tensor]:
        """[w_ih, w_hh, b_ih, b_hh] of one GRU over the seeds' concatenated units: block-diagonal per gate."""
        ps = [self.weight_ih, self.weight_hh, self.bias_ih, self.bias_hh]
        if seed is not None:
            ps = [p[seed : seed + 1] for p in ps]
        k, h = ps[0].shape[0], self.hidden_size

        def block(w: Tensor) -> Tensor:  # [K, 3H, X] -> [3KH, KX]
            return torch.cat([torch.block_diag(*w[:, g * h : (g + 1) * h]) for g in range(3)])

        def bias(b: Tensor) -> Tensor:  # [K, 3H] -> [3KH], gate-major like the weights' rows
            return b.view(k, 3, h).transpose(0, 1).reshape(3 * k * h)

        return [block(ps[0]), block(ps[1]), bias(ps[2]), bias(ps[3])]

    def step(self, x: Tensor, h: Tensor, seed: int | None = None) -> Tensor:
        """One step for E slots per seed: [K, E, I], [K, E, H] -> [K, E, H]."""
        k, e = x.shape[:2]
        out = torch.gru_cell(_join(x), _join(h), *self._weights(seed))
        return out.view(e, k, -1).transpose(0, 1)

    def unroll(self, x: Tensor, h0: Tensor | None = None, seed: int | None = None) -> tuple[Tensor, Tensor]:
        """Whole sequences from h0 (zeros by default): [K, n, T, I] -> (h_1..h_T [K, n, T, H], h_T [K, n, H])."""
        k, n, t = x.shape[:3]
        flat = x.permute(1, 2, 0, 3).reshape(n, t, -1)
        hx = x.new_zeros(1, n, k * self.hidden_size) if h0 is None else _join(h0)[None]
        out, h_last = torch.gru(flat, hx, self._weights(seed), True, 1, 0.0, self.training, False, True)
        return out.view(n, t, k, -1).permute(2, 0, 1, 3), h_last[0].view(n, k, -1).transpose(0, 1)


def _join(x: Tensor) -> Tensor:
    """[K, E, D] -> [E, K·D]: the seeds' units side by side, seed-major."""
    return x.transpose(0, 1).reshape(x.shape[1], -1)


class DiagGaussianHead(nn.Module):
    """π(u | features) = N(mean(features), diag(σ²)) with a state-independent learnable log σ per seed
    (variBAD, garage). The env receives clip(u, −1, 1); PPO's ratios use the density of u."""

    def __init__(self, in_dim: int, act_dim: int, init_std: float) -> None:
        super().__init__()
        self.mean = seed_linear(in_dim, act_dim, lambda layer: orthogonal(layer, 0.01))
        self.log_std = nn.Parameter(torch.full((1, act_dim), math.log(init_std)))

    def forward(self, features: Tensor, seed: int | None = None) -> tuple[Tensor, Tensor]:
        """[K, *, F] -> (mean, log σ) [K, *, A]."""
        mean = self.mean(features, seed)
        log_std = self.log_std if seed is None else self.log_std[seed : seed + 1]
        log_std = log_std.clamp(LOG_STD_MIN, LOG_STD_MAX).view(log_std.shape[0], *[1] * (mean.dim() - 2), -1)
        return mean, log_std.expand_as(mean)


class RunningMeanStd:
    """Per seed, the running mean and variance of [K, N, D] samples (Chan et al.'s parallel update), in
    float64 on ``device``; the sample counts [K] too, so an update reads nothing back to the host."""

    def __init__(self, dim: int, device: torch.device | str = "cpu", num_seeds: int = 1) -> None:
        self.device = torch.device(device)
        self.mean = torch.zeros(num_seeds, dim, dtype=torch.float64, device=self.device)
        self.var = torch.ones(num_seeds, dim, dtype=torch.float64, device=self.device)
        # as in OpenAI baselines: the first batch almost replaces the (0, 1) init
        self.count = torch.full((num_seeds,), 1e-4, dtype=torch.float64, device=self.device)
        self._refresh()

    def _refresh(self) -> None:
        # float32 copies, so normalising at every acting step costs two ops
        self._mean32 = self.mean.float()
        self._std32 = (self.var + 1e-8).sqrt().float()

    def update(self, x: Tensor, weight: Tensor | None = None) -> None:
        """Seed k's samples are ``x[k]`` [N, D] where ``weight[k]`` [N] is 1 (all of them without ``weight``)."""
        x = x.reshape(self.mean.shape[0], -1, self.mean.shape[1]).to(torch.float64)
        w = torch.ones_like(x[..., 0]) if weight is None else weight.reshape(x.shape[:2]).to(torch.float64)
        n = w.sum(1)  # [K]
        safe = n.clamp_min(1.0)[:, None]
        batch_mean = (x * w[..., None]).sum(1) / safe
        batch_var = ((x - batch_mean[:, None]).pow(2) * w[..., None]).sum(1) / safe
        delta = batch_mean - self.mean
        total = self.count + n
        m2 = self.var * self.count[:, None] + batch_var * n[:, None] + delta.pow(2) * (self.count * n / total)[:, None]
        seen = (n > 0)[:, None]  # a seed without samples keeps its statistics
        self.mean = torch.where(seen, self.mean + delta * (n / total)[:, None], self.mean)
        self.var = torch.where(seen, m2 / total[:, None], self.var)
        self.count = total
        self._refresh()

    def normalize(self, x: Tensor, clip: float = 10.0, seed: int | None = None) -> Tensor:
        """(x − mean) / sqrt(var + 1e-8) for float32 x [K, *, D] (seed ``seed``'s statistics for [1, *, D]),
        clipped to ±clip."""
        mean, std = (self._mean32, self._std32) if seed is None else (self._mean32[seed, None], self._std32[seed, None])
        shape = (mean.shape[0], *[1] * (x.dim() - 2), mean.shape[1])
        return ((x - mean.view(shape)) / std.view(shape)).clamp(-clip, clip)

    def merge(self, others: list[RunningMeanStd]) -> None:
        """These statistics followed by ``others``' along the seed axis (`merge_seeds`)."""
        parts = [self, *others]
        self.mean = torch.cat([p.mean for p in parts])
        self.var = torch.cat([p.var for p in parts])
        self.count = torch.cat([p.count for p in parts])
        self._refresh()

    def state_dict(self) -> dict[str, Any]:
        return {"mean": self.mean.clone(), "var": self.var.clone(), "count": self.count.clone()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        # checkpoints load onto the CPU: the statistics go back to the normaliser's device
        self.mean, self.var = state["mean"].to(self.device, copy=True), state["var"].to(self.device, copy=True)
        self.count = state["count"].to(self.device, torch.float64, copy=True)
        self._refresh()


def clip_grad_norms(params: list[nn.Parameter], max_norm: float) -> Tensor:
    """Per seed, scale the gradients of ``params`` (each [K, ...]) so their joint norm is at most
    ``max_norm`` (`torch.nn.utils.clip_grad_norm_`'s rule, coefficient max_norm / (norm + 1e-6) capped at
    1, applied to each seed alone); returns the norms before clipping [K]."""
    grads = [p.grad for p in params if p.grad is not None]
    k = grads[0].shape[0]
    norm = torch.stack([g.reshape(k, -1).pow(2).sum(1) for g in grads]).sum(0).sqrt()
    coef = (max_norm / (norm + 1e-6)).clamp(max=1.0)
    for g in grads:
        g.mul_(coef.view(k, *[1] * (g.dim() - 1)))
    return norm
