"""What training K seeds in one batched agent costs against one seed (docs/seeds.md).

    python bench/seed_batch.py                                    # pearl, metacard; K = 1 3 10; smoke small paper
    python bench/seed_batch.py --budgets smoke --seeds 1 2 3 --steps 200
    python bench/seed_batch.py --device cuda --budgets paper
    python bench/seed_batch.py --quick                            # a few steps each: a check, not a figure
    python bench/seed_batch.py --budgets --whole-run-iterations 3  # only the whole-run figures
    python bench/seed_batch.py --methods rl2 varibad --seeds 1 3     # the recurrent PPO agents' learn

Each method is built as a run builds it (``resolve(method, env, budget=...)``), for seeds 0..K-1 in
one agent (`MethodSpec.build_seeds`), and ``agent.update`` is timed on random batches of the
budget's shapes with a different batch per seed; for RL² and variBAD one call is ``agent.learn`` (all PPO
epochs and VAE steps of an iteration) on random trials of the schedule's shapes (tasks × one trial of
``episodes_per_trial`` episodes). The K values of one (method, budget) are timed in
interleaved rounds, so a load change on a shared machine hits all alike. Columns: ``calls/s``
(batched updates per second), ``seed-steps/s`` (K × calls/s: one seed's gradient steps per second),
``cost vs K=1`` (time per call over the one-seed agent's; ≤ 2 for K = 3 is the CPU target at
smoke sizes) and ``seeds/s gain`` (K / cost). Rates are process-CPU time on the CPU, wall time on CUDA.

Whole runs (``--whole-run-iterations``, at the smoke budget): the K-seed trainer of `harness.run`
(collection of all seeds' slots in one rollout, batched updates, meta-tests) runs that many iterations
after its first (which adds the initial collection), and ``env-steps/s/seed`` is one seed's training env
steps per wall second, so K seeds cost nothing extra where it stays flat. Figures are printed, never
asserted.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from grad_steps import DimsCache, Timer, random_transitions  # noqa: E402 - bench/ is not a package

try:
    from harness.config.run_config import resolve
except ModuleNotFoundError:  # run from a checkout without an installed package
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from harness.config.run_config import resolve
from harness.config.registry import get_method
from harness.suites import make_suite
from harness.training.trainer import make_trainer
from metacard.core.device import autocast, configure_matmul, resolve_device
from metacard.core.protocols import TrialBatch
from metacard.core.seeding import torch_stream
from metacard.core.types import TrainBatch, TransitionBatch


def seed_batches(spec, num_seeds: int, obs_dim: int, act_dim: int, device: torch.device) -> list[TrainBatch]:
    """Two [K, ...] batches (used in turn), each seed with its own random transitions."""
    gen = torch_stream(0, "seed_batch", device)
    t = spec.meta_batch

    def one() -> TrainBatch:
        ctx, rl, extra = (
            random_transitions(t, n, obs_dim, act_dim, device, gen)
            for n in (spec.context_size, spec.batch_size, spec.context_size)
        )
        return TrainBatch(
            torch.arange(t, device=device),
            TransitionBatch(**ctx),
            TransitionBatch(**rl),
            TransitionBatch(**extra) if spec.num_context_draws > 1 else None,
        )

    return [TrainBatch.stack([one() for _ in range(num_seeds)]) for _ in range(2)]


def seed_trials(cfg, num_seeds: int, obs_dim: int, act_dim: int, device: torch.device) -> list[TrialBatch]:
    """Two [K, E, L] trial batches (used in turn) of the on-policy schedule's shapes, random per seed."""
    gen = torch_stream(0, "seed_trials", device)
    sch = cfg.schedule
    e, length = sch.num_tasks, sch.episodes_per_trial * cfg.horizon

    def one() -> TrialBatch:
        def r(*shape: int) -> torch.Tensor:
            return torch.randn(num_seeds, e, length, *shape, generator=gen, device=device)

        raw = r(act_dim)
        episode_end = torch.zeros(num_seeds, e, length, device=device)
        episode_end[..., cfg.horizon - 1 :: cfg.horizon] = 1.0
        zeros = torch.zeros(num_seeds, e, length, device=device)
        return TrialBatch(r(obs_dim), raw.clamp(-1, 1), raw, r(), r(obs_dim), zeros, episode_end, zeros + 1.0)

    return [one(), one()]


def sweep(
    method: str, env: str, budget: str, ks: list[int], dims: DimsCache, device: torch.device, precision: str, args
) -> dict[int, Timer]:
    overrides = {"algo.pretrain_steps": 0} if method == "ccm" else {}
    cfg = resolve(method, env, budget=budget, overrides=overrides, precision=precision)
    obs_dim, act_dim = dims(env, cfg.suite)
    spec = get_method(method)
    agents = {k: spec.build_seeds(cfg.algo, obs_dim, act_dim, range(k), device) for k in ks}
    on_policy = spec.family == "on-policy"
    if on_policy:
        batches = {k: seed_trials(cfg, k, obs_dim, act_dim, device) for k in ks}
    else:
        batches = {k: seed_batches(agents[k].data_spec, k, obs_dim, act_dim, device) for k in ks}
    steps = args.steps or (4 if args.quick else 8 if on_policy else 100 if budget == "smoke" else 20)
    rounds, warmup = (1, 1) if args.quick else (4, 3)
    sch = cfg.schedule

    def step_of(k: int):
        def step(i: int) -> object:
            if on_policy:
                return agents[k].learn(batches[k][i % 2], sch.num_epochs, sch.num_minibatches)
            with autocast(device, precision):
                return agents[k].update(batches[k][i % 2])

        return step

    timers = {k: Timer() for k in ks}  # per call: K seeds' steps each
    for k in ks:
        for i in range(warmup):
            step_of(k)(i)
    per_round = max(1, steps // rounds)
    for _ in range(rounds):
        for k in ks:
            timers[k].time(step_of(k), per_round, device)
    return timers


def whole_run(method: str, env: str, k: int, iterations: int, device: torch.device) -> tuple[float, float, float]:
    """(env-steps/s per seed, wall s per iteration, process-CPU s per iteration) of ``iterations`` smoke iterations."""
    sets = {"schedule.num_iterations": iterations + 1}
    cfgs = [resolve(method, env, seed, "smoke", overrides=sets) for seed in range(k)]
    suites = [make_suite(env, c.seed, c.suite) for c in cfgs]
    probe = suites[0].make_env()
    agent = get_method(method).build_seeds(cfgs[0].algo, probe.obs_dim, probe.act_dim, range(k), device)
    probe.close()
    trainer = make_trainer(cfgs, suites, agent)
    try:
        logs = trainer.run_iteration(time.perf_counter)  # iteration 1 also collects every task's initial data
        before = sum(log.env_steps for log in logs)
        wall, cpu = time.perf_counter(), time.process_time()
        for _ in range(iterations):
            logs = trainer.run_iteration(time.perf_counter)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    finally:
        trainer.close()
    steps = sum(log.env_steps for log in logs) - before
    return steps / k / wall, wall / iterations, cpu / iterations


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", nargs="+", default=["pearl", "metacard"])
    parser.add_argument("--env", default="door-close")
    parser.add_argument(
        "--budgets", nargs="*", default=["smoke", "small", "paper"], choices=["smoke", "small", "paper"]
    )
    parser.add_argument("--seeds", nargs="+", type=int, default=[1, 3, 10], help="values of K to compare")
    parser.add_argument("--device", default="cpu", help="auto, cpu, cuda or cuda:N")
    parser.add_argument("--precision", default="fp32", choices=["fp32", "bf16"])
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads on the CPU")
    parser.add_argument(
        "--steps", type=int, default=None, help="timed calls per K (default 100 smoke, 20 otherwise; on-policy 8)"
    )
    parser.add_argument("--quick", action="store_true", help="a few steps each (a check that runs, not a figure)")
    parser.add_argument(
        "--whole-run-iterations", type=int, default=2, help="smoke iterations timed per K in whole runs (0: none)"
    )
    args = parser.parse_args(argv)
    try:
        device = resolve_device(args.device)
    except ValueError as e:
        parser.exit(2, f"seed_batch: {e}\n")
    ks = sorted(set(args.seeds))
    if ks[0] < 1:
        parser.exit(2, "seed_batch: every K must be at least 1\n")
    torch.set_num_threads(args.threads)
    configure_matmul(device, args.precision)
    gpu = f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else ""
    basis = "process-CPU" if device.type == "cpu" else "wall"
    print(
        f"env={args.env} device={device}{gpu} precision={args.precision} torch={torch.__version__} "
        f"threads={torch.get_num_threads()} rates: {basis} time"
    )
    print(
        f"{'method':<9} {'budget':<6} {'K':>3} {'calls/s':>9} {'seed-steps/s':>12} "
        f"{'cost vs K=1':>11} {'seeds/s gain':>12}"
    )
    dims = DimsCache(None, None)
    for budget in args.budgets:
        for method in args.methods:
            timers = sweep(method, args.env, budget, ks, dims, device, args.precision, args)
            rate = {k: (t.cpu_rate if device.type == "cpu" else t.wall_rate) for k, t in timers.items()}
            base = rate.get(1)  # calls/s of the one-seed agent
            for k in ks:
                cost = f"{base / rate[k]:11.2f}" if base else f"{'-':>11}"
                gain = f"{k * rate[k] / base:12.2f}" if base else f"{'-':>12}"
                print(f"{method:<9} {budget:<6} {k:>3} {rate[k]:9.1f} {k * rate[k]:12.1f} {cost} {gain}", flush=True)
    if args.whole_run_iterations > 0:
        print(
            f"\nwhole runs at smoke on {args.env}, {args.whole_run_iterations} iteration(s) after the first (wall time)"
        )
        print(f"{'method':<9} {'K':>3} {'env-steps/s/seed':>16} {'wall s/it':>9} {'cpu s/it':>8}")
        for method in args.methods:
            for k in ks:
                per_seed, wall, cpu = whole_run(method, args.env, k, args.whole_run_iterations, device)
                print(f"{method:<9} {k:>3} {per_seed:16.1f} {wall:9.2f} {cpu:8.2f}", flush=True)


if __name__ == "__main__":
    main()
