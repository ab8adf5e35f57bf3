"""The on-policy meta-training loop shared by the recurrent PPO methods (RL², variBAD).

Each iteration: sample ``num_tasks`` train tasks -> one trial of ``episodes_per_trial``
episodes on each, all slots stepped together (`harness.collect.rollout`: one batched recurrent
forward per step) -> the trials, padded into a `TrialBatch`, go to ``agent.learn`` (PPO epochs
over minibatches of whole trials; variBAD's VAE steps) -> meta-test every ``eval_every``
iterations with `harness.protocol.evaluate`, exactly as the off-policy loop does. Collection and
learning are separate calls; the loop holds no method logic and computes no loss.

The agent's recurrent state is reset only when a trial starts (``agent.reset``); between the
episodes of a trial ``end_episode`` marks the boundary. The Gaussian samples behind the clipped
actions are recorded agent-side (``raw_actions``), everything else comes from the rollout.

Device (docs/device.md): the trials go to ``agent.device`` once per iteration (one copy per field),
the torch streams live there, and ``learn``'s statistics are fetched in one device→host copy.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch

from harness.collect import Rollout, rollout
from harness.config import RunConfig
from harness.protocol import EvalResult, eval_metrics, eval_tasks, evaluate_splits
from harness.schedule import IterationLog, OnPolicySchedule
from harness.suites.base import TaskSuite
from harness.vec_env import VecMetaEnv
from metacard.core.device import fetch_means, restore_generator
from metacard.core.protocols import OnPolicyAgent, TrialBatch
from metacard.core.seeding import numpy_stream, torch_stream

NUMPY_STREAMS = ("collect", "tasks", "eval")
TORCH_STREAMS = ("collect_act", "eval_act")


def trials_from_rollout(out: Rollout, raw_actions: list[np.ndarray], device: torch.device | str = "cpu") -> TrialBatch:
    """One trial per slot of ``out`` (its episodes in order), zero-padded into [E, L, *] tensors on
    ``device`` (padded on the host, then one host→device copy per field)."""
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
        return torch.as_tensor(arr, device=device)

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


class OnPolicyTrainer:
    """Owns the env slots, the random streams and the counters of one run; checkpointable.

    Implements `harness.trainer.Trainer` for one seed: the recurrent agents have no seed axis yet
    (issue #11), so several seeds of RL² or variBAD run as separate processes.
    The agent must implement `OnPolicyAgent`.
    """

    num_seeds = 1

    def __init__(self, cfgs: Sequence[RunConfig], suites: Sequence[TaskSuite], agent: OnPolicyAgent) -> None:
        if len(cfgs) != 1 or len(suites) != 1:
            raise ValueError(
                f"{cfgs[0].method} trains one seed per process (the on-policy methods have no seed axis yet);"
                f" got {len(cfgs)} seeds: run them one by one"
            )
        cfg, suite = cfgs[0], suites[0]
        if not isinstance(cfg.schedule, OnPolicySchedule):
            raise ValueError(f"the on-policy loop needs an OnPolicySchedule, got {type(cfg.schedule).__name__}")
        if not isinstance(agent, OnPolicyAgent):
            raise ValueError(f"{type(agent).__name__} does not implement OnPolicyAgent (raw_actions, learn)")
        self.cfg, self.suite, self.agent = cfg, suite, agent
        sch = cfg.schedule
        probe = suite.make_env()
        n_eval = max(self._eval_tasks("train"), self._eval_tasks("test"), key=len)
        slots = max(sch.num_tasks, min(len(suite.train_tasks), 10), len(n_eval))
        self.vec = VecMetaEnv([probe] + [suite.make_env() for _ in range(slots - 1)], cfg.horizon)
        self.rngs = {n: numpy_stream(cfg.seed, n) for n in NUMPY_STREAMS}
        self.generators = {n: torch_stream(cfg.seed, n, agent.device) for n in TORCH_STREAMS}
        self.iteration = 0  # completed iterations
        self.env_steps = 0

    def _eval_tasks(self, split: str) -> list:
        return eval_tasks(self.suite.train_tasks, self.suite.test_tasks, self.cfg.protocol, split)

    # ---- collection -------------------------------------------------------------------------
    def sample_tasks(self) -> np.ndarray:
        n_train, k = len(self.suite.train_tasks), self.cfg.schedule.num_tasks
        return self.rngs["tasks"].choice(n_train, size=k, replace=k > n_train)

    def collect(self, task_ids: np.ndarray) -> tuple[TrialBatch, Rollout]:
        """One trial per task, all slots at once; the recurrent state is carried across its episodes."""
        self.vec.set_tasks([self.suite.train_tasks[t] for t in task_ids])
        self.agent.reset(len(task_ids), self.generators["collect_act"])
        out = rollout(
            self.vec,
            self.agent,
            self.rngs["collect"],
            num_slots=len(task_ids),
            deterministic=False,
            num_episodes=self.cfg.schedule.episodes_per_trial,
            between_episodes=lambda slots, _done: self.agent.end_episode(slots, infer=True),
        )
        self.env_steps += out.num_steps
        return trials_from_rollout(out, self.agent.raw_actions(), self.agent.device), out

    # ---- evaluation -------------------------------------------------------------------------
    def evaluate(self) -> dict[str, EvalResult]:
        return evaluate_splits(
            self.agent, self.vec, self.suite, self.cfg.protocol, self.rngs["eval"], self.generators["eval_act"]
        )

    def run_iteration(self, clock: Callable[[], float]) -> list[IterationLog]:
        """One iteration; a list of one `IterationLog`, as `harness.trainer.Trainer` asks."""
        sch = self.cfg.schedule
        t0 = clock()
        steps0 = self.env_steps
        trials, out = self.collect(self.sample_tasks())
        t1 = clock()
        stats = self.agent.learn(trials, sch.num_epochs, sch.num_minibatches)
        metrics = fetch_means(stats, 1, prefix="train/")  # the iteration's one device→host copy of statistics
        t2 = clock()
        self.iteration += 1
        evals = self.evaluate() if self.iteration % sch.eval_every == 0 or self.iteration == sch.num_iterations else {}
        t3 = clock()
        returns = np.asarray([[ep.ret for ep in eps] for eps in out.episodes])  # [E, episodes]
        metrics["train/trial_return"] = float(returns.sum(1).mean())
        for k, r in enumerate(returns.mean(0)):
            metrics[f"train/return_episode_{k + 1}"] = float(r)
        metrics.update(eval_metrics(evals))
        metrics.update(
            {
                "time/env_steps_per_s": (self.env_steps - steps0) / max(t1 - t0, 1e-9),
                "time/update_s": t2 - t1,
                "time/eval_s": t3 - t2,
                "progress/iteration": float(self.iteration),
            }
        )
        return [IterationLog(self.iteration, self.env_steps, metrics, evals)]

    # ---- checkpointing ----------------------------------------------------------------------
    def state_dicts(self) -> list[dict[str, Any]]:
        return [self.state_dict()]

    def load_state_dicts(self, states: Sequence[dict[str, Any]]) -> None:
        (state,) = states
        self.load_state_dict(state)

    def state_dict(self) -> dict[str, Any]:
        return {
            "iteration": self.iteration,
            "env_steps": self.env_steps,
            "agent": self.agent.state_dict(),
            "rngs": {n: g.bit_generator.state for n, g in self.rngs.items()},
            "generators": {n: g.get_state() for n, g in self.generators.items()},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.iteration, self.env_steps = int(state["iteration"]), int(state["env_steps"])
        self.agent.load_state_dict(state["agent"])
        for n, s in state["rngs"].items():
            self.rngs[n].bit_generator.state = s
        for n, s in state["generators"].items():
            restore_generator(self.generators[n], s)  # a state from another device type reseeds (docs/device.md)

    def total_env_steps(self) -> int:
        """Training env steps of the whole run if no episode terminates early (an upper bound)."""
        return self.cfg.schedule.total_env_steps(len(self.suite.train_tasks), self.cfg.horizon)

    def close(self) -> None:
        self.vec.close()
