"""Where a run ran: library versions and the CPU model, recorded as tags so a result can be checked
against a rerun on another machine (``harness reproduce``, `reports.results`)."""

from __future__ import annotations

import functools
import platform
import subprocess
from importlib import metadata
from pathlib import Path

LIBRARIES = ("torch", "numpy", "metaworld", "mujoco", "gymnasium", "mlflow")
"""The libraries whose versions can change a run's numbers (tag ``version.<name>``)."""


def cpu_model() -> str:
    """The CPU's marketing name from /proc/cpuinfo (Linux), else `platform.processor()`."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.lower().startswith(("model name", "hardware")):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def _version(name: str) -> str:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return "absent"


@functools.cache
def provenance() -> dict[str, str]:
    """Tags ``host.cpu_model``, ``host.python`` and ``version.<library>`` for every library of `LIBRARIES`."""
    tags = {"host.cpu_model": cpu_model(), "host.python": platform.python_version()}
    tags.update({f"version.{name}": _version(name) for name in LIBRARIES})
    return tags


SOURCE_ENV = "HARNESS_SOURCE_NAME"
"""The harness command a process serves (set by `harness.cli.main`; worker processes inherit it)."""


def git_sha() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5, cwd=Path(__file__).resolve().parent
        )
        sha = out.stdout.strip()
        return sha or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"
