"""The meta-test protocol: one method-agnostic function, the same for train and test tasks.

For every task (all tasks of the split run in parallel slots): start from the prior with an
empty context, run ``num_exploration_episodes`` episodes while the context accumulates, then
``num_scored_episodes`` episodes that are scored. After episode k (1-based) the belief is
re-inferred from all context so far if k >= ``num_prior_episodes``; before that z is redrawn
from the prior (oyster's ``num_exp_traj_eval``). Repeated ``num_trials`` times from scratch.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from harness.config.protocol import ProtocolConfig
from harness.suites.base import Task, TaskSuite
from harness.training.collect import Episode, rollout
from harness.training.vec_env import VecMetaEnv
from metacard.core.protocols import MetaAgent


@dataclass(frozen=True)
class EvalResult:
    success_rate: float | None
    """Mean over tasks and trials of any-step success in the scored episodes, in [0, 1]; None where
    the suite defines no success (`TaskSuite.has_success`)."""
    ret: float
    """Mean return of the scored episodes."""
    returns_by_episode: np.ndarray
    """[episodes_per_trial] mean return of episode k over tasks and trials: the adaptation curve."""
    latents: np.ndarray
    """[tasks * trials, Z] posterior means after exploration, for t-SNE."""
    task_index: np.ndarray
    """[tasks * trials] task index of each latent row."""
    diagnostics: dict[str, float] = field(default_factory=dict)
    """Mean over the scored episodes of each per-episode diagnostic (e.g. ``min_obj_to_target``)."""
    context_features: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.float32))
    """[tasks * trials, 2·O + A + 1] `context_features` of the context each latent row was inferred from:
    the raw-feature reference of the t-SNE separation score."""


CONTEXT_FIELDS = ("obs", "act", "rew", "next_obs")


def context_features(transitions: dict[str, np.ndarray], episodes: list[Episode], num_exploration: int) -> np.ndarray:
    """Mean of (obs, act, rew, next_obs) [2·O + A + 1] over one trial's exploration episodes, the context
    its latent is read after (the whole trial when there are none, as the latent then is)."""
    n = sum(ep.length for ep in episodes[:num_exploration]) or transitions["obs"].shape[0]
    return np.concatenate([transitions[k][:n].mean(axis=0) for k in CONTEXT_FIELDS])


def evaluate(
    agent: MetaAgent,
    vec: VecMetaEnv,
    tasks: list[Task],
    protocol: ProtocolConfig,
    rng: np.random.Generator,
    generator: torch.Generator,
    *,
    has_success: bool = True,
) -> EvalResult:
    """Run the protocol on ``tasks`` (at most ``vec.num_envs`` at a time) with the eval streams given;
    ``has_success``: whether their suite defines success (else ``success_rate`` is None)."""
    return evaluate_seeds(agent, vec, [tasks], protocol, [rng], [generator], has_success=has_success)[0]


def evaluate_seeds(
    agent: MetaAgent,
    vec: VecMetaEnv,
    tasks: Sequence[list[Task]],
    protocol: ProtocolConfig,
    rngs: Sequence[np.random.Generator],
    generators: Sequence[torch.Generator],
    *,
    has_success: bool = True,
) -> list[EvalResult]:
    """`evaluate` for each of an agent's K seeds at once, seed k on ``tasks[k]`` (as many per seed) with its
    own streams: K × chunk slots in one rollout, seed-major; one result per seed."""
    k_seeds, per_seed = len(tasks), vec.num_envs // len(tasks)
    acc = [_Accumulator() for _ in range(k_seeds)]
    for _ in range(protocol.num_trials):
        for start in range(0, len(tasks[0]), per_seed):
            chunks = [t[start : start + per_seed] for t in tasks]
            e = len(chunks[0])
            vec.set_tasks([task for chunk in chunks for task in chunk])
            agent.reset(k_seeds * e, list(generators))
            latent = np.full((k_seeds * e, agent.latent_dim), np.nan, np.float32)

            def between(slots: np.ndarray, done: np.ndarray, latent: np.ndarray = latent) -> None:
                infer = done >= protocol.num_prior_episodes
                agent.end_episode(slots[infer], infer=True)
                agent.end_episode(slots[~infer], infer=False)
                adapted = slots[done == protocol.num_exploration_episodes]
                if len(adapted):
                    latent[adapted] = agent.belief_mean()[adapted]

            out = rollout(
                vec,
                agent,
                rngs,
                num_slots=k_seeds * e,
                deterministic=protocol.deterministic,
                num_episodes=protocol.episodes_per_trial,
                between_episodes=between,
            )
            unset = np.isnan(latent).any(axis=1)  # no exploration episodes: the belief after the trial
            latent[unset] = agent.belief_mean()[unset]
            for k, chunk in enumerate(chunks):
                mine = slice(k * e, (k + 1) * e)
                acc[k].add(out.transitions[mine], out.episodes[mine], latent[mine], chunk, protocol)
    return [a.result(protocol, has_success=has_success) for a in acc]


@dataclass
class _Accumulator:
    """One seed's scored episodes, latents and context features across chunks and trials."""

    returns: list = field(default_factory=list)
    successes: list = field(default_factory=list)
    latents: list = field(default_factory=list)
    index: list = field(default_factory=list)
    features: list = field(default_factory=list)
    scored_diagnostics: dict[str, list[float]] = field(default_factory=dict)

    def add(
        self,
        transitions: list,
        episodes: list[list[Episode]],
        latent: np.ndarray,
        chunk: list[Task],
        protocol: ProtocolConfig,
    ) -> None:
        self.returns.append([[ep.ret for ep in eps] for eps in episodes])
        self.successes.append([[ep.success for ep in eps] for eps in episodes])
        for eps in episodes:
            for ep in eps[protocol.num_exploration_episodes :]:
                for name, value in ep.diagnostics.items():
                    self.scored_diagnostics.setdefault(name, []).append(value)
        self.latents.append(latent)
        self.index.extend(t.index for t in chunk)
        n_explore = protocol.num_exploration_episodes
        self.features += [context_features(t, e, n_explore) for t, e in zip(transitions, episodes, strict=True)]

    def result(self, protocol: ProtocolConfig, *, has_success: bool) -> EvalResult:
        ret = np.concatenate([np.asarray(r, float) for r in self.returns])  # [tasks * trials, episodes]
        suc = np.concatenate([np.asarray(s, float) for s in self.successes])
        scored = slice(protocol.num_exploration_episodes, None)
        return EvalResult(
            success_rate=float(suc[:, scored].mean()) if has_success else None,
            ret=float(ret[:, scored].mean()),
            returns_by_episode=ret.mean(axis=0),
            latents=np.concatenate(self.latents),
            task_index=np.asarray(self.index),
            diagnostics={name: float(np.mean(v)) for name, v in self.scored_diagnostics.items()},
            context_features=np.stack(self.features),
        )


def eval_tasks(tasks_train: list[Task], tasks_test: list[Task], protocol: ProtocolConfig, split: str) -> list[Task]:
    """The tasks a split is meta-tested on: the first ``max_{train,test}_tasks`` of the suite's list."""
    tasks = tasks_train if split == "train" else tasks_test
    limit = protocol.max_train_tasks if split == "train" else protocol.max_test_tasks
    return tasks[:limit] if limit is not None else tasks


def evaluate_splits(
    agent: MetaAgent,
    vec: VecMetaEnv,
    suite: TaskSuite,
    protocol: ProtocolConfig,
    rng: np.random.Generator,
    generator: torch.Generator,
) -> dict[str, EvalResult]:
    """`evaluate` on the train subset and the test tasks, as every trainer reports them."""
    return evaluate_seed_splits(agent, vec, [suite], protocol, [rng], [generator])[0]


def evaluate_seed_splits(
    agent: MetaAgent,
    vec: VecMetaEnv,
    suites: Sequence[TaskSuite],
    protocol: ProtocolConfig,
    rngs: Sequence[np.random.Generator],
    generators: Sequence[torch.Generator],
) -> list[dict[str, EvalResult]]:
    """`evaluate_splits` for each seed of an agent, seed k on ``suites[k]``'s tasks: one dict per seed."""
    per_split = {
        split: evaluate_seeds(
            agent,
            vec,
            [eval_tasks(s.train_tasks, s.test_tasks, protocol, split) for s in suites],
            protocol,
            rngs,
            generators,
            has_success=suites[0].has_success,
        )
        for split in ("train", "test")
    }
    return [{split: results[k] for split, results in per_split.items()} for k in range(len(suites))]


def eval_metrics(evals: dict[str, EvalResult]) -> dict[str, float]:
    """``eval/{split}/success_rate`` (where the suite defines success), ``/return`` and
    ``/return_episode_k`` (docs/metrics.md)."""
    metrics: dict[str, float] = {}
    for split, res in evals.items():
        if res.success_rate is not None:
            metrics[f"eval/{split}/success_rate"] = res.success_rate
        metrics[f"eval/{split}/return"] = res.ret
        for k, r in enumerate(res.returns_by_episode):
            metrics[f"eval/{split}/return_episode_{k + 1}"] = float(r)
        for name, value in res.diagnostics.items():
            metrics[f"eval/{split}/{name}"] = value
    return metrics
