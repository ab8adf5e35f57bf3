"""Rollouts of a `MetaAgent` on E task slots at once: one batched policy call per step.

This is the only code that steps environments for training or evaluation. The caller
decides how z changes between episodes (``between_episodes``): PEARL's training schedule
conditions on the encoder buffer, the meta-test protocol on the online context.

With K seeds in one agent (docs/seeds.md) the slots are seed-major (K groups of E) and each group
resets its environments from its own seed's generator, so every slot runs as in a lone run.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from harness.training.diagnostics import reduce_episode
from harness.training.vec_env import VecMetaEnv
from metacard.core.buffers import FIELDS
from metacard.core.protocols import MetaAgent

BetweenEpisodes = Callable[[np.ndarray, np.ndarray], None]
"""Called with the slots starting a new episode and how many episodes each has finished."""


@dataclass
class Episode:
    ret: float
    success: bool
    """Any step of the episode reported success (Meta-World's episode success)."""
    length: int
    diagnostics: dict[str, float] = field(default_factory=dict)
    """The suite's step diagnostics reduced over the episode (`harness.training.diagnostics.reduce_episode`)."""


@dataclass
class Rollout:
    transitions: list[dict[str, np.ndarray]]
    """Per slot: [n, *] arrays with keys obs, act, rew, next_obs, terminated."""
    episodes: list[list[Episode]] = field(default_factory=list)
    """Per slot, in order."""

    @property
    def num_steps(self) -> int:
        return sum(t["obs"].shape[0] for t in self.transitions)


def rollout(
    vec: VecMetaEnv,
    agent: MetaAgent,
    rng: np.random.Generator | Sequence[np.random.Generator],
    *,
    num_slots: int,
    deterministic: bool,
    min_steps: int | None = None,
    num_episodes: int | None = None,
    between_episodes: BetweenEpisodes | None = None,
) -> Rollout:
    """Run whole episodes in slots 0..num_slots-1 until each has ``min_steps`` steps or ``num_episodes`` episodes.

    The agent must have been ``reset`` for these slots; episodes are never cut short. ``rng`` gives the
    environments' reset seeds: one generator, or one per seed for seed-major slots.
    """
    if (min_steps is None) == (num_episodes is None):
        raise ValueError("give exactly one of min_steps and num_episodes")
    e = num_slots
    rngs = [rng] if isinstance(rng, np.random.Generator) else list(rng)
    per_seed = e // len(rngs)
    slot_rng = [rngs[s // per_seed] for s in range(e)]
    steps_taken: list[tuple[np.ndarray, ...]] = []  # per env step, all slots: (obs, act, rew, next_obs, term, active)
    episodes: list[list[Episode]] = [[] for _ in range(e)]
    active = np.ones(e, bool)
    steps = np.zeros(e, np.int64)
    ep_ret = np.zeros(e)
    ep_success = np.zeros(e, bool)
    ep_len = np.zeros(e, np.int64)
    ep_diag: list[dict[str, list[float]]] = [{} for _ in range(e)]
    obs = np.stack([vec.reset(s, int(slot_rng[s].integers(2**31))) for s in range(e)])
    while active.any():
        act = agent.act(obs, deterministic, active)
        out = vec.step(act, np.pad(active, (0, vec.num_envs - e)))
        nxt, rew, term = out.next_obs[:e], out.rew[:e], out.terminated[:e]
        agent.observe(obs, act, rew, nxt, active)
        done = active & (term | out.truncated[:e])
        steps_taken.append((obs, act, rew, nxt, term, active.copy()))  # fresh arrays every step: no copies
        for s in np.flatnonzero(active):
            for name, value in out.diagnostics[s].items():
                ep_diag[s].setdefault(name, []).append(value)
        steps += active
        ep_ret += np.where(active, rew, 0.0)
        ep_len += active
        ep_success |= active & (out.success[:e] > 0)
        obs = nxt.copy()
        restart = []
        for s in np.flatnonzero(done):
            episodes[s].append(
                Episode(float(ep_ret[s]), bool(ep_success[s]), int(ep_len[s]), reduce_episode(ep_diag[s]))
            )
            ep_ret[s], ep_success[s], ep_len[s], ep_diag[s] = 0.0, False, 0, {}
            finished = steps[s] >= min_steps if min_steps is not None else len(episodes[s]) >= num_episodes
            if finished:
                active[s] = False
            else:
                obs[s] = vec.reset(s, int(slot_rng[s].integers(2**31)))
                restart.append(s)
        if restart and between_episodes is not None:
            slots = np.asarray(restart)
            between_episodes(slots, np.asarray([len(episodes[s]) for s in slots]))
    # [steps, E, *] per field, then each slot's active steps in order: one stack per field, not one row per step
    stacked = [np.stack(column) for column in zip(*steps_taken, strict=True)]
    was_active = stacked.pop()
    shaped = [f.reshape(*f.shape[:2], -1).astype(np.float32) for f in stacked]  # rew, term [steps, E] -> [steps, E, 1]
    transitions = [{k: f[was_active[:, s], s] for k, f in zip(FIELDS, shaped, strict=True)} for s in range(e)]
    return Rollout(transitions, episodes)
