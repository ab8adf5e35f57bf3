"""Network building blocks shared by every SAC-family method."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.nn import functional as F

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


class MLP(nn.Module):
    """ReLU MLP: [*, in] -> [*, out], rlkit initialisation."""

    def __init__(self, in_dim: int, hidden: tuple[int, ...], out_dim: int, last_init: float = 3e-3) -> None:
        super().__init__()
        dims = (in_dim, *hidden)
        self.hidden = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.last = nn.Linear(dims[-1], out_dim)
        for layer in self.hidden:
            _init_hidden(layer)
        _init_last(self.last, last_init)

    def trunk(self, x: Tensor) -> Tensor:
        for layer in self.hidden:
            x = F.relu(layer(x))
        return x

    def forward(self, x: Tensor) -> Tensor:
        return self.last(self.trunk(x))


class EnsembleMLP(nn.Module):
    """``num_heads`` independent ReLU MLPs evaluated in one batched matmul per layer.

    Input [B, in] (shared by all heads) or [H, B, in]; output [H, B, out]. Used for the twin
    Q networks and the twin successor-feature networks.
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
            w = torch.empty(num_heads, a, b).uniform_(-bound, bound)
            bias = torch.empty(num_heads, 1, b).uniform_(-bound, bound) if last else torch.full((num_heads, 1, b), 0.1)
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(bias))

    def forward(self, x: Tensor) -> Tensor:
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.num_heads, -1, -1)
        n = len(self.weights)
        for i, (w, b) in enumerate(zip(self.weights, self.biases)):
            x = torch.baddbmm(b, x, w)
            if i < n - 1:
                x = F.relu(x)
        return x


@dataclass(frozen=True)
class PolicyOutput:
    """A tanh-Gaussian action sample with the quantities SAC losses need; all [B, *]."""

    action: Tensor  # [B, A] in (-1, 1)
    log_prob: Tensor  # [B, 1], with the tanh change-of-variables correction
    mean: Tensor  # [B, A] pre-tanh mean
    log_std: Tensor  # [B, A]


class TanhGaussianPolicy(nn.Module):
    """π(a | s, z): a Gaussian on pre-tanh actions, squashed by tanh (rlkit's TanhGaussianPolicy)."""

    def __init__(self, in_dim: int, hidden: tuple[int, ...], act_dim: int) -> None:
        super().__init__()
        self.net = MLP(in_dim, hidden, act_dim, last_init=1e-3)
        self.log_std_head = nn.Linear(hidden[-1], act_dim)
        _init_last(self.log_std_head, 1e-3)

    def _pre_tanh(
        self, x: Tensor, deterministic: bool, generator: torch.Generator | None
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(u, mean, log_std, std): the pre-tanh sample, or the mean when ``deterministic``."""
        h = self.net.trunk(x)
        mean = self.net.last(h)
        log_std = self.log_std_head(h).clamp(LOG_STD_MIN, LOG_STD_MAX)
        std = log_std.exp()
        if deterministic:
            return mean, mean, log_std, std
        return (
            mean + std * torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device),
            mean,
            log_std,
            std,
        )

    def act(self, x: Tensor, deterministic: bool = False, generator: torch.Generator | None = None) -> Tensor:
        """The action alone, with the same draw as ``forward`` (acting needs no log-probability)."""
        return torch.tanh(self._pre_tanh(x, deterministic, generator)[0])

    def forward(self, x: Tensor, deterministic: bool = False, generator: torch.Generator | None = None) -> PolicyOutput:
        u, mean, log_std, std = self._pre_tanh(x, deterministic, generator)
        normal_log_prob = -0.5 * ((u - mean) / std).pow(2) - log_std - 0.5 * math.log(2 * math.pi)
        # log(1 - tanh(u)^2), written stably as 2 (log 2 - u - softplus(-2u))
        squash = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))
        log_prob = (normal_log_prob - squash).sum(-1, keepdim=True)
        return PolicyOutput(torch.tanh(u), log_prob, mean, log_std)
