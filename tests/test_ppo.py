"""The shared PPO core: GAE and the clipped losses against hand computations, trial handling, one update."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from baselines.ppo import (
    PPOConfig,
    PPOData,
    RunningMeanStd,
    gae,
    gaussian_entropy,
    gaussian_log_prob,
    ppo_losses,
    ppo_update,
    prepare_trials,
    scale_rewards,
    trial_last_step,
)

GAMMA, LAM = 0.9, 0.8
REWARDS = torch.tensor([[1.0, 2.0, 3.0]])
VALUES = torch.tensor([[0.5, 1.0, 1.5]])
NO = torch.zeros(1, 3)


def _gae(terminated=NO, truncated=NO, bootstrap=None):
    boot = torch.tensor([[0.0, 4.0, 2.0]]) if bootstrap is None else bootstrap
    return gae(REWARDS, VALUES, terminated, truncated, boot, GAMMA, LAM)


def test_gae_matches_hand_computation_on_an_uncut_sequence() -> None:
    # δ2 = 3 + .9·2.0 − 1.5 = 3.3 (the cut sequence bootstraps with V(s_3) = 2.0)
    # δ1 = 2 + .9·1.5 − 1.0 = 2.35;  δ0 = 1 + .9·1.0 − .5 = 1.4;  γλ = .72
    # A2 = 3.3;  A1 = 2.35 + .72·3.3 = 4.726;  A0 = 1.4 + .72·4.726 = 4.80272
    out = _gae()
    torch.testing.assert_close(out.advantages, torch.tensor([[4.80272, 4.726, 3.3]]))
    torch.testing.assert_close(out.returns, torch.tensor([[5.30272, 5.726, 4.8]]))


def test_gae_termination_does_not_bootstrap_and_cuts_the_trace() -> None:
    # terminated at t=1: δ1 = 2 + 0 − 1 = 1.0 and A1 = δ1 (A2 does not leak back); A0 = 1.4 + .72·1.0
    out = _gae(terminated=torch.tensor([[0.0, 1.0, 0.0]]))
    torch.testing.assert_close(out.advantages, torch.tensor([[2.12, 1.0, 3.3]]))


def test_gae_truncation_bootstraps_with_the_value_of_the_true_next_state() -> None:
    # truncated at t=1 with V(s_2') = 4.0: δ1 = 2 + .9·4 − 1 = 4.6, trace cut; A0 = 1.4 + .72·4.6
    out = _gae(truncated=torch.tensor([[0.0, 1.0, 0.0]]))
    torch.testing.assert_close(out.advantages, torch.tensor([[4.712, 4.6, 3.3]]))


def test_gae_terminal_last_step_ignores_the_bootstrap_value() -> None:
    out = _gae(terminated=torch.tensor([[0.0, 0.0, 1.0]]), bootstrap=torch.full((1, 3), 100.0))
    # δ2 = 3 − 1.5 = 1.5;  A1 = 2.35 + .72·1.5 = 3.43;  A0 = 1.4 + .72·3.43 = 3.8696
    torch.testing.assert_close(out.advantages, torch.tensor([[3.8696, 3.43, 1.5]]))


def test_gae_termination_wins_over_truncation() -> None:
    both = torch.tensor([[0.0, 1.0, 0.0]])
    torch.testing.assert_close(_gae(terminated=both, truncated=both).advantages, _gae(terminated=both).advantages)


CFG = PPOConfig(clip=0.2, clip_value=True, value_loss="mse", normalize_rewards=False)


def _losses(log_ratio, adv, values=None, old_values=None, returns=None, mask=None, cfg=CFG):
    n = log_ratio.shape[1]
    zeros = torch.zeros(1, n)
    return ppo_losses(
        log_ratio,
        zeros,
        adv,
        zeros if values is None else values,
        zeros if old_values is None else old_values,
        zeros if returns is None else returns,
        torch.full((1, n), 2.0),
        torch.ones(1, n) if mask is None else mask,
        cfg,
    )


def test_clipped_surrogate_matches_hand_computation() -> None:
    # ε = 0.2. ρ = 1.3, A = +1: min(1.3, 1.2) = 1.2;  ρ = 0.7, A = +1: min(0.7, 0.8) = 0.7
    #          ρ = 0.7, A = −1: min(−0.7, −0.8) = −0.8;  ρ = 1.3, A = −1: min(−1.3, −1.2) = −1.3
    # policy loss = −mean(1.2, 0.7, −0.8, −1.3) = 0.05; the 5th step is padding (ignored)
    log_ratio = torch.log(torch.tensor([[1.3, 0.7, 0.7, 1.3, 5.0]]))
    adv = torch.tensor([[1.0, 1.0, -1.0, -1.0, 100.0]])
    out = _losses(log_ratio, adv, mask=torch.tensor([[1.0, 1, 1, 1, 0]]))
    torch.testing.assert_close(out.policy, torch.tensor(0.05))
    torch.testing.assert_close(out.clip_fraction, torch.tensor(1.0))
    torch.testing.assert_close(out.entropy, torch.tensor(2.0))
    ratio = torch.tensor([1.3, 0.7, 0.7, 1.3])
    torch.testing.assert_close(out.approx_kl, ((ratio - 1) - ratio.log()).mean())


def test_clipped_surrogate_has_no_gradient_outside_the_trust_region() -> None:
    log_ratio = torch.log(torch.tensor([[1.3, 0.7, 1.1]])).requires_grad_()
    _losses(log_ratio, torch.tensor([[1.0, -1.0, 1.0]])).policy.backward()
    grad = log_ratio.grad[0]
    assert grad[0] == 0 and grad[1] == 0  # clipped: ρ > 1 + ε with A > 0, ρ < 1 − ε with A < 0
    torch.testing.assert_close(grad[2], torch.tensor(-1.1 / 3))  # unclipped: −ρ·A / n


def test_value_loss_takes_the_larger_of_clipped_and_unclipped_errors() -> None:
    # V_old = 0, V = 0.5, R = 1, ε = 0.2: unclipped (0.5 − 1)² = 0.25; clipped V = 0.2, (0.2 − 1)² = 0.64
    kw = {"values": torch.tensor([[0.5]]), "old_values": torch.zeros(1, 1), "returns": torch.ones(1, 1)}
    mse = _losses(torch.zeros(1, 1), torch.zeros(1, 1), **kw)
    torch.testing.assert_close(mse.value, torch.tensor(0.5 * 0.64))
    huber = _losses(torch.zeros(1, 1), torch.zeros(1, 1), cfg=PPOConfig(clip=0.2, value_loss="huber"), **kw)
    torch.testing.assert_close(huber.value, torch.tensor(0.5 * 0.5 * 0.64))  # smooth-L1 = ½e² for |e| < 1
    plain = _losses(
        torch.zeros(1, 1), torch.zeros(1, 1), cfg=PPOConfig(clip=0.2, value_loss="mse", clip_value=False), **kw
    )
    torch.testing.assert_close(plain.value, torch.tensor(0.5 * 0.25))


def test_trials_are_one_episode_for_gae_and_end_terminal() -> None:
    """Episode ends inside a trial do not cut GAE; the trial's last step does not bootstrap; padding is zero."""
    cfg = PPOConfig(discount=GAMMA, gae_lambda=LAM, normalize_rewards=False, normalize_advantages=False)
    rewards = torch.tensor([[1.0, 2.0, 3.0], [1.0, 2.0, 9.0]])
    values = torch.tensor([[0.5, 1.0, 1.5], [0.5, 1.0, 7.0]])
    mask = torch.tensor([[1.0, 1.0, 1.0], [1.0, 1.0, 0.0]])
    data = prepare_trials(rewards, values, torch.zeros(2, 3), mask, RunningMeanStd(1), cfg)
    term = torch.tensor([[0.0, 0.0, 1.0]])
    expected0 = gae(rewards[:1], values[:1], term, NO, NO, GAMMA, LAM).advantages
    expected1 = gae(rewards[1:, :2], values[1:, :2], torch.tensor([[0.0, 1.0]]), NO[:, :2], NO[:, :2], GAMMA, LAM)
    torch.testing.assert_close(data.advantages[:1], expected0)
    torch.testing.assert_close(data.advantages[1, :2], expected1.advantages[0])
    assert data.advantages[1, 2] == 0 and data.returns[1, 2] == 0
    torch.testing.assert_close(trial_last_step(mask), torch.tensor([[0.0, 0, 1], [0, 1, 0]]))


def test_advantage_normalisation_uses_real_steps_only() -> None:
    cfg = PPOConfig(normalize_rewards=False)
    mask = torch.tensor([[1.0, 1.0, 1.0, 0.0]])
    data = prepare_trials(
        torch.tensor([[1.0, -2.0, 3.0, 50.0]]), torch.zeros(1, 4), torch.zeros(1, 4), mask, RunningMeanStd(1), cfg
    )
    real = data.advantages[mask.bool()]
    assert abs(float(real.mean())) < 1e-6 and abs(float(real.std(unbiased=False)) - 1.0) < 1e-4
    assert data.advantages[0, 3] == 0


def test_reward_scaling_divides_by_the_std_of_the_discounted_return() -> None:
    cfg = PPOConfig(discount=0.5, normalize_rewards=True, reward_clip=100.0)
    rms = RunningMeanStd(1)
    rewards = torch.tensor([[2.0, 2.0, 2.0], [4.0, 0.0, 0.0]])
    mask = torch.tensor([[1.0, 1.0, 1.0], [1.0, 1.0, 0.0]])
    scaled = scale_rewards(rewards, mask, rms, cfg)
    returns = np.array([2.0, 3.0, 3.5, 4.0, 2.0])  # ret_t = .5·ret_{t−1} + r_t, per trial, real steps only
    assert rms.mean.item() == pytest.approx(returns.mean(), rel=1e-3)
    std = math.sqrt(float(rms.var[0]) + 1e-8)
    torch.testing.assert_close(scaled, rewards / std)


def test_running_mean_std_matches_the_statistics_of_all_samples() -> None:
    rng = np.random.default_rng(0)
    parts = [rng.normal(3.0, 2.0, size=(n, 2)) for n in (5, 17, 40)]
    rms = RunningMeanStd(2)
    for p in parts:
        rms.update(torch.as_tensor(p))
    allx = np.concatenate(parts)
    np.testing.assert_allclose(rms.mean.numpy(), allx.mean(0), rtol=1e-4)
    np.testing.assert_allclose(rms.var.numpy(), allx.var(0), rtol=1e-3)
    clone = RunningMeanStd(2)
    clone.load_state_dict(rms.state_dict())
    x = torch.randn(3, 2)
    torch.testing.assert_close(clone.normalize(x), rms.normalize(x))


def test_gaussian_log_prob_and_entropy() -> None:
    u, mean, log_std = torch.tensor([[0.5, -1.0]]), torch.tensor([[0.0, 0.0]]), torch.log(torch.tensor([[1.0, 2.0]]))
    expected = torch.distributions.Normal(mean, log_std.exp()).log_prob(u).sum(-1)
    torch.testing.assert_close(gaussian_log_prob(u, mean, log_std), expected)
    torch.testing.assert_close(
        gaussian_entropy(log_std), torch.distributions.Normal(mean, log_std.exp()).entropy().sum(-1)
    )


def test_ppo_update_moves_the_policy_towards_positive_advantages() -> None:
    torch.manual_seed(0)
    mean = torch.nn.Parameter(torch.zeros(1))
    log_std = torch.zeros(1)
    u = torch.tensor([[[1.0], [-1.0], [1.0], [-1.0]]]).expand(4, 4, 1).contiguous()  # [trials, T, A]
    adv = torch.tensor([1.0, -1.0, 1.0, -1.0]).expand(4, 4).contiguous()
    old = gaussian_log_prob(u, mean.detach().expand_as(u), log_std.expand_as(u))
    data = PPOData(old, torch.zeros(4, 4), adv, torch.zeros(4, 4), torch.ones(4, 4))

    def evaluate(index: torch.Tensor):
        m = mean.expand_as(u[index])
        return (
            gaussian_log_prob(u[index], m, log_std.expand_as(m)),
            torch.zeros(len(index), 4),
            torch.zeros(len(index), 4),
        )

    opt = torch.optim.Adam([mean], lr=0.05)
    stats = ppo_update(evaluate, [mean], opt, data, PPOConfig(), 3, 2, torch.Generator().manual_seed(0))
    assert mean.item() > 0.1
    assert {"loss/policy", "loss/value", "entropy", "approx_kl", "clip_fraction", "grad_norm"} <= stats.keys()
    with pytest.raises(ValueError, match="minibatches"):
        ppo_update(evaluate, [mean], opt, data, PPOConfig(), 1, 5, torch.Generator())


def test_ppo_config_validates() -> None:
    with pytest.raises(ValueError, match="clip"):
        PPOConfig(clip=1.5)
    with pytest.raises(ValueError, match="value_loss"):
        PPOConfig(value_loss="l1")  # type: ignore[arg-type]
