"""Raw single-env stepping speed of the task suites, random actions, one core.

    python bench/env_speed.py [--steps N] [--all] [--seed S] [--quick]

Prints, per env: observation size, env steps/s (``step`` calls only), mean ``reset``
time and the wall-clock steps/s including resets at the suite horizon or on
termination. Figures are printed, never asserted (the machine is shared and noisy).
`vec_steps` is the raw stepping of several slots at once that bench/collect_speed.py and
bench/onpolicy_collect.py hold the collector against.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

try:
    from harness.suites import ALL_ENVS, make_suite
except ModuleNotFoundError:  # run from a checkout without an installed package
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from harness.suites import ALL_ENVS, make_suite
from harness.training.vec_env import VecMetaEnv

DEFAULT_ENVS = (
    "point-robot",
    "half-cheetah-dir",
    "half-cheetah-mass",
    "ant-goal",
    "walker-rand-params",
    "door-close",
    "button-press",
)


def _pin_to_one_core() -> None:
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})


def measure(name: str, steps: int, seed: int) -> dict[str, float]:
    """Step ``steps`` times through the train tasks in turn; returns obs_dim, step/s, reset ms, wall step/s."""
    suite = make_suite(name, seed)
    env = suite.make_env()
    actions = np.random.default_rng(seed).uniform(-1.0, 1.0, size=(steps, env.act_dim)).astype(np.float32)
    horizon = suite.info.horizon
    step_time = reset_time = 0.0
    resets = 0
    t_in_episode = horizon  # forces a reset before the first step
    wall = time.perf_counter()
    for i in range(steps):
        if t_in_episode >= horizon:
            env.set_task(suite.train_tasks[resets % len(suite.train_tasks)])
            t0 = time.perf_counter()
            env.reset(seed + resets)
            reset_time += time.perf_counter() - t0
            resets += 1
            t_in_episode = 0
        t0 = time.perf_counter()
        result = env.step(actions[i])
        step_time += time.perf_counter() - t0
        t_in_episode = horizon if result.terminated else t_in_episode + 1
    wall = time.perf_counter() - wall
    env.close()
    return {
        "obs_dim": env.obs_dim,
        "steps_per_s": steps / step_time,
        "reset_ms": 1e3 * reset_time / resets,
        "wall_steps_per_s": steps / wall,
        "resets": resets,
    }


def vec_steps(vec: VecMetaEnv, slots: int, steps_per_slot: int, seed: int = 0) -> tuple[int, float, float]:
    """Raw stepping of slots 0..slots-1 of ``vec`` together, random actions, a reset wherever an episode
    ends (as `harness.training.collect.rollout` steps them, without the policy and the bookkeeping).

    Returns (env steps, wall seconds, process-CPU seconds); env steps count one per slot per step.
    """
    rng = np.random.default_rng(seed)
    for s in range(slots):
        vec.reset(s, seed + s)
    active = np.zeros(vec.num_envs, bool)
    active[:slots] = True
    actions = rng.uniform(-1.0, 1.0, (steps_per_slot, vec.num_envs, vec.act_dim)).astype(np.float32)
    wall, cpu = time.perf_counter(), time.process_time()
    for i in range(steps_per_slot):
        out = vec.step(actions[i], active)
        for s in np.flatnonzero(out.terminated[:slots] | out.truncated[:slots]):
            vec.reset(int(s), int(rng.integers(2**31)))
    return steps_per_slot * slots, time.perf_counter() - wall, time.process_time() - cpu


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000, help="env steps per env")
    parser.add_argument("--all", action="store_true", help="all envs instead of a representative subset")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="300 steps per env (a check, not a figure)")
    args = parser.parse_args(argv)
    if args.quick:
        args.steps = 300
    _pin_to_one_core()
    names = ALL_ENVS if args.all else DEFAULT_ENVS
    print(f"{'env':24s} {'obs':>4s} {'steps/s':>9s} {'reset ms':>9s} {'wall steps/s':>13s} {'resets':>7s}")
    for name in names:
        r = measure(name, args.steps, args.seed)
        print(
            f"{name:24s} {r['obs_dim']:4d} {r['steps_per_s']:9.0f} {r['reset_ms']:9.2f} "
            f"{r['wall_steps_per_s']:13.0f} {r['resets']:7d}",
            flush=True,
        )


if __name__ == "__main__":
    main()
