"""RL² and variBAD learn to adapt on the two-armed meta-bandit within a CPU budget of a few minutes.

On ``two-armed-bandit`` (10 pulls per episode, half the tasks favour each arm) a policy that
ignores the rewards scores about 5 per episode whatever it does; one that finds the good arm
early and keeps pulling it approaches the good arm's ≈ 8. The trained agent is meta-tested on
the 10 test tasks with the usual protocol (2 exploration episodes, the 3rd scored), 10 trials
each to tame the Bernoulli noise, and compared with the same agent before training.
"""

from __future__ import annotations

import dataclasses
import time

import pytest

from harness.config.registry import get_method
from harness.config.run_config import resolve
from harness.suites import make_suite
from harness.training.protocol import evaluate
from harness.training.trainer import make_trainer
from metacard.core.seeding import numpy_stream, seed_torch_init, torch_stream

BANDIT = {"suite.horizon": 10, "schedule.num_iterations": 150, "schedule.eval_every": 1000}
"""The small toy budget (16 trials per iteration, 4 epochs × 4 minibatches) shortened to 150 iterations."""


@dataclasses.dataclass(frozen=True)
class BanditScore:
    trained: float
    untrained: float
    by_episode: tuple[float, ...]
    cpu_seconds: float
    """Process CPU time (the 2-core dev machine is shared, so wall time is not a measure)."""


def bandit_score(method: str, seed: int = 0) -> BanditScore:
    t0 = time.process_time()
    cfg = resolve(method, "two-armed-bandit", seed, "small", overrides=BANDIT)
    suite = make_suite("two-armed-bandit", seed, cfg.suite)
    probe = suite.make_env()
    seed_torch_init(seed)
    agent = get_method(method).build(cfg.algo, probe.obs_dim, probe.act_dim, torch_stream(seed, "train"))
    trainer = make_trainer([cfg], [suite], agent)
    protocol = dataclasses.replace(cfg.protocol, num_trials=10)

    def score():
        return evaluate(
            agent,
            trainer.vec,
            suite.test_tasks,
            protocol,
            numpy_stream(seed, "test-eval"),
            torch_stream(seed, "test-eval"),
        )

    untrained = score().ret
    while trainer.iteration < cfg.schedule.num_iterations:
        trainer.run_iteration(time.perf_counter)
    res = score()
    trainer.close()
    return BanditScore(res.ret, untrained, tuple(float(r) for r in res.returns_by_episode), time.process_time() - t0)


@pytest.mark.learning
@pytest.mark.parametrize("method", ["rl2", "varibad"])
def test_recurrent_methods_learn_to_find_the_good_arm(method: str) -> None:
    res = bandit_score(method)
    print(method, res)  # shown with -s: the numbers quoted in docs/methods/{rl2,varibad}.md
    # measured at seed 0, one torch thread: rl2 trained 7.46 vs untrained 4.90 (25 CPU s, 38 s wall on the
    # shared 2-core machine); varibad 8.01 vs 4.56 (31 CPU s, 74 s wall); the good arm pays ≈ 8.1 per episode
    assert res.untrained < 6.0, res
    assert res.trained > 6.5, res
