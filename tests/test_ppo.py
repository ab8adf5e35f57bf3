"""The shared PPO core: GAE and the clipped losses against hand computations, trial handling, one update,
and the device contract's pieces (no host sync in an update, one host→device copy per acting call)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from baselines.ppo import (
    PPOConfig,
    PPOData,
    explained_variance,
    gae,
    gaussian_entropy,
    gaussian_log_prob,
    host_actions,
    ppo_losses,
    ppo_update,
    prepare_trials,
    scale_rewards,
    step_to_device,
    take_trials,
    trial_last_step,
)
from baselines.recurrent import RunningMeanStd
from tests.device_checks import count_host_copies, host_reads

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
    data = prepare_trials(rewards[None], values[None], torch.zeros(1, 2, 3), mask[None], RunningMeanStd(1), cfg)
    term = torch.tensor([[0.0, 0.0, 1.0]])
    expected0 = gae(rewards[:1], values[:1], term, NO, NO, GAMMA, LAM).advantages
    expected1 = gae(rewards[1:, :2], values[1:, :2], torch.tensor([[0.0, 1.0]]), NO[:, :2], NO[:, :2], GAMMA, LAM)
    torch.testing.assert_close(data.advantages[0, :1], expected0)
    torch.testing.assert_close(data.advantages[0, 1, :2], expected1.advantages[0])
    assert data.advantages[0, 1, 2] == 0 and data.returns[0, 1, 2] == 0
    torch.testing.assert_close(trial_last_step(mask), torch.tensor([[0.0, 0, 1], [0, 1, 0]]))


def test_advantage_normalisation_uses_real_steps_only() -> None:
    cfg = PPOConfig(normalize_rewards=False)
    mask = torch.tensor([[[1.0, 1.0, 1.0, 0.0]]])
    data = prepare_trials(
        torch.tensor([[[1.0, -2.0, 3.0, 50.0]]]),
        torch.zeros(1, 1, 4),
        torch.zeros(1, 1, 4),
        mask,
        RunningMeanStd(1),
        cfg,
    )
    real = data.advantages[mask.bool()]
    assert abs(float(real.mean())) < 1e-6 and abs(float(real.std(unbiased=False)) - 1.0) < 1e-4
    assert data.advantages[0, 0, 3] == 0


def test_advantages_are_normalised_per_seed() -> None:
    """Two seeds with rewards on different scales: each seed's advantages are standardised on its own."""
    cfg = PPOConfig(normalize_rewards=False)
    rewards = torch.tensor([[[1.0, -2.0, 3.0]], [[100.0, 0.0, -40.0]]])
    data = prepare_trials(
        rewards, torch.zeros(2, 1, 3), torch.zeros(2, 1, 3), torch.ones(2, 1, 3), RunningMeanStd(1), cfg
    )
    for k in range(2):
        alone = prepare_trials(
            rewards[k : k + 1], *(torch.zeros(1, 1, 3),) * 2, torch.ones(1, 1, 3), RunningMeanStd(1), cfg
        )
        torch.testing.assert_close(data.advantages[k], alone.advantages[0])


def test_reward_scaling_divides_by_the_std_of_the_discounted_return() -> None:
    cfg = PPOConfig(discount=0.5, normalize_rewards=True, reward_clip=100.0)
    rms = RunningMeanStd(1)
    rewards = torch.tensor([[[2.0, 2.0, 2.0], [4.0, 0.0, 0.0]]])
    mask = torch.tensor([[[1.0, 1.0, 1.0], [1.0, 1.0, 0.0]]])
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
        rms.update(torch.as_tensor(p)[None])
    allx = np.concatenate(parts)
    np.testing.assert_allclose(rms.mean[0].numpy(), allx.mean(0), rtol=1e-4)
    np.testing.assert_allclose(rms.var[0].numpy(), allx.var(0), rtol=1e-3)
    clone = RunningMeanStd(2)
    clone.load_state_dict(rms.state_dict())
    x = torch.randn(1, 3, 2)
    torch.testing.assert_close(clone.normalize(x), rms.normalize(x))


def test_running_statistics_weight_samples_by_the_mask_and_keep_seeds_apart() -> None:
    """A masked update equals an update with the real samples alone, per seed; a seed with no real sample
    keeps its statistics."""
    x = torch.arange(24.0).reshape(2, 6, 2)
    mask = torch.tensor([[1.0, 1.0, 0.0, 1.0, 0.0, 0.0], [0.0] * 6])
    both = RunningMeanStd(2, num_seeds=2)
    both.update(x, mask)
    alone = RunningMeanStd(2)
    alone.update(x[0, mask[0].bool()][None])
    torch.testing.assert_close(both.mean[0], alone.mean[0])
    torch.testing.assert_close(both.var[0], alone.var[0])
    torch.testing.assert_close(both.mean[1], torch.zeros(2, dtype=torch.float64))
    torch.testing.assert_close(both.var[1], torch.ones(2, dtype=torch.float64))
    assert both.count.tolist() == pytest.approx([3.0001, 1e-4])


def test_gaussian_log_prob_and_entropy() -> None:
    u, mean, log_std = torch.tensor([[0.5, -1.0]]), torch.tensor([[0.0, 0.0]]), torch.log(torch.tensor([[1.0, 2.0]]))
    expected = torch.distributions.Normal(mean, log_std.exp()).log_prob(u).sum(-1)
    torch.testing.assert_close(gaussian_log_prob(u, mean, log_std), expected)
    torch.testing.assert_close(
        gaussian_entropy(log_std), torch.distributions.Normal(mean, log_std.exp()).entropy().sum(-1)
    )


U = torch.tensor([[[[1.0], [-1.0], [1.0], [-1.0]]]]).expand(1, 4, 4, 1).contiguous()  # [seed, trials, T, A]
ADV = torch.tensor([1.0, -1.0, 1.0, -1.0]).expand(1, 4, 4).contiguous()


def test_ppo_update_moves_the_policy_towards_positive_advantages() -> None:
    mean = torch.nn.Parameter(torch.zeros(1, 1))  # [seed, A]
    old = gaussian_log_prob(U, torch.zeros_like(U), torch.zeros_like(U))
    data = PPOData(old, torch.zeros(1, 4, 4), ADV, torch.zeros(1, 4, 4), torch.ones(1, 4, 4))

    def evaluate(index: torch.Tensor):
        u = take_trials(U, index)
        m = mean[:, None, None].expand_as(u)
        return (
            gaussian_log_prob(u, m, torch.zeros_like(m)),
            torch.zeros(1, index.shape[1], 4),
            torch.zeros(1, index.shape[1], 4),
        )

    opt = torch.optim.Adam([mean], lr=0.05)
    stats = ppo_update(evaluate, [mean], opt, data, PPOConfig(), 3, 2, [torch.Generator().manual_seed(0)])
    assert mean.item() > 0.1
    assert {"loss/policy", "loss/value", "entropy", "approx_kl", "clip_fraction", "grad_norm"} <= stats.keys()
    with pytest.raises(ValueError, match="minibatches"):
        ppo_update(evaluate, [mean], opt, data, PPOConfig(), 1, 5, [torch.Generator()])


def test_ppo_config_validates() -> None:
    with pytest.raises(ValueError, match="clip"):
        PPOConfig(clip=1.5)
    with pytest.raises(ValueError, match="value_loss"):
        PPOConfig(value_loss="l1")  # type: ignore[arg-type]


def _update_problem():
    mean = torch.nn.Parameter(torch.zeros(1, 1))
    old = gaussian_log_prob(U, torch.zeros_like(U), torch.zeros_like(U))
    data = PPOData(old, torch.zeros(1, 4, 4), ADV, torch.ones(1, 4, 4), torch.ones(1, 4, 4))

    def evaluate(index: torch.Tensor):
        u = take_trials(U, index)
        m = mean[:, None, None].expand_as(u)
        zeros = torch.zeros(1, index.shape[1], 4)
        return gaussian_log_prob(u, m, torch.zeros_like(m)), zeros, zeros + mean[:, :, None]

    return mean, evaluate, data


def test_ppo_update_reads_nothing_back_and_returns_one_value_per_seed() -> None:
    mean, evaluate, data = _update_problem()
    opt = torch.optim.Adam([mean], lr=0.05)
    with host_reads() as calls:
        stats = ppo_update(evaluate, [mean], opt, data, PPOConfig(), 3, 2, [torch.Generator().manual_seed(0)])
    assert calls == []
    assert all(isinstance(v, torch.Tensor) and v.shape == (1,) for v in stats.values())
    assert {"loss/policy", "grad_norm", "explained_variance"} <= stats.keys()


def test_the_sync_counter_counts_reads_from_project_code_only() -> None:
    from metacard.core.device import fetch_means

    with host_reads() as calls:
        torch.ones(()).item()  # from this test file: not counted
        fetch_means({"x": torch.ones(())}, 1)  # the loop's one fetch: counted
    assert [c.split()[-1] for c in calls] == ["cpu", "tolist"]


def test_the_minibatch_statistics_are_means_summed_in_float64() -> None:
    """One epoch of two minibatches: each statistic is the float64 mean of the two steps' float32 values,
    exactly what summing Python floats gave before the statistics stayed on the device."""
    mean, evaluate, data = _update_problem()
    opt = torch.optim.Adam([mean], lr=0.05)
    gen = torch.Generator().manual_seed(0)
    order = torch.randperm(4, generator=torch.Generator().manual_seed(0)).chunk(2)
    policy_losses = []
    probe = [torch.nn.Parameter(mean.detach().clone())]
    probe_opt = torch.optim.Adam(probe, lr=0.05)
    for index in order:  # the same two steps by hand
        u = U[0, index]
        m = probe[0][0].expand_as(u)
        losses = ppo_losses(
            gaussian_log_prob(u, m, torch.zeros_like(m)),
            data.old_log_prob[0, index],
            data.advantages[0, index],
            torch.zeros(2, 4) + probe[0][0],
            data.old_values[0, index],
            data.returns[0, index],
            torch.zeros(2, 4),
            data.mask[0, index],
            PPOConfig(),
        )
        probe_opt.zero_grad()
        losses.total(PPOConfig()).backward()
        torch.nn.utils.clip_grad_norm_(probe, PPOConfig().max_grad_norm)
        probe_opt.step()
        policy_losses.append(losses.policy.item())
    stats = ppo_update(evaluate, [mean], opt, data, PPOConfig(), 1, 2, [gen])
    assert stats["loss/policy"].dtype == torch.float64
    assert float(stats["loss/policy"]) == (policy_losses[0] + policy_losses[1]) / 2


def test_explained_variance_is_a_tensor_and_nan_where_returns_are_constant() -> None:
    mask = torch.tensor([[1.0, 1.0, 1.0, 0.0]])
    returns = torch.tensor([[1.0, 2.0, 3.0, 50.0]])
    torch.testing.assert_close(explained_variance(returns, returns, mask), torch.tensor(1.0))
    # V = mean(R): Var(R − V) = Var(R), so 0
    torch.testing.assert_close(explained_variance(torch.full((1, 4), 2.0), returns, mask), torch.tensor(0.0))
    assert torch.isnan(explained_variance(torch.zeros(1, 4), torch.ones(1, 4), mask))


def test_running_statistics_live_on_their_device_and_load_from_cpu_tensors() -> None:
    rms = RunningMeanStd(2, "meta")
    assert rms.mean.device.type == "meta" and rms.var.dtype == torch.float64
    cpu = RunningMeanStd(2)
    cpu.update(torch.randn(1, 5, 2, generator=torch.Generator().manual_seed(0)))
    rms.load_state_dict(cpu.state_dict())
    assert rms.mean.device.type == "meta" and rms.count.device.type == "meta"


def test_a_step_crosses_to_the_device_in_one_copy(monkeypatch: pytest.MonkeyPatch) -> None:
    act, rew, active = np.ones((3, 2), np.float32), np.arange(3, dtype=np.float32), np.array([True, False, True])
    with count_host_copies(monkeypatch) as copies:
        a, r, on = step_to_device(torch.device("cpu"), 1, act, rew, active)
    assert len(copies) == 1
    torch.testing.assert_close(a, torch.ones(1, 3, 2))
    assert r[0, :, 0].tolist() == [0.0, 1.0, 2.0] and on[0, :, 0].tolist() == [1.0, 0.0, 1.0]
    raw, clipped = host_actions(torch.tensor([[[-3.0, 0.5], [2.0, -0.25]]]))
    np.testing.assert_array_equal(clipped, [[-1.0, 0.5], [1.0, -0.25]])
    assert raw[0, 0] == -3.0 and clipped.dtype == np.float32
