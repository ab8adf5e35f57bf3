"""Collector throughput: env steps/s of `harness.collect.rollout` with a tiny PEARL policy.

    python bench/collect_speed.py [--envs door-close half-cheetah-dir point-robot] [--slots 5] [--steps 2000]

Prints figures for this machine; never asserts.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from harness.collect import rollout
from harness.config import resolve
from harness.registry import get_method
from harness.suites import make_suite
from harness.vec_env import VecMetaEnv


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument(
        "--envs",
        nargs="+",
        default=["door-close", "button-press", "half-cheetah-dir", "ant-goal", "walker-rand-params", "point-robot"],
    )
    p.add_argument("--slots", type=int, default=5)
    p.add_argument("--steps", type=int, default=2000, help="per slot")
    args = p.parse_args()
    torch.set_num_threads(1)
    print(f"{'env':24s} {'slots':>5s} {'env steps/s':>12s}")
    for env in args.envs:
        cfg = resolve("pearl", env, budget="smoke")
        suite = make_suite(env, 0, cfg.suite)
        vec = VecMetaEnv([suite.make_env() for _ in range(args.slots)], cfg.horizon)
        agent = get_method("pearl").build(cfg.algo, vec.obs_dim, vec.act_dim, torch.Generator().manual_seed(0))
        vec.set_tasks([suite.train_tasks[i % len(suite.train_tasks)] for i in range(args.slots)])
        agent.reset(args.slots, torch.Generator().manual_seed(0))
        t0 = time.perf_counter()
        out = rollout(
            vec, agent, np.random.default_rng(0), num_slots=args.slots, deterministic=False, min_steps=args.steps
        )
        dt = time.perf_counter() - t0
        print(f"{env:24s} {args.slots:5d} {out.num_steps / dt:12.0f}")
        vec.close()


if __name__ == "__main__":
    main()
