"""Builders shared by several test modules: smoke-budget agents and trainers on point-robot, random batches of
the contract's types, which networks a loss reaches, a scripted agent for the meta-test protocol, and the CLI's
one-line errors. Test modules import what they share from here (and the device-contract checks from
``tests/device_checks.py``), never from one another."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from types import ModuleType
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import pytest
import torch

from harness.cli import main
from harness.config.registry import get_method
from harness.config.run_config import RunConfig, resolve
from harness.suites import make_suite
from harness.suites.base import TaskSuite
from harness.training.trainer import Trainer, make_trainer
from metacard.core.method import MethodSpec
from metacard.core.protocols import TrialBatch
from metacard.core.seeding import seed_torch_init, torch_stream
from metacard.core.types import DataSpec, TrainBatch, TransitionBatch

if TYPE_CHECKING:
    from baselines.rl2 import RL2Agent
    from baselines.varibad import VariBADAgent

OBS_DIM, ACT_DIM = 2, 2
"""point-robot's observation and action sizes, which the agents here are built for."""

# ---- agents and trainers ------------------------------------------------------------------------------


def smoke_agent(method: str, overrides: dict | None = None, act_dim: int = ACT_DIM) -> Any:
    """A set-encoder agent of ``method`` at the smoke budget on point-robot's sizes: network initialisation
    seeded with `seed_torch_init(0)`, the agent's generator with 0."""
    cfg = resolve(method, "point-robot", budget="smoke", overrides=overrides)
    seed_torch_init(0)
    return get_method(method).build(cfg.algo, OBS_DIM, act_dim, torch.Generator().manual_seed(0))


def ccm_agent(overrides: dict | None = None) -> Any:
    """`smoke_agent` of CCM without contrastive pre-training unless ``overrides`` set ``algo.pretrain_steps``:
    its updates go straight to RL."""
    return smoke_agent("ccm", {"algo.pretrain_steps": 0, **(overrides or {})})


class SmokeRun(NamedTuple):
    """What `smoke_trainer` builds: the run config, the suite, the agent and the loop holding both."""

    cfg: RunConfig
    suite: TaskSuite
    agent: Any
    trainer: Trainer


def smoke_trainer(
    method: str,
    env: str = "point-robot",
    *,
    seed: int = 0,
    overrides: dict | None = None,
    generator: torch.Generator | None = None,
) -> SmokeRun:
    """A one-seed training loop of ``method`` on ``env`` at the smoke budget: network initialisation seeded with
    `seed_torch_init(seed)`, the agent's generator ``generator`` (default: the run's ``train`` stream)."""
    cfg = resolve(method, env, seed, "smoke", overrides=overrides)
    suite = make_suite(env, seed, cfg.suite)
    probe = suite.make_env()
    seed_torch_init(seed)
    generator = torch_stream(seed, "train") if generator is None else generator
    agent = get_method(method).build(cfg.algo, probe.obs_dim, probe.act_dim, generator)
    probe.close()
    return SmokeRun(cfg, suite, agent, make_trainer([cfg], [suite], agent))


def short_trainer(method: str, **overrides: Any) -> SmokeRun:
    """`smoke_trainer` of ``method`` on point-robot for three iterations, with ``overrides``; the agent's
    generator a fresh one seeded with 0."""
    overrides = {"schedule.num_iterations": 3, **overrides}
    return smoke_trainer(method, overrides=overrides, generator=torch.Generator().manual_seed(0))


def point_robot_method(method: str, overrides: dict) -> tuple[MethodSpec, RunConfig, int]:
    """``method``'s spec, its smoke-budget config on point-robot with ``overrides``, and the observation size it
    builds for there (larger where the method observes the goal)."""
    cfg = resolve(method, "point-robot", budget="smoke", overrides=overrides)
    probe = make_suite("point-robot", 0, cfg.suite).make_env()
    obs_dim = probe.obs_dim
    probe.close()
    return get_method(method), cfg, obs_dim


def rl2_agent(seed: int = 0, **kw: Any) -> RL2Agent:
    """A tiny RL² agent on point-robot's sizes; ``kw``: `RL2Config` fields."""
    from baselines.rl2 import RL2Agent, RL2Config

    cfg = RL2Config(hidden_size=8, state_embed=4, action_embed=4, reward_embed=4, head_hidden=(8,), **kw)
    torch.manual_seed(seed)
    return RL2Agent(cfg, OBS_DIM, ACT_DIM, torch.Generator().manual_seed(seed))


VARIBAD_TINY = {
    "latent_dim": 2,
    "encoder_hidden": 8,
    "state_embed": 4,
    "action_embed": 4,
    "reward_embed": 4,
    "policy_hidden": (8,),
    "policy_embed": 4,
    "reward_decoder_hidden": (8,),
    "state_decoder_hidden": (8,),
    "precollect_frames": 0,
}
"""`VariBADConfig` fields of `varibad_agent`: every network a few units wide, no precollection."""


def varibad_agent(seed: int = 0, **kw: Any) -> VariBADAgent:
    """A tiny variBAD agent (`VARIBAD_TINY`, overridden by ``kw``) on point-robot's sizes."""
    from baselines.varibad import VariBADAgent, VariBADConfig

    torch.manual_seed(seed)
    return VariBADAgent(VariBADConfig(**{**VARIBAD_TINY, **kw}), OBS_DIM, ACT_DIM, torch.Generator().manual_seed(seed))


def act_and_observe(agent: Any, obs: np.ndarray, active: np.ndarray | None = None, rew: float = 1.0) -> np.ndarray:
    """One sampled action of every slot and its observed step (reward ``rew``, next state ``obs + 0.1``; all slots
    active unless ``active``); the action."""
    e = obs.shape[0]
    act = agent.act(obs, deterministic=False)
    agent.observe(obs, act, np.full(e, rew, np.float32), obs + 0.1, np.ones(e, bool) if active is None else active)
    return act


class ScriptedAgent:
    """Stands still until its belief has been inferred, then drives at full speed along +x.

    On the point robot the return of an episode therefore tells which belief it ran with.
    """

    latent_dim = 1
    data_spec = DataSpec(1, 1, 1)

    def __init__(self) -> None:
        self.calls: list[tuple[str, tuple[int, ...], bool]] = []

    def reset(self, num_envs: int, generator: torch.Generator) -> None:
        self.inferred = np.zeros(num_envs, bool)
        self.steps = np.zeros(num_envs, int)
        self.calls.append(("reset", (num_envs,), False))

    def act(self, obs: np.ndarray, deterministic: bool, active: np.ndarray | None = None) -> np.ndarray:
        return np.where(self.inferred[:, None], np.array([[1.0, 0.0]]), 0.0).astype(np.float32)

    def observe(self, obs, act, rew, next_obs, active) -> None:  # noqa: ANN001
        self.steps += active

    def end_episode(self, slots: np.ndarray, infer: bool) -> None:
        if len(slots):
            self.calls.append(("end_episode", tuple(int(s) for s in slots), infer))
            self.inferred[slots] = infer

    def condition(self, slots, context) -> None:  # noqa: ANN001
        raise AssertionError("the protocol must not condition on external context")

    def belief_mean(self) -> np.ndarray:
        return self.steps[:, None].astype(np.float32)


# ---- batches --------------------------------------------------------------------------------------------


def random_transitions(
    t: int, n: int, obs_dim: int, act_dim: int, seed: int | torch.Generator = 0, *, terminal_rate: float = 0.0
) -> TransitionBatch:
    """Random transitions [T, N, *]: Gaussian observations and rewards, uniform actions in [-1, 1]; terminal with
    probability ``terminal_rate`` (drawn last; none when 0). ``seed``: of a fresh generator, or a generator to
    draw from."""
    g = torch.Generator().manual_seed(seed) if isinstance(seed, int) else seed
    return TransitionBatch(
        obs=torch.randn(t, n, obs_dim, generator=g),
        act=torch.rand(t, n, act_dim, generator=g) * 2 - 1,
        rew=torch.randn(t, n, 1, generator=g),
        next_obs=torch.randn(t, n, obs_dim, generator=g),
        terminated=(torch.rand(t, n, 1, generator=g) < terminal_rate).float()
        if terminal_rate
        else torch.zeros(t, n, 1),
    )


def train_batch(agent: Any, seed: int = 0, terminal_every: int = 0) -> TrainBatch:
    """One seed's batch [1, T, *] of the agent's data spec on point-robot's sizes: the context from ``seed``, the
    RL rows from ``seed + 1`` (every ``terminal_every``-th of them terminal, from the first; none when 0) and,
    for a method that asks for two context draws, the second from ``seed + 2``."""
    spec = agent.data_spec
    t = spec.meta_batch
    context = random_transitions(t, spec.context_size, OBS_DIM, ACT_DIM, seed=seed)
    rl = random_transitions(t, spec.batch_size, OBS_DIM, ACT_DIM, seed=seed + 1)
    if terminal_every:
        terminated = torch.zeros_like(rl.terminated)
        terminated[:, ::terminal_every] = 1.0
        rl = dataclasses.replace(rl, terminated=terminated)
    extra = (
        random_transitions(t, spec.context_size, OBS_DIM, ACT_DIM, seed=seed + 2)
        if spec.num_context_draws > 1
        else None
    )
    return TrainBatch.stack([TrainBatch(torch.arange(t), context, rl, extra)])  # the seed axis, K = 1


def random_trials(n: int = 3, length: int = 6, seed: int = 0) -> TrialBatch:
    """``n`` random trials [1, n, L] on point-robot's sizes, one seed: an episode ends at step 2 of each, and the
    second trial is shorter (its last steps padded)."""
    g = torch.Generator().manual_seed(seed)
    mask = torch.ones(n, length)
    mask[1, 4:] = 0.0  # a shorter trial, padded
    episode_end = torch.zeros(n, length)
    episode_end[:, 2] = 1.0
    act = torch.rand(n, length, ACT_DIM, generator=g) * 2 - 1
    fields = {
        "obs": torch.randn(n, length, OBS_DIM, generator=g) * mask[..., None],
        "act": act * mask[..., None],
        "raw_act": act * mask[..., None],
        "rew": torch.randn(n, length, generator=g) * mask,
        "next_obs": torch.randn(n, length, OBS_DIM, generator=g) * mask[..., None],
        "terminated": torch.zeros(n, length),
        "episode_end": episode_end * mask,
        "mask": mask,
    }
    return TrialBatch(**{k: v[None] for k, v in fields.items()})  # one seed


# ---- what a loss reaches, what a call receives ----------------------------------------------------------


def attr(obj: Any, dotted: str) -> Any:
    """``obj.a.b`` for ``"a.b"``."""
    for name in dotted.split("."):
        obj = getattr(obj, name)
    return obj


def reached(agent: Any, loss: torch.Tensor, names: Iterable[str]) -> set[str]:
    """The networks among ``names`` (dotted attributes of ``agent``, e.g. ``explorer.qf``) that ``loss`` gives a
    non-zero gradient; their gradients are cleared first, the graph kept."""
    modules = {name: attr(agent, name) for name in names}
    for module in modules.values():
        for p in module.parameters():
            p.grad = None
    loss.backward(retain_graph=True)
    return {
        name
        for name, module in modules.items()
        if any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters())
    }


def flat_tensors(state: Any, prefix: str = "") -> dict[str, torch.Tensor]:
    """Every tensor of a nested state (dicts, lists, tuples) by its dotted path."""
    if isinstance(state, dict):
        return {k: v for key, sub in state.items() for k, v in flat_tensors(sub, f"{prefix}{key}.").items()}
    if isinstance(state, list | tuple):
        return {k: v for i, sub in enumerate(state) for k, v in flat_tensors(sub, f"{prefix}{i}.").items()}
    return {prefix: state} if isinstance(state, torch.Tensor) else {}


class Spy:
    """Wraps ``module.name`` (a function the code under test calls by that name) and records every call's
    positional arguments and result, calling through unchanged."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch, module: ModuleType, name: str) -> None:
        self.calls: list[tuple[tuple[Any, ...], Any]] = []
        real = getattr(module, name)

        def wrapper(*args: Any, **kwargs: Any) -> Any:
            out = real(*args, **kwargs)
            self.calls.append((args, out))
            return out

        monkeypatch.setattr(module, name, wrapper)


# ---- the CLI --------------------------------------------------------------------------------------------


def one_line_stderr(capsys: pytest.CaptureFixture[str]) -> str:
    """What the command wrote to stderr: one line, no traceback."""
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "Traceback" not in err, err
    return err


def one_line_error(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    """``harness`` with ``argv`` fails with exit 2 and one line on stderr, no traceback; the line."""
    assert main(argv) == 2
    return one_line_stderr(capsys)
