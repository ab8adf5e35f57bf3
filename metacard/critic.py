"""MetaCARD's decoupled reward and dynamics components (Eqs. 3–12).

Networks: features φ_μ, reward weights w_φ(z), forward model f_ξ, inverse model h_ρ, twin
context-aware successor features ψ_ζ1,2 with Polyak targets. Implements
`metacard.core.protocols.SuccessorFeatureCritic`: ``q == (psi * reward_weights.unsqueeze(-3)).sum(-1)``.
Every network holds a leading seed axis K (`metacard.core.seeds`): inputs and outputs are [K, B, *].
"""

from __future__ import annotations

import copy
import math

import torch
from torch import Tensor, nn

from metacard.core.nets import MLP, EnsembleMLP


def _feature_init(hidden: tuple[int, ...]) -> float:
    # φ and w meet in a product (Eq. 3): rlkit's ±3e-3 last layer would start both near 0, a
    # saddle of φᵀw with tiny gradients, so they get an ordinary fan-in bound instead.
    return 1.0 / math.sqrt(hidden[-1])


class ContextAwareCritic(nn.Module):
    """All of MetaCARD's value-side networks; shapes use K seeds and B transitions (usually T*B flattened).

    With ``phi_uses_z`` the features are state features φ(x, z) (reward features φ(s', z),
    Eq. 5) and the forward and inverse models exist; otherwise the features are the paper's
    reward-only simplification φ(s, a, s') and there are no forward or inverse models.
    """

    num_heads = 2

    def __init__(
        self, obs_dim: int, act_dim: int, latent_dim: int, feature_dim: int, hidden: tuple[int, ...], phi_uses_z: bool
    ) -> None:
        super().__init__()
        self.feature_dim = feature_dim
        self.phi_uses_z = phi_uses_z
        init = _feature_init(hidden)
        phi_in = obs_dim + latent_dim if phi_uses_z else 2 * obs_dim + act_dim
        self.phi = MLP(phi_in, hidden, feature_dim, last_init=init)
        self.w = MLP(latent_dim, hidden, feature_dim, last_init=init)
        if phi_uses_z:
            self.forward_model = MLP(feature_dim + act_dim, hidden, feature_dim)  # f_ξ, Eq. 6
            self.inverse_model = MLP(2 * feature_dim, hidden, act_dim)  # h_ρ, Eq. 7
        self.psi_net = EnsembleMLP(self.num_heads, obs_dim + act_dim + latent_dim, hidden, feature_dim)
        self.psi_target = copy.deepcopy(self.psi_net).requires_grad_(False)

    # ---- features and reward weights (Eq. 3) -------------------------------------------------
    def state_features(self, obs: Tensor, z: Tensor) -> Tensor:
        """φ_μ(x, z) [K, B, D]; only with ``phi_uses_z``."""
        return self.phi(torch.cat([obs, z], -1))

    def transition_features(self, obs: Tensor, act: Tensor, next_obs: Tensor) -> Tensor:
        """φ_μ(s, a, s') [K, B, D]; only without ``phi_uses_z``."""
        return self.phi(torch.cat([obs, act, next_obs], -1))

    def reward_weights(self, z: Tensor) -> Tensor:
        """w_φ(z) [K, B, D]."""
        return self.w(z)

    def predict_next_features(self, phi_obs: Tensor, act: Tensor) -> Tensor:
        """f_ξ(φ(s, z), a) -> φ̂(s', z) [K, B, D] (Eq. 6)."""
        return self.forward_model(torch.cat([phi_obs, act], -1))

    def predict_action(self, phi_obs: Tensor, phi_next: Tensor) -> Tensor:
        """h_ρ(φ(s, z), φ(s', z)) -> â [K, B, A] (Eq. 7)."""
        return self.inverse_model(torch.cat([phi_obs, phi_next], -1))

    # ---- successor features and Q (Eqs. 4, 12) ------------------------------------------------
    def psi(self, obs: Tensor, act: Tensor, z: Tensor) -> Tensor:
        """ψ_ζj(s, a, z) [K, heads, B, D], both heads in one batched matmul."""
        return self.psi_net(torch.cat([obs, act, z], -1))

    def target_psi(self, obs: Tensor, act: Tensor, z: Tensor) -> Tensor:
        """Polyak-averaged ψ̄_ζj(s, a, z) [K, heads, B, D] (the paper's footnote 1)."""
        return self.psi_target(torch.cat([obs, act, z], -1))

    def q(self, obs: Tensor, act: Tensor, z: Tensor) -> Tensor:
        """Q_j = ψ_jᵀ w(z) [K, heads, B, 1] (Eq. 4)."""
        return (self.psi(obs, act, z) * self.reward_weights(z).unsqueeze(-3)).sum(-1, keepdim=True)

    def groups(self) -> dict[str, nn.Module]:
        """Parameter groups by the paper's names: each is trained by one loss (Alg. 1 lines 10–12)."""
        out: dict[str, nn.Module] = {"phi": self.phi, "w": self.w}
        if self.phi_uses_z:
            out.update(forward=self.forward_model, inverse=self.inverse_model)
        out.update(psi=self.psi_net, psi_target=self.psi_target)
        return out
