"""MetaCARD's losses as pure functions of tensors (no networks, no optimisers).

Shapes: B transitions (T*B flattened in the agent), H critic heads, D = feature_dim,
A = action dim. Expectations over the replay batch are means over B; vector errors
|x| are L1 norms over the last axis; per-head losses are summed over the heads.

The actor's loss (Eq. 13) is SAC's, `metacard.core.sac.policy_loss`: E[α_SAC log π(ã|s, z̄) − Q(s, ã, z̄)],
the KL of Eq. 13 up to log Z, plus rlkit's regularisers. ``alpha`` below is always the α of Eq. 15, the
weight of the KL term; the actor's entropy weight is the SAC temperature α_SAC (``temperature``).

Every function is rank-polymorphic in a leading seed axis K (`metacard.core.seeds`): it reduces
over negative dims only, so [H, B, D]-style inputs give a scalar and [K, H, B, D]-style inputs
give one value per seed [K]. Shapes below are written without the optional (K,).
"""

from __future__ import annotations

import functools
from typing import Literal, NamedTuple

import torch
from torch import Tensor


# Eq. 5
def reward_loss(phi_next: Tensor, w: Tensor, rew: Tensor) -> Tensor:
    """L_r = E[½ (r − φ(s', z)ᵀ w(z))²]; phi_next, w [B, D], rew [B, 1]."""
    return 0.5 * (rew - (phi_next * w).sum(-1, keepdim=True)).pow(2).mean((-2, -1))


# Eq. 8
def auxiliary_loss(phi_next_pred: Tensor, phi_next: Tensor, act_pred: Tensor, act: Tensor) -> Tensor:
    """L_aux = E[|φ̂(s', z) − φ(s', z)|₁ + |â − a|₁]; features [B, D], actions [B, A]."""
    return ((phi_next_pred - phi_next).abs().sum(-1) + (act_pred - act).abs().sum(-1)).mean(-1)


# Eq. 9
def dynamics_loss(l_r: Tensor, l_aux: Tensor, lam: float) -> Tensor:
    """L_dynamics = L_r + λ L_aux."""
    return l_r + lam * l_aux


# Eq. 12 (before the min)
def q_values(psi: Tensor, w: Tensor) -> Tensor:
    """Q_j = ψ_jᵀ w [H, B, 1] from psi [H, B, D] and w [B, D]."""
    return (psi * w.unsqueeze(-3)).sum(-1, keepdim=True)


# Eq. 12
def min_q(psi: Tensor, w: Tensor) -> Tensor:
    """Q = min_j ψ_jᵀ w [B, 1]."""
    return functools.reduce(torch.minimum, q_values(psi, w).unbind(-3))  # cheaper backward than .min(dim=-3)


# Eq. 10
def csf_target(phi_next: Tensor, terminated: Tensor, psi_next: Tensor, w_bar: Tensor, discount: float) -> Tensor:
    """ψ̂ = φ(s', z̄) + (1 − d)·γ·ψ̄_j*(s', a', z̄) [B, D], with j* = argmin_j ψ̄_jᵀ w(z̄).

    phi_next [B, D], terminated [B, 1], psi_next [H, B, D] (target heads at a' ~ π(s', z̄)),
    w_bar [B, D]. Taking the head whose Q is smallest makes ψ̂ᵀw SAC's clipped double-Q target.
    """
    j = q_values(psi_next, w_bar).argmin(dim=-3, keepdim=True)  # [1, B, 1]
    chosen = torch.take_along_dim(psi_next, j, dim=-3).squeeze(-3)  # [B, D]
    return phi_next + (1.0 - terminated) * discount * chosen


# Eq. 11 (target)
def q_target(psi_hat: Tensor, w_bar: Tensor, entropy_term: Tensor | None = None) -> Tensor:
    """y = ψ̂ᵀ w(z̄) [B, 1], minus the optional soft-backup term γ(1 − d)α log π(a'|s') [B, 1]."""
    y = (psi_hat * w_bar).sum(-1, keepdim=True)
    return y if entropy_term is None else y - entropy_term


# Eq. 11
def critic_loss(q_pred: Tensor, y: Tensor) -> Tensor:
    """L_critic = Σ_j E[½ (ψ_j(s, a, z)ᵀ w(z) − y)²]; q_pred [H, B, 1], y [B, 1] (no gradient)."""
    return 0.5 * (q_pred - y.unsqueeze(-3)).pow(2).mean(dim=(-2, -1)).sum(-1)


# Eq. 14 (ψ term, as written)
def psi_error(psi: Tensor, psi_hat: Tensor) -> Tensor:
    """Σ_j E[|ψ_j(s, a, z) − ψ̂(s, a, z̄)|₁]; psi [H, B, D], psi_hat [B, D] (no gradient)."""
    return (psi - psi_hat.unsqueeze(-3)).abs().sum(-1).mean(-1).sum(-1)


# Eq. 14 (ψ term measured along w(z̄), the only direction Eq. 11 trains ψ in)
def psi_error_along_w(psi: Tensor, psi_hat: Tensor, w_bar: Tensor) -> Tensor:
    """Σ_j E[|(ψ_j(s, a, z) − ψ̂)ᵀ w(z̄)|] (Q units); psi [H, B, D], psi_hat, w_bar [B, D] (no gradient)."""
    return ((psi - psi_hat.unsqueeze(-3)) * w_bar.unsqueeze(-3)).sum(-1).abs().mean(-1).sum(-1)


class CARDLoss(NamedTuple):
    """L_CARD of Eq. 14 and its two terms (one value per seed [K])."""

    total: Tensor  # r + psi
    r: Tensor  # the reward term: L_r ("paper") or L_r / c² ("scale_free")
    psi: Tensor  # the ψ term: Σ_j E|ψ_j − ψ̂|₁ ("paper") or Σ_j E|(ψ_j − ψ̂)ᵀ w(z̄)| / c ("scale_free")


# Eq. 14
def card_loss(
    l_r: Tensor,
    psi: Tensor,
    psi_hat: Tensor,
    form: Literal["paper", "scale_free"] = "paper",
    w_bar: Tensor | None = None,
    reward_scale: float = 1.0,
) -> CARDLoss:
    """L_CARD = L_r + Σ_j E[|ψ_j(s, a, z) − ψ̂(s, a, z̄)|₁] as written (``form="paper"``), or its scale-free
    reading (``"scale_free"``, `scale_free_card_terms`, which needs w_bar and c); psi [H, B, D], psi_hat and
    w_bar [B, D] (no gradient)."""
    if form == "paper":
        r, psi_term = l_r, psi_error(psi, psi_hat)
    elif form == "scale_free" and w_bar is not None:
        r, psi_term = scale_free_card_terms(l_r, psi, psi_hat, w_bar, reward_scale)
    else:
        raise ValueError(f"card_form must be 'paper' or 'scale_free' (with w_bar), got {form!r}")
    return CARDLoss(r + psi_term, r, psi_term)


# Eq. 14, scale-free reading (docs/methods/metacard.md, `card_form`)
def scale_free_card_terms(
    l_r: Tensor, psi: Tensor, psi_hat: Tensor, w_bar: Tensor, reward_scale: float
) -> tuple[Tensor, Tensor]:
    """(L_r / c², Σ_j E[|(ψ_j − ψ̂)ᵀ w(z̄)|] / c): both terms in env-reward units, independent of c and d."""
    return l_r / reward_scale**2, psi_error_along_w(psi, psi_hat, w_bar) / reward_scale


# Eq. 15 (log p(Q), "reward" reading)
def reward_q_target(rew: Tensor, terminated: Tensor, psi_next: Tensor, w_bar: Tensor, discount: float) -> Tensor:
    """y_r = r + (1 − d)·γ·min_j ψ̄_j(s', a', z̄)ᵀ w(z̄) [B, 1]: PEARL's Bellman target for MetaCARD's Q = ψᵀw.

    rew [B, 1] (scaled), terminated [B, 1], psi_next [H, B, D], w_bar [B, D].
    """
    return rew + (1.0 - terminated) * discount * min_q(psi_next, w_bar)


# Eq. 15 (minimised)
def encoder_loss(
    l_q: Tensor, kl_per_task: Tensor, l_card: Tensor, alpha: float, beta: float, kl_reduction: str = "sum"
) -> Tensor:
    """L_encoder = −log p(Q) + α KL + β L_CARD, KL = Σ_tasks (``"sum"``, PEARL's) or mean_tasks (``"mean"``)
    of KL(q(z|c) ‖ N(0, I)); l_q is the Q-space Bellman error standing for −log p(Q), kl_per_task [T].
    β = 0 leaves L_CARD out of the graph (the Fig. 7 ablation)."""
    loss = l_q + alpha * reduce_kl(kl_per_task, kl_reduction)
    return loss + beta * l_card if beta > 0 else loss


def reduce_kl(kl_per_task: Tensor, reduction: str) -> Tensor:
    """Σ_tasks (``"sum"``) or mean over tasks (``"mean"``) of the per-task KL [T] -> scalar ([K, T] -> [K])."""
    if reduction not in ("sum", "mean"):
        raise ValueError(f"kl_reduction must be 'sum' or 'mean', got {reduction!r}")
    return kl_per_task.sum(-1) if reduction == "sum" else kl_per_task.mean(-1)
