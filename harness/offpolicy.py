"""The off-policy meta-training loop shared by the SAC-family methods (PEARL §1.5).

Each iteration: collect (prior, posterior and extra-RL phases on sampled train tasks, all
in parallel slots) -> ``num_train_steps_per_itr`` calls of ``agent.update`` -> meta-test
every ``eval_every`` iterations. Collection and learning are separate calls; the loop
holds no method logic.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from harness.collect import rollout
from harness.config import RunConfig
from harness.diagnostics import ReplayReturn, log_pi_above_uniform
from harness.protocol import EvalResult, eval_metrics, eval_tasks, evaluate_splits
from harness.schedule import IterationLog
from harness.suites.base import TaskSuite
from harness.vec_env import VecMetaEnv
from metacard.core.buffers import MultiTaskReplay
from metacard.core.device import add_stats, autocast, fetch_means, restore_generator
from metacard.core.protocols import MetaAgent
from metacard.core.seeding import numpy_stream, torch_stream
from metacard.core.types import TrainBatch

NUMPY_STREAMS = ("collect", "tasks", "eval")
TORCH_STREAMS = ("collect_act", "collect_context", "eval_act", "replay")
"""On the agent's device: replay and context draws never leave it (issue #10)."""


class OffPolicyTrainer:
    """Owns the buffers, the random streams and the counters of one run; checkpointable.

    Implements `harness.trainer.Trainer`.
    """

    def __init__(self, cfg: RunConfig, suite: TaskSuite, agent: MetaAgent) -> None:
        self.cfg, self.suite, self.agent = cfg, suite, agent
        sch = cfg.schedule
        n_train = len(suite.train_tasks)
        probe = suite.make_env()
        obs_dim, act_dim = probe.obs_dim, probe.act_dim
        n_eval = max(self._eval_tasks("train"), self._eval_tasks("test"), key=len)
        slots = max(sch.num_tasks_sample, min(n_train, 10), len(n_eval))
        self.vec = VecMetaEnv([probe] + [suite.make_env() for _ in range(slots - 1)], cfg.horizon)
        self.device = agent.device
        self.rl_buffer = MultiTaskReplay(n_train, obs_dim, act_dim, sch.replay_capacity, self.device)
        self.enc_buffer = MultiTaskReplay(n_train, obs_dim, act_dim, sch.replay_capacity, self.device)
        self.replay_return = ReplayReturn(n_train, cfg.algo.sac.reward_scale, cfg.algo.sac.discount)
        self.rngs = {n: numpy_stream(cfg.seed, n) for n in NUMPY_STREAMS}
        self.generators = {n: torch_stream(cfg.seed, n, self.device) for n in TORCH_STREAMS}
        self.iteration = 0  # completed iterations
        self.env_steps = 0

    def _eval_tasks(self, split: str) -> list:
        return eval_tasks(self.suite.train_tasks, self.suite.test_tasks, self.cfg.protocol, split)

    # ---- collection -------------------------------------------------------------------------
    def _collect(self, task_ids: np.ndarray, num_steps: int, posterior: bool, to_encoder: bool) -> None:
        if num_steps == 0:
            return
        self.vec.set_tasks([self.suite.train_tasks[t] for t in task_ids])
        self.agent.reset(len(task_ids), self.generators["collect_act"])
        rng = self.rngs["collect"]
        spec = self.agent.data_spec

        def between(slots: np.ndarray, _done: np.ndarray) -> None:
            if posterior:  # z from the posterior of a context drawn from the task's encoder buffer
                ctx = self.enc_buffer.sample(task_ids[slots], spec.context_size, self.generators["collect_context"])
                self.agent.condition(slots, ctx)
            else:
                self.agent.end_episode(slots, infer=False)

        # the first episode of a posterior phase still runs with a prior z (oyster)
        out = rollout(
            self.vec,
            self.agent,
            rng,
            num_slots=len(task_ids),
            deterministic=False,
            min_steps=num_steps,
            between_episodes=between,
        )
        ids = [int(t) for t in task_ids]
        self.rl_buffer.add_many(ids, out.transitions)  # one host→device copy per buffer and phase
        if to_encoder:
            self.enc_buffer.add_many(ids, out.transitions)
        for t, data, eps in zip(ids, out.transitions, out.episodes):
            self.replay_return.add(t, data["rew"], [ep.length for ep in eps])
        self.env_steps += out.num_steps

    def collect_iteration(self) -> None:
        sch = self.cfg.schedule
        n_train = len(self.suite.train_tasks)
        if self.iteration == 0:
            ids = np.arange(n_train)
            for start in range(0, n_train, self.vec.num_envs):
                self._collect(ids[start : start + self.vec.num_envs], sch.num_initial_steps, False, True)
        task_ids = self.rngs["tasks"].integers(0, n_train, sch.num_tasks_sample)
        for t in task_ids:
            self.enc_buffer.clear(int(t))
        self._collect(task_ids, sch.num_steps_prior, posterior=False, to_encoder=True)
        self._collect(task_ids, sch.num_steps_posterior, posterior=True, to_encoder=True)
        self._collect(task_ids, sch.num_extra_rl_steps_posterior, posterior=True, to_encoder=False)

    # ---- learning ---------------------------------------------------------------------------
    def sample_batch(self) -> TrainBatch:
        """Tasks and transitions drawn on the device, from the device's storage: no host round trip."""
        spec, g = self.agent.data_spec, self.generators["replay"]
        task_ids = torch.randint(0, len(self.suite.train_tasks), (spec.meta_batch,), generator=g, device=self.device)
        context = self.enc_buffer.sample(task_ids, spec.context_size, g)
        rl = self.rl_buffer.sample(task_ids, spec.batch_size, g)
        extra = self.enc_buffer.sample(task_ids, spec.context_size, g) if spec.num_context_draws > 1 else None
        return TrainBatch.stack([TrainBatch(task_ids, context, rl, extra)])  # the seed axis, K = 1

    def train_iteration(self) -> dict[str, float]:
        """``num_train_steps_per_itr`` updates; their statistics are summed on the device and fetched once."""
        sums: dict[str, torch.Tensor | float] = {}
        n = self.cfg.schedule.num_train_steps_per_itr
        with autocast(self.device, self.cfg.precision):
            for _ in range(n):
                add_stats(sums, self.agent.update(self.sample_batch()))
        return fetch_means(sums, n, prefix="train/")

    # ---- evaluation -------------------------------------------------------------------------
    def evaluate(self) -> dict[str, EvalResult]:
        return evaluate_splits(
            self.agent, self.vec, self.suite, self.cfg.protocol, self.rngs["eval"], self.generators["eval_act"]
        )

    def run_iteration(self, clock: Callable[[], float]) -> IterationLog:
        t0 = clock()
        steps0 = self.env_steps
        self.collect_iteration()
        t1 = clock()
        metrics = self.train_iteration()
        t2 = clock()
        self.iteration += 1
        sch = self.cfg.schedule
        evals = self.evaluate() if self.iteration % sch.eval_every == 0 or self.iteration == sch.num_iterations else {}
        t3 = clock()
        metrics.update(eval_metrics(evals))
        metrics.update(
            {
                "time/env_steps_per_s": (self.env_steps - steps0) / max(t1 - t0, 1e-9),
                "time/grad_steps_per_s": sch.num_train_steps_per_itr / max(t2 - t1, 1e-9),
                "time/eval_s": t3 - t2,
                "progress/iteration": float(self.iteration),
                "diag/replay_return": self.replay_return.mean(),
            }
        )
        if "train/log_pi_mean" in metrics:
            metrics["diag/log_pi_above_uniform"] = log_pi_above_uniform(metrics["train/log_pi_mean"], self.vec.act_dim)
        return IterationLog(self.iteration, self.env_steps, metrics, evals)

    # ---- checkpointing ----------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "iteration": self.iteration,
            "env_steps": self.env_steps,
            "agent": self.agent.state_dict(),
            "rl_buffer": self.rl_buffer.state_dict(),
            "enc_buffer": self.enc_buffer.state_dict(),
            "replay_return": self.replay_return.state_dict(),
            "rngs": {n: g.bit_generator.state for n, g in self.rngs.items()},
            "generators": {n: g.get_state() for n, g in self.generators.items()},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.iteration, self.env_steps = int(state["iteration"]), int(state["env_steps"])
        self.agent.load_state_dict(state["agent"])
        self.rl_buffer.load_state_dict(state["rl_buffer"])
        self.enc_buffer.load_state_dict(state["enc_buffer"])
        self.replay_return.load_state_dict(state["replay_return"])
        for n, s in state["rngs"].items():
            self.rngs[n].bit_generator.state = s
        for n, s in state["generators"].items():
            restore_generator(self.generators[n], s)

    def total_env_steps(self) -> int:
        """Training env steps of the whole run (episodes are finished, so a lower bound)."""
        return self.cfg.schedule.total_env_steps(len(self.suite.train_tasks), self.cfg.horizon)

    def close(self) -> None:
        self.vec.close()
