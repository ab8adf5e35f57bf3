"""Collector throughput against raw env stepping: env steps/s of `harness.training.collect.rollout` with a real
agent of the budget on ``--device``, and of the same env slots stepped with random actions alone.

    python bench/collect_speed.py                         # door-close, half-cheetah-dir, point-robot; CPU
    python bench/collect_speed.py --device cuda --budgets paper --method metacard
    python bench/collect_speed.py --quick                 # one episode per slot: a check, not a figure

Per (env, budget): the suite's env in ``schedule.num_tasks_sample`` slots (the off-policy loop's
collection width; ``--slots`` to change), each on its own train task. "raw" is
`env_speed.vec_steps` (``VecMetaEnv.step`` on all slots, resets at episode ends); "collector" is
``rollout`` with the method's agent (built as a run builds it, acting from the prior) for the same
number of steps per slot, whole episodes. The two alternate over rounds, so load on a shared machine
hits both alike. ``ratio`` = collector steps/s over raw steps/s (process-CPU time on the CPU, wall
time on CUDA). Figures are printed, never asserted.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

try:
    from harness.training.collect import rollout
except ModuleNotFoundError:  # run from a checkout without an installed package
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from harness.training.collect import rollout
from env_speed import vec_steps  # bench/ is on sys.path when this file runs as a script

from harness.config.registry import get_method
from harness.config.run_config import resolve
from harness.suites import make_suite
from harness.training.vec_env import VecMetaEnv
from metacard.core.device import resolve_device
from metacard.core.seeding import seed_torch_init, torch_stream

DEFAULT_ENVS = ("door-close", "half-cheetah-dir", "point-robot")
"""One env per suite: Meta-World ML1, MuJoCo, the toy."""


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def bench(
    method: str, env: str, budget: str, slots: int | None, steps: int | None, rounds: int, device: torch.device
) -> dict[str, float]:
    """Raw and collector env steps, wall and process-CPU seconds, summed over ``rounds``."""
    cfg = resolve(method, env, budget=budget)
    e = slots or cfg.schedule.num_tasks_sample
    per_slot = steps or cfg.horizon
    suite = make_suite(env, 0, cfg.suite)
    vec = VecMetaEnv([suite.make_env() for _ in range(e)], cfg.horizon)
    vec.set_tasks([suite.train_tasks[i % len(suite.train_tasks)] for i in range(e)])
    seed_torch_init(0)
    agent = get_method(method).build(cfg.algo, vec.obs_dim, vec.act_dim, torch_stream(0, "train", device))
    rng, act_rng = np.random.default_rng(0), torch_stream(0, "collect_act", device)
    agent.reset(e, torch_stream(0, "warmup_act", device))
    for _ in range(3):  # first calls pay for lazy initialisation (allocator, kernels), not for collection
        agent.act(np.zeros((e, vec.obs_dim), np.float32), False)
    totals = dict.fromkeys(("raw_steps", "raw_wall", "raw_cpu", "col_steps", "col_wall", "col_cpu"), 0.0)
    for _ in range(rounds):
        n, wall, cpu = vec_steps(vec, e, per_slot)
        totals["raw_steps"] += n
        totals["raw_wall"] += wall
        totals["raw_cpu"] += cpu
        agent.reset(e, act_rng)
        _sync(device)
        wall, cpu = time.perf_counter(), time.process_time()
        out = rollout(vec, agent, rng, num_slots=e, deterministic=False, min_steps=per_slot)
        _sync(device)
        totals["col_steps"] += out.num_steps
        totals["col_wall"] += time.perf_counter() - wall
        totals["col_cpu"] += time.process_time() - cpu
    vec.close()
    return {"slots": e, **totals}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=list(DEFAULT_ENVS))
    p.add_argument("--method", default="pearl", help="whose agent acts (any registered method)")
    p.add_argument("--budgets", nargs="+", default=["smoke", "small", "paper"], choices=["smoke", "small", "paper"])
    p.add_argument("--device", default="cpu", help="auto, cpu, cuda or cuda:N")
    p.add_argument("--slots", type=int, default=None, help="env slots (default: the budget's num_tasks_sample)")
    p.add_argument("--steps", type=int, default=None, help="env steps per slot per round (default: 5 episodes)")
    p.add_argument("--rounds", type=int, default=3, help="alternations of raw and collector stepping")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    p.add_argument("--quick", action="store_true", help="one episode per slot, one round (a check, not a figure)")
    args = p.parse_args(argv)
    try:
        device = resolve_device(args.device)
    except ValueError as e:
        p.exit(2, f"collect_speed: {e}\n")
    torch.set_num_threads(args.threads)
    use_cpu = device.type == "cpu"
    print(f"method={args.method} device={device} torch={torch.__version__} threads={torch.get_num_threads()}")
    print(f"ratio = collector / raw env steps/s ({'process-CPU' if use_cpu else 'wall'} time)")
    print(
        f"{'env':<18} {'budget':<6} {'slots':>5} {'raw wall/s':>10} {'raw cpu/s':>9} "
        f"{'coll wall/s':>11} {'coll cpu/s':>10} {'ratio':>6}"
    )
    failures = 0
    for env in args.envs:
        for budget in args.budgets:
            horizon = resolve(args.method, env, budget=budget).horizon
            steps = args.steps or (horizon if args.quick else 5 * horizon)
            rounds = 1 if args.quick else args.rounds
            try:
                r = bench(args.method, env, budget, args.slots, steps, rounds, device)
            except Exception as e:  # report and go on with the others
                failures += 1
                print(f"{env:<18} {budget:<6} failed: {type(e).__name__}: {e}", flush=True)
                continue
            raw_wall, raw_cpu = r["raw_steps"] / r["raw_wall"], r["raw_steps"] / r["raw_cpu"]
            col_wall, col_cpu = r["col_steps"] / r["col_wall"], r["col_steps"] / r["col_cpu"]
            ratio = col_cpu / raw_cpu if use_cpu else col_wall / raw_wall
            print(
                f"{env:<18} {budget:<6} {int(r['slots']):>5} {raw_wall:10.0f} {raw_cpu:9.0f} "
                f"{col_wall:11.0f} {col_cpu:10.0f} {ratio:6.2f}",
                flush=True,
            )
    if failures:
        sys.exit(f"collect_speed: {failures} measurement(s) failed")


if __name__ == "__main__":
    main()
