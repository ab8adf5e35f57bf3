"""Where a run's tensors live and in what precision they are computed.

The contract every method follows (docs/device.md):
- an agent's device is its training generator's (``generator.device``): networks are initialised
  on the CPU from the seeded default generator, so every device starts from the same weights, and
  then moved; every tensor an agent makes names ``device=`` explicitly;
- ``update`` and ``learn`` return [K] tensors (one value per seed), or Python floats for config
  constants, and never read a value back to the host; the loop sums them over an iteration and
  fetches once (`fetch_seed_means`);
- the precision is applied by the loop around the update (`autocast`), not by the methods.
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping
from contextlib import AbstractContextManager, nullcontext

import torch
from torch import Tensor

PRECISIONS = ("fp32", "bf16")


def resolve_device(name: str) -> torch.device:
    """``auto`` (the first CUDA device if there is one, else the CPU), ``cpu``, ``cuda`` or ``cuda:N``;
    anything unavailable raises ``ValueError`` with a one-line reason."""
    if name == "auto":
        return torch.device("cuda:0" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ValueError(f"unknown device {name!r}; valid: auto, cpu, cuda, cuda:N") from None
    if device.type == "cpu":
        return torch.device("cpu")
    if device.type != "cuda":
        raise ValueError(f"unsupported device {name!r}; valid: auto, cpu, cuda, cuda:N")
    if not torch.cuda.is_available():
        raise ValueError(f"device {name!r} requested but this machine has no CUDA device (torch {torch.__version__})")
    index = 0 if device.index is None else device.index
    if index >= torch.cuda.device_count():
        raise ValueError(f"device {name!r} requested but only {torch.cuda.device_count()} CUDA device(s) are visible")
    return torch.device("cuda", index)


def configure_matmul(device: torch.device, precision: str) -> None:
    """fp32 on CUDA allows TF32 matmuls (recorded as the run's ``tf32`` tag); the CPU is left exact."""
    if device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = uses_tf32(device, precision)


def uses_tf32(device: torch.device, precision: str) -> bool:
    return device.type == "cuda" and precision == "fp32"


def autocast(device: torch.device, precision: str) -> AbstractContextManager[object]:
    """bf16 autocast of the forward/backward (fp32 master weights and optimiser state), or nothing for fp32."""
    if precision == "fp32":
        return nullcontext()
    if precision != "bf16":
        raise ValueError(f"unknown precision {precision!r}; valid: {', '.join(PRECISIONS)}")
    return torch.autocast(device.type, dtype=torch.bfloat16)


def add_stats(sums: dict[str, Tensor | float], stats: Mapping[str, Tensor | float]) -> None:
    """Accumulate one update's statistics into ``sums`` without a host sync (device tensors stay on the device)."""
    for k, v in stats.items():
        v = v.detach().float() if isinstance(v, Tensor) else v
        sums[k] = sums[k] + v if k in sums else v


def fetch_means(sums: Mapping[str, Tensor | float], n: int, prefix: str = "") -> dict[str, float]:
    """``sums / n`` of one seed's statistics (0-dim or [1] tensors) as Python floats, with one copy."""
    return fetch_seed_means(sums, n, 1, prefix)[0]


def fetch_seed_means(
    sums: Mapping[str, Tensor | float], n: int, num_seeds: int, prefix: str = ""
) -> list[dict[str, float]]:
    """``sums / n`` per seed: tensor entries are [K] (one value per seed; 0-dim for one seed), floats are
    shared config constants. One device→host copy for all tensor entries together."""
    names = [k for k, v in sums.items() if isinstance(v, Tensor)]
    shared = {f"{prefix}{k}": float(v) / n for k, v in sums.items() if not isinstance(v, Tensor)}
    out = [dict(shared) for _ in range(num_seeds)]
    if names:
        values = torch.stack([sums[k].reshape(num_seeds) for k in names]).cpu().tolist()  # the iteration's one sync
        for name, per_seed in zip(names, values, strict=True):
            for k, v in enumerate(per_seed):
                out[k][f"{prefix}{name}"] = v / n
    return out


def restore_generators(generators: list[torch.Generator], states: list[Tensor]) -> None:
    """`restore_generator` for one generator per seed; the counts must agree."""
    if len(states) != len(generators):
        raise ValueError(f"{len(states)} generator states for {len(generators)} seeds")
    for g, s in zip(generators, states, strict=True):
        restore_generator(g, s)


def restore_generator(generator: torch.Generator, state: Tensor) -> None:
    """Set a generator from a checkpointed state. A state of another device type (a CPU checkpoint resumed
    on CUDA, or back) cannot be set: the stream is then reseeded from a hash of that state, so the resumed
    run is still fully determined by its checkpoint, though not identical to an uninterrupted one."""
    state = state.cpu()
    if state.numel() == generator.get_state().numel():
        generator.set_state(state)
        return
    generator.manual_seed(zlib.crc32(state.numpy().tobytes()))
