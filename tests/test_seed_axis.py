"""The seed axis: K seeds trained as one batched agent are K independent lone runs.

Every SAC-family method is built for seeds 0, 1, 2 together (`MethodSpec.build_seeds`) and alone,
and fed the same per-seed batches: seed k's logged statistics and its parameters after each update
must equal the lone run's, and changing one seed's data must leave the others untouched.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from metacard.core.seeds import merge_states, split_state
from metacard.core.types import DataSpec, TrainBatch
from tests.helpers import flat_tensors, point_robot_method, random_transitions

SEED_AXIS_METHODS = ("pearl", "sac", "oracle", "metacard", "sfc", "ccm")
SEEDS = (0, 1, 2)
TOL = 1e-5
UPDATES = 3
OVERRIDES = {"ccm": {"algo.pretrain_steps": 1}}
"""CCM pre-trains for its first updates (5 at the smoke budget): one pre-training update, then RL updates."""


def seed_batch(spec: DataSpec, obs_dim: int, act_dim: int, data_seed: int, num_tasks: int = 2) -> TrainBatch:
    """One seed's batch, without the seed axis: random transitions of the spec's shapes."""
    g = torch.Generator().manual_seed(data_seed)
    t = spec.meta_batch
    task_ids = torch.randint(0, num_tasks, (t,), generator=g)
    context = random_transitions(t, spec.context_size, obs_dim, act_dim, g, terminal_rate=0.1)
    rl = random_transitions(t, spec.batch_size, obs_dim, act_dim, g, terminal_rate=0.1)
    extra = (
        random_transitions(t, spec.context_size, obs_dim, act_dim, g, terminal_rate=0.1)
        if spec.num_context_draws > 1
        else None
    )
    return TrainBatch(task_ids, context, rl, extra)


def _stats(out: dict) -> dict[str, torch.Tensor]:
    return {k: v.detach().reshape(-1) for k, v in out.items() if isinstance(v, torch.Tensor)}


def _nets(agent) -> dict[str, torch.Tensor]:
    return {f"{n}.{p}": t.detach().clone() for n, net in agent.networks().items() for p, t in net.named_parameters()}


def _train(agent, batches_per_update: list[list[TrainBatch]]) -> list[dict[str, torch.Tensor]]:
    return [_stats(agent.update(TrainBatch.stack(bs))) for bs in batches_per_update]


def _data(method: str, data_seeds: list[int]) -> list[list[TrainBatch]]:
    spec, cfg, obs_dim = point_robot_method(method, OVERRIDES.get(method, {}))
    data = spec.build(cfg.algo, obs_dim, 2, torch.Generator()).data_spec  # what the method asks for (CCM: two draws)
    return [[seed_batch(data, obs_dim, 2, 100 * u + s) for s in data_seeds] for u in range(UPDATES)]


@pytest.mark.parametrize("method", SEED_AXIS_METHODS)
def test_each_seed_of_a_batched_agent_equals_that_seed_run_alone(method: str) -> None:
    spec, cfg, obs_dim = point_robot_method(method, OVERRIDES.get(method, {}))
    data = _data(method, list(SEEDS))
    together = spec.build_seeds(cfg.algo, obs_dim, 2, SEEDS, torch.device("cpu"))
    assert together.num_seeds == len(SEEDS)
    stats = _train(together, data)
    params = _nets(together)
    for k, seed in enumerate(SEEDS):
        alone = spec.build_seeds(cfg.algo, obs_dim, 2, [seed], torch.device("cpu"))
        alone_stats = _train(alone, [[bs[k]] for bs in data])
        for step, (got, want) in enumerate(zip(stats, alone_stats, strict=True)):
            assert got.keys() == want.keys()
            for name in want:
                torch.testing.assert_close(
                    got[name][k], want[name][0], atol=TOL, rtol=TOL, msg=f"{name}, update {step}"
                )
        for name, p in _nets(alone).items():
            torch.testing.assert_close(params[name][k], p[0], atol=TOL, rtol=TOL, msg=name)


@pytest.mark.parametrize("method", SEED_AXIS_METHODS)
def test_changing_one_seeds_data_changes_no_other_seed(method: str) -> None:
    spec, cfg, obs_dim = point_robot_method(method, OVERRIDES.get(method, {}))
    base, changed = _data(method, [0, 1, 2]), _data(method, [0, 7, 2])
    runs = []
    for data in (base, changed):
        agent = spec.build_seeds(cfg.algo, obs_dim, 2, SEEDS, torch.device("cpu"))
        runs.append((_train(agent, data), _nets(agent)))
    (stats_a, nets_a), (stats_b, nets_b) = runs
    for name in nets_a:
        for k in (0, 2):
            torch.testing.assert_close(nets_a[name][k], nets_b[name][k], atol=1e-6, rtol=1e-6, msg=name)
    assert any(not torch.allclose(nets_a[n][1], nets_b[n][1]) for n in nets_a), "seed 1 ignored its own data"
    for a, b in zip(stats_a, stats_b, strict=True):
        for name in a:
            torch.testing.assert_close(a[name][[0, 2]], b[name][[0, 2]], atol=1e-6, rtol=1e-6, msg=name)


@pytest.mark.parametrize("method", SEED_AXIS_METHODS)
def test_a_batched_agent_acts_per_seed_with_each_seeds_networks(method: str) -> None:
    """Acting on K × E seed-major slots: seed k's actions are those of seed k acting alone."""
    spec, cfg, obs_dim = point_robot_method(method, OVERRIDES.get(method, {}))
    e = 2
    obs = np.random.default_rng(0).normal(size=(len(SEEDS) * e, obs_dim)).astype(np.float32)
    together = spec.build_seeds(cfg.algo, obs_dim, 2, SEEDS, torch.device("cpu"))
    together.reset(len(SEEDS) * e, [torch.Generator().manual_seed(10 + s) for s in SEEDS])
    got = together.act(obs, deterministic=False)
    for k, seed in enumerate(SEEDS):
        alone = spec.build_seeds(cfg.algo, obs_dim, 2, [seed], torch.device("cpu"))
        alone.reset(e, torch.Generator().manual_seed(10 + seed))
        np.testing.assert_allclose(got[k * e : (k + 1) * e], alone.act(obs[k * e : (k + 1) * e], False), atol=TOL)


@pytest.mark.parametrize("method", SEED_AXIS_METHODS)
def test_a_seeds_slice_of_the_state_is_its_lone_state_and_merging_the_slices_restores_the_batch(method: str) -> None:
    spec, cfg, obs_dim = point_robot_method(method, OVERRIDES.get(method, {}))
    data = _data(method, list(SEEDS))[:1]
    together = spec.build_seeds(cfg.algo, obs_dim, 2, SEEDS, torch.device("cpu"))
    _train(together, data)
    state = together.state_dict()
    slices = [split_state(state, k, len(SEEDS)) for k in range(len(SEEDS))]
    alone = spec.build_seeds(cfg.algo, obs_dim, 2, [SEEDS[1]], torch.device("cpu"))
    _train(alone, [[data[0][1]]])
    mine, lone = flat_tensors(slices[1]), flat_tensors(alone.state_dict())
    assert mine.keys() == lone.keys()
    for name, t in lone.items():
        if t.is_floating_point():
            torch.testing.assert_close(mine[name], t, atol=TOL, rtol=TOL, msg=name)
        else:
            assert torch.equal(mine[name], t), name  # generator states, counters
    merged = flat_tensors(merge_states(slices))
    assert all(torch.equal(merged[n], t) for n, t in flat_tensors(state).items())
    further = spec.build_seeds(cfg.algo, obs_dim, 2, SEEDS, torch.device("cpu"))
    _train(further, _data(method, list(SEEDS))[:2])
    with pytest.raises(ValueError, match="different steps"):  # Adam's step count: 1 in one, 2 in the other
        merge_states([slices[0], split_state(further.state_dict(), 0, len(SEEDS))])
