"""Network building blocks shared by every SAC-family method, each with a leading seed axis (`metacard.core.seeds`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from metacard.core import seeds
from metacard.core.seeds import Generators

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # PEARL's clamp (rlkit TanhGaussianPolicy)


def _init_hidden(layer: nn.Linear) -> None:
    # rlkit's fanin_init with hidden biases at 0.1; we use the true fan-in (rlkit takes size[0],
    # the output width, for nn.Linear weights) -- a deliberate fix, see docs/methods/pearl.md.
    bound = 1.0 / math.sqrt(layer.in_features)
    nn.init.uniform_(layer.weight, -bound, bound)
    nn.init.constant_(layer.bias, 0.1)


def _init_last(layer: nn.Linear, scale: float) -> None:
    nn.init.uniform_(layer.weight, -scale, scale)
    nn.init.uniform_(layer.bias, -scale, scale)


class SeedLinear(nn.Module):
    """An affine layer per seed: weight [K, in, out], bias [K, 1, out]; [K, *, in] -> [K, *, out].

    Made for one seed (K = 1) from an initialised ``nn.Linear`` (`from_linear`), so a lone run's
    weights are exactly rlkit's; `metacard.core.seeds.merge_modules` stacks seeds. ``seed`` picks one
    seed's slice for an input [1, *, in] (acting on one task slot).
    """

    def __init__(self, weight: Tensor, bias: Tensor) -> None:
        super().__init__()
        self.weight = nn.Parameter(weight)
        self.bias = nn.Parameter(bias)

    @staticmethod
    def from_linear(layer: nn.Linear) -> SeedLinear:
        return SeedLinear(layer.weight.detach().T.contiguous()[None], layer.bias.detach()[None, None].clone())

    def forward(self, x: Tensor, seed: int | None = None) -> Tensor:
        w, b = (self.weight, self.bias) if seed is None else (self.weight[seed : seed + 1], self.bias[seed : seed + 1])
        out = torch.baddbmm(b, x.reshape(x.shape[0], -1, x.shape[-1]), w)  # one batched matmul for every seed
        return out.reshape(*x.shape[:-1], w.shape[-1])


class MLP(nn.Module):
    """ReLU MLP with a leading seed axis: [K, *, in] -> [K, *, out], rlkit initialisation."""

    def __init__(self, in_dim: int, hidden: tuple[int, ...], out_dim: int, last_init: float = 3e-3) -> None:
        super().__init__()
        dims = (in_dim, *hidden)
        layers = [nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:])]
        last = nn.Linear(dims[-1], out_dim)
        for layer in layers:
            _init_hidden(layer)
        _init_last(last, last_init)
        self.hidden = nn.ModuleList(SeedLinear.from_linear(layer) for layer in layers)
        self.last = SeedLinear.from_linear(last)

    def trunk(self, x: Tensor, seed: int | None = None) -> Tensor:
        for layer in self.hidden:
            x = F.relu(layer(x, seed))
        return x

    def forward(self, x: Tensor, seed: int | None = None) -> Tensor:
        return self.last(self.trunk(x, seed), seed)


class EnsembleMLP(nn.Module):
    """``num_heads`` independent ReLU MLPs per seed, evaluated in one batched matmul per layer.

    Input [K, B, in] (shared by all heads) or [K, H, B, in]; output [K, H, B, out]. Used for the
    twin Q networks and the twin successor-feature networks.
    """

    def __init__(self, num_heads: int, in_dim: int, hidden: tuple[int, ...], out_dim: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        dims = (in_dim, *hidden, out_dim)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
            last = i == len(dims) - 2
            bound = 3e-3 if last else 1.0 / math.sqrt(a)
            w = torch.empty(1, num_heads, a, b).uniform_(-bound, bound)
            bias = (
                torch.empty(1, num_heads, 1, b).uniform_(-bound, bound)
                if last
                else torch.full((1, num_heads, 1, b), 0.1)
            )
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(bias))

    def forward(self, x: Tensor) -> Tensor:
        k, h = x.shape[0], self.num_heads
        if x.dim() == 3:
            x = x.unsqueeze(1).expand(-1, h, -1, -1)
        m = x.shape[2]
        x = x.reshape(k * h, m, x.shape[-1])
        n = len(self.weights)
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = torch.baddbmm(b.flatten(0, 1), x, w.flatten(0, 1))  # seeds × heads in one bmm
            if i < n - 1:
                x = F.relu(x)
        return x.reshape(k, h, m, -1)


@dataclass(frozen=True)
class PolicyOutput:
    """A tanh-Gaussian action sample with the quantities SAC losses need; all [K, B, *]."""

    action: Tensor  # [K, B, A] in (-1, 1)
    log_prob: Tensor  # [K, B, 1], with the tanh change-of-variables correction
    mean: Tensor  # [K, B, A] pre-tanh mean
    log_std: Tensor  # [K, B, A]


class TanhGaussianPolicy(nn.Module):
    """π(a | s, z): a Gaussian on pre-tanh actions, squashed by tanh (rlkit's TanhGaussianPolicy)."""

    def __init__(self, in_dim: int, hidden: tuple[int, ...], act_dim: int) -> None:
        super().__init__()
        self.net = MLP(in_dim, hidden, act_dim, last_init=1e-3)
        log_std_head = nn.Linear(hidden[-1], act_dim)
        _init_last(log_std_head, 1e-3)
        self.log_std_head = SeedLinear.from_linear(log_std_head)

    def _pre_tanh(
        self, x: Tensor, deterministic: bool, generators: Sequence[torch.Generator | None] | None
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(u, mean, log_std, std): the pre-tanh sample, or the mean when ``deterministic``; x [K, B, in]."""
        h = self.net.trunk(x)
        mean = self.net.last(h)
        log_std = self.log_std_head(h).clamp(LOG_STD_MIN, LOG_STD_MAX)
        std = log_std.exp()
        if deterministic:
            return mean, mean, log_std, std
        if generators is None:
            raise ValueError("a stochastic action needs one generator per seed")
        eps = seeds.randn(mean.shape[1:], generators, mean.dtype, mean.device)
        return mean + std * eps, mean, log_std, std

    def act(
        self, x: Tensor, deterministic: bool = False, generators: Sequence[torch.Generator | None] | None = None
    ) -> Tensor:
        """The action alone, with the same draw as ``forward`` (acting needs no log-probability)."""
        return torch.tanh(self._pre_tanh(x, deterministic, generators)[0])

    def forward(self, x: Tensor, deterministic: bool = False, generators: Generators | None = None) -> PolicyOutput:
        u, mean, log_std, std = self._pre_tanh(x, deterministic, generators)
        normal_log_prob = -0.5 * ((u - mean) / std).pow(2) - log_std - 0.5 * math.log(2 * math.pi)
        # log(1 - tanh(u)^2), written stably as 2 (log 2 - u - softplus(-2u))
        squash = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
        log_prob = (normal_log_prob - squash).sum(-1, keepdim=True)
        return PolicyOutput(torch.tanh(u), log_prob, mean, log_std)
