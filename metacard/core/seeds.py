"""The seed axis: K seeds of one configuration trained as one batched network.

Every network (the SAC family's here and in `metacard.core.nets`, the recurrent PPO agents' in
`baselines.recurrent`) holds its parameters with a leading seed axis ``[K, ...]`` and every tensor of
an update is ``[K, ...]``; K = 1 is the ordinary run, not a second code path. Seeds stay
independent because nothing mixes the axis:

- each seed's parameters, Adam moments and target networks are its own slices (Adam and Polyak
  averaging are elementwise);
- losses are reduced per seed to ``[K]`` and stepped as their sum, so seed k's gradient is the one
  it would get alone;
- every random draw comes from the seed's own generator (`randn`, `randint`).

A K-seed agent is K ordinary agents, each built under its own seed exactly as a lone run builds
it, merged with `merge_seeds`: seed k starts from the weights it would have alone.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

Generators = Sequence[torch.Generator]
"""One generator per seed, in seed order."""


def randn(
    shape: Sequence[int], generators: Sequence[torch.Generator | None], dtype: torch.dtype, device: torch.device
) -> Tensor:
    """Standard normal draws [K, *shape], row k from seed k's generator (as a lone run would draw them);
    a seed given ``None`` draws nothing and gets zeros (a seed that is not acting)."""
    draws = [
        torch.zeros(tuple(shape), dtype=dtype, device=device)
        if g is None
        else torch.randn(tuple(shape), generator=g, dtype=dtype, device=device)
        for g in generators
    ]
    return draws[0][None] if len(draws) == 1 else torch.stack(draws)


def rand(shape: Sequence[int], generators: Generators, device: torch.device) -> Tensor:
    """Uniform draws in [0, 1) [K, *shape], row k from seed k's generator."""
    draws = [torch.rand(tuple(shape), generator=g, device=device) for g in generators]
    return draws[0][None] if len(draws) == 1 else torch.stack(draws)


def randint(high: int, shape: Sequence[int], generators: Generators, device: torch.device) -> Tensor:
    """Uniform integers in [0, high) [K, *shape], row k from seed k's generator."""
    draws = [torch.randint(0, high, tuple(shape), generator=g, device=device) for g in generators]
    return draws[0][None] if len(draws) == 1 else torch.stack(draws)


def acting_generators(
    generator: torch.Generator | Sequence[torch.Generator], num_envs: int, num_seeds: int
) -> list[torch.Generator]:
    """An agent's ``reset`` argument as one acting generator per seed (one generator: a one-seed agent), with
    the slots split evenly between the seeds (seed-major); anything else raises ``ValueError``."""
    gens = [generator] if isinstance(generator, torch.Generator) else list(generator)
    if len(gens) != num_seeds or num_envs % num_seeds:
        raise ValueError(f"{num_envs} slots and {len(gens)} generators for {num_seeds} seeds")
    return gens


def slots_by_seed(slots: np.ndarray, slots_per_seed: int) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """Seed-major ``slots`` grouped by seed, in seed order: (seed k, positions of its slots in ``slots``,
    their rows within seed k)."""
    slots = np.asarray(slots, np.int64)
    seed_of = slots // slots_per_seed
    for k in np.unique(seed_of):
        mine = np.flatnonzero(seed_of == k)
        yield int(k), mine, slots[mine] % slots_per_seed


def merge_modules(modules: Sequence[nn.Module]) -> nn.Module:
    """One module whose every parameter is the concatenation of the modules' along the seed axis.

    The modules must share a structure and hold a leading seed axis of size 1 (the networks of
    `metacard.core.nets`). ``requires_grad`` is kept; the first module is changed in place.
    """
    first = modules[0]
    others = [dict(m.named_parameters()) for m in modules[1:]]
    for name, p in list(first.named_parameters()):
        owner_name, _, leaf = name.rpartition(".")
        owner = first.get_submodule(owner_name)
        merged = torch.cat([p.data, *(o[name].data for o in others)])
        setattr(owner, leaf, nn.Parameter(merged, requires_grad=p.requires_grad))
    return first


def num_seeds(module: nn.Module) -> int:
    """K: the size of the leading seed axis of the module's parameters."""
    return next(module.parameters()).shape[0]


def split_state(state: Any, seed: int, num_seeds: int) -> Any:
    """Seed ``seed``'s part of a K-seed agent's ``state_dict``: exactly the state that seed alone would have.

    Tensors of one or more dims carry the seed axis first and are sliced; 0-dim tensors (Adam's shared
    step count) and plain values are shared; ``generators`` lists hold one state per seed.
    """
    if isinstance(state, dict):
        return {k: [v[seed]] if k == "generators" else split_state(v, seed, num_seeds) for k, v in state.items()}
    if isinstance(state, list | tuple):
        return type(state)(split_state(v, seed, num_seeds) for v in state)
    if isinstance(state, Tensor) and state.dim() > 0:
        if state.shape[0] != num_seeds:
            raise ValueError(f"a state tensor of shape {tuple(state.shape)} has no seed axis of size {num_seeds}")
        return state[seed : seed + 1].clone()
    return state


def merge_states(states: Sequence[Any]) -> Any:
    """The inverse of `split_state`: one-seed states (seeds at the same step) -> the K-seed agent's state."""
    first = states[0]
    if isinstance(first, dict):
        if any(s.keys() != first.keys() for s in states):
            raise ValueError("the seeds' states hold different entries")
        return {
            k: [g for s in states for g in s[k]] if k == "generators" else merge_states([s[k] for s in states])
            for k in first
        }
    if isinstance(first, list | tuple):
        return type(first)(merge_states(parts) for parts in zip(*states, strict=True))
    if isinstance(first, Tensor) and first.dim() > 0:
        return torch.cat(list(states))
    if any(not _same(s, first) for s in states[1:]):
        raise ValueError(f"the seeds' states differ in a shared value ({first!r}): they are at different steps")
    return first


def _same(a: Any, b: Any) -> bool:
    return bool(torch.equal(a, b)) if isinstance(a, Tensor) else a == b
