"""Gradient steps per second of the SAC-family methods against a plain-torch SAC of the same sizes,
and the time of one PPO ``learn`` of the on-policy methods (docs/device.md).

    python bench/grad_steps.py                                   # every method, smoke small paper, door-close, CPU
    python bench/grad_steps.py --device cuda --precision bf16 --budgets paper
    python bench/grad_steps.py --methods pearl metacard --budgets small --steps 50 --threads 2
    python bench/grad_steps.py --quick                           # a few steps each: a check, not a figure
    python bench/grad_steps.py --methods pearl metacard --seeds 3  # 3 seeds in one batched agent (docs/seeds.md)

SAC family (pearl, metacard, sfc, ccm; also sac and oracle when named): each method is built as a run
builds it (``resolve(method, env, budget=...)``, then ``METHOD.build`` with the training generator on
``--device``) and ``agent.update`` is timed on random batches of the budget's shapes, under the
precision's autocast as the loop applies it. `ReferenceSAC` is the yardstick, measured in the same
process in interleaved rounds (machine load hits both alike): a PEARL-shaped SAC v1 update written
here in plain torch, with the method's widths, latent size and batch shapes. ``ratio`` is the time
per step of the method over the reference's (process-CPU time on the CPU, wall time on CUDA), ``x
pearl`` over PEARL's at the same budget. CCM is timed past its contrastive pre-training
(``pretrain_steps=0``): its RL update is the steady state. With ``--seeds K`` the method trains K
seeds in one batched agent (`MethodSpec.build_seeds`) and its rates are per seed (K updates of one
seed each per call), against the one-seed reference; bench/seed_batch.py sweeps K.

On-policy (rl2, varibad, fp32 only): one ``learn(trials, num_epochs, num_minibatches)`` on a random
`TrialBatch` of the budget's shapes (``schedule.num_tasks`` trials of ``episodes_per_trial``
episodes at the horizon), seconds per call and per PPO epoch (variBAD's include its VAE updates);
with ``--seeds K`` one call learns all K seeds.

Figures are printed, never asserted. On a shared machine read the process-CPU rates.
"""

from __future__ import annotations

import argparse
import copy
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor, nn
from torch.nn import functional as F

try:
    from harness.config.run_config import resolve
except ModuleNotFoundError:  # run from a checkout without an installed package
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from harness.config.run_config import resolve
from harness.config.registry import get_method
from harness.suites import make_suite
from metacard.core.device import autocast, configure_matmul, resolve_device
from metacard.core.protocols import TrialBatch
from metacard.core.seeding import seed_torch_init, torch_stream
from metacard.core.types import TrainBatch, TransitionBatch

SAC_METHODS = ("pearl", "metacard", "sfc", "ccm", "sac", "oracle")
ON_POLICY_METHODS = ("rl2", "varibad")
DEFAULT_METHODS = ("pearl", "metacard", "sfc", "ccm", "rl2", "varibad")


# ---- the plain-torch reference ----------------------------------------------------------------


def _mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(in_dim, width), nn.ReLU()]
        in_dim = width
    return nn.Sequential(*layers, nn.Linear(in_dim, out_dim))


@dataclass(frozen=True)
class ReferenceSizes:
    obs_dim: int
    act_dim: int
    latent_dim: int
    """Z; 0 runs no encoder (the memoryless rows)."""
    hidden: tuple[int, ...]
    """Widths of the policy, each Q and V."""
    encoder_hidden: tuple[int, ...]
    use_next_obs: bool
    """Context rows (s, a, r, s') instead of (s, a, r)."""
    bottleneck: bool = True
    """Gaussian factors with a product and a KL; False: the mean of per-row embeddings (CCM)."""
    lr: float = 3e-4
    kl_weight: float = 0.1
    reward_scale: float = 5.0
    discount: float = 0.99
    tau: float = 0.005


class ReferenceSAC:
    """PEARL's update (SAC v1, α = 1, reward scaling) written out in plain torch, without the project's
    nets, losses or agent classes: the cost a hand-written update of these sizes has on this device.

    One ``update`` is oyster's order of steps: encoder and twin Q on the Bellman loss + KL, then V on
    min Q − log π at the new action of the just-stepped Q, the Polyak update of the target V, then the
    policy. Every network has its own plain Adam.
    """

    def __init__(self, sizes: ReferenceSizes, device: torch.device, generator: torch.Generator) -> None:
        s, z = sizes, sizes.latent_dim
        self.sizes, self.generator = s, generator
        ctx_dim = s.obs_dim + s.act_dim + 1 + (s.obs_dim if s.use_next_obs else 0)
        self.encoder = _mlp(ctx_dim, s.encoder_hidden, 2 * z if s.bottleneck else z).to(device) if z else None
        self.q1 = _mlp(s.obs_dim + s.act_dim + z, s.hidden, 1).to(device)
        self.q2 = _mlp(s.obs_dim + s.act_dim + z, s.hidden, 1).to(device)
        self.v = _mlp(s.obs_dim + z, s.hidden, 1).to(device)
        self.v_target = copy.deepcopy(self.v).requires_grad_(False)
        self.trunk = _mlp(s.obs_dim + z, s.hidden[:-1], s.hidden[-1]).to(device)  # last hidden layer, then ReLU
        self.mean_head = nn.Linear(s.hidden[-1], s.act_dim).to(device)
        self.log_std_head = nn.Linear(s.hidden[-1], s.act_dim).to(device)
        self.policy_params = [*self.trunk.parameters(), *self.mean_head.parameters(), *self.log_std_head.parameters()]
        adam = torch.optim.Adam
        self.encoder_opt = adam(self.encoder.parameters(), lr=s.lr) if z else None
        self.q_opt = adam([*self.q1.parameters(), *self.q2.parameters()], lr=s.lr)
        self.v_opt = adam(self.v.parameters(), lr=s.lr)
        self.policy_opt = adam(self.policy_params, lr=s.lr)

    def infer(self, context: Tensor) -> tuple[Tensor, Tensor]:
        """z per task [T, Z] (reparameterised) and Σ_tasks KL(q(z|c) ‖ N(0, I)) from context rows [T, N, C]."""
        t, z_dim = context.shape[0], self.sizes.latent_dim
        if self.encoder is None:
            return context.new_zeros(t, 0), context.new_zeros(())
        out = self.encoder(context)  # [T, N, 2Z] or [T, N, Z]
        if not self.sizes.bottleneck:
            return out.mean(1), context.new_zeros(())
        mu, var = out[..., :z_dim], F.softplus(out[..., z_dim:]).clamp_min(1e-7)
        var_post = 1.0 / (1.0 / var).sum(1)  # product of the N Gaussian factors: [T, Z]
        mu_post = var_post * (mu / var).sum(1)
        eps = torch.randn(mu_post.shape, generator=self.generator, device=mu_post.device, dtype=mu_post.dtype)
        z = mu_post + var_post.sqrt() * eps
        kl = 0.5 * (var_post + mu_post.pow(2) - 1.0 - var_post.log()).sum()
        return z, kl

    def sample_action(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """tanh-Gaussian action [B, A], its log-probability [B, 1], pre-tanh mean and log σ."""
        h = F.relu(self.trunk(x))
        mean, log_std = self.mean_head(h), self.log_std_head(h).clamp(-20.0, 2.0)
        eps = torch.randn(mean.shape, generator=self.generator, device=mean.device, dtype=mean.dtype)
        u = mean + log_std.exp() * eps
        log_prob = -0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
        log_prob = log_prob - 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))  # tanh change of variables
        return torch.tanh(u), log_prob.sum(-1, keepdim=True), mean, log_std

    def update(self, context: dict[str, Tensor], rl: dict[str, Tensor]) -> dict[str, Tensor]:
        """One gradient step on context rows and RL transitions, both [T, *, *] dicts of obs, act, rew,
        next_obs, terminated; returns the losses as 0-dim tensors (no host sync)."""
        s = self.sizes
        parts = [context["obs"], context["act"], context["rew"]] + ([context["next_obs"]] if s.use_next_obs else [])
        z_task, kl = self.infer(torch.cat(parts, -1))  # [T, Z]
        n = rl["obs"].shape[1]
        obs, act, rew, next_obs, done = (rl[k].flatten(0, 1) for k in ("obs", "act", "rew", "next_obs", "terminated"))
        z = z_task.repeat_interleave(n, 0)  # [T*B, Z]: the z of each transition's task

        obs_act_z = torch.cat([obs, act, z], -1)
        q1, q2 = self.q1(obs_act_z), self.q2(obs_act_z)
        with torch.no_grad():
            y = s.reward_scale * rew + (1.0 - done) * s.discount * self.v_target(torch.cat([next_obs, z], -1))
        q_loss = (q1 - y).pow(2).mean() + (q2 - y).pow(2).mean()
        self.q_opt.zero_grad()
        if self.encoder_opt is not None:
            self.encoder_opt.zero_grad()
        (q_loss + s.kl_weight * kl).backward()
        self.q_opt.step()
        if self.encoder_opt is not None:
            self.encoder_opt.step()

        z_bar = z.detach()  # V and the policy never train the encoder
        obs_z = torch.cat([obs, z_bar], -1)
        action, log_pi, mean, log_std = self.sample_action(obs_z)
        obs_new_z = torch.cat([obs, action, z_bar], -1)
        q_new = torch.min(self.q1(obs_new_z), self.q2(obs_new_z))
        v_loss = (self.v(obs_z) - (q_new - log_pi).detach()).pow(2).mean()
        self.v_opt.zero_grad()
        v_loss.backward()
        self.v_opt.step()
        with torch.no_grad():
            for target, source in zip(self.v_target.parameters(), self.v.parameters(), strict=True):
                target.lerp_(source, s.tau)

        policy_loss = (log_pi - q_new).mean() + 1e-3 * (mean.pow(2).mean() + log_std.pow(2).mean())
        self.policy_opt.zero_grad()
        policy_loss.backward(inputs=self.policy_params)  # the Q networks' weights need no gradient here
        self.policy_opt.step()
        return {
            "loss/q": q_loss.detach(),
            "loss/kl": kl.detach(),
            "loss/v": v_loss.detach(),
            "loss/policy": policy_loss.detach(),
        }


def reference_sizes(algo: object, obs_dim: int, act_dim: int) -> ReferenceSizes:
    """The reference's sizes from a SAC-family method's config (its net, encoder, sac blocks)."""
    net, enc, sac = algo.net, algo.encoder, algo.sac  # type: ignore[attr-defined]
    return ReferenceSizes(
        obs_dim,
        act_dim,
        enc.latent_dim,
        tuple(net.hidden),
        tuple(enc.hidden),
        enc.use_next_obs,
        enc.information_bottleneck,
        net.lr,
        enc.kl_weight,
        sac.reward_scale,
        sac.discount,
        sac.tau,
    )


# ---- random batches -------------------------------------------------------------------------


def random_transitions(
    tasks: int, n: int, obs_dim: int, act_dim: int, device: torch.device, generator: torch.Generator
) -> dict[str, Tensor]:
    """obs, act, rew, next_obs, terminated, each [tasks, n, *], float32 on ``device``."""

    def normal(*shape: int) -> Tensor:
        return torch.randn(shape, generator=generator, device=device)

    return {
        "obs": normal(tasks, n, obs_dim),
        "act": torch.rand((tasks, n, act_dim), generator=generator, device=device) * 2 - 1,
        "rew": normal(tasks, n, 1),
        "next_obs": normal(tasks, n, obs_dim),
        "terminated": torch.zeros(tasks, n, 1, device=device),
    }


def random_batch(
    rng_or_generator: object, tasks: int, n: int, obs_dim: int, act_dim: int, device: torch.device | str = "cpu"
) -> TransitionBatch:
    """A `TransitionBatch` [tasks, n, *] of random transitions (kept for bench/metacard_diagnostics_cost.py,
    which passes a numpy generator: its draws seed a torch generator)."""
    generator = rng_or_generator
    if not isinstance(generator, torch.Generator):
        seed = int(generator.integers(2**31))  # type: ignore[attr-defined]
        generator = torch.Generator(device=device).manual_seed(seed)
    return TransitionBatch(**random_transitions(tasks, n, obs_dim, act_dim, torch.device(device), generator))


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


@dataclass
class Timer:
    """Accumulated wall and process-CPU seconds of the timed calls of one competitor."""

    wall: float = 0.0
    cpu: float = 0.0
    steps: int = 0
    seeds_per_step: int = 1
    """Seeds one timed call updates: rates are per seed (one seed's gradient steps per second)."""

    def time(self, step: Callable[[int], object], steps: int, device: torch.device) -> None:
        _sync(device)
        wall, cpu = time.perf_counter(), time.process_time()
        for i in range(steps):
            step(i)
        _sync(device)
        self.wall += time.perf_counter() - wall
        self.cpu += time.process_time() - cpu
        self.steps += steps * self.seeds_per_step

    @property
    def wall_rate(self) -> float:
        return self.steps / self.wall

    @property
    def cpu_rate(self) -> float:
        return self.steps / self.cpu


# ---- the SAC family -------------------------------------------------------------------------


class DimsCache:
    """(obs_dim, act_dim) of an env under a run's suite options, probed once per distinct options."""

    def __init__(self, obs_dim: int | None, act_dim: int | None) -> None:
        self.given = (obs_dim, act_dim)
        self.seen: dict[tuple[str, str], tuple[int, int]] = {}

    def __call__(self, env: str, suite_options: object) -> tuple[int, int]:
        key = (env, repr(suite_options))
        if key not in self.seen:
            probe = make_suite(env, 0, suite_options).make_env()  # type: ignore[arg-type]
            self.seen[key] = (probe.obs_dim, probe.act_dim)
            probe.close()
        obs_dim, act_dim = self.seen[key]
        return self.given[0] or obs_dim, self.given[1] or act_dim


@dataclass(frozen=True)
class SACResult:
    method: str
    budget: str
    method_timer: Timer
    reference_timer: Timer


def bench_sac(
    method: str,
    env: str,
    budget: str,
    dims: DimsCache,
    device: torch.device,
    precision: str,
    steps: int,
    warmup: int,
    rounds: int,
    seeds: int = 1,
) -> SACResult:
    overrides = {"algo.pretrain_steps": 0} if method == "ccm" else {}
    cfg = resolve(method, env, budget=budget, overrides=overrides, precision=precision)
    obs_dim, act_dim = dims(env, cfg.suite)
    agent = get_method(method).build_seeds(cfg.algo, obs_dim, act_dim, range(seeds), device)
    seed_torch_init(0)
    reference = ReferenceSAC(reference_sizes(cfg.algo, obs_dim, act_dim), device, torch_stream(0, "reference", device))
    spec, gen = agent.data_spec, torch_stream(0, "bench_batches", device)

    def draw() -> tuple[dict[str, Tensor], dict[str, Tensor], dict[str, Tensor]]:
        t, o, a = spec.meta_batch, obs_dim, act_dim
        ctx = random_transitions(t, spec.context_size, o, a, device, gen)
        extra = random_transitions(t, spec.context_size, o, a, device, gen)
        return ctx, random_transitions(t, spec.batch_size, o, a, device, gen), extra

    draws = [draw() for _ in range(2 * seeds)]  # two batches in turn: no step sees the same numbers twice in a row
    one_seed = [
        TrainBatch(
            torch.arange(spec.meta_batch, device=device),
            TransitionBatch(**ctx),
            TransitionBatch(**rl),
            TransitionBatch(**extra) if spec.num_context_draws > 1 else None,
        )
        for ctx, rl, extra in draws
    ]
    batches = [TrainBatch.stack(one_seed[i::2]) for i in range(2)]  # [K, ...]: each seed its own data

    def method_step(i: int) -> object:
        with autocast(device, precision):
            return agent.update(batches[i % 2])

    def reference_step(i: int) -> object:
        ctx, rl, _ = draws[i % 2]
        with autocast(device, precision):
            return reference.update(ctx, rl)

    for i in range(warmup):
        method_step(i)
        reference_step(i)
    timers = Timer(seeds_per_step=seeds), Timer()
    per_round = max(1, steps // rounds)
    for _ in range(rounds):  # interleaved, so a load change on a shared machine hits both
        timers[0].time(method_step, per_round, device)
        timers[1].time(reference_step, per_round, device)
    return SACResult(method, budget, *timers)


def sac_header(device: torch.device, precision: str) -> None:
    basis = "process-CPU" if device.type == "cpu" else "wall"
    print(f"\nSAC family: gradient steps/s; ratio = time per step / the plain-torch reference's ({basis} time)")
    print(
        f"{'method':<9} {'budget':<6} {'device':<7} {'prec':<5} {'wall/s':>8} {'cpu/s':>8} "
        f"{'ref wall/s':>10} {'ref cpu/s':>9} {'ratio':>6} {'x pearl':>7}"
    )


def sac_row(r: SACResult, pearl: Timer | None, device: torch.device, precision: str) -> str:
    """One table row; ``x pearl`` is the time per step over PEARL's at the same budget, when measured."""

    def rate(t: Timer) -> float:
        return t.cpu_rate if device.type == "cpu" else t.wall_rate

    m, ref = r.method_timer, r.reference_timer
    vs_pearl = f"{rate(pearl) / rate(m):7.2f}" if pearl is not None else f"{'-':>7}"
    return (
        f"{r.method:<9} {r.budget:<6} {str(device):<7} {precision:<5} {m.wall_rate:8.1f} {m.cpu_rate:8.1f} "
        f"{ref.wall_rate:10.1f} {ref.cpu_rate:9.1f} {rate(ref) / rate(m):6.2f} {vs_pearl}"
    )


# ---- the on-policy methods ------------------------------------------------------------------


def random_trials(
    num_trials: int,
    episodes: int,
    horizon: int,
    obs_dim: int,
    act_dim: int,
    device: torch.device,
    seeds: int = 1,
) -> TrialBatch:
    """``num_trials`` full-length trials per seed of ``episodes`` episodes at ``horizon`` steps:
    [K, E, L, *] (the `TrialBatch` layout) with L = episodes · horizon, every step real (mask 1), an
    episode end every ``horizon`` steps."""
    gen = torch_stream(0, "bench_trials", device)
    k, e, n = seeds, num_trials, episodes * horizon

    def normal(*shape: int) -> Tensor:
        return torch.randn(shape, generator=gen, device=device)

    raw_act = normal(k, e, n, act_dim)
    episode_end = torch.zeros(k, e, n, device=device)
    episode_end[..., horizon - 1 :: horizon] = 1.0
    return TrialBatch(
        obs=normal(k, e, n, obs_dim),
        act=raw_act.clamp(-1.0, 1.0),
        raw_act=raw_act,
        rew=normal(k, e, n),
        next_obs=normal(k, e, n, obs_dim),
        terminated=torch.zeros(k, e, n, device=device),
        episode_end=episode_end,
        mask=torch.ones(k, e, n, device=device),
    )


def bench_onpolicy(
    method: str, env: str, budget: str, dims: DimsCache, device: torch.device, calls: int, seeds: int = 1
) -> tuple[str, int, int, int, int, Timer]:
    overrides = {"algo.precollect_frames": 0} if method == "varibad" else {}  # time real PPO + VAE updates
    cfg = resolve(method, env, budget=budget, overrides=overrides)
    obs_dim, act_dim = dims(env, cfg.suite)
    sch = cfg.schedule
    agent = get_method(method).build_seeds(cfg.algo, obs_dim, act_dim, range(seeds), device)
    trials = random_trials(sch.num_tasks, sch.episodes_per_trial, cfg.horizon, obs_dim, act_dim, device, seeds)
    agent.learn(trials, sch.num_epochs, sch.num_minibatches)  # warm-up (and variBAD's first VAE batch)
    timer = Timer()  # per call: with K seeds one call learns all of them
    timer.time(lambda _: agent.learn(trials, sch.num_epochs, sch.num_minibatches), calls, device)
    return method, sch.num_tasks, trials.obs.shape[2], sch.num_epochs, sch.num_minibatches, timer


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--methods", nargs="+", default=list(DEFAULT_METHODS), choices=SAC_METHODS + ON_POLICY_METHODS)
    parser.add_argument("--env", default="door-close")
    parser.add_argument("--obs-dim", type=int, default=None, help="override the env's observation size")
    parser.add_argument("--act-dim", type=int, default=None, help="override the env's action size")
    parser.add_argument(
        "--budgets", nargs="+", default=["smoke", "small", "paper"], choices=["smoke", "small", "paper"]
    )
    parser.add_argument("--device", default="cpu", help="auto, cpu, cuda or cuda:N")
    parser.add_argument("--precision", default="fp32", choices=["fp32", "bf16"])
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads on the CPU")
    parser.add_argument(
        "--steps", type=int, default=None, help="timed steps per method (default 100 smoke, 30 otherwise)"
    )
    parser.add_argument("--learn-calls", type=int, default=None, help="timed on-policy learn calls (default 3)")
    parser.add_argument("--quick", action="store_true", help="a few steps each (a check that runs, not a figure)")
    parser.add_argument("--seeds", type=int, default=1, help="seeds trained together in one agent")
    args = parser.parse_args(argv)
    try:
        device = resolve_device(args.device)
    except ValueError as e:
        parser.exit(2, f"grad_steps: {e}\n")
    torch.set_num_threads(args.threads)
    configure_matmul(device, args.precision)
    gpu = f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else ""
    print(
        f"env={args.env} device={device}{gpu} precision={args.precision} torch={torch.__version__} "
        f"threads={torch.get_num_threads()}"
    )
    dims = DimsCache(args.obs_dim, args.act_dim)
    failures = 0

    def failed(method: str, budget: str, error: Exception) -> None:  # report and go on with the others
        nonlocal failures
        failures += 1
        print(f"{method:<9} {budget:<6} failed: {type(error).__name__}: {error}", flush=True)

    sac_methods = [m for m in args.methods if m in SAC_METHODS]
    if sac_methods:
        sac_header(device, args.precision)
    for budget in args.budgets:
        steps = args.steps or (4 if args.quick else 100 if budget == "smoke" else 30)
        rounds, warmup = (1, 1) if args.quick else (5, 3)
        pearl = None
        for method in sac_methods:
            try:
                r = bench_sac(method, args.env, budget, dims, device, args.precision, steps, warmup, rounds, args.seeds)
            except Exception as e:
                failed(method, budget, e)
                continue
            pearl = r.method_timer if method == "pearl" else pearl
            print(sac_row(r, pearl, device, args.precision), flush=True)
    on_policy = [m for m in args.methods if m in ON_POLICY_METHODS]
    if on_policy and args.precision != "fp32":
        print(f"\non-policy ({', '.join(on_policy)}): skipped, they run fp32 only (docs/device.md)")
    elif on_policy:
        calls = args.learn_calls or (1 if args.quick else 3)
        print("\non-policy: one PPO learn on random full-length trials (variBAD's include its VAE updates)")
        print(
            f"{'method':<9} {'budget':<6} {'trials':>6} {'steps':>6} {'epochs':>6} {'minib':>5} "
            f"{'s/learn':>8} {'s/epoch':>8} {'cpu s/learn':>11}"
        )
        for budget in args.budgets:
            for method in on_policy:
                try:
                    name, e, length, epochs, minib, t = bench_onpolicy(
                        method, args.env, budget, dims, device, calls, args.seeds
                    )
                except Exception as err:
                    failed(method, budget, err)
                    continue
                per_learn = t.wall / t.steps
                print(
                    f"{name:<9} {budget:<6} {e:>6} {length:>6} {epochs:>6} {minib:>5} "
                    f"{per_learn:8.2f} {per_learn / epochs:8.3f} {t.cpu / t.steps:11.2f}",
                    flush=True,
                )
    if failures:
        sys.exit(f"grad_steps: {failures} measurement(s) failed")


if __name__ == "__main__":
    main()
