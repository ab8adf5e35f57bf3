"""SFC: the successor-feature losses by hand, and which networks each loss trains."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from baselines.sfc import SFCConfig, reward_regression_loss, sf_td_loss, sf_td_target
from harness.config.run_config import resolve
from metacard.core.pearl import critic_losses
from metacard.core.types import TrainBatch
from tests.device_checks import (
    assert_bf16_update_close_to_fp32,
    assert_networks_placed_on_the_device,
    assert_update_names_every_device,
    assert_update_reads_nothing_back,
)
from tests.helpers import reached, smoke_agent, train_batch

NETS = ("encoder", "policy", "qf", "vf", "target_vf", "phi", "w", "psi", "target_psi")


def _losses(agent, batch: TrainBatch):
    critic, z = critic_losses(agent, batch)
    return critic, agent.feature_losses(batch, z, critic.q, critic.kl), z


# ---- the losses by hand ---------------------------------------------------------------------------


def test_sf_td_target_adds_discounted_next_successor_features_except_at_terminals() -> None:
    phi = torch.tensor([[1.0, -2.0], [0.5, 3.0]])
    psi_next = torch.tensor([[10.0, 20.0], [-4.0, 8.0]])
    y = sf_td_target(phi, torch.tensor([[0.0], [1.0]]), psi_next, discount=0.9)
    torch.testing.assert_close(y, torch.tensor([[1.0 + 9.0, -2.0 + 18.0], [0.5, 3.0]]))


def test_sf_td_loss_is_the_mean_squared_error_over_transitions_and_features() -> None:
    psi = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    y = torch.tensor([[0.0, 2.0], [1.0, 7.0]])
    assert sf_td_loss(psi, y).item() == pytest.approx((1 + 0 + 4 + 9) / 4)


def test_reward_regression_loss_by_hand() -> None:
    phi = torch.tensor([[1.0, 2.0], [0.0, 1.0]])
    w = torch.tensor([[0.5, 0.5], [2.0, -1.0]])  # φᵀw = 1.5, -1
    rew = torch.tensor([[1.0], [1.0]])
    assert reward_regression_loss(phi, w, rew).item() == pytest.approx(0.5 * (0.25 + 4.0) / 2)


class _Constant(nn.Module):
    """Replaces a network by a constant output (plus a zero-weight parameter, so that it has one)."""

    def __init__(self, value: torch.Tensor) -> None:
        super().__init__()
        self.value = value
        self.dummy = nn.Parameter(torch.zeros(()))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.value.expand(*x.shape[:-1], -1) + 0.0 * self.dummy


def test_agent_sf_loss_uses_phi_as_cumulant_and_the_target_network_at_the_next_state() -> None:
    agent = smoke_agent("sfc", {"algo.sac.discount": 0.5})
    batch = train_batch(agent, terminal_every=2)  # every other transition ends in a terminal state
    agent.phi = _Constant(torch.tensor([[1.0, 2.0] + [0.0] * (agent.cfg.feature_dim - 2)]))
    agent.target_psi = _Constant(torch.tensor([[4.0, -2.0] + [0.0] * (agent.cfg.feature_dim - 2)]))
    agent.psi = _Constant(torch.zeros(1, agent.cfg.feature_dim))
    _, feat, _ = _losses(agent, batch)
    # y = φ + (1 − d)·γ·ψ̄: (3, 1) on non-terminals, (1, 2) on terminals; ψ = 0; mean over B and D
    d = agent.cfg.feature_dim
    expected = 0.5 * (9 + 1) / d + 0.5 * (1 + 4) / d
    assert feat.psi.item() == pytest.approx(expected)


# ---- gradient routing -----------------------------------------------------------------------------


def test_reward_loss_reaches_phi_w_and_encoder_only() -> None:
    agent = smoke_agent("sfc")
    _, feat, _ = _losses(agent, train_batch(agent))
    assert reached(agent, feat.r, NETS) == {"encoder", "phi", "w"}


def test_sf_loss_reaches_psi_and_encoder_but_no_target_or_policy() -> None:
    agent = smoke_agent("sfc")
    _, feat, _ = _losses(agent, train_batch(agent))
    assert reached(agent, feat.psi, NETS) == {"encoder", "psi"}


def test_encoder_loss_reaches_only_the_networks_of_its_terms() -> None:
    agent = smoke_agent("sfc")
    _, feat, _ = _losses(agent, train_batch(agent))
    assert reached(agent, feat.encoder, NETS) == {"encoder", "phi", "w", "psi"}  # update() steps only the encoder on it
    agent = smoke_agent("sfc", {"algo.critic_trains_encoder": True})
    _, feat, _ = _losses(agent, train_batch(agent))
    assert reached(agent, feat.encoder, NETS) == {"encoder", "phi", "w", "psi", "qf"}


def _encoder_grad_after_update(overrides: dict | None) -> list[torch.Tensor]:
    agent = smoke_agent("sfc", overrides)
    agent.update(train_batch(agent))
    return [p.grad.clone() for p in agent.encoder.parameters()]  # what the encoder stepped on


def _encoder_grad_of(overrides: dict | None, with_q: bool) -> list[torch.Tensor]:
    agent = smoke_agent("sfc", overrides)  # same seeds: the same z draws as in update()
    critic, feat, _ = _losses(agent, train_batch(agent))
    cfg = agent.cfg
    n = agent.data_spec.meta_batch * agent.data_spec.batch_size  # the SF terms are sums over the T·B transitions
    loss = critic.kl + n * (cfg.reward_weight * feat.r + cfg.sf_weight * feat.psi) + (critic.q if with_q else 0.0)
    return list(torch.autograd.grad(loss, list(agent.encoder.parameters())))


@pytest.mark.parametrize("critic_trains_encoder", [False, True])
def test_update_trains_the_encoder_on_kl_and_sf_losses_and_on_q_only_if_configured(critic_trains_encoder: bool) -> None:
    overrides = {"algo.critic_trains_encoder": critic_trains_encoder, "algo.reward_weight": 0.5, "algo.sf_weight": 2.0}
    stepped = _encoder_grad_after_update(overrides)
    for g_step, g_ref in zip(stepped, _encoder_grad_of(overrides, with_q=critic_trains_encoder), strict=True):
        torch.testing.assert_close(g_step, g_ref)
    other = _encoder_grad_of(overrides, with_q=not critic_trains_encoder)
    assert any(not torch.allclose(a, b) for a, b in zip(stepped, other))  # the Q loss does make a difference


def test_update_steps_every_network_and_targets_only_by_polyak() -> None:
    agent = smoke_agent("sfc")
    before = {n: [p.detach().clone() for p in getattr(agent, n).parameters()] for n in NETS}
    stats = agent.update(train_batch(agent))
    assert all(np.isfinite(float(v)) for v in stats.values())
    assert {"loss/r", "loss/sf", "loss/encoder", "loss/q", "loss/kl"} <= stats.keys()
    for n, old in before.items():
        assert any(not torch.equal(a, b) for a, b in zip(old, getattr(agent, n).parameters())), n
    for n in ("target_vf", "target_psi"):
        assert all(p.grad is None for p in getattr(agent, n).parameters()), n
    assert all(p.grad is not None for p in agent.phi.parameters())


# ---- config ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "bad",
    [
        {"feature_dim": 0},
        {"reward_weight": -1.0},
        {"sf_weight": -0.1},
        {"reward_weight": 0.0, "sf_weight": 0.0},  # the encoder would learn from the KL alone
    ],
)
def test_invalid_config_values_are_refused(bad: dict) -> None:
    with pytest.raises(ValueError):
        SFCConfig(**bad)


def test_zero_sf_weights_are_allowed_when_the_critic_trains_the_encoder() -> None:
    assert SFCConfig(reward_weight=0.0, sf_weight=0.0, critic_trains_encoder=True).critic_trains_encoder


def test_unknown_sfc_override_is_refused() -> None:
    with pytest.raises(ValueError):
        resolve("sfc", "point-robot", overrides={"algo.sf_wieght": 1.0})


def test_state_dict_round_trip_includes_the_successor_feature_networks() -> None:
    agent, clone = smoke_agent("sfc"), smoke_agent("sfc", {"algo.sac.discount": 0.9})
    agent.update(train_batch(agent))
    clone.load_state_dict(agent.state_dict())
    for n in ("phi", "w", "psi", "target_psi"):
        for a, b in zip(getattr(agent, n).parameters(), getattr(clone, n).parameters(), strict=True):
            assert torch.equal(a, b), n
    assert set(agent.state_dict()["optimizers"]) == {"encoder", "policy", "qf", "vf", "phi", "w", "psi"}


def test_sac_v2_temperature_is_tuned_when_the_budget_asks_for_it() -> None:
    agent = smoke_agent("sfc", {"algo.sac.learn_temperature": True})
    before = agent.temperature.log_alpha.detach().clone()
    stats = agent.update(train_batch(agent))
    assert not torch.equal(before, agent.temperature.log_alpha.detach())
    assert float(stats["alpha"]) == pytest.approx(agent.temperature.value.item(), rel=1e-2)


# ---- the device contract (docs/device.md) ---------------------------------------------------------


@pytest.mark.parametrize("critic_trains_encoder", [False, True])
def test_update_reads_nothing_back_to_the_host(critic_trains_encoder: bool) -> None:
    agent = smoke_agent("sfc", {"algo.critic_trains_encoder": critic_trains_encoder})
    stats = assert_update_reads_nothing_back(agent, train_batch(agent))
    assert {"loss/r", "loss/sf", "loss/encoder", "loss/q"} <= stats.keys()


def test_update_creates_every_tensor_on_the_agents_device() -> None:
    agent = smoke_agent("sfc")
    assert_update_names_every_device(agent, train_batch(agent))


def test_the_successor_feature_networks_are_moved_to_the_agents_device(monkeypatch: pytest.MonkeyPatch) -> None:
    assert_networks_placed_on_the_device(lambda: smoke_agent("sfc"), monkeypatch)
    agent = smoke_agent("sfc")  # on_device restored
    assert {"phi", "w", "psi", "target_psi"} <= {n for n, m in vars(agent).items() if isinstance(m, nn.Module)}


def test_bf16_update_is_finite_close_to_fp32_and_keeps_fp32_weights() -> None:
    agent = smoke_agent("sfc")
    assert_bf16_update_close_to_fp32(lambda: smoke_agent("sfc"), train_batch(agent))
