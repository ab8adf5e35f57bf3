"""harness.latents: the t-SNE study's latents come from the run's own agent, through a protocol cut where
its latent is read (no scored episode), and a checkpoint of another config is refused."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from harness.config.protocol import ProtocolConfig
from harness.config.run_config import resolve
from harness.latents import STREAMS, latent_protocol, read_agent_state, rebuild_agent
from harness.store import checkpoint
from harness.suites import make_suite
from harness.training.protocol import evaluate
from harness.training.vec_env import VecMetaEnv
from metacard.core.config import to_json
from metacard.core.seeding import numpy_stream, torch_stream


def test_latent_protocol_keeps_the_exploration_episodes_only() -> None:
    ml1 = latent_protocol(ProtocolConfig(num_exploration_episodes=3, num_prior_episodes=0), 5)
    assert (ml1.episodes_per_trial, ml1.num_exploration_episodes, ml1.num_trials) == (3, 0, 5)  # was 4 per trial
    assert ml1.num_prior_episodes == 0  # belief updates as in the full protocol
    mujoco = latent_protocol(ProtocolConfig(num_exploration_episodes=2, num_prior_episodes=2), 20)
    assert (mujoco.episodes_per_trial, mujoco.num_prior_episodes, mujoco.num_trials) == (2, 2, 20)  # was 3
    # no exploration: the latent is read after the whole trial, which stays whole
    whole = latent_protocol(ProtocolConfig(num_exploration_episodes=0, num_scored_episodes=2), 1)
    assert whole.episodes_per_trial == 2


@pytest.mark.parametrize("method", ["pearl", "metacard"])
def test_the_cut_protocol_reads_the_same_latents_as_the_full_one(method: str) -> None:
    cfg = resolve(method, "point-robot", 0, "smoke")
    suite = make_suite(cfg.env, cfg.seed, cfg.suite)
    tasks = suite.test_tasks[:4]
    vec = VecMetaEnv([suite.make_env() for _ in tasks], cfg.horizon)
    agent = rebuild_agent(cfg, vec.obs_dim, vec.act_dim)

    def run(protocol: ProtocolConfig):  # fresh streams each time, as the study gives each agent
        return evaluate(agent, vec, tasks, protocol, numpy_stream(0, STREAMS[0]), torch_stream(0, STREAMS[1]))

    full = run(replace(cfg.protocol, num_trials=1))
    cut = run(latent_protocol(cfg.protocol, 1))
    vec.close()
    assert cfg.protocol.num_exploration_episodes == 2 and len(full.returns_by_episode) == 3
    assert len(cut.returns_by_episode) == 2  # a third fewer episodes stepped
    np.testing.assert_array_equal(cut.latents, full.latents)
    np.testing.assert_array_equal(cut.context_features, full.context_features)
    assert cut.task_index.tolist() == full.task_index.tolist() == [0, 1, 2, 3]


def test_read_agent_state_refuses_a_checkpoint_of_another_config(tmp_path: Path) -> None:
    cfg, other = resolve("pearl", "point-robot", 0, "smoke"), resolve("pearl", "point-robot", 1, "smoke")
    trained = rebuild_agent(other, 2, 2)
    meta = checkpoint.Meta("run", other.config_hash, to_json(other), "exp", 2, 100)
    checkpoint.save(tmp_path / "checkpoint.pt", meta, {"agent": trained.state_dict()})
    with pytest.raises(ValueError, match=f"run x holds config {other.config_hash}, not {cfg.config_hash}"):
        read_agent_state(cfg, tmp_path / "checkpoint.pt", "run x")

    state = read_agent_state(other, tmp_path / "checkpoint.pt")
    rebuilt, fresh = rebuild_agent(cfg, 2, 2, state), rebuild_agent(cfg, 2, 2)
    weights = list(rebuilt.policy.parameters())
    assert all(torch.equal(a, b) for a, b in zip(weights, trained.policy.parameters(), strict=True))
    assert not all(torch.equal(a, b) for a, b in zip(weights, fresh.policy.parameters(), strict=True))
