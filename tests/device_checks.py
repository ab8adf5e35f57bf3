"""Checks of the device contract (docs/device.md) that need no GPU, shared by the method tests.

- `host_reads`: calls of the Tensor methods that read a value back to the host, made from project code;
- `default_device_meta`: the default device of tensor factories called from project code set to meta,
  so a tensor the project makes without ``device=`` becomes a meta tensor and fails once mixed with
  the run's CPU tensors;
- `count_host_copies`: ``torch.as_tensor`` calls on numpy data from project code (host→device copies);
- `assert_update_reads_nothing_back`, `assert_update_names_every_device`, `assert_networks_placed_on_the_device`,
  `assert_bf16_update_close_to_fp32`: a SAC-family agent's update and networks against the contract.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn
from torch.overrides import TorchFunctionMode
from torch.utils._device import _device_constructors

from metacard.core.acting import SetEncoderAgent
from metacard.core.device import autocast
from metacard.core.types import TrainBatch

PROJECT = tuple(str(Path(__file__).resolve().parents[1] / d) for d in ("metacard", "baselines", "harness"))
HOST_READS = ("item", "tolist", "cpu", "numpy", "__float__", "__int__", "__bool__")


def _from_project(depth: int) -> bool:
    return sys._getframe(depth + 1).f_code.co_filename.startswith(PROJECT)


@contextmanager
def host_reads() -> Iterator[list[str]]:
    """Calls of Tensor methods that read a value back to the host, made from project code (``file:line name``)."""
    calls: list[str] = []
    own = {name: torch.Tensor.__dict__.get(name) for name in HOST_READS}  # None: inherited from TensorBase

    def counted(name: str, original: Callable) -> Callable:
        def read(self, *args, **kwargs):
            if _from_project(1):
                caller = sys._getframe(1)
                calls.append(f"{Path(caller.f_code.co_filename).name}:{caller.f_lineno} {name}")
            return original(self, *args, **kwargs)

        return read

    for name in HOST_READS:
        setattr(torch.Tensor, name, counted(name, getattr(torch.Tensor, name)))
    try:
        yield calls
    finally:
        for name, original in own.items():
            if original is None:
                delattr(torch.Tensor, name)
            else:
                setattr(torch.Tensor, name, original)


class _ProjectFactoriesOnMeta(TorchFunctionMode):
    """torch's default-device mode (`torch.set_default_device`) for tensor factories called from project
    code only: torch's own internals (e.g. Adam's step counter, which torch 2.11 makes without a device)
    are torch's business on every device, and would otherwise fail this check under older torch."""

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func in _device_constructors() and kwargs.get("device") is None and _from_project(1):
            kwargs["device"] = "meta"
        return func(*args, **kwargs)


@contextmanager
def default_device_meta() -> Iterator[None]:
    with _ProjectFactoriesOnMeta():
        yield


@contextmanager
def count_host_copies(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[str]]:
    """``torch.as_tensor`` calls on numpy data made from project code (each a host→device copy off the CPU),
    by calling function name."""
    calls: list[str] = []
    original = torch.as_tensor

    def counted(data, *args, **kwargs):
        if isinstance(data, np.ndarray) and _from_project(1):
            calls.append(sys._getframe(1).f_code.co_name)
        return original(data, *args, **kwargs)

    with monkeypatch.context() as m:
        m.setattr(torch, "as_tensor", counted)
        yield calls


def assert_update_reads_nothing_back(agent, batch: TrainBatch) -> dict:
    """One update makes no host read and returns one value per seed [K] without gradient (or config floats)."""
    with host_reads() as calls:
        stats = agent.update(batch)
    assert calls == []
    k_seeds = batch.task_ids.shape[0]
    for k, v in stats.items():
        is_per_seed = isinstance(v, torch.Tensor) and v.shape == (k_seeds,) and not v.requires_grad
        assert isinstance(v, float) or is_per_seed, k
    return stats


def assert_update_names_every_device(agent, batch: TrainBatch) -> None:
    """With torch's default device set to meta, a tensor made without ``device=`` is a meta tensor
    and fails against the agent's CPU tensors."""
    with default_device_meta():
        stats = agent.update(batch)
    assert all(not isinstance(v, torch.Tensor) or v.device == agent.device for v in stats.values())
    assert np.isfinite([float(v) for v in stats.values()]).all()


def assert_networks_placed_on_the_device(build: Callable[[], object], monkeypatch: pytest.MonkeyPatch) -> None:
    """Every network an agent holds goes through ``on_device``: with it moving to meta, no CPU parameter is left."""
    monkeypatch.setattr(SetEncoderAgent, "on_device", lambda self, module: module.to("meta"))
    agent = build()
    agents = [agent, *(v for v in vars(agent).values() if hasattr(v, "optimizers"))]  # CCM's explorer
    modules = {f"{i}.{n}": m for i, a in enumerate(agents) for n, m in vars(a).items() if isinstance(m, nn.Module)}
    assert {"0.encoder", "0.policy", "0.qf", "0.vf", "0.target_vf", "0.temperature"} <= modules.keys()
    for name, module in modules.items():
        assert all(t.device.type == "meta" for t in (*module.parameters(), *module.buffers())), name
    for a in agents:
        assert all(p.device.type == "meta" for o in a.optimizers.values() for g in o.param_groups for p in g["params"])


def assert_bf16_update_close_to_fp32(build: Callable[[], object], batch: TrainBatch) -> None:
    """One update under CPU bf16 autocast: finite statistics, losses within bf16's error of fp32's on the
    same batch and weights, and fp32 parameters and gradients (the master weights)."""
    stats = {}
    for precision in ("fp32", "bf16"):
        agent = build()
        with autocast(torch.device("cpu"), precision):
            stats[precision] = {k: float(v) for k, v in agent.update(batch).items()}
        params = [p for m in vars(agent).values() if isinstance(m, nn.Module) for p in m.parameters()]
        assert all(p.dtype == torch.float32 for p in params)
        assert all(p.grad.dtype == torch.float32 for p in params if p.grad is not None)
    assert stats["fp32"].keys() == stats["bf16"].keys()
    assert np.isfinite(list(stats["bf16"].values())).all()
    for k, want in stats["fp32"].items():
        if k.startswith(("loss/", "explore/loss/")):  # bf16 keeps ~3 significant digits; the policy's noise
            assert stats["bf16"][k] == pytest.approx(want, rel=0.15, abs=0.02), k  # is drawn in bf16 too
