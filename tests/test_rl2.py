"""RL²: recurrent-state semantics, acting/learning consistency, end-to-end gradients, contract, device contract."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from harness.training.collect import rollout
from harness.training.onpolicy import trials_from_rollout
from metacard.core.protocols import OnPolicyAgent
from metacard.core.types import TrainBatch
from tests.device_checks import host_reads
from tests.helpers import act_and_observe, rl2_agent, short_trainer

OBS, ACT = 2, 2


def test_hidden_state_is_kept_across_episodes_and_reset_at_a_new_task() -> None:
    agent = rl2_agent()
    obs = np.random.default_rng(0).normal(size=(3, OBS)).astype(np.float32)
    agent.reset(3, torch.Generator().manual_seed(1))
    assert torch.count_nonzero(agent.h) == 0
    for _ in range(4):
        act_and_observe(agent, obs)
    h = agent.h.clone()
    assert torch.count_nonzero(h) > 0
    agent.end_episode(np.array([0, 1]), infer=False)  # infer is irrelevant to a recurrent agent
    agent.end_episode(np.array([2]), infer=True)
    torch.testing.assert_close(agent.h, h)
    torch.testing.assert_close(agent.belief_mean(), h[0].numpy())
    assert agent.new_episode.flatten().tolist() == [1.0, 1.0, 1.0]
    agent.reset(3, torch.Generator().manual_seed(1))  # new task = new trial
    assert torch.count_nonzero(agent.h) == 0 and torch.count_nonzero(agent.prev_act) == 0
    assert torch.count_nonzero(agent.new_episode) == 0


def test_inactive_slots_keep_their_state() -> None:
    agent = rl2_agent()
    obs = np.ones((3, OBS), np.float32)
    agent.reset(3, torch.Generator().manual_seed(1))
    act_and_observe(agent, obs)
    h = agent.h.clone()
    act_and_observe(agent, obs, active=np.array([True, False, True]))
    torch.testing.assert_close(agent.h[0, 1], h[0, 1])
    assert not torch.equal(agent.h[0, 0], h[0, 0])
    assert [len(r) for r in agent.raw_actions()] == [2, 1, 2]


def test_the_gru_input_carries_the_previous_action_reward_and_new_episode_flag() -> None:
    agent = rl2_agent()
    obs = np.zeros((2, OBS), np.float32)
    agent.reset(2, torch.Generator().manual_seed(1))
    act = act_and_observe(agent, obs, rew=0.7)
    np.testing.assert_allclose(agent.prev_act[0].numpy(), act)
    np.testing.assert_allclose(agent.prev_rew.numpy(), 0.7)
    agent.end_episode(np.array([1]), infer=True)
    assert agent.new_episode.flatten().tolist() == [0.0, 1.0]
    act_and_observe(agent, obs)
    assert agent.new_episode.flatten().tolist() == [0.0, 0.0]


def test_actions_are_clipped_gaussian_samples_in_range() -> None:
    agent = rl2_agent(init_std=5.0)
    agent.reset(64, torch.Generator().manual_seed(1))
    obs = np.zeros((64, OBS), np.float32)
    act = act_and_observe(agent, obs)
    raw = agent.raw_actions()
    assert act.shape == (64, ACT) and np.all(np.abs(act) <= 1.0)
    np.testing.assert_array_equal(act, np.clip(np.stack([r[0] for r in raw]), -1, 1))
    assert np.abs(np.stack([r[0] for r in raw])).max() > 1.0  # raw samples are kept unclipped for PPO


def test_sequence_inputs_reproduce_the_acting_computation() -> None:
    """The update's full-sequence GRU sees exactly what acting saw: mean actions replay bit for bit."""
    cfg, suite, agent, trainer = short_trainer("rl2")
    trainer.run_iteration(lambda: 0.0)  # moves the observation normaliser away from identity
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
    assert trials.episode_end.sum(-1).tolist() == [[3.0, 3.0]]
    with torch.no_grad():
        mean, _, _ = agent.net.heads(agent.net.gru.unroll(agent.sequence_inputs(trials))[0])
    torch.testing.assert_close(mean, trials.raw_act, atol=1e-5, rtol=1e-5)


def test_ppo_trains_rl2_end_to_end_through_the_gru() -> None:
    cfg, suite, agent, trainer = short_trainer("rl2")
    trials, _ = trainer.collect(trainer.sample_tasks())
    trainer.close()
    x = agent.sequence_inputs(trials)
    log_prob, entropy, value = agent.policy_terms(x, trials.raw_act)
    (log_prob.sum() + value.sum()).backward()
    for name, module in [
        ("embeddings", agent.net.state_embed),
        ("gru", agent.net.gru),
        ("actor", agent.net.actor),
        ("critic", agent.net.critic),
    ]:
        grads = [p.grad for p in module.parameters()]
        assert all(g is not None and g.abs().sum() > 0 for g in grads), name
    agent.net.zero_grad()
    before = {n: p.detach().clone() for n, p in agent.net.named_parameters()}
    stats = agent.learn(trials, 2, 1)
    changed = {n for n, p in agent.net.named_parameters() if not torch.equal(before[n], p)}
    assert {"gru.weight_ih", "gru.weight_hh", "state_embed.weight", "pi.mean.weight"} <= changed
    assert all(np.isfinite(float(v)) for v in stats.values())


def test_contract_shapes_update_and_state_dict_round_trip() -> None:
    cfg, suite, agent, trainer = short_trainer("rl2")
    assert isinstance(agent, OnPolicyAgent)
    assert agent.latent_dim == cfg.algo.hidden_size and agent.data_spec.batch_size == 0
    before = copy.deepcopy(agent.state_dict()["nets"])
    trainer.run_iteration(lambda: 0.0)
    trainer.close()
    after = agent.state_dict()["nets"]["net"]
    assert any(not torch.equal(before["net"][k], after[k]) for k in after)
    clone = short_trainer("rl2")[2]
    clone.load_state_dict(copy.deepcopy(agent.state_dict()))
    obs = np.random.default_rng(3).normal(size=(4, OBS)).astype(np.float32)
    acts = []
    for a in (agent, clone):
        a.reset(4, torch.Generator().manual_seed(7))
        seq = [a.act(obs, deterministic=False)]
        a.observe(obs, seq[0], np.ones(4, np.float32), obs, np.ones(4, bool))
        seq.append(a.act(obs, deterministic=False))
        acts.append(np.stack(seq))
    np.testing.assert_array_equal(acts[0], acts[1])
    with pytest.raises(TypeError, match="learn"):
        agent.update(TrainBatch(np.zeros(1), None, None))  # type: ignore[arg-type]


def test_condition_reads_a_context_as_one_episode() -> None:
    from metacard.core.types import TransitionBatch

    agent = rl2_agent()
    agent.reset(3, torch.Generator().manual_seed(1))
    ctx = TransitionBatch(*(torch.randn(2, 5, d) for d in (OBS, ACT, 1, OBS)), torch.zeros(2, 5, 1))
    agent.condition(np.array([0, 2]), ctx)
    assert torch.count_nonzero(agent.h[0, 1]) == 0 and torch.count_nonzero(agent.h[0, 0]) > 0
    torch.testing.assert_close(agent.prev_act[0, 2], ctx.act[1, -1])
    assert agent.new_episode.flatten().tolist() == [1.0, 0.0, 1.0]


def test_learn_reads_nothing_back_to_the_host() -> None:
    cfg, suite, agent, trainer = short_trainer("rl2", **{"schedule.num_tasks": 4})
    trials, _ = trainer.collect(trainer.sample_tasks())
    trainer.close()
    with host_reads() as calls:
        stats = agent.learn(trials, 2, 2)  # several minibatch steps: the statistics are summed on the device
    assert calls == []
    assert {k for k, v in stats.items() if isinstance(v, float)} == {"lr"}
    assert all(v.shape == (1,) for v in stats.values() if isinstance(v, torch.Tensor))  # one value per seed
