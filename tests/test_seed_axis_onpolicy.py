"""The seed axis of the recurrent PPO agents: RL² and variBAD built for seeds 0, 1, 2 together
are three lone runs. Seed k's statistics and state after each ``learn`` equal the lone agent's fed the same
trials; changing one seed's trials leaves the others untouched; acting uses each seed's own networks."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from metacard.core.buffers import stack_trials
from metacard.core.protocols import TrialBatch
from metacard.core.seeds import split_state
from tests.helpers import flat_tensors, point_robot_method

METHODS = ("rl2", "varibad")
SEEDS = (0, 1, 2)
TOL = 1e-5
ACT = 2
OVERRIDES = {"varibad": {"algo.precollect_frames": 0}}


def seed_trials(obs_dim: int, data_seed: int, n: int = 4, length: int = 9) -> TrialBatch:
    """One seed's trials [1, n, L]: random steps, three episodes per trial, the last trial shorter."""
    g = torch.Generator().manual_seed(data_seed)
    mask = torch.ones(n, length)
    mask[-1, 6:] = 0.0
    episode_end = torch.zeros(n, length)
    episode_end[:, 2::3] = 1.0
    raw = torch.randn(n, length, ACT, generator=g) * 1.5
    fields = {
        "obs": torch.randn(n, length, obs_dim, generator=g),
        "act": raw.clamp(-1, 1),
        "raw_act": raw,
        "rew": torch.randn(n, length, generator=g),
        "next_obs": torch.randn(n, length, obs_dim, generator=g),
        "terminated": torch.zeros(n, length),
        "episode_end": episode_end,
        "mask": mask,
    }
    return TrialBatch(**{k: (v * (mask if v.dim() == 2 else mask[..., None]))[None] for k, v in fields.items()})


def _learn(agent, trials_per_update: list[TrialBatch]) -> list[dict[str, torch.Tensor]]:
    return [
        {k: v.reshape(-1) for k, v in agent.learn(t, 2, 2).items() if isinstance(v, torch.Tensor)}
        for t in trials_per_update
    ]


def _data(obs_dim: int, data_seeds: list[int], updates: int = 2) -> list[TrialBatch]:
    return [stack_trials([seed_trials(obs_dim, 100 * u + s) for s in data_seeds]) for u in range(updates)]


@pytest.mark.parametrize("method", METHODS)
def test_each_seed_of_a_batched_recurrent_agent_learns_as_that_seed_alone(method: str) -> None:
    spec, cfg, obs_dim = point_robot_method(method, OVERRIDES.get(method, {}))
    data = _data(obs_dim, list(SEEDS))
    together = spec.build_seeds(cfg.algo, obs_dim, ACT, SEEDS, torch.device("cpu"))
    assert together.num_seeds == len(SEEDS)
    stats = _learn(together, data)
    state = together.state_dict()
    for k, seed in enumerate(SEEDS):
        alone = spec.build_seeds(cfg.algo, obs_dim, ACT, [seed], torch.device("cpu"))
        alone_stats = _learn(alone, [t.seed(k) for t in data])
        for step, (got, want) in enumerate(zip(stats, alone_stats, strict=True)):
            assert got.keys() == want.keys()
            for name in want:
                torch.testing.assert_close(got[name][k], want[name][0], atol=TOL, rtol=TOL, msg=f"{name}, {step}")
        mine, lone = flat_tensors(split_state(state, k, len(SEEDS))), flat_tensors(alone.state_dict())
        assert mine.keys() == lone.keys()
        for name, t in lone.items():
            if t.is_floating_point():
                torch.testing.assert_close(mine[name], t, atol=TOL, rtol=TOL, msg=name)
            else:
                assert torch.equal(mine[name], t), name  # generator states, buffer lengths, counters


@pytest.mark.parametrize("method", METHODS)
def test_changing_one_seeds_trials_changes_no_other_seed(method: str) -> None:
    spec, cfg, obs_dim = point_robot_method(method, OVERRIDES.get(method, {}))
    states = []
    for data_seeds in ([0, 1, 2], [0, 7, 2]):
        agent = spec.build_seeds(cfg.algo, obs_dim, ACT, SEEDS, torch.device("cpu"))
        _learn(agent, _data(obs_dim, data_seeds))
        states.append(flat_tensors(agent.state_dict()["nets"]))
    a, b = states
    for name in a:
        for k in (0, 2):
            torch.testing.assert_close(a[name][k], b[name][k], atol=1e-6, rtol=1e-6, msg=name)
    assert any(not torch.allclose(a[n][1], b[n][1]) for n in a), "seed 1 ignored its own trials"


@pytest.mark.parametrize("method", METHODS)
def test_a_batched_recurrent_agent_acts_per_seed_with_each_seeds_networks(method: str) -> None:
    """Two steps on K × E seed-major slots (the second after a belief update): seed k's actions are seed k's
    alone; a seed none of whose slots is active draws nothing, as a lone agent whose slots are all done."""
    spec, cfg, obs_dim = point_robot_method(method, OVERRIDES.get(method, {}))
    e = 2
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(len(SEEDS) * e, obs_dim)).astype(np.float32)
    rew = rng.normal(size=len(SEEDS) * e).astype(np.float32)
    active = np.array([True, True, False, False, True, False])  # seed 1 is done

    def two_steps(agent, o, r, on, seeds):
        agent.reset(len(o), [torch.Generator().manual_seed(10 + s) for s in seeds])
        first = agent.act(o, deterministic=False, active=on)
        agent.observe(o, first, r, o + 0.5, on)
        return first, agent.act(o + 0.5, deterministic=False, active=on)

    together = spec.build_seeds(cfg.algo, obs_dim, ACT, SEEDS, torch.device("cpu"))
    got = two_steps(together, obs, rew, active, SEEDS)
    for k, seed in enumerate(SEEDS):
        alone = spec.build_seeds(cfg.algo, obs_dim, ACT, [seed], torch.device("cpu"))
        mine = slice(k * e, (k + 1) * e)
        want = two_steps(alone, obs[mine], rew[mine], active[mine], [seed])
        for g, w in zip(got, want, strict=True):
            np.testing.assert_allclose(g[mine], w, atol=TOL)
