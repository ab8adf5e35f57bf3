"""The meta-test protocol, driven by a scripted agent on the real toy suite."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from harness.config.protocol import ProtocolConfig
from harness.suites import Task, make_suite
from harness.suites.toy import PointTask
from harness.training.protocol import evaluate
from harness.training.vec_env import VecMetaEnv
from tests.helpers import ScriptedAgent


@pytest.fixture
def setup():
    suite = make_suite("point-robot", 0)
    vec = VecMetaEnv([suite.make_env() for _ in range(4)], horizon=20)
    return suite, vec


def test_prior_episodes_then_posterior_and_only_the_last_is_scored(setup) -> None:
    suite, vec = setup
    tasks = suite.test_tasks[:3]
    agent = ScriptedAgent()
    proto = ProtocolConfig(num_exploration_episodes=2, num_prior_episodes=2, num_scored_episodes=1)
    res = evaluate(agent, vec, tasks, proto, np.random.default_rng(0), torch.Generator())
    ends = [c for c in agent.calls if c[0] == "end_episode"]
    assert ends == [("end_episode", (0, 1, 2), False), ("end_episode", (0, 1, 2), True)]
    assert agent.calls[0] == ("reset", (3,), False)
    # standing still at the origin, 1 away from every goal: return -20; the driven episode differs
    assert res.returns_by_episode[:2] == pytest.approx([-20.0, -20.0])
    assert res.returns_by_episode[2] != pytest.approx(-20.0)
    assert res.ret == pytest.approx(res.returns_by_episode[2])
    # the latent is captured after the 2 exploration episodes (40 observed steps)
    np.testing.assert_array_equal(res.latents[:, 0], [40, 40, 40])
    np.testing.assert_array_equal(res.task_index, [t.index for t in tasks])


def test_belief_updated_after_every_episode_and_several_scored_episodes(setup) -> None:
    suite, vec = setup
    agent = ScriptedAgent()
    proto = ProtocolConfig(num_exploration_episodes=1, num_prior_episodes=0, num_scored_episodes=2, num_trials=2)
    res = evaluate(agent, vec, suite.test_tasks[:6], proto, np.random.default_rng(0), torch.Generator())
    # 6 tasks on 4 slots: two chunks per trial, two trials -> 4 resets
    assert [c for c in agent.calls if c[0] == "reset"] == [("reset", (4,), False), ("reset", (2,), False)] * 2
    assert all(c[2] for c in agent.calls if c[0] == "end_episode")
    assert len(res.task_index) == 12 and len(res.returns_by_episode) == 3
    assert res.returns_by_episode[0] == pytest.approx(-20.0)
    assert res.ret == pytest.approx(res.returns_by_episode[1:].mean())


def test_success_rate_counts_any_step_success_of_scored_episodes(setup) -> None:
    suite, vec = setup
    # driving along +x passes a goal on the x axis (success at some step, not at the end) and
    # never comes near (0, 1); standing still in the exploration episode never succeeds
    on_axis = [Task("point-robot", "test", 0, payload=PointTask(goal=(0.5, 0.0)))]
    off_axis = [Task("point-robot", "test", 1, payload=PointTask(goal=(0.0, 1.0)))]
    agent = ScriptedAgent()
    proto = ProtocolConfig(num_exploration_episodes=1, num_prior_episodes=0)
    near = evaluate(agent, vec, on_axis, proto, np.random.default_rng(0), torch.Generator())
    away = evaluate(agent, vec, off_axis, proto, np.random.default_rng(0), torch.Generator())
    assert near.success_rate == 1.0 and away.success_rate == 0.0
