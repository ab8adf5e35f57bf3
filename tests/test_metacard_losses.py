"""MetaCARD's loss functions against numbers worked out by hand on tiny tensors (Eqs. 5–15)."""

from __future__ import annotations

import pytest
import torch

from metacard.core.nets import PolicyOutput
from metacard.core.sac import policy_loss
from metacard.critic import ContextAwareCritic
from metacard.losses import (
    auxiliary_loss,
    card_loss,
    critic_loss,
    csf_target,
    dynamics_loss,
    encoder_loss,
    min_q,
    q_target,
    q_values,
    reduce_kl,
    reward_loss,
    reward_q_target,
    scale_free_card_terms,
)


def t(x: object) -> torch.Tensor:
    return torch.tensor(x, dtype=torch.float32)


PHI_NEXT = t([[1.0, 2.0], [0.0, 1.0]])  # [B=2, D=2]
W = t([[0.5, -1.0], [2.0, 3.0]])
REW = t([[1.0], [2.0]])
# target heads [H=2, B=2, D=2]: Q at w_bar below is (4, 1) for head 0 and (2, 2) for head 1,
# so row 0 bootstraps from head 1 and row 1 from head 0
PSI_NEXT = t([[[2.0, 2.0], [1.0, 0.0]], [[1.0, 1.0], [0.0, -2.0]]])
W_BAR = t([[1.0, 1.0], [1.0, -1.0]])
TERMINATED = t([[0.0], [1.0]])


def test_reward_loss_is_half_squared_error_of_phi_dot_w_eq5() -> None:
    # φᵀw = (-1.5, 3); residuals (2.5, -1); ½(6.25 + 1) / 2
    assert reward_loss(PHI_NEXT, W, REW).item() == pytest.approx(1.8125)


def test_auxiliary_loss_is_l1_forward_plus_l1_inverse_error_eq8() -> None:
    phi_pred = t([[1.0, 0.0], [2.0, 2.0]])
    phi_next = t([[0.0, 0.0], [1.0, 4.0]])
    act_pred = t([[0.5], [-0.5]])
    act = t([[0.0], [0.5]])
    # row 0: |1| + |0| + |0.5| = 1.5; row 1: |1| + |-2| + |-1| = 4
    assert auxiliary_loss(phi_pred, phi_next, act_pred, act).item() == pytest.approx(2.75)


def test_dynamics_loss_adds_lambda_times_auxiliary_eq9() -> None:
    assert dynamics_loss(t(1.8125), t(2.75), 0.5).item() == pytest.approx(3.1875)
    assert dynamics_loss(t(1.8125), t(2.75), 0.0).item() == pytest.approx(1.8125)


def test_q_is_psi_dot_w_and_the_min_over_heads_eq12() -> None:
    psi = t([[[1.0, 2.0]], [[3.0, -1.0]]])  # [H=2, B=1, D=2]
    w = t([[2.0, 1.0]])
    assert q_values(psi, w).flatten().tolist() == [4.0, 5.0]
    assert min_q(psi, w).flatten().tolist() == [4.0]


def test_csf_target_bootstraps_from_the_lower_q_head_and_stops_at_terminals_eq10() -> None:
    phi = t([[1.0, 0.0], [0.0, 1.0]])
    psi_hat = csf_target(phi, TERMINATED, PSI_NEXT, W_BAR, discount=0.5)
    # row 0: [1, 0] + 0.5 * head1 [1, 1]; row 1 is terminal: φ only
    assert psi_hat.tolist() == [[1.5, 0.5], [0.0, 1.0]]


def test_q_target_is_csf_target_dot_w_bar_minus_the_optional_entropy_term_eq11() -> None:
    psi_hat = t([[1.5, 0.5], [0.0, 1.0]])
    assert q_target(psi_hat, W_BAR).flatten().tolist() == [2.0, -1.0]
    assert q_target(psi_hat, W_BAR, t([[0.25], [0.0]])).flatten().tolist() == [1.75, -1.0]


def test_reward_q_target_uses_observed_reward_and_min_head_eq15() -> None:
    # min_j ψ̄_jᵀw̄ = (2, 1); row 0: 1 + 0.5 * 2; row 1 terminal: 2
    y = reward_q_target(REW, TERMINATED, PSI_NEXT, W_BAR, discount=0.5)
    assert y.flatten().tolist() == [2.0, 2.0]


def test_critic_loss_sums_half_mse_over_heads_eq11() -> None:
    q_pred = t([[[1.0], [0.0]], [[3.0], [-1.0]]])
    y = t([[2.0], [-1.0]])
    # head 0: ½(1 + 1)/2 = 0.5; head 1: ½(1 + 0)/2 = 0.25
    assert critic_loss(q_pred, y).item() == pytest.approx(0.75)


def test_card_loss_adds_reward_loss_and_l1_csf_error_per_head_eq14() -> None:
    psi = t([[[1.0, 1.0], [0.0, 0.0]], [[2.0, 0.0], [0.0, 2.0]]])
    psi_hat = t([[1.5, 0.5], [0.0, 1.0]])
    # every row of both heads is 1 away in L1: 1.8125 + 1 + 1
    assert card_loss(t(1.8125), psi, psi_hat).total.item() == pytest.approx(3.8125)


def test_card_loss_in_its_scale_free_form_sums_the_scale_free_terms_and_refuses_other_forms() -> None:
    psi = t([[[1.0, 1.0], [0.0, 0.0]], [[2.0, 0.0], [0.0, 2.0]]])
    psi_hat, w_bar = t([[1.5, 0.5], [0.0, 1.0]]), t([[1.0, 0.0], [0.0, 2.0]])
    r, psi_term = scale_free_card_terms(t(1.8125), psi, psi_hat, w_bar, 2.0)
    got = card_loss(t(1.8125), psi, psi_hat, "scale_free", w_bar, 2.0)
    assert (got.r.item(), got.psi.item(), got.total.item()) == (r.item(), psi_term.item(), (r + psi_term).item())
    with pytest.raises(ValueError, match="card_form"):
        card_loss(t(1.8125), psi, psi_hat, "scale_free")  # no w(z̄)
    with pytest.raises(ValueError, match="card_form"):
        card_loss(t(1.8125), psi, psi_hat, "other", w_bar)  # type: ignore[arg-type]


def test_encoder_loss_weights_kl_sum_by_alpha_and_card_by_beta_eq15() -> None:
    kl = t([1.0, 3.0])
    assert encoder_loss(t(0.75), kl, t(3.8125), alpha=0.1, beta=0.01).item() == pytest.approx(1.188125)
    card = t(3.8125).requires_grad_()
    no_card = encoder_loss(t(0.75), kl, card, alpha=0.1, beta=0.0)
    assert no_card.item() == pytest.approx(1.15)
    assert not no_card.requires_grad  # β = 0: L_CARD is not in the graph at all


def test_policy_loss_is_entropy_regularised_negative_q_plus_rlkit_regularisers_eq13() -> None:
    pi = PolicyOutput(
        action=t([[0.0], [0.0]]), log_prob=t([[-1.0], [0.5]]), mean=t([[1.0], [0.0]]), log_std=t([[0.0], [-1.0]])
    )
    # α log π − Q = (-2.5, -0.75) -> -1.625; 0.1 * mean(μ²) = 0.05; 0.2 * mean(log σ²) = 0.1
    assert policy_loss(pi, t([[2.0], [1.0]]), 0.5, 0.1, 0.2).item() == pytest.approx(-1.475)


def test_every_loss_on_a_seed_axis_gives_each_seeds_value_alone() -> None:
    # rank polymorphism: inputs with a leading seed axis [K, ...] give one value per seed, seed k's
    # being the value of its own inputs without the axis
    g = torch.Generator().manual_seed(3)
    k, h, b, d, a, tasks = 3, 2, 5, 4, 2, 3
    shapes = {"phi": (b, d), "w": (b, d), "rew": (b, 1), "psi": (h, b, d), "psi_next": (h, b, d), "act": (b, a)}
    x = {name: torch.randn(k, *shape, generator=g) for name, shape in shapes.items()}
    x |= {"done": (torch.rand(k, b, 1, generator=g) < 0.5).float(), "kl": torch.rand(k, tasks, generator=g)}
    x |= {"l_r": torch.rand(k, generator=g), "l_card": torch.rand(k, generator=g)}
    x |= {"log_prob": torch.randn(k, b, 1, generator=g), "mean": torch.randn(k, b, a, generator=g)}
    x |= {"temperature": torch.tensor([0.5, 1.0, 2.0])[:, None, None]}  # α_SAC per seed [K, 1, 1], as passed
    x["psi_hat"] = csf_target(x["phi"], x["done"], x["psi_next"], x["w"], 0.9)

    def pi(x: dict[str, torch.Tensor]) -> PolicyOutput:
        return PolicyOutput(action=x["act"].tanh(), log_prob=x["log_prob"], mean=x["mean"], log_std=x["act"])

    cases = {
        "reward_loss": lambda x: reward_loss(x["phi"], x["w"], x["rew"]),
        "auxiliary_loss": lambda x: auxiliary_loss(x["phi"], x["w"], x["act"], x["mean"]),
        "q_values": lambda x: q_values(x["psi"], x["w"]),
        "min_q": lambda x: min_q(x["psi"], x["w"]),
        "csf_target": lambda x: csf_target(x["phi"], x["done"], x["psi_next"], x["w"], 0.9),
        "q_target": lambda x: q_target(x["psi_hat"], x["w"], x["rew"]),
        "critic_loss": lambda x: critic_loss(q_values(x["psi"], x["w"]), x["rew"]),
        "card_loss": lambda x: torch.stack(card_loss(x["l_r"], x["psi"], x["psi_hat"]), -1),
        "card_loss_scale_free": lambda x: torch.stack(
            card_loss(x["l_r"], x["psi"], x["psi_hat"], "scale_free", x["w"], 3.0), -1
        ),
        "scale_free_card_terms": lambda x: torch.stack(
            scale_free_card_terms(x["l_r"], x["psi"], x["psi_hat"], x["w"], 3.0), -1
        ),
        "reward_q_target": lambda x: reward_q_target(x["rew"], x["done"], x["psi_next"], x["w"], 0.9),
        "encoder_loss": lambda x: encoder_loss(x["l_r"], x["kl"], x["l_card"], 0.1, 0.01),
        "reduce_kl_mean": lambda x: reduce_kl(x["kl"], "mean"),
        "policy_loss": lambda x: policy_loss(pi(x), x["rew"], x["temperature"], 0.1, 0.2),
    }
    for name, loss in cases.items():
        batched = loss(x)
        for i in range(k):
            torch.testing.assert_close(batched[i], loss({n: v[i] for n, v in x.items()}), msg=name)


@pytest.fixture(params=[True, False], ids=["phi(s,z)", "phi(s,a,s')"])
def critic(request: pytest.FixtureRequest) -> ContextAwareCritic:
    torch.manual_seed(0)
    return ContextAwareCritic(obs_dim=3, act_dim=2, latent_dim=4, feature_dim=6, hidden=(8,), phi_uses_z=request.param)


def test_critic_q_equals_psi_dot_reward_weights(critic: ContextAwareCritic) -> None:
    g = torch.Generator().manual_seed(1)
    obs, act, z = (torch.randn(1, 5, dim, generator=g) for dim in (3, 2, 4))  # [K=1, B=5, *]
    psi, w = critic.psi(obs, act, z), critic.reward_weights(z)
    assert psi.shape == (1, 2, 5, 6) and w.shape == (1, 5, 6)
    q = critic.q(obs, act, z)
    assert q.shape == (1, 2, 5, 1)
    torch.testing.assert_close(q, (psi * w.unsqueeze(-3)).sum(-1, keepdim=True))


def test_scaling_reward_weights_by_c_scales_q_by_c(critic: ContextAwareCritic) -> None:
    g = torch.Generator().manual_seed(2)
    obs, act, z = (torch.randn(1, 5, dim, generator=g) for dim in (3, 2, 4))  # [K=1, B=5, *]
    q = critic.q(obs, act, z)
    with torch.no_grad():  # w's output layer is linear: scaling it scales w(z) by c
        critic.w.last.weight.mul_(-3.0)
        critic.w.last.bias.mul_(-3.0)
    torch.testing.assert_close(critic.q(obs, act, z), -3.0 * q)
