"""One optimiser step of several losses, each back-propagated into its own parameters only.

Every SAC-family update routes its losses this way (torchrl's habit: losses return terms, the caller steps):
PEARL's Bellman error reaches the encoder and Q, MetaCARD's L_dynamics reaches φ, w, f and h, and so on.
Losses are per seed [K]; a loss is summed over seeds before its backward pass, which gives every seed its
own gradient, since seeds share no parameters (`metacard.core.seeds`).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

from torch import Tensor, nn
from torch.optim import Optimizer

Route = tuple[Tensor, Iterable[nn.Parameter]]
"""A per-seed loss [K] and the parameters it trains."""


def parameters(*modules: nn.Module) -> list[nn.Parameter]:
    """The parameters of ``modules``, in order: the target list of one route."""
    return [p for m in modules for p in m.parameters()]


def routed_step(optimizers: Sequence[Optimizer], routes: Sequence[Route]) -> None:
    """Zero the gradients of ``optimizers``, accumulate ∇loss into each route's parameters only, then step
    ``optimizers`` in order.

    Routes run in order on one graph, kept between them (losses of one step share z and the networks'
    forward passes); a route whose loss has no graph or whose parameters are all frozen is skipped (a fixed
    temperature, MetaCARD's f and h without φ(s', z)). Two routes into one parameter add their gradients.
    """
    for optimizer in optimizers:
        optimizer.zero_grad(set_to_none=True)
    for loss, params in routes:
        trained = [p for p in params if p.requires_grad]
        if loss.requires_grad and trained:
            loss.sum().backward(inputs=trained, retain_graph=True)
    for optimizer in optimizers:
        optimizer.step()
