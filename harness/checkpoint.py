"""Atomic checkpoints: a run killed at any moment resumes from its last complete checkpoint."""

from __future__ import annotations

import os
import pickle
from pathlib import Path
from typing import Any

import torch


class CheckpointError(RuntimeError):
    """A checkpoint exists but cannot be read."""


def save(path: Path, state: dict[str, Any]) -> None:
    """Write to a temporary file, fsync, then rename: a kill leaves either the old or the new file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    with open(tmp, "wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def load(path: Path) -> dict[str, Any]:
    try:
        state = torch.load(path, weights_only=False)
    except (OSError, RuntimeError, EOFError, pickle.UnpicklingError, ValueError) as e:
        raise CheckpointError(
            f"corrupt checkpoint {path}: {type(e).__name__}; delete it or rerun with --fresh"
        ) from None
    if not isinstance(state, dict) or "format" not in state:
        raise CheckpointError(f"corrupt checkpoint {path}: not a harness checkpoint; delete it or rerun with --fresh")
    return state
