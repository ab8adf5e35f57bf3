"""Shared learning-signal check for the toy suites: adapted return vs prior-only return.

Train a method on a toy suite with a fixed seed, then meta-test the test tasks twice with
the same trained agent: with the usual protocol (the belief is inferred from the
exploration episodes) and with a prior-only protocol (z always drawn from the prior).
A method that infers the task must score clearly higher with adaptation.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any

from harness.config import resolve
from harness.protocol import evaluate
from harness.registry import get_method
from harness.suites import make_suite
from harness.trainer import make_trainer
from metacard.core.seeding import numpy_stream, seed_torch_init, torch_stream

TOY_LEARNING = {
    "algo.net.hidden": "64,64",
    "algo.encoder.hidden": "64,64",
    "algo.data.batch_size": 64,
    "algo.net.lr": 1e-3,
    "schedule.num_iterations": 40,
    "schedule.num_train_steps_per_itr": 250,
    "schedule.eval_every": 1000,
}
"""A budget that fits a learning test in a few CPU minutes (SAC-family methods)."""


@dataclasses.dataclass(frozen=True)
class LearningResult:
    adapted_return: float
    prior_return: float
    seconds: float


def adapted_vs_prior(
    method: str,
    env: str = "point-robot",
    overrides: dict[str, Any] | None = None,
    seed: int = 0,
    variant: str = "default",
) -> LearningResult:
    t0 = time.perf_counter()
    cfg = resolve(method, env, seed, "small", variant, {**TOY_LEARNING, **(overrides or {})})
    suite = make_suite(env, seed, cfg.suite)
    probe = suite.make_env()
    seed_torch_init(seed)
    agent = get_method(method).build(cfg.algo, probe.obs_dim, probe.act_dim, torch_stream(seed, "train"))
    trainer = make_trainer([cfg], [suite], agent)
    while trainer.iteration < cfg.schedule.num_iterations:
        trainer.run_iteration(time.perf_counter)
    episodes = cfg.protocol.episodes_per_trial
    prior_only = dataclasses.replace(cfg.protocol, num_prior_episodes=episodes)
    scores = [
        evaluate(
            agent,
            trainer.vec,
            suite.test_tasks,
            protocol,
            numpy_stream(seed, "test-eval"),
            torch_stream(seed, "test-eval"),
        ).ret
        for protocol in (cfg.protocol, prior_only)
    ]
    trainer.close()
    return LearningResult(float(scores[0]), float(scores[1]), time.perf_counter() - t0)
