"""Shared learning-signal check for the toy suites: adapted return vs prior-only return.

Train a method on a toy suite with a fixed seed, then meta-test the test tasks twice with
the same trained agent: with the usual protocol (the belief is inferred from the
exploration episodes) and with a prior-only protocol (z always drawn from the prior).
A method that infers the task must score clearly higher with adaptation.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from typing import Any

import torch

from harness.config.registry import get_method
from harness.config.run_config import resolve
from harness.suites import make_suite
from harness.training.protocol import evaluate_seeds
from harness.training.trainer import make_trainer
from metacard.core.seeding import numpy_stream, torch_stream

TOY_LEARNING = {
    "schedule.num_iterations": 40,
    "schedule.num_train_steps_per_itr": 250,
    "schedule.eval_every": 1000,
}
"""The toys' small budget (its sizes: harness.config.budgets.TOY_SMALL_SIZES) shortened to fit a learning test in
a few CPU minutes (SAC-family methods)."""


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
    return adapted_vs_prior_seeds(method, env, overrides, [seed], variant)[0]


def adapted_vs_prior_seeds(
    method: str,
    env: str = "point-robot",
    overrides: dict[str, Any] | None = None,
    seeds: Sequence[int] = (0,),
    variant: str = "default",
) -> list[LearningResult]:
    """Train ``seeds`` together (one batched agent, docs/seeds.md), then meta-test each seed on its test tasks
    with and without inference; one result per seed (``seconds``: the whole batch's)."""
    t0 = time.perf_counter()
    cfgs = [resolve(method, env, seed, "small", variant, {**TOY_LEARNING, **(overrides or {})}) for seed in seeds]
    suites = [make_suite(env, c.seed, c.suite) for c in cfgs]
    probe = suites[0].make_env()
    agent = get_method(method).build_seeds(cfgs[0].algo, probe.obs_dim, probe.act_dim, seeds, torch.device("cpu"))
    trainer = make_trainer(cfgs, suites, agent)
    while trainer.iteration < cfgs[0].schedule.num_iterations:
        trainer.run_iteration(time.perf_counter)
    episodes = cfgs[0].protocol.episodes_per_trial
    prior_only = dataclasses.replace(cfgs[0].protocol, num_prior_episodes=episodes)
    scores = [
        evaluate_seeds(
            agent,
            trainer.vec,
            [s.test_tasks for s in suites],
            protocol,
            [numpy_stream(seed, "test-eval") for seed in seeds],
            [torch_stream(seed, "test-eval") for seed in seeds],
        )
        for protocol in (cfgs[0].protocol, prior_only)
    ]
    trainer.close()
    seconds = time.perf_counter() - t0
    return [LearningResult(float(a.ret), float(p.ret), seconds) for a, p in zip(*scores, strict=True)]
