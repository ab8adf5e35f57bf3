"""The on-policy core shared by RL² and variBAD (`baselines.ppo`), pinned on tiny hand-made tensors: GAE with
a time-out and a terminal in one sequence, the clipped surrogate's gradient on each side of the clip range,
value clipping's gradient, the total loss, per-seed advantage normalisation; and how the two recurrent agents
use it: the recurrent state carried across the episodes of a trial and rebuilt exactly at update time, and
which networks each of variBAD's ELBO terms trains."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import baselines.rl2
import baselines.varibad
from baselines.ppo import PPOConfig, PPOLosses, gae, normalize, ppo_losses, previous_step
from baselines.varibad import ELBOTerms, VariBADConfig
from metacard.core.protocols import TrialBatch
from tests.helpers import VARIBAD_TINY, Spy, random_trials, rl2_agent, varibad_agent

OBS, ACT = 2, 2


def t(x: object) -> torch.Tensor:
    return torch.tensor(x, dtype=torch.float32)


# ---- GAE ------------------------------------------------------------------------------------------------


def test_gae_by_hand_with_a_time_out_and_a_terminal_in_one_sequence() -> None:
    # γ = 0.9, λ = 0.8 (γλ = 0.72). Step 1 is cut by a time-out (bootstrap from the true s'_2: V = 4.0),
    # step 3 is a true terminal (its bootstrap 100 is never read).
    #   δ3 = 4 − 2.0 = 2.0                δ2 = 3 + .9·2.0 − 1.5 = 3.3
    #   δ1 = 2 + .9·4.0 − 1.0 = 4.6       δ0 = 1 + .9·1.0 − 0.5 = 1.4
    #   A3 = 2.0   A2 = 3.3 + .72·2.0 = 4.74   A1 = 4.6 (trace cut)   A0 = 1.4 + .72·4.6 = 4.712
    rewards, values = t([[1.0, 2.0, 3.0, 4.0]]), t([[0.5, 1.0, 1.5, 2.0]])
    terminated, truncated = t([[0.0, 0.0, 0.0, 1.0]]), t([[0.0, 1.0, 0.0, 0.0]])
    bootstrap = t([[0.0, 4.0, 0.0, 100.0]])
    out = gae(rewards, values, terminated, truncated, bootstrap, 0.9, 0.8)
    torch.testing.assert_close(out.advantages, t([[4.712, 4.6, 4.74, 2.0]]))
    torch.testing.assert_close(out.returns, t([[5.212, 5.6, 6.24, 4.0]]))  # the λ-returns A + V


def test_gae_with_lambda_zero_is_the_td_error_and_with_lambda_one_the_monte_carlo_advantage() -> None:
    # one episode of 3 steps ending in a terminal, seeds on the leading axis [K=2, B=1, T=3]
    rewards = t([[[1.0, 2.0, 3.0]], [[-1.0, 0.0, 5.0]]])
    values = t([[[0.5, 1.0, 1.5]], [[2.0, -1.0, 0.0]]])
    terminated = t([[[0.0, 0.0, 1.0]]] * 2)
    none = torch.zeros(2, 1, 3)
    td = gae(rewards, values, terminated, none, none, 0.5, 0.0).advantages
    # δ_t = r_t + γ V_{t+1} − V_t (V after the terminal is 0)
    torch.testing.assert_close(td, t([[[1.0, 1.75, 1.5]], [[-3.5, 1.0, 5.0]]]))
    mc = gae(rewards, values, terminated, none, none, 0.5, 1.0).advantages
    # Σ_k γ^k r_{t+k} − V_t: (1 + 1 + .75, 2 + 1.5, 3) − V and (−1 + 0 + 1.25, 0 + 2.5, 5) − V
    torch.testing.assert_close(mc, t([[[2.25, 2.5, 1.5]], [[-1.75, 3.5, 5.0]]]))


# ---- the clipped surrogate and the value loss ---------------------------------------------------------


def _policy_loss(log_prob: torch.Tensor, advantages: torch.Tensor, clip: float) -> PPOLosses:
    n = log_prob.shape[-1]
    zeros, ones = torch.zeros(1, n), torch.ones(1, n)
    cfg = PPOConfig(clip=clip, normalize_rewards=False)
    return ppo_losses(log_prob, zeros, advantages, zeros, zeros, zeros, zeros, ones, cfg)


RATIOS = [1.3, 0.7, 1.3, 0.7, 1.1, 0.9]
ADVANTAGES = [1.0, -1.0, -1.0, 1.0, 2.0, -1.0]


def test_clipped_surrogate_value_and_gradient_on_each_side_of_the_clip_range() -> None:
    # ε = 0.2; L = −mean_t min(ρ_t A_t, clip(ρ_t, 0.8, 1.2) A_t), ρ_t = exp(log π − log π_old)
    #   ρ = 1.3, A = +1 -> 1.2 (clipped: no gradient)    ρ = 0.7, A = −1 -> −0.8 (clipped: no gradient)
    #   ρ = 1.3, A = −1 -> −1.3 (the unclipped side)       ρ = 0.7, A = +1 -> 0.7 (the unclipped side)
    #   ρ = 1.1, A = +2 -> 2.2 (inside)                    ρ = 0.9, A = −1 -> −0.9 (inside)
    # L = −1.1 / 6; ∂L/∂log π_t = −ρ_t A_t / 6 where the min takes ρ A, 0 where it takes the clipped term
    log_prob = torch.log(t([RATIOS])).requires_grad_()
    out = _policy_loss(log_prob, t([ADVANTAGES]), clip=0.2)
    torch.testing.assert_close(out.policy, t(-1.1 / 6))
    torch.testing.assert_close(out.clip_fraction, t(4 / 6))
    out.policy.backward()
    want = [0.0, 0.0, 1.3 / 6, -0.7 / 6, -2.2 / 6, 0.9 / 6]
    torch.testing.assert_close(log_prob.grad, t([want]))


def test_the_clip_range_is_the_configured_epsilon() -> None:
    # ε = 0.05: ρ = 1.1 with A > 0 and ρ = 0.9 with A < 0 are now outside, on the clipped side
    log_prob = torch.log(t([RATIOS])).requires_grad_()
    out = _policy_loss(log_prob, t([ADVANTAGES]), clip=0.05)
    # 1.05 + (−0.95) + (−1.3) + 0.7 + 2·1.05 + (−0.95) = 0.65
    torch.testing.assert_close(out.policy, t(-0.65 / 6))
    out.policy.backward()
    torch.testing.assert_close(log_prob.grad, t([[0.0, 0.0, 1.3 / 6, -0.7 / 6, 0.0, 0.0]]))


def test_clipped_value_loss_value_and_gradient() -> None:
    # V_old = 0.3, R = 1, ε = 0.2, squared error, ½·mean_t max((V − R)², (V_old + clip(V − V_old, ±ε) − R)²)
    #   V = 0.8: (−0.2)² = 0.04 vs V_c = 0.5: 0.25 -> the clipped term, constant in V: no gradient
    #   V = −0.2: 1.44 vs V_c = 0.1: 0.81 -> the unclipped term: ∂/∂V = (V − R) / 3 = −0.4
    #   V = 0.4 (inside): 0.36 both -> ∂/∂V = (V − R) / 3 = −0.2
    values = t([[0.8, -0.2, 0.4]]).requires_grad_()
    zeros, ones = torch.zeros(1, 3), torch.ones(1, 3)
    cfg = PPOConfig(clip=0.2, value_loss="mse", clip_value=True, normalize_rewards=False)
    out = ppo_losses(zeros, zeros, zeros, values, torch.full((1, 3), 0.3), ones, zeros, ones, cfg)
    torch.testing.assert_close(out.value, t(0.5 * (0.25 + 1.44 + 0.36) / 3))
    out.value.backward()
    torch.testing.assert_close(values.grad, t([[0.0, -0.4, -0.2]]))


def test_total_loss_adds_the_weighted_value_loss_and_subtracts_the_entropy_bonus() -> None:
    losses = PPOLosses(policy=t(1.0), value=t(2.0), entropy=t(3.0), approx_kl=t(0.0), clip_fraction=t(0.0))
    # 1 + 0.25·2 − 0.1·3
    torch.testing.assert_close(losses.total(PPOConfig(value_coef=0.25, entropy_coef=0.1)), t(1.2))


def test_advantages_are_standardised_over_each_seeds_real_steps_by_hand() -> None:
    # seed 0: real (1, 2, 3) -> mean 2, var 2/3; its padding 99 is scaled but not counted
    # seed 1: (10, 10, 10, 30) -> mean 15, var 75
    x = t([[[1.0, 2.0, 3.0, 99.0]], [[10.0, 10.0, 10.0, 30.0]]])
    mask = t([[[1.0, 1.0, 1.0, 0.0]], [[1.0, 1.0, 1.0, 1.0]]])
    s0, s1 = math.sqrt(2 / 3), math.sqrt(75.0)
    want = t([[[-1 / s0, 0.0, 1 / s0, 97 / s0]], [[-5 / s1, -5 / s1, -5 / s1, 15 / s1]]])
    torch.testing.assert_close(normalize(x, mask), want)


# ---- recurrent state and trial inputs -----------------------------------------------------------------


def test_previous_step_inputs_shift_by_one_and_flag_the_first_step_of_each_later_episode() -> None:
    # one trial of two episodes, steps 0-1 and 2-3
    act = t([[[[0.1, 0.2], [0.3, 0.4], [0.5, 0.6], [0.7, 0.8]]]])
    rew = t([[[1.0, 2.0, 3.0, 4.0]]])
    episode_end = t([[[0.0, 1.0, 0.0, 1.0]]])
    zeros, ones = torch.zeros(1, 1, 4), torch.ones(1, 1, 4)
    trials = TrialBatch(torch.zeros(1, 1, 4, OBS), act, act, rew, torch.zeros(1, 1, 4, OBS), zeros, episode_end, ones)
    prev_act, prev_rew, new_episode = previous_step(trials)
    torch.testing.assert_close(prev_act, t([[[[0.0, 0.0], [0.1, 0.2], [0.3, 0.4], [0.5, 0.6]]]]))
    torch.testing.assert_close(prev_rew[..., 0], t([[[0.0, 1.0, 2.0, 3.0]]]))
    torch.testing.assert_close(new_episode[..., 0], t([[[0.0, 0.0, 1.0, 0.0]]]))


LENGTHS = (3, 3)  # two episodes in one trial


def _act_one_trial(agent: object, seed: int = 0) -> TrialBatch:
    """Step ``agent`` (one slot) through a fixed trial of ``LENGTHS`` episodes with mean actions, as the
    harness does: one ``reset`` for the trial, ``end_episode`` between its episodes. Returns the trial."""
    rng = np.random.default_rng(seed)
    n = sum(LENGTHS)
    obs = rng.normal(size=(n, OBS)).astype(np.float32)
    next_obs = rng.normal(size=(n, OBS)).astype(np.float32)
    rew = rng.normal(size=n).astype(np.float32) * 2.0
    ends = np.cumsum(LENGTHS) - 1
    agent.reset(1, torch.Generator().manual_seed(1))
    actions = []
    for step in range(n):
        a = agent.act(obs[step : step + 1], deterministic=True)
        agent.observe(obs[step : step + 1], a, rew[step : step + 1], next_obs[step : step + 1], np.ones(1, bool))
        actions.append(a[0])
        if step in ends[:-1]:
            agent.end_episode(np.array([0]), infer=True)
    episode_end = np.zeros(n, np.float32)
    episode_end[ends] = 1.0

    def trial(x: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x, np.float32))[None, None]

    return TrialBatch(
        obs=trial(obs),
        act=trial(np.stack(actions)),
        raw_act=trial(agent.raw_actions()[0]),
        rew=trial(rew),
        next_obs=trial(next_obs),
        terminated=torch.zeros(1, 1, n),
        episode_end=trial(episode_end),
        mask=torch.ones(1, 1, n),
    )


def _sharp_policy(head: torch.nn.Module) -> None:
    """Scale a Gaussian head's mean layer up (its orthogonal gain 0.01 starts every mean near 0), so that an
    input the policy did not act on moves the mean by many σ."""
    with torch.no_grad():
        head.mean.weight.mul_(100.0)


def test_rl2_update_replays_the_acting_gru_state_carried_across_the_trials_episodes() -> None:
    agent = rl2_agent(init_std=0.05)
    _sharp_policy(agent.net.pi)
    trials = _act_one_trial(agent)
    with torch.no_grad():
        mean, _, _ = agent.net.heads(agent.net.gru.unroll(agent.sequence_inputs(trials))[0])
        torch.testing.assert_close(mean, trials.raw_act, rtol=1e-5, atol=1e-6)  # u = mean when acting
        # the second episode does not restart from h = 0: its first step reads the first episode's state
        second = TrialBatch(*(getattr(trials, f)[:, :, LENGTHS[0] :] for f in TrialBatch.__dataclass_fields__))
        fresh, _, _ = agent.net.heads(agent.net.gru.unroll(agent.sequence_inputs(second))[0])
    assert (fresh[0, 0, 0] - mean[0, 0, LENGTHS[0]]).abs().max() > 0.05


@pytest.mark.parametrize("method", ["rl2", "varibad"])
def test_behaviour_log_probs_at_update_are_those_of_the_acting_policy(
    method: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    # a trial acted with mean actions (u_t = μ_t) has log π_old(u_t) = −Σ_j (log σ_j + ½ log 2π), the density's
    # maximum, at every step, if and only if ``learn`` rebuilds each step's recurrent input exactly
    # (RL²: h_t over (s_t, a_{t−1}, r_{t−1}, d_t); variBAD: the belief q_t after t transitions, q_0 the prior)
    if method == "rl2":
        agent = rl2_agent(init_std=0.05)
        _sharp_policy(agent.net.pi)
    else:
        agent = varibad_agent(init_std=0.05)
        _sharp_policy(agent.policy.pi)
    module = baselines.rl2 if method == "rl2" else baselines.varibad
    spy = Spy(monkeypatch, module, "prepare_trials")
    trials = _act_one_trial(agent)
    agent.learn(trials, 1, 1)
    ((args, _),) = spy.calls
    old_log_prob = args[2]  # [1, 1, L]
    peak = -ACT * (math.log(0.05) + 0.5 * math.log(2 * math.pi))
    torch.testing.assert_close(old_log_prob, torch.full_like(old_log_prob, peak), rtol=0, atol=1e-3)


# ---- variBAD's ELBO ------------------------------------------------------------------------------------


def test_each_elbo_term_trains_the_encoder_and_only_its_own_decoder() -> None:
    agent = varibad_agent(decode_state=True)
    nets = {
        "encoder": agent.encoder,
        "reward_decoder": agent.reward_decoder,
        "state_decoder": agent.state_decoder,
        "policy": agent.policy,
    }
    terms = agent.vae_losses(random_trials())
    want = {
        "reward": {"encoder", "reward_decoder"},  # (r̂(s, a, s', m) − r)²
        "state": {"encoder", "state_decoder"},  # (ŝ'(s, a, m) − s')²
        "kl": {"encoder"},  # KL(q_t ‖ q_{t−1})
    }
    for name, reached in want.items():
        got = set()
        for net_name, module in nets.items():
            params = list(module.parameters())
            grads = torch.autograd.grad(getattr(terms, name).sum(), params, retain_graph=True, allow_unused=True)
            if any(g is not None and float(g.abs().sum()) > 0 for g in grads):
                got.add(net_name)
        assert got == reached, name


def test_elbo_total_weights_each_term_by_its_own_coefficient() -> None:
    cfg = VariBADConfig(**{**VARIBAD_TINY, "reward_loss_coef": 2.0, "state_loss_coef": 3.0, "kl_weight": 0.5})
    terms = ELBOTerms(reward=t([1.0]), state=t([10.0]), kl=t([100.0]))
    torch.testing.assert_close(terms.total(cfg), t([2.0 + 30.0 + 50.0]))
