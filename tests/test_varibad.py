"""variBAD: belief semantics, the ELBO terms by hand, gradient routing (no RL gradient into the encoder), contract,
device contract (on-device VAE buffer, no host sync in ``learn``)."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch

from baselines.varibad import (
    VariBADConfig,
    gaussian_kl,
    kl_to_previous,
    subsample,
)
from harness.config.run_config import resolve
from harness.training.collect import rollout
from harness.training.onpolicy import trials_from_rollout
from metacard.core.buffers import TrialBuffer, load_buffer_states, stack_buffer_states
from metacard.core.protocols import OnPolicyAgent, TrialBatch
from metacard.core.types import TransitionBatch
from tests.device_checks import host_reads
from tests.helpers import act_and_observe, random_trials, short_trainer, varibad_agent

OBS, ACT = 2, 2


def test_belief_starts_at_the_learned_prior_is_kept_across_episodes_and_reset_at_a_new_task() -> None:
    agent = varibad_agent()
    agent.reset(3, torch.Generator().manual_seed(1))
    with torch.no_grad():
        prior_mu, prior_logvar = agent.encoder.posterior(torch.zeros(1, 1, agent.cfg.encoder_hidden))
    torch.testing.assert_close(agent.mu, prior_mu.expand(1, 3, -1))
    torch.testing.assert_close(agent.logvar, prior_logvar.expand(1, 3, -1))
    obs = np.random.default_rng(0).normal(size=(3, OBS)).astype(np.float32)
    for _ in range(3):
        act_and_observe(agent, obs)
    mu = agent.mu.clone()
    assert not torch.allclose(mu, prior_mu.expand(1, 3, -1))
    agent.end_episode(np.array([0, 1, 2]), infer=False)
    torch.testing.assert_close(agent.mu, mu)
    np.testing.assert_array_equal(agent.belief_mean(), mu[0].numpy())
    act_and_observe(agent, obs, active=np.array([True, False, True]))
    torch.testing.assert_close(agent.mu[0, 1], mu[0, 1])  # an inactive slot's belief does not move
    agent.reset(3, torch.Generator().manual_seed(1))
    torch.testing.assert_close(agent.mu, prior_mu.expand(1, 3, -1))


def test_gaussian_kl_by_hand() -> None:
    z = torch.zeros(1)
    # KL(N(1, 1) ‖ N(0, 1)) = ½ (0 − 0 − 1 + 1 + 1) = 0.5
    torch.testing.assert_close(gaussian_kl(torch.ones(1), z, z, z), torch.tensor(0.5))
    # KL(N(0, 2) ‖ N(0, 1)) = ½ (−ln 2 − 1 + 2) ;  KL(N(0, 1) ‖ N(1, 2)) = ½ (ln 2 − 1 + ½ + ½)
    ln2 = torch.tensor([math.log(2.0)])
    torch.testing.assert_close(gaussian_kl(z, ln2, z, z), torch.tensor(0.5 * (1 - math.log(2))))
    torch.testing.assert_close(gaussian_kl(z, z, torch.ones(1), ln2), torch.tensor(0.5 * math.log(2)))


def test_kl_is_to_the_previous_posterior_with_a_standard_normal_before_the_prior() -> None:
    mu = torch.tensor([[[1.0], [1.0], [3.0]]])  # q_0, q_1, q_2 with Z = 1
    logvar = torch.tensor([[[0.0], [math.log(2.0)], [math.log(2.0)]]])
    kl = kl_to_previous(mu, logvar)[0]
    # q_0 vs N(0, 1): 0.5;  q_1 = N(1, 2) vs q_0 = N(1, 1): ½(−ln2 − 1 + 2);  q_2 = N(3, 2) vs q_1: ½(0 − 1 + 1 + 4/2)
    torch.testing.assert_close(kl, torch.tensor([0.5, 0.5 * (1 - math.log(2)), 1.0]))


def test_subsample_picks_distinct_valid_indices_and_zero_weights_filler() -> None:
    valid = torch.tensor([[[1.0, 1, 1, 1, 1, 1], [1, 1, 0, 0, 0, 0]]])  # one seed, two rows
    index, weight = subsample(valid, 4, [torch.Generator().manual_seed(0)])
    index, weight = index[0], weight[0]
    assert index.shape == (2, 4)
    assert len(set(index[0].tolist())) == 4 and weight[0].tolist() == [1.0] * 4
    assert set(index[1, :2].tolist()) == {0, 1} and weight[1].tolist() == [1.0, 1.0, 0.0, 0.0]
    everything, w = subsample(valid, None, [torch.Generator()])
    assert everything.shape == (1, 2, 6) and torch.equal(w, valid)


def test_elbo_terms_match_a_hand_computation_over_every_posterior_and_every_transition() -> None:
    agent = varibad_agent(decode_state=True, subsample_elbos=None, subsample_decodes=None, tbptt_steps=None)
    trials = random_trials()
    gen_state = agent.generators[0].get_state()
    terms = agent.vae_losses(trials)
    with torch.no_grad():
        mu, logvar = (x[0] for x in agent.encoder.posteriors(trials))  # [n, T + 1, Z] of the one seed
        eps = torch.randn(mu.shape, generator=torch.Generator().set_state(gen_state))
        trials = trials.seed(0)
        obs, act, next_obs, rewards = trials.obs[0], trials.act[0], trials.next_obs[0], trials.rew[0]
        lengths = trials.mask[0].sum(1).long().tolist()
        rew, state, kl = 0.0, 0.0, 0.0
        for i, length in enumerate(lengths):
            for t in range(length + 1):  # q_0 (prior) .. q_T
                m = mu[i, t] + (0.5 * logvar[i, t]).exp() * eps[i, t]
                prev_mu = mu[i, t - 1] if t else torch.zeros_like(m)
                prev_lv = logvar[i, t - 1] if t else torch.zeros_like(m)
                var, prev_var = logvar[i, t].exp(), prev_lv.exp()
                kl += float(
                    0.5 * (prev_lv - logvar[i, t] - 1 + var / prev_var + (mu[i, t] - prev_mu) ** 2 / prev_var).sum()
                )
                for j in range(length):  # decode the whole trial, past and future ([None]: the seed axis)
                    r_hat = agent.reward_decoder(m[None], obs[i, j][None], act[i, j][None], next_obs[i, j][None])
                    rew += float((r_hat - rewards[i, j]) ** 2)
                    s_hat = agent.state_decoder(m[None], obs[i, j][None], act[i, j][None])
                    state += float(((s_hat - next_obs[i, j]) ** 2).mean())
    n = len(lengths)
    assert terms.reward.item() == pytest.approx(rew / n, rel=1e-4)
    assert terms.state.item() == pytest.approx(state / n, rel=1e-4)
    assert terms.kl.item() == pytest.approx(kl / n, rel=1e-4)
    cfg = agent.cfg
    total = cfg.reward_loss_coef * terms.reward + cfg.state_loss_coef * terms.state + cfg.kl_weight * terms.kl
    torch.testing.assert_close(terms.total(cfg), total)


def test_subsampled_elbo_is_finite_and_tbptt_keeps_gradients_flowing() -> None:
    agent = varibad_agent(subsample_elbos=3, subsample_decodes=2, tbptt_steps=2)
    terms = agent.vae_losses(random_trials())
    terms.total(agent.cfg).backward()
    assert all(torch.isfinite(t) for t in (terms.reward, terms.kl))
    assert agent.encoder.gru.weight_hh.grad.abs().sum() > 0


def test_no_policy_gradient_reaches_the_encoder() -> None:
    """PPO steps the policy only; the VAE steps the encoder and decoders only."""
    cfg, suite, agent, trainer = short_trainer("varibad", **{"algo.num_vae_updates": 0})
    trials, _ = trainer.collect(trainer.sample_tasks())
    trainer.close()
    enc = copy.deepcopy(agent.encoder.state_dict())
    pol = copy.deepcopy(agent.policy.state_dict())
    agent.learn(trials, 2, 1)
    assert all(torch.equal(enc[k], v) for k, v in agent.encoder.state_dict().items())
    assert any(not torch.equal(pol[k], v) for k, v in agent.policy.state_dict().items())
    agent.policy.zero_grad()
    agent.vae_losses(trials).total(agent.cfg).backward()
    assert all(p.grad is None for p in agent.policy.parameters())
    assert agent.encoder.gru.weight_ih.grad.abs().sum() > 0
    pol = copy.deepcopy(agent.policy.state_dict())
    agent.vae_step()
    assert all(torch.equal(pol[k], v) for k, v in agent.policy.state_dict().items())
    assert any(not torch.equal(enc[k], v) for k, v in agent.encoder.state_dict().items())


def test_policy_inputs_at_update_reproduce_the_acting_beliefs() -> None:
    cfg, suite, agent, trainer = short_trainer("varibad")
    trainer.run_iteration(lambda: 0.0)  # non-trivial normalisers and weights
    trainer.vec.set_tasks(suite.train_tasks[:2])
    agent.reset(2, torch.Generator().manual_seed(3))
    out = rollout(
        trainer.vec,
        agent,
        np.random.default_rng(0),
        num_slots=2,
        deterministic=True,
        num_episodes=3,
        between_episodes=lambda s, _d: agent.end_episode(s, infer=True),
    )
    trials = trials_from_rollout(out, agent.raw_actions())
    trainer.close()
    with torch.no_grad():
        mu, logvar = agent.encoder.posteriors(trials)
        obs, latent = agent.policy_inputs(trials.obs, mu[:, :, :-1], logvar[:, :, :-1])
        mean, _, _ = agent.policy(obs, latent)
    torch.testing.assert_close(mean, trials.raw_act, atol=1e-5, rtol=1e-5)


def test_dynamics_tasks_decode_states_and_reward_tasks_do_not() -> None:
    assert resolve("varibad", "point-robot-wind", budget="smoke").algo.decode_state
    assert not resolve("varibad", "point-robot", budget="smoke").algo.decode_state
    assert resolve("varibad", "point-robot", budget="smoke").algo.decode_reward
    with pytest.raises(ValueError, match="decoder"):
        VariBADConfig(decode_reward=False, decode_state=False)


def test_precollection_delays_every_update() -> None:
    cfg, suite, agent, trainer = short_trainer("varibad", **{"algo.precollect_frames": 10_000})
    trials, _ = trainer.collect(trainer.sample_tasks())
    trainer.close()
    before = copy.deepcopy(agent.state_dict()["nets"])
    stats = agent.learn(trials, 1, 1)
    assert stats == {"vae/buffer_trials": 2.0}
    assert all(torch.equal(before[n][k], v) for n, s in agent.state_dict()["nets"].items() for k, v in s.items())


def _stored(buffer: TrialBuffer) -> list[dict[str, torch.Tensor]]:
    """The buffer's trials in slot order, each cut to its own length."""
    lengths = buffer.lengths[: len(buffer)].tolist()
    return [{f: buffer.storage[f][i, :n] for f in TrialBuffer.FIELDS} for i, n in enumerate(lengths)]


def _fifo(batches: list[TrialBatch], capacity: int) -> list[dict[str, torch.Tensor]]:
    """The buffer before ebd24ea, a list of trials overwritten in turn: what the device buffer must hold."""
    trials: list[dict[str, torch.Tensor]] = []
    slot = 0
    for batch in batches:
        for e, n in enumerate(batch.mask[0].sum(1).long().tolist()):
            trial = {f: getattr(batch, f)[0, e, :n] for f in TrialBuffer.FIELDS}
            if len(trials) < capacity:
                trials.append(trial)
            else:
                trials[slot] = trial
            slot = (slot + 1) % capacity
    return trials


@pytest.mark.parametrize("capacity", [4, 2, 100])
def test_vae_buffer_keeps_the_most_recent_trials_in_fifo_slots(capacity: int) -> None:
    buffer = TrialBuffer(capacity)
    batches = [random_trials(seed=seed) for seed in range(3)]  # 3 trials each; capacity 2 < one batch
    batches.append(random_trials(n=3, length=4, seed=3))  # shorter trials into longer rows
    for batch in batches:
        buffer.add(batch)
    expected = _fifo(batches, capacity)
    assert len(buffer) == len(expected) and buffer.frames_added == 3 * (6 + 4 + 6) + 3 * 4
    for got, want in zip(_stored(buffer), expected, strict=True):
        for f in TrialBuffer.FIELDS:
            torch.testing.assert_close(got[f], want[f], rtol=0, atol=0)
    rows = buffer.storage["obs"][: len(buffer)]
    steps = torch.arange(rows.shape[1])
    assert torch.all(rows[steps.expand(len(buffer), -1) >= buffer.lengths[: len(buffer), None]] == 0)


def test_vae_batches_are_distinct_trials_padded_to_the_longest_stored() -> None:
    buffer = TrialBuffer(4)
    batch = random_trials(seed=0)  # lengths 6, 4, 6
    buffer.add(batch)
    sample = buffer.sample(10, torch.Generator().manual_seed(0))
    assert sample.num_trials == 3 and sample.obs.shape[2] == 6
    assert sorted(sample.mask[0].sum(1).tolist()) == [4.0, 6.0, 6.0]
    order = torch.randperm(3, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(sample.rew[0], batch.rew[0, order])  # the same draws as before ebd24ea, on the device
    two = buffer.sample(2, torch.Generator().manual_seed(1))
    assert two.num_trials == 2 and len(set(two.rew[0, :, 0].tolist())) == 2


def test_vae_buffers_round_trip_alone_and_as_a_seed_axis() -> None:
    """A buffer's state reloads into an identical buffer; the seeds' buffers stacked along a seed axis (the
    agent's checkpoint) unstack into each seed's exact buffer, its own trial length included."""
    buffers = [TrialBuffer(5), TrialBuffer(5)]
    for seed in range(2):
        buffers[0].add(random_trials(seed=seed))
        buffers[1].add(random_trials(length=4, seed=10 + seed))  # shorter trials: padded when stacked
    clones = [TrialBuffer(5), TrialBuffer(5)]
    load_buffer_states(clones, copy.deepcopy(stack_buffer_states(buffers)))
    lone = TrialBuffer(5)
    lone.load_state_dict(copy.deepcopy(buffers[1].state_dict()))
    for other, buffer in ((clones[0], buffers[0]), (clones[1], buffers[1]), (lone, buffers[1])):
        assert (len(other), other.next, other.frames_added) == (len(buffer), buffer.next, buffer.frames_added)
        assert other.max_length == buffer.max_length
        for a, b in zip(_stored(other), _stored(buffer), strict=True):
            assert all(torch.equal(a[f], b[f]) for f in TrialBuffer.FIELDS)
        for f in TrialBuffer.FIELDS:
            torch.testing.assert_close(other.storage[f][: len(other)], buffer.storage[f][: len(buffer)])


def test_contract_shapes_update_and_state_dict_round_trip() -> None:
    cfg, suite, agent, trainer = short_trainer("varibad")
    assert isinstance(agent, OnPolicyAgent)
    assert agent.latent_dim == cfg.algo.latent_dim
    before = copy.deepcopy(agent.state_dict()["nets"])
    trainer.run_iteration(lambda: 0.0)
    trainer.close()
    after = agent.state_dict()["nets"]
    for net in ("encoder", "policy", "reward_decoder"):
        assert any(not torch.equal(before[net][k], v) for k, v in after[net].items()), net
    clone = short_trainer("varibad")[2]
    clone.load_state_dict(copy.deepcopy(agent.state_dict()))
    assert len(clone.buffers[0]) == len(agent.buffers[0])
    obs = np.random.default_rng(3).normal(size=(4, OBS)).astype(np.float32)
    acts = []
    for a in (agent, clone):
        a.reset(4, torch.Generator().manual_seed(7))
        first = a.act(obs, deterministic=False)
        a.observe(obs, first, np.ones(4, np.float32), obs, np.ones(4, bool))
        acts.append(np.stack([first, a.act(obs, deterministic=False)]))
        assert np.all(np.abs(acts[-1]) <= 1.0)
    np.testing.assert_array_equal(acts[0], acts[1])
    ctx = TransitionBatch(*(torch.randn(2, 5, d) for d in (OBS, ACT, 1, OBS)), torch.zeros(2, 5, 1))
    agent.condition(np.array([0, 3]), ctx)
    assert agent.belief_mean().shape == (4, cfg.algo.latent_dim)


@pytest.mark.parametrize("precollect_frames", [0, 10_000])
def test_learn_reads_nothing_back_to_the_host(precollect_frames: int) -> None:
    overrides = {"schedule.num_tasks": 4, "algo.num_vae_updates": 2, "algo.precollect_frames": precollect_frames}
    cfg, suite, agent, trainer = short_trainer("varibad", **overrides)
    trials, _ = trainer.collect(trainer.sample_tasks())
    trainer.close()
    with host_reads() as calls:
        stats = agent.learn(trials, 2, 2)
    # before pre-collection ends, the buffers' step counts are read once per learn to know whether it has
    assert [c.split()[-1] for c in calls] == (["__int__"] if precollect_frames else [])
    floats = {"vae/buffer_trials"} if precollect_frames else {"vae/buffer_trials", "lr"}
    assert {k for k, v in stats.items() if isinstance(v, float)} == floats
    assert all(v.shape == (1,) for v in stats.values() if isinstance(v, torch.Tensor))  # one value per seed
    assert agent.buffers[0].storage["obs"].device == agent.device
