"""Named random streams from one root seed (no global RNG anywhere in package code).

Each stream is derived from the root seed and a stable hash of its name, so adding a
stream never shifts the others, and evaluation draws never disturb training draws.
"""

from __future__ import annotations

import zlib

import numpy as np
import torch


def _spawn_key(name: str) -> tuple[int]:
    return (zlib.crc32(name.encode()),)


def numpy_stream(root_seed: int, name: str) -> np.random.Generator:
    """An independent ``np.random.Generator`` for stream ``name``."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(root_seed, spawn_key=_spawn_key(name))))


def torch_stream(root_seed: int, name: str, device: torch.device | str = "cpu") -> torch.Generator:
    """An independent ``torch.Generator`` on ``device`` for stream ``name`` (CPU and CUDA generators
    seeded alike still draw different numbers: a run's numbers depend on its device)."""
    seed = int(np.random.SeedSequence(root_seed, spawn_key=_spawn_key(name)).generate_state(1, np.uint64)[0])
    return torch.Generator(device=device).manual_seed(seed & 0x7FFF_FFFF_FFFF_FFFF)


def seed_torch_init(root_seed: int) -> None:
    """Seed torch's default generator, used only by parameter initialisation inside ``nn.Module``s."""
    torch.manual_seed(int(numpy_stream(root_seed, "torch_init").integers(2**31)))
