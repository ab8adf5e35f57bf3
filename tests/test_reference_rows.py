"""The `sac` and `oracle` reference rows: no task inference, and the true task in the observation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from harness.config.registry import get_method
from harness.config.run_config import resolve
from harness.suites import make_suite
from metacard.core.types import TrainBatch
from tests.device_checks import (
    assert_bf16_update_close_to_fp32,
    assert_update_names_every_device,
    assert_update_reads_nothing_back,
)
from tests.helpers import random_transitions
from tests.learning import adapted_vs_prior


@pytest.mark.parametrize("method", ["sac", "oracle"])
def test_memoryless_rows_ignore_the_context(method: str) -> None:
    cfg = resolve(method, "point-robot", budget="smoke")
    assert cfg.algo.encoder.latent_dim == 0 and not cfg.algo.encoder.information_bottleneck
    obs_dim = make_suite("point-robot", 0, cfg.suite).make_env().obs_dim
    d = cfg.algo.data
    rl = random_transitions(d.meta_batch, d.batch_size, obs_dim, 2, seed=0)
    ctx_a, ctx_b = (random_transitions(d.meta_batch, d.context_size, obs_dim, 2, seed=s) for s in (1, 2))
    losses = []
    for ctx in (ctx_a, ctx_b):  # same seed, same RL batch, different contexts: identical updates
        torch.manual_seed(0)  # network initialisation
        agent = get_method(method).build(cfg.algo, obs_dim, 2, torch.Generator().manual_seed(0))
        batch = TrainBatch.stack([TrainBatch(torch.arange(d.meta_batch), ctx, rl)])
        stats = {k: float(v) for k, v in agent.update(batch).items()}
        losses.append(stats)
        assert all(p.grad is None for p in agent.encoder.parameters())
        assert stats["loss/kl"] == 0.0 and "kl" not in stats
    assert losses[0] == losses[1]


def test_oracle_observes_the_task_and_sac_does_not() -> None:
    for env, goal in (("button-press", slice(-3, None)), ("half-cheetah-dir", slice(-1, None))):
        views = {}
        for method in ("sac", "oracle"):
            cfg = resolve(method, env, budget="smoke")
            suite = make_suite(env, 0, cfg.suite)
            e = suite.make_env()
            e.set_task(suite.train_tasks[1])
            views[method] = (e.reset(0), e.step(np.zeros(e.act_dim)).obs, suite.train_tasks[1])
            e.close()
        task = views["oracle"][2]
        if env == "button-press":  # Meta-World's own goal slice: zero in ML1, the goal for the oracle
            assert not views["sac"][0][goal].any() and views["oracle"][0].shape == views["sac"][0].shape
            assert np.abs(views["oracle"][1][goal]).sum() > 0.1
            np.testing.assert_allclose(views["oracle"][1][:-3], views["sac"][1][:-3], atol=1e-6)
        else:  # the task parameters appended
            assert views["oracle"][0].shape[0] == views["sac"][0].shape[0] + 1
            np.testing.assert_allclose(views["oracle"][1][goal], [v for _, v in task.params])


@pytest.mark.slow  # ~3.5 CPU-minutes per method: the ML1 evidence runs are the real check
def test_oracle_beats_memoryless_sac_on_the_point_robot() -> None:
    short = {"schedule.num_iterations": 20}
    oracle = adapted_vs_prior("oracle", "point-robot", short)
    sac = adapted_vs_prior("sac", "point-robot", short)
    # a goal it sees vs a goal it must guess (passed at seed 0 on this machine)
    assert oracle.adapted_return > sac.adapted_return + 3.0, (oracle, sac)


def _memoryless(method: str):
    cfg = resolve(method, "point-robot", budget="smoke")
    obs_dim = make_suite("point-robot", 0, cfg.suite).make_env().obs_dim
    d = cfg.algo.data
    one_seed = TrainBatch(
        torch.arange(d.meta_batch),
        random_transitions(d.meta_batch, d.context_size, obs_dim, 2, seed=1),
        random_transitions(d.meta_batch, d.batch_size, obs_dim, 2, seed=0),
    )
    batch = TrainBatch.stack([one_seed])

    def build():
        torch.manual_seed(0)
        return get_method(method).build(cfg.algo, obs_dim, 2, torch.Generator().manual_seed(0))

    return build, batch


@pytest.mark.parametrize("method", ["sac", "oracle"])
def test_memoryless_update_keeps_to_the_device_contract(method: str) -> None:
    # z of size 0: the KL is a constant 0 that must still be made on the agent's device
    build, batch = _memoryless(method)
    assert float(assert_update_reads_nothing_back(build(), batch)["loss/kl"]) == 0.0
    assert_update_names_every_device(build(), batch)
    assert_bf16_update_close_to_fp32(build, batch)
