"""Checks of the device contract (docs/device.md) that need no GPU, shared by the method tests.

- `host_reads`: calls of the Tensor methods that read a value back to the host, made from project code;
- `default_device_meta`: the default device of tensor factories called from project code set to meta,
  so a tensor the project makes without ``device=`` becomes a meta tensor and fails once mixed with
  the run's CPU tensors;
- `count_host_copies`: ``torch.as_tensor`` calls on numpy data from project code (host→device copies).
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.overrides import TorchFunctionMode
from torch.utils._device import _device_constructors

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
