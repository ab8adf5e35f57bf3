"""The off-policy meta-training loop shared by the SAC-family methods (PEARL §1.5).

Each iteration: collect (prior, posterior and extra-RL phases on sampled train tasks, all
in parallel slots) -> ``num_train_steps_per_itr`` calls of ``agent.update`` -> meta-test
every ``eval_every`` iterations. Collection and learning are separate calls; the loop
holds no method logic.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from harness.config.run_config import RunConfig
from harness.suites.base import TaskSuite
from harness.training.collect import rollout
from harness.training.diagnostics import ReplayReturn, log_pi_above_uniform
from harness.training.iteration_log import IterationLog
from harness.training.lockstep import MIN_SLOTS, Lockstep
from harness.training.protocol import eval_metrics
from harness.training.vec_env import VecMetaEnv
from metacard.core.buffers import MultiTaskReplay
from metacard.core.device import add_stats, autocast, fetch_seed_means, restore_generator
from metacard.core.protocols import MetaAgent
from metacard.core.seeding import numpy_stream, torch_stream
from metacard.core.types import TrainBatch, TransitionBatch

NUMPY_STREAMS = ("collect", "tasks", "eval")
TORCH_STREAMS = ("collect_act", "collect_context", "eval_act", "replay")
"""On the agent's device: replay and context draws never leave it (docs/device.md)."""


@dataclass
class SeedRun:
    """What one seed of a run owns besides its slice of the agent: tasks, buffers, streams, counters."""

    cfg: RunConfig
    suite: TaskSuite
    rl_buffer: MultiTaskReplay
    enc_buffer: MultiTaskReplay
    replay_return: ReplayReturn
    rngs: dict[str, np.random.Generator]
    generators: dict[str, torch.Generator]
    env_steps: int = 0

    @staticmethod
    def create(cfg: RunConfig, suite: TaskSuite, obs_dim: int, act_dim: int, device: torch.device) -> SeedRun:
        n_train, capacity = len(suite.train_tasks), cfg.schedule.replay_capacity
        return SeedRun(
            cfg,
            suite,
            MultiTaskReplay(n_train, obs_dim, act_dim, capacity, device),
            MultiTaskReplay(n_train, obs_dim, act_dim, capacity, device),
            ReplayReturn(n_train, cfg.algo.sac.reward_scale, cfg.algo.sac.discount),
            {n: numpy_stream(cfg.seed, n) for n in NUMPY_STREAMS},
            {n: torch_stream(cfg.seed, n, device) for n in TORCH_STREAMS},
        )

    def state_dict(self) -> dict[str, Any]:
        return {
            "env_steps": self.env_steps,
            "rl_buffer": self.rl_buffer.state_dict(),
            "enc_buffer": self.enc_buffer.state_dict(),
            "replay_return": self.replay_return.state_dict(),
            "rngs": {n: g.bit_generator.state for n, g in self.rngs.items()},
            "generators": {n: g.get_state() for n, g in self.generators.items()},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.env_steps = int(state["env_steps"])
        self.rl_buffer.load_state_dict(state["rl_buffer"])
        self.enc_buffer.load_state_dict(state["enc_buffer"])
        self.replay_return.load_state_dict(state["replay_return"])
        for n, s in state["rngs"].items():
            self.rngs[n].bit_generator.state = s
        for n, s in state["generators"].items():
            restore_generator(self.generators[n], s)


class OffPolicyTrainer(Lockstep):
    """Owns the environments, the iteration count and, per seed (`SeedRun`), the buffers, random streams
    and counters of K seeds trained together by one agent (K = 1 is an ordinary run).

    Seeds run in lockstep: every phase collects all seeds' slots in one rollout (seed-major slots, one
    batched policy call per step), every gradient step updates all seeds in one batched call, and each
    seed's draws come from its own streams, so seed k's numbers are those of seed k run alone.
    Implements `harness.training.trainer.Trainer`.
    """

    def __init__(self, cfgs: Sequence[RunConfig], suites: Sequence[TaskSuite], agent: MetaAgent) -> None:
        if len(cfgs) != len(suites) or len(cfgs) != getattr(agent, "num_seeds", 1):
            raise ValueError(f"{len(cfgs)} configs and {len(suites)} suites for an agent of {agent.num_seeds} seeds")
        self.cfg, self.agent = cfgs[0], agent
        sch = self.cfg.schedule
        probe = suites[0].make_env()
        obs_dim, act_dim = probe.obs_dim, probe.act_dim
        n_train = len(suites[0].train_tasks)
        n_eval = max(self.eval_tasks(suites[0], "train"), self.eval_tasks(suites[0], "test"), key=len)
        self.slots = max(sch.num_tasks_sample, min(n_train, MIN_SLOTS), len(n_eval))
        """Env slots per seed; the vector env holds K groups of them, seed-major."""
        envs = [
            probe if (k, j) == (0, 0) else suite.make_env() for k, suite in enumerate(suites) for j in range(self.slots)
        ]
        self.vec = VecMetaEnv(envs, self.cfg.horizon)
        self.device = agent.device
        self.seeds = [SeedRun.create(cfg, suite, obs_dim, act_dim, self.device) for cfg, suite in zip(cfgs, suites)]
        self.iteration = 0  # completed iterations

    # ---- collection -------------------------------------------------------------------------
    def _collect(self, task_ids: list[np.ndarray], num_steps: int, *, posterior: bool, to_encoder: bool) -> None:
        """One phase on every seed's ``task_ids[k]`` (the same count per seed) in one rollout."""
        if num_steps == 0:
            return
        e = len(task_ids[0])
        self.vec.set_tasks([s.suite.train_tasks[t] for s, ids in zip(self.seeds, task_ids) for t in ids])
        self.agent.reset(self.num_seeds * e, [s.generators["collect_act"] for s in self.seeds])
        spec = self.agent.data_spec

        def between(slots: np.ndarray, _done: np.ndarray) -> None:
            if not posterior:
                self.agent.end_episode(slots, infer=False)
                return
            # z from the posterior of a context drawn from the task's encoder buffer, per seed
            contexts = []
            for k, s in enumerate(self.seeds):
                mine = slots[slots // e == k] % e
                if len(mine):
                    contexts.append(
                        s.enc_buffer.sample(task_ids[k][mine], spec.context_size, s.generators["collect_context"])
                    )
            self.agent.condition(slots, TransitionBatch.cat(contexts))

        # the first episode of a posterior phase still runs with a prior z (oyster)
        out = rollout(
            self.vec,
            self.agent,
            [s.rngs["collect"] for s in self.seeds],
            num_slots=self.num_seeds * e,
            deterministic=False,
            min_steps=num_steps,
            between_episodes=between,
        )
        for k, s in enumerate(self.seeds):
            ids = [int(t) for t in task_ids[k]]
            transitions, episodes = out.transitions[k * e : (k + 1) * e], out.episodes[k * e : (k + 1) * e]
            s.rl_buffer.add_many(ids, transitions)  # one host→device copy per buffer and phase
            if to_encoder:
                s.enc_buffer.add_many(ids, transitions)
            for t, data, eps in zip(ids, transitions, episodes):
                s.replay_return.add(t, data["rew"], [ep.length for ep in eps])
            s.env_steps += sum(data["obs"].shape[0] for data in transitions)

    def collect_iteration(self) -> None:
        sch = self.cfg.schedule
        n_train = len(self.seeds[0].suite.train_tasks)
        if self.iteration == 0:
            ids = np.arange(n_train)
            for start in range(0, n_train, self.slots):
                chunk = [ids[start : start + self.slots]] * self.num_seeds
                self._collect(chunk, sch.num_initial_steps, posterior=False, to_encoder=True)
        task_ids = [s.rngs["tasks"].integers(0, n_train, sch.num_tasks_sample) for s in self.seeds]
        for s, ids in zip(self.seeds, task_ids):
            for t in ids:
                s.enc_buffer.clear(int(t))
        self._collect(task_ids, sch.num_steps_prior, posterior=False, to_encoder=True)
        self._collect(task_ids, sch.num_steps_posterior, posterior=True, to_encoder=True)
        self._collect(task_ids, sch.num_extra_rl_steps_posterior, posterior=True, to_encoder=False)

    # ---- learning ---------------------------------------------------------------------------
    def sample_batch(self) -> TrainBatch:
        """Every seed's tasks and transitions, drawn on the device from its own storage and streams: [K, ...]."""
        spec, n_train = self.agent.data_spec, len(self.seeds[0].suite.train_tasks)
        batches = []
        for s in self.seeds:
            g = s.generators["replay"]
            task_ids = torch.randint(0, n_train, (spec.meta_batch,), generator=g, device=self.device)
            context = s.enc_buffer.sample(task_ids, spec.context_size, g)
            rl = s.rl_buffer.sample(task_ids, spec.batch_size, g)
            extra = s.enc_buffer.sample(task_ids, spec.context_size, g) if spec.num_context_draws > 1 else None
            batches.append(TrainBatch(task_ids, context, rl, extra))
        return TrainBatch.stack(batches)

    def train_iteration(self) -> list[dict[str, float]]:
        """``num_train_steps_per_itr`` updates of all seeds; their per-seed statistics are summed on the device
        and fetched once."""
        sums: dict[str, torch.Tensor | float] = {}
        n = self.cfg.schedule.num_train_steps_per_itr
        with autocast(self.device, self.cfg.precision):
            for _ in range(n):
                add_stats(sums, self.agent.update(self.sample_batch()))
        return fetch_seed_means(sums, n, self.num_seeds, prefix="train/")

    def run_iteration(self, clock: Callable[[], float]) -> list[IterationLog]:
        """One iteration of every seed: one `IterationLog` per seed, in seed order."""
        t0 = clock()
        steps0 = [s.env_steps for s in self.seeds]
        self.collect_iteration()
        t1 = clock()
        train = self.train_iteration()
        t2 = clock()
        self.iteration += 1
        sch = self.cfg.schedule
        due = self.iteration % sch.eval_every == 0 or self.iteration == sch.num_iterations
        evals = self.evaluate() if due else [{} for _ in self.seeds]
        t3 = clock()
        logs = []
        for s, before, metrics, seed_evals in zip(self.seeds, steps0, train, evals, strict=True):
            metrics.update(eval_metrics(seed_evals))
            metrics.update(
                {  # rates per seed: one seed's steps over the wall time all seeds shared
                    "time/env_steps_per_s": (s.env_steps - before) / max(t1 - t0, 1e-9),
                    "time/grad_steps_per_s": sch.num_train_steps_per_itr / max(t2 - t1, 1e-9),
                    "time/eval_s": t3 - t2,
                    "progress/iteration": float(self.iteration),
                    "diag/replay_return": s.replay_return.mean(),
                }
            )
            if "train/log_pi_mean" in metrics:
                metrics["diag/log_pi_above_uniform"] = log_pi_above_uniform(
                    metrics["train/log_pi_mean"], self.vec.act_dim
                )
            logs.append(IterationLog(self.iteration, s.env_steps, metrics, seed_evals))
        return logs

    # ---- checkpointing ----------------------------------------------------------------------
    def total_env_steps(self) -> int:
        """Training env steps of the whole run, per seed (episodes are finished, so a lower bound)."""
        return self.cfg.schedule.total_env_steps(len(self.seeds[0].suite.train_tasks), self.cfg.horizon)

    def close(self) -> None:
        self.vec.close()
