"""The on-policy meta-training loop shared by the recurrent PPO methods (RL², variBAD).

Each iteration: sample ``num_tasks`` train tasks -> one trial of ``episodes_per_trial``
episodes on each, all slots stepped together (`harness.training.collect.rollout`: one batched recurrent
forward per step) -> the trials, padded into a `TrialBatch`, go to ``agent.learn`` (PPO epochs
over minibatches of whole trials; variBAD's VAE steps) -> meta-test every ``eval_every``
iterations with `harness.training.protocol.evaluate_seeds`, exactly as the off-policy loop does. K seeds
(docs/seeds.md) share every step: their slots sit side by side in one vector env. Collection and
learning are separate calls; the loop holds no method logic and computes no loss.

The agent's recurrent state is reset only when a trial starts (``agent.reset``); between the
episodes of a trial ``end_episode`` marks the boundary. The Gaussian samples behind the clipped
actions are recorded agent-side (``raw_actions``), everything else comes from the rollout.

Device (docs/device.md): the trials go to ``agent.device`` once per iteration (one copy per field),
the torch streams live there, and ``learn``'s statistics are fetched in one device→host copy.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from harness.config.run_config import RunConfig
from harness.config.schedule import OnPolicySchedule
from harness.suites.base import TaskSuite
from harness.training.collect import Rollout, rollout
from harness.training.iteration_log import IterationLog
from harness.training.lockstep import MIN_SLOTS, Lockstep
from harness.training.protocol import eval_metrics
from harness.training.vec_env import VecMetaEnv
from metacard.core.device import fetch_seed_means, restore_generator
from metacard.core.protocols import OnPolicyAgent, TrialBatch
from metacard.core.seeding import numpy_stream, torch_stream

NUMPY_STREAMS = ("collect", "tasks", "eval")
TORCH_STREAMS = ("collect_act", "eval_act")


def trials_from_rollout(
    out: Rollout, raw_actions: list[np.ndarray], num_seeds: int = 1, device: torch.device | str = "cpu"
) -> TrialBatch:
    """One trial per slot of ``out`` (its episodes in order; slots seed-major), zero-padded into
    [K, E, L, *] tensors on ``device`` (padded on the host, then one host→device copy per field)."""
    lengths = [t["obs"].shape[0] for t in out.transitions]
    for slot, (n, raw) in enumerate(zip(lengths, raw_actions, strict=True)):
        if raw.shape[0] != n:
            raise RuntimeError(f"slot {slot}: the agent recorded {raw.shape[0]} actions for {n} steps")
    e, longest = len(lengths), max(lengths)

    def pad(key: str) -> np.ndarray:
        first = out.transitions[0][key]
        arr = np.zeros((e, longest, *first.shape[1:]), np.float32)
        for s, t in enumerate(out.transitions):
            arr[s, : lengths[s]] = t[key]
        return arr

    raw = np.zeros((e, longest, raw_actions[0].shape[1]), np.float32)
    mask = np.zeros((e, longest), np.float32)
    episode_end = np.zeros((e, longest), np.float32)
    for s, n in enumerate(lengths):
        raw[s, :n] = raw_actions[s]
        mask[s, :n] = 1.0
        episode_end[s, np.cumsum([ep.length for ep in out.episodes[s]]) - 1] = 1.0

    def t(arr: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(arr, device=device).view(num_seeds, e // num_seeds, *arr.shape[1:])

    return TrialBatch(
        obs=t(pad("obs")),
        act=t(pad("act")),
        raw_act=t(raw),
        rew=t(pad("rew"))[..., 0],
        next_obs=t(pad("next_obs")),
        terminated=t(pad("terminated"))[..., 0],
        episode_end=t(episode_end),
        mask=t(mask),
    )


@dataclass
class OnPolicySeed:
    """What one seed of a run owns besides its slice of the agent: its tasks, streams and env-step count."""

    cfg: RunConfig
    suite: TaskSuite
    rngs: dict[str, np.random.Generator]
    generators: dict[str, torch.Generator]
    env_steps: int = 0

    @staticmethod
    def create(cfg: RunConfig, suite: TaskSuite, device: torch.device) -> OnPolicySeed:
        return OnPolicySeed(
            cfg,
            suite,
            {n: numpy_stream(cfg.seed, n) for n in NUMPY_STREAMS},
            {n: torch_stream(cfg.seed, n, device) for n in TORCH_STREAMS},
        )

    def state_dict(self) -> dict[str, Any]:
        return {
            "env_steps": self.env_steps,
            "rngs": {n: g.bit_generator.state for n, g in self.rngs.items()},
            "generators": {n: g.get_state() for n, g in self.generators.items()},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.env_steps = int(state["env_steps"])
        for n, s in state["rngs"].items():
            self.rngs[n].bit_generator.state = s
        for n, s in state["generators"].items():
            restore_generator(self.generators[n], s)  # a state from another device type reseeds (docs/device.md)


class OnPolicyTrainer(Lockstep):
    """Owns the env slots, the iteration count and, per seed (`OnPolicySeed`), the streams and counters of
    K seeds trained together by one recurrent agent (K = 1 is an ordinary run).

    Seeds run in lockstep: each iteration collects every seed's trials in one rollout (seed-major slots,
    one batched recurrent step per env step) and learns from them in one batched ``learn``; seed k's
    draws come from its own streams, so its numbers are those of seed k run alone.
    Implements `harness.training.trainer.Trainer`; the agent must implement `OnPolicyAgent`.
    """

    def __init__(self, cfgs: Sequence[RunConfig], suites: Sequence[TaskSuite], agent: OnPolicyAgent) -> None:
        if len(cfgs) != len(suites) or len(cfgs) != agent.num_seeds:
            raise ValueError(f"{len(cfgs)} configs and {len(suites)} suites for an agent of {agent.num_seeds} seeds")
        cfg = cfgs[0]
        if not isinstance(cfg.schedule, OnPolicySchedule):
            raise ValueError(f"the on-policy loop needs an OnPolicySchedule, got {type(cfg.schedule).__name__}")
        if not isinstance(agent, OnPolicyAgent):
            raise ValueError(f"{type(agent).__name__} does not implement OnPolicyAgent (raw_actions, learn)")
        self.cfg, self.agent = cfg, agent
        sch = cfg.schedule
        probe = suites[0].make_env()
        n_eval = max(self.eval_tasks(suites[0], "train"), self.eval_tasks(suites[0], "test"), key=len)
        self.slots = max(sch.num_tasks, min(len(suites[0].train_tasks), MIN_SLOTS), len(n_eval))
        """Env slots per seed; the vector env holds K groups of them, seed-major."""
        envs = [
            probe if (k, j) == (0, 0) else suite.make_env() for k, suite in enumerate(suites) for j in range(self.slots)
        ]
        self.vec = VecMetaEnv(envs, cfg.horizon)
        self.seeds = [OnPolicySeed.create(c, suite, agent.device) for c, suite in zip(cfgs, suites, strict=True)]
        self.iteration = 0  # completed iterations

    # ---- collection -------------------------------------------------------------------------
    def sample_tasks(self) -> list[np.ndarray]:
        """Each seed's train tasks for this iteration, from its own stream."""
        n_train, k = len(self.seeds[0].suite.train_tasks), self.cfg.schedule.num_tasks
        return [s.rngs["tasks"].choice(n_train, size=k, replace=k > n_train) for s in self.seeds]

    def collect(self, task_ids: list[np.ndarray]) -> tuple[TrialBatch, Rollout]:
        """One trial per task and seed, all slots at once; the recurrent state is carried across its episodes."""
        e = len(task_ids[0])
        self.vec.set_tasks([s.suite.train_tasks[t] for s, ids in zip(self.seeds, task_ids) for t in ids])
        self.agent.reset(self.num_seeds * e, [s.generators["collect_act"] for s in self.seeds])
        out = rollout(
            self.vec,
            self.agent,
            [s.rngs["collect"] for s in self.seeds],
            num_slots=self.num_seeds * e,
            deterministic=False,
            num_episodes=self.cfg.schedule.episodes_per_trial,
            between_episodes=lambda slots, _done: self.agent.end_episode(slots, infer=True),
        )
        for k, s in enumerate(self.seeds):
            s.env_steps += sum(t["obs"].shape[0] for t in out.transitions[k * e : (k + 1) * e])
        trials = trials_from_rollout(out, self.agent.raw_actions(), self.num_seeds, self.agent.device)
        return trials, out

    def run_iteration(self, clock: Callable[[], float]) -> list[IterationLog]:
        """One iteration of every seed: one `IterationLog` per seed, in seed order."""
        sch = self.cfg.schedule
        t0 = clock()
        steps0 = [s.env_steps for s in self.seeds]
        trials, out = self.collect(self.sample_tasks())
        t1 = clock()
        stats = self.agent.learn(trials, sch.num_epochs, sch.num_minibatches)
        train = fetch_seed_means(stats, 1, self.num_seeds, prefix="train/")  # the iteration's one copy of statistics
        t2 = clock()
        self.iteration += 1
        due = self.iteration % sch.eval_every == 0 or self.iteration == sch.num_iterations
        evals = self.evaluate() if due else [{} for _ in self.seeds]
        t3 = clock()
        e = trials.num_trials
        logs = []
        for k, (s, before, metrics, seed_evals) in enumerate(zip(self.seeds, steps0, train, evals, strict=True)):
            returns = np.asarray([[ep.ret for ep in eps] for eps in out.episodes[k * e : (k + 1) * e]])  # [E, episodes]
            metrics["train/trial_return"] = float(returns.sum(1).mean())
            for j, r in enumerate(returns.mean(0)):
                metrics[f"train/return_episode_{j + 1}"] = float(r)
            metrics.update(eval_metrics(seed_evals))
            metrics.update(
                {  # rates per seed: one seed's steps over the wall time all seeds shared
                    "time/env_steps_per_s": (s.env_steps - before) / max(t1 - t0, 1e-9),
                    "time/update_s": t2 - t1,
                    "time/eval_s": t3 - t2,
                    "progress/iteration": float(self.iteration),
                }
            )
            logs.append(IterationLog(self.iteration, s.env_steps, metrics, seed_evals))
        return logs

    # ---- checkpointing ----------------------------------------------------------------------
    def total_env_steps(self) -> int:
        """Training env steps of the whole run, per seed, if no episode terminates early (an upper bound)."""
        return self.cfg.schedule.total_env_steps(len(self.seeds[0].suite.train_tasks), self.cfg.horizon)

    def close(self) -> None:
        self.vec.close()
