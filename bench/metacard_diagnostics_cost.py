"""What MetaCARD's encoder-gradient diagnostics cost: update rate at several ``diagnostics_every``.

    python bench/metacard_diagnostics_cost.py --env point-robot --budget small
    python bench/metacard_diagnostics_cost.py --env door-close --obs-dim 39 --act-dim 4 --every 0 20

One agent per setting, built as a run builds it (``resolve`` with ``algo.diagnostics_every``), timed
on `bench/grad_steps.py`'s random batches in interleaved rounds (so machine load hits every
setting alike), one torch thread, process-CPU rate. Prints, asserts nothing.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from grad_steps import random_batch  # bench/ is on sys.path when this file runs as a script

from harness.config.registry import get_method
from harness.config.run_config import resolve
from metacard.core.types import TrainBatch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="point-robot")
    parser.add_argument("--budget", default="small")
    parser.add_argument("--obs-dim", type=int, default=2)
    parser.add_argument("--act-dim", type=int, default=2)
    parser.add_argument("--every", type=int, nargs="+", default=[0, 20, 1], help="diagnostics_every values")
    parser.add_argument("--steps", type=int, default=100, help="timed updates per setting (in 5 rounds)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    agents = {}
    for every in args.every:
        cfg = resolve("metacard", args.env, budget=args.budget, overrides={"algo.diagnostics_every": every})
        agents[every] = get_method("metacard").build(cfg.algo, args.obs_dim, args.act_dim, torch.Generator())
    spec, rng = agents[args.every[0]].data_spec, np.random.default_rng(0)
    batches = [
        TrainBatch.stack(  # one seed: the seed axis K = 1
            [
                TrainBatch(
                    torch.arange(spec.meta_batch),
                    random_batch(rng, spec.meta_batch, spec.context_size, args.obs_dim, args.act_dim),
                    random_batch(rng, spec.meta_batch, spec.batch_size, args.obs_dim, args.act_dim),
                )
            ]
        )
        for _ in range(2)
    ]
    cpu = dict.fromkeys(agents, 0.0)
    rounds = 5
    for _ in range(rounds):
        for every, agent in agents.items():
            start = time.process_time()
            for i in range(args.steps // rounds):
                agent.update(batches[i % 2])
            cpu[every] += time.process_time() - start
    base = args.steps / cpu[args.every[0]]
    for every, seconds in cpu.items():
        rate = args.steps / seconds
        print(f"{args.env} {args.budget} diagnostics_every={every:<3} {rate:6.1f} cpu steps/s ({rate / base - 1:+.1%})")


if __name__ == "__main__":
    main()
