"""A checkpoint write that fails part-way (a full disk at any byte, a write that makes no progress) raises
CheckpointError, keeps the previous checkpoint byte for byte and leaves no temporary file."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from harness.store import checkpoint
from harness.store.checkpoint import CheckpointError, Meta


def _state(scale: float) -> dict:
    return {"agent": {"w": torch.full((64, 64), scale)}, "replay": np.arange(2000, dtype=np.float32) * scale}


def _meta(iteration: int) -> Meta:
    return Meta("run", "0" * 16, "{}", "exp", iteration, 100 * iteration)


def _failing_write(budget: int, mode: str):
    real = os.write
    written = 0

    def write(fd: int, data) -> int:
        nonlocal written
        room = budget - written
        if room <= 0:
            if mode == "enospc":
                raise OSError(errno.ENOSPC, "No space left on device")
            return 0  # a write that makes no progress
        n = real(fd, bytes(data[:room]))
        written += n
        return n

    return write


@pytest.mark.parametrize("mode", ["enospc", "no-progress"])
def test_a_write_failing_at_any_byte_keeps_the_previous_checkpoint(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, mode: str
) -> None:
    path = tmp_path / "run" / checkpoint.FILE_NAME
    checkpoint.save(path, _meta(1), _state(1.0))
    before = path.read_bytes()
    size = len(before)
    for budget in sorted({0, 1, 100, size // 2, size - 1, *range(0, size, max(1, size // 16))}):
        monkeypatch.setattr(checkpoint.os, "write", _failing_write(budget, mode))
        with pytest.raises(CheckpointError, match="cannot write checkpoint"):
            checkpoint.save(path, _meta(2), _state(2.0))
        monkeypatch.undo()
        assert path.read_bytes() == before, budget
        assert sorted(p.name for p in path.parent.iterdir()) == [checkpoint.FILE_NAME], budget
    meta, state = checkpoint.load(path)
    assert meta.iteration == 1 and float(state["agent"]["w"][0, 0]) == 1.0
