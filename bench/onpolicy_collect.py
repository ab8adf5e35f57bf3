"""Speed of the on-policy collector: env steps/s of whole trials on E slots, and of one update.

    python bench/onpolicy_collect.py [--methods rl2 varibad] [--envs point-robot half-cheetah-dir]
                                     [--slots 16] [--budget small] [--iterations 3]

For each (method, env): E slots each run one trial of the schedule's episodes with one batched
recurrent forward per step (`OnPolicyTrainer.collect`), then one ``agent.learn`` on those trials.
Prints collection steps/s (env + policy), the raw env-only steps/s of the same slots with random
actions, and the update time. One torch thread; figures are printed, never asserted.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

try:
    from harness.config.run_config import resolve
except ModuleNotFoundError:  # run from a checkout without an installed package
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from harness.config.run_config import resolve
from env_speed import vec_steps  # bench/ is on sys.path when this file runs as a script

from harness.config.registry import get_method
from harness.suites import make_suite
from harness.training.trainer import make_trainer
from metacard.core.seeding import seed_torch_init, torch_stream


def bench(method: str, env: str, slots: int, budget: str, iterations: int) -> None:
    cfg = resolve(method, env, 0, budget, overrides={"schedule.num_tasks": slots, "schedule.num_minibatches": 1})
    suite = make_suite(env, 0, cfg.suite)
    probe = suite.make_env()
    seed_torch_init(0)
    agent = get_method(method).build(cfg.algo, probe.obs_dim, probe.act_dim, torch_stream(0, "train"))
    probe.close()
    trainer = make_trainer([cfg], [suite], agent)
    collect_s, update_s, steps = 0.0, 0.0, 0
    for _ in range(iterations):
        t0 = time.perf_counter()
        before = trainer.env_steps
        trials, _ = trainer.collect(trainer.sample_tasks())
        t1 = time.perf_counter()
        agent.learn(trials, 1, 1)
        t2 = time.perf_counter()
        collect_s, update_s, steps = collect_s + t1 - t0, update_s + t2 - t1, steps + trainer.env_steps - before
    raw_steps, raw_wall, _ = vec_steps(trainer.vec, slots, 2000 if env.startswith("point") else 300)
    env_only = raw_steps / raw_wall
    trainer.close()
    print(
        f"{method:8s} {env:18s} E={slots:3d} trial={trials.obs.shape[1]:5d} steps | "
        f"collect {steps / collect_s:8.0f} steps/s (env only {env_only:8.0f}) | "
        f"learn(1 epoch, 1 minibatch) {update_s / iterations:6.2f} s"
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--methods", nargs="+", default=["rl2", "varibad"])
    p.add_argument("--envs", nargs="+", default=["point-robot", "half-cheetah-dir"])
    p.add_argument("--slots", type=int, default=16)
    p.add_argument("--budget", default="small")
    p.add_argument("--iterations", type=int, default=3)
    args = p.parse_args()
    torch.set_num_threads(1)
    for env in args.envs:
        for method in args.methods:
            bench(method, env, args.slots, args.budget, args.iterations)


if __name__ == "__main__":
    main()
