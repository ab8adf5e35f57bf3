"""Named presets: dotted config overrides saved as JSON, e.g. the best parameters of a tuning study.

A preset is ``<presets dir>/<name>.json``::

    {"name": "metacard-ml1", "method": "metacard",
     "overrides": {"algo.lam": 0.4, "algo.encoder.kl_weight": 0.08, "algo.beta": 0.02},
     "source": {...}}

``harness run --preset NAME`` applies ``overrides`` before any ``--set``; ``source`` records
where the values came from (study, trial, objective) and is not read back. The presets
directory is ``$HARNESS_PRESETS_DIR`` if set, else ``./presets``.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

PRESET_FORMAT = 1
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")


def presets_dir(directory: str | Path | None = None) -> Path:
    """Where named presets live: ``directory``, else ``$HARNESS_PRESETS_DIR``, else ``./presets``."""
    return Path(directory or os.environ.get("HARNESS_PRESETS_DIR") or "presets")


def preset_path(name_or_path: str | Path, directory: str | Path | None = None) -> Path:
    """A name (``metacard-ml1``) maps into the presets directory; a path (``a/b.json``) is taken as is."""
    text = str(name_or_path)
    if text.endswith(".json") or "/" in text or os.sep in text:
        return Path(text)
    if not _NAME.fullmatch(text):
        raise ValueError(f"bad preset name {text!r}: use letters, digits, '.', '_' and '-'")
    return presets_dir(directory) / f"{text}.json"


def save_preset(
    name: str,
    overrides: dict[str, Any],
    *,
    method: str | None = None,
    source: dict[str, Any] | None = None,
    directory: str | Path | None = None,
) -> Path:
    """Write a preset (replacing one of the same name) and return its path."""
    path = preset_path(name, directory)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {
        "format": PRESET_FORMAT,
        "name": path.stem,
        "method": method,
        "overrides": dict(sorted(overrides.items())),
        "source": source or {},
    }
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    tmp.replace(path)  # atomic: a reader never sees half a preset
    return path


def load_preset(
    name_or_path: str | Path, directory: str | Path | None = None, *, method: str | None = None
) -> dict[str, Any]:
    """The dotted overrides of a preset; with ``method``, refuse a preset saved for another method.

    Every problem (missing file, bad JSON, wrong shape, wrong method) raises ``ValueError`` with one line.
    """
    path = preset_path(name_or_path, directory)
    if not path.is_file():
        raise ValueError(f"preset {str(name_or_path)!r} not found (looked for {path})")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"preset {path} is not valid JSON: {e}") from None
    overrides = data.get("overrides") if isinstance(data, dict) else None
    if not isinstance(overrides, dict) or not all(isinstance(k, str) for k in overrides):
        raise ValueError(f'preset {path} must be a JSON object with an "overrides" object of dotted keys')
    saved_for = data.get("method")
    if method is not None and saved_for not in (None, method):
        raise ValueError(f"preset {path.stem!r} was saved for method {saved_for!r}, not {method!r}")
    return dict(overrides)
