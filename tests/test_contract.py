"""The shared method contract, checked for every registered method on the toy suite at smoke size."""

from __future__ import annotations

import copy
import time

import numpy as np
import pytest
import torch

from harness.config.registry import get_method, method_names
from harness.config.run_config import resolve
from harness.suites import make_suite
from harness.training.trainer import make_trainer
from metacard.core.protocols import MetaAgent
from metacard.core.seeding import seed_torch_init
from metacard.core.types import TransitionBatch


def _build(method: str):
    cfg = resolve(method, "point-robot", budget="smoke", overrides={"schedule.num_iterations": 1})
    suite = make_suite("point-robot", 0, cfg.suite)
    seed_torch_init(0)
    obs_dim = suite.make_env().obs_dim  # 2, or 4 where the method observes the goal (oracle)
    agent = get_method(method).build(cfg.algo, obs_dim, 2, torch.Generator().manual_seed(0))
    return cfg, suite, agent


def _params(agent) -> torch.Tensor:
    state = agent.state_dict()
    flat = []

    def walk(x) -> None:
        if isinstance(x, torch.Tensor) and x.is_floating_point():
            flat.append(x.flatten())
        elif isinstance(x, dict):
            for v in x.values():
                walk(v)

    walk(state.get("nets", state))
    return torch.cat(flat)


@pytest.mark.parametrize("method", method_names())
def test_acting_api_shapes_and_action_range(method: str) -> None:
    _, suite, agent = _build(method)
    assert isinstance(agent, MetaAgent)
    e, d = 3, suite.make_env().obs_dim
    agent.reset(e, torch.Generator().manual_seed(1))
    obs = np.random.default_rng(0).normal(size=(e, d)).astype(np.float32)
    act = agent.act(obs, deterministic=False)
    assert act.shape == (e, 2) and np.all(np.abs(act) <= 1.0)
    agent.observe(obs, act, np.ones(e, np.float32), obs + 0.1, np.array([True, True, False]))
    agent.end_episode(np.array([0, 1]), infer=True)
    assert agent.belief_mean().shape == (e, agent.latent_dim)
    assert np.isfinite(agent.belief_mean()).all()
    if get_method(method).family == "off-policy":
        ctx = TransitionBatch(*(torch.randn(2, 5, n) for n in (d, 2, 1, d)), torch.zeros(2, 5, 1))
        agent.condition(np.array([0, 2]), ctx)
    assert agent.act(obs, deterministic=True).shape == (e, 2)


@pytest.mark.parametrize("method", method_names())
def test_one_training_iteration_updates_parameters(method: str) -> None:
    cfg, suite, agent = _build(method)
    trainer = make_trainer([cfg], [suite], agent)
    before = _params(agent).clone()
    [log] = trainer.run_iteration(time.perf_counter)
    trainer.close()
    assert log.env_steps > 0 and log.iteration == 1
    assert not torch.equal(before, _params(agent))
    train_stats = {k: v for k, v in log.metrics.items() if k.startswith("train/")}
    assert train_stats and all(np.isfinite(v) for v in train_stats.values())
    for split in ("train", "test"):
        assert 0.0 <= log.metrics[f"eval/{split}/success_rate"] <= 1.0
        assert np.isfinite(log.metrics[f"eval/{split}/return"])


@pytest.mark.parametrize("method", method_names())
def test_state_dict_round_trip_reproduces_actions(method: str) -> None:
    cfg, suite, agent = _build(method)
    trainer = make_trainer([cfg], [suite], agent)
    trainer.run_iteration(time.perf_counter)
    trainer.close()
    _, _, clone = _build(method)
    clone.load_state_dict(copy.deepcopy(agent.state_dict()))
    obs = np.random.default_rng(3).normal(size=(4, suite.make_env().obs_dim)).astype(np.float32)
    acts = []
    for a in (agent, clone):
        a.reset(4, torch.Generator().manual_seed(7))
        acts.append(a.act(obs, deterministic=False))
    np.testing.assert_array_equal(acts[0], acts[1])
