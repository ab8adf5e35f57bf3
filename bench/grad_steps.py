"""Gradient steps per second of the SAC-family methods on random batches of the right shapes.

    python bench/grad_steps.py                          # metacard and pearl on door-close (obs 39, act 4)
    python bench/grad_steps.py --env point-robot --obs-dim 2 --act-dim 2 --budgets smoke small

Builds each method exactly as a run would (``resolve(method, env, budget=...)`` then
``METHOD.build``), so sizes are the budget's, and times ``agent.update`` alone on one
torch thread. Prints wall-clock and process-CPU rates: on a shared machine the CPU rate is
the steadier number. Prints, asserts nothing.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from harness.config import resolve
from harness.registry import get_method
from metacard.core.types import TrainBatch, TransitionBatch


def random_batch(rng: np.random.Generator, tasks: int, n: int, obs_dim: int, act_dim: int) -> TransitionBatch:
    return TransitionBatch.from_numpy(
        {
            "obs": rng.normal(size=(tasks, n, obs_dim)),
            "act": rng.uniform(-1, 1, size=(tasks, n, act_dim)),
            "rew": rng.normal(size=(tasks, n, 1)),
            "next_obs": rng.normal(size=(tasks, n, obs_dim)),
            "terminated": np.zeros((tasks, n, 1)),
        }
    )


def grad_steps_per_s(
    method: str, env: str, budget: str, obs_dim: int, act_dim: int, steps: int, warmup: int
) -> tuple[float, float]:
    """(wall-clock, process-CPU) gradient steps per second of ``method`` at ``budget``."""
    cfg = resolve(method, env, budget=budget)
    agent = get_method(method).build(cfg.algo, obs_dim, act_dim, torch.Generator().manual_seed(0))
    spec, rng = agent.data_spec, np.random.default_rng(0)
    batches = [
        TrainBatch(
            np.arange(spec.meta_batch),
            random_batch(rng, spec.meta_batch, spec.context_size, obs_dim, act_dim),
            random_batch(rng, spec.meta_batch, spec.batch_size, obs_dim, act_dim),
        )
        for _ in range(2)
    ]
    for i in range(warmup):
        agent.update(batches[i % 2])
    wall, cpu = time.perf_counter(), time.process_time()
    for i in range(steps):
        agent.update(batches[i % 2])
    return steps / (time.perf_counter() - wall), steps / (time.process_time() - cpu)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", nargs="+", default=["metacard", "pearl"])
    parser.add_argument("--env", default="door-close")
    parser.add_argument("--obs-dim", type=int, default=39)
    parser.add_argument("--act-dim", type=int, default=4)
    parser.add_argument("--budgets", nargs="+", default=["smoke", "paper"])
    parser.add_argument("--steps", type=int, default=None, help="timed steps (default: 100 smoke, 20 otherwise)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    print(f"env={args.env} obs={args.obs_dim} act={args.act_dim} torch={torch.__version__} threads=1")
    print(f"{'method':<10} {'budget':<7} {'wall steps/s':>13} {'cpu steps/s':>12}")
    for budget in args.budgets:
        steps = args.steps or (100 if budget == "smoke" else 20)
        for method in args.methods:
            wall, cpu = grad_steps_per_s(method, args.env, budget, args.obs_dim, args.act_dim, steps, warmup=3)
            print(f"{method:<10} {budget:<7} {wall:>13.1f} {cpu:>12.1f}", flush=True)


if __name__ == "__main__":
    main()
