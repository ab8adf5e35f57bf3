"""One run's latent context: rebuild the trained agent of a run from its checkpoint and embed its test tasks.

The t-SNE study (Fig. 6) meta-tests a finished run again, ``num_trials`` times on each of its first test
tasks, and keeps per trial the posterior mean that the meta-test protocol (`harness.training.protocol`) reads
after the exploration episodes. Beside each latent it keeps two references on the same row: the mean
transition of the context the latent was inferred from, and the latent of the run's iteration-0 agent
(same seed, same streams, no checkpoint), so a figure can show what training added to the separation.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from harness.config.registry import get_method
from harness.store import checkpoint
from harness.suites import make_suite
from harness.training.protocol import evaluate
from harness.training.vec_env import VecMetaEnv
from metacard.core.config import json_hash
from metacard.core.seeding import numpy_stream, torch_stream

if TYPE_CHECKING:
    from harness.config.protocol import ProtocolConfig
    from harness.config.run_config import RunConfig

STREAMS = ("tsne", "tsne_act")
"""The embedding's own environment and acting streams: the same run always gives the same points, whatever
else was evaluated, and the trained and the untrained agent see the same draws."""


@dataclass(frozen=True)
class RunLatents:
    """One run's latents on its test tasks: K = trials × tasks rows, trial-major."""

    z: np.ndarray
    """[K, Z] posterior means of the trained agent after the exploration episodes."""
    task_index: np.ndarray
    """[K] test-task index of each row."""
    context_features: np.ndarray
    """[K, 2·O + A + 1] mean (obs, act, rew, next obs) of the context each row of ``z`` was inferred from."""
    z_untrained: np.ndarray
    """[K, Z] the same protocol and streams run by the iteration-0 agent."""

    def save(self, path: Path) -> Path:
        """Write the keys of ``latents.npz`` (z, task_index, split, all "test") and the two references, as
        plain arrays (read back without pickle)."""
        np.savez(
            path,
            z=self.z,
            task_index=self.task_index,
            split=np.full(len(self.task_index), "test"),
            context_features=self.context_features,
            z_untrained=self.z_untrained,
        )
        return path


def latent_protocol(protocol: ProtocolConfig, num_trials: int) -> ProtocolConfig:
    """``protocol`` run ``num_trials`` times and only as far as its latent is read: the exploration episodes
    (the whole trial where there are none), with no scored episode after them.

    The latent is then the belief after the shortened trial, which is the belief after the exploration
    episodes of the full one (same episodes, same belief updates: ``num_prior_episodes`` is kept), and its
    context features average the same transitions. The scored episodes were never part of a latent; on
    ML1 (3 exploration episodes, 1 scored) they were a quarter of the embedding's env steps."""
    episodes = protocol.num_exploration_episodes or protocol.episodes_per_trial
    return replace(protocol, num_exploration_episodes=0, num_scored_episodes=episodes, num_trials=num_trials)


def rebuild_agent(cfg: RunConfig, obs_dim: int, act_dim: int, agent_state: dict[str, Any] | None = None) -> Any:
    """The run's agent on the CPU as `harness.run` builds it before training (seed ``cfg.seed``: its
    iteration-0 weights); with ``agent_state`` (a checkpoint's ``state["agent"]``) loaded, the trained agent."""
    agent = get_method(cfg.method).build_seeds(cfg.algo, obs_dim, act_dim, [cfg.seed], torch.device("cpu"))
    if agent_state is not None:
        agent.load_state_dict(agent_state)
    return agent


def read_agent_state(cfg: RunConfig, path: Path, name: str = "the checkpoint") -> dict[str, Any]:
    """The agent's state in the checkpoint at ``path`` (weights only: `harness.store.checkpoint.load` runs
    no code from the file), refused with ``ValueError`` unless it holds ``cfg`` itself."""
    meta, state = checkpoint.load(path)
    saved = json_hash(meta.config)
    if saved != cfg.config_hash or meta.config_hash != saved:
        raise ValueError(f"{name} holds config {saved}, not {cfg.config_hash}")
    return state["agent"]


def embed_run(cfg: RunConfig, path: Path, num_trials: int, num_tasks: int, name: str = "the checkpoint") -> RunLatents:
    """Latents of the trained agent in the checkpoint at ``path`` (which must hold ``cfg``) and of its
    iteration-0 agent: `latent_protocol` on the run's first ``num_tasks`` test tasks, all of them in
    parallel slots of one suite, each agent from fresh copies of the `STREAMS`. Costs
    2 × num_trials × num_tasks × (exploration episodes) episodes."""
    torch.set_num_threads(cfg.threads)
    agent_state = read_agent_state(cfg, path, name)
    suite = make_suite(cfg.env, cfg.seed, cfg.suite)
    tasks = suite.test_tasks[:num_tasks]
    vec = VecMetaEnv([suite.make_env() for _ in tasks], cfg.horizon)
    protocol = latent_protocol(cfg.protocol, num_trials)
    try:
        trained, untrained = (
            evaluate(
                rebuild_agent(cfg, vec.obs_dim, vec.act_dim, state),
                vec,
                tasks,
                protocol,
                numpy_stream(cfg.seed, STREAMS[0]),
                torch_stream(cfg.seed, STREAMS[1]),
            )
            for state in (agent_state, None)
        )
    finally:
        vec.close()
    return RunLatents(trained.latents, trained.task_index, trained.context_features, untrained.latents)
