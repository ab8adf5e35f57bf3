"""Checkpoints that cannot run code, written atomically, checked before a run resumes from them.

File format (``FORMAT``): one ``torch.save`` of plain containers only, so it loads with
``torch.load(weights_only=True)``, which refuses any pickled global (a crafted file cannot run code):

    {"format": FORMAT, "meta": {"run_id", "config_hash", "config" (canonical JSON), "experiment",
     "iteration", "env_steps"}, "trainer": the trainer's state_dict}

Numpy arrays and scalars in a state dict (replay buffers) are stored as tensors under a one-key tag
(``{"__ndarray__": t}``, ``{"__npscalar__": t}``) and turned back into numpy on load, bit for bit.
Tensors are mapped to ``map_location`` on load (CPU unless told otherwise).

Writes go to a uniquely named temporary file in the same folder, fsync, then rename: a kill leaves
the old or the new file, and two writers never share a temporary file.
"""

from __future__ import annotations

import errno
import io
import os
import pickle
import tempfile
import zipfile
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

FORMAT = 4
"""1: pickled numpy arrays, no config hash (before 88d0338); 2: weights-only, meta with config hash; 3: the agent's
networks, optimiser moments and training generators carry the seed axis (2b1a855), one seed per file."""
FILE_NAME = "checkpoint.pt"
_ARRAY, _SCALAR = "__ndarray__", "__npscalar__"
_FIX = "delete it or rerun with --fresh"
_UMASK = os.umask(0o022)
os.umask(_UMASK)  # read once, at import (os.umask can only be read by setting it)


class CheckpointError(RuntimeError):
    """A checkpoint cannot be read, written or used for this run (one line, for the CLI)."""


@dataclass(frozen=True)
class Meta:
    """What a checkpoint says about the run it belongs to; checked before a resume."""

    run_id: str
    config_hash: str
    config: str
    """The run's canonical config JSON (`metacard.core.config.to_json`)."""
    experiment: str
    iteration: int
    env_steps: int


def encode(state: Any) -> Any:
    """A state dict with numpy arrays/scalars as tagged tensors; containers without any are kept as they are
    (module state dicts keep their ``_metadata``)."""
    if isinstance(state, np.ndarray):
        if state.dtype.kind not in "biuf":
            raise TypeError(f"checkpoints store numeric arrays only, got dtype {state.dtype}")
        return {_ARRAY: torch.from_numpy(np.array(state, copy=True))}
    if isinstance(state, np.generic):
        return {_SCALAR: torch.from_numpy(np.array(state))}
    if isinstance(state, Mapping):
        out = {k: encode(v) for k, v in state.items()}
        return state if all(out[k] is v for k, v in state.items()) else out
    if isinstance(state, (list, tuple)):
        items = [encode(v) for v in state]
        return state if all(a is b for a, b in zip(items, state, strict=True)) else type(state)(items)
    return state


def decode(state: Any) -> Any:
    """Inverse of `encode`."""
    if isinstance(state, Mapping):
        if len(state) == 1 and _ARRAY in state:
            return state[_ARRAY].numpy()
        if len(state) == 1 and _SCALAR in state:
            return state[_SCALAR].numpy()[()]
        out = {k: decode(v) for k, v in state.items()}
        return state if all(out[k] is v for k, v in state.items()) else out
    if isinstance(state, (list, tuple)):
        items = [decode(v) for v in state]
        return state if all(a is b for a, b in zip(items, state, strict=True)) else type(state)(items)
    return state


def save(path: Path, meta: Meta, trainer_state: Mapping[str, Any]) -> None:
    """Write atomically; an unwritable or full folder, or a write that stops part-way, raises `CheckpointError`
    and leaves the previous checkpoint as it was and no temporary file.

    The archive is serialised in memory first, so every failure of the disk is an ``OSError`` of `_write_all`
    (torch's own writer reports a full disk as ``RuntimeError: [enforce fail at inline_container.cc] unexpected
    pos``, which no caller can tell from a bug)."""
    payload = {"format": FORMAT, "meta": asdict(meta), "trainer": encode(trainer_state)}
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    data = buffer.getbuffer()
    tmp: str | None = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            os.fchmod(fd, 0o666 & ~_UMASK)  # mkstemp makes it private; a checkpoint gets the usual mode
            _write_all(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
        tmp = None
    except OSError as e:
        raise CheckpointError(f"cannot write checkpoint {path}: {e.strerror or e}") from None
    finally:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)


def _write_all(fd: int, data: memoryview) -> None:
    """Every byte of ``data`` to ``fd``; a write that makes no progress is a full disk (``OSError``)."""
    done = 0
    while done < len(data):
        n = os.write(fd, data[done:])
        if n <= 0:
            raise OSError(errno.ENOSPC, f"short write: {done} of {len(data)} bytes")
        done += n


def load(path: Path, map_location: str | torch.device = "cpu") -> tuple[Meta, dict[str, Any]]:
    """(meta, trainer state) of a checkpoint of this format; anything else raises `CheckpointError`
    without running any code from the file."""
    try:
        is_zip = zipfile.is_zipfile(path)
    except OSError as e:
        raise CheckpointError(f"cannot read checkpoint {path}: {e.strerror or e}; {_FIX}") from None
    if not is_zip:  # torch.save always writes a zip: torch's legacy (plain pickle) loader is never used
        raise CheckpointError(f"corrupt checkpoint {path}: not a torch zip archive; {_FIX}")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError:
        unsafe = _unsafe_globals(path)
        if not unsafe:
            raise CheckpointError(f"corrupt checkpoint {path}: UnpicklingError; {_FIX}") from None
        what = "numpy objects, as format 1 did" if all(n.startswith("numpy") for n in unsafe) else "globals (code)"
        raise CheckpointError(
            f"refused checkpoint {path}: it holds pickled {what} ({', '.join(unsafe)}), not loaded; this version"
            f" reads weights-only checkpoints of format {FORMAT}; {_FIX}"
        ) from None
    except (OSError, RuntimeError, EOFError, ValueError, zipfile.BadZipFile, KeyError) as e:
        raise CheckpointError(f"corrupt checkpoint {path}: {type(e).__name__}; {_FIX}") from None
    if not isinstance(state, dict) or "format" not in state:
        raise CheckpointError(f"corrupt checkpoint {path}: not a harness checkpoint; {_FIX}")
    if state["format"] != FORMAT:
        raise CheckpointError(
            f"checkpoint {path} has format {state['format']!r}, this version reads format {FORMAT}; {_FIX}"
        )
    try:
        meta = Meta(**state["meta"])
        trainer = decode(state["trainer"])
    except (KeyError, TypeError) as e:
        raise CheckpointError(f"corrupt checkpoint {path}: incomplete ({type(e).__name__}: {e}); {_FIX}") from None
    return meta, trainer


def _unsafe_globals(path: Path) -> list[str]:
    """The pickled globals a weights-only load refuses, listed without unpickling anything."""
    try:
        return list(torch.serialization.get_unsafe_globals_in_checkpoint(path))
    except Exception:  # noqa: BLE001 - unreadable: reported as corrupt
        return []
