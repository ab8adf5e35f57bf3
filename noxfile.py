"""Routine tasks. Sessions run in the current environment (``venv_backend="none"``): install the
project first (README), then e.g. ``nox -s tests``, ``nox -s smoke``, ``nox -s bench``."""

from __future__ import annotations

import sys

import nox

nox.options.default_venv_backend = "none"
nox.options.sessions = ["lint", "tests"]
PY = sys.executable  # nox with venv_backend="none" would otherwise take `python` from PATH


@nox.session
def tests(session: nox.Session) -> None:
    """The default test suite (what CI runs), two workers."""
    session.run(PY, "-m", "pytest", "-n", "2", *session.posargs)


@nox.session
def lint(session: nox.Session) -> None:
    session.run(PY, "-m", "ruff", "check", ".")
    session.run(PY, "-m", "ruff", "format", "--check", ".")


@nox.session
def smoke(session: nox.Session) -> None:
    """One smoke-budget run of MetaCARD on door-close into the local MLflow store."""
    session.run(PY, "-m", "harness.cli", "run", "--method", "metacard", "--env", "door-close", "--budget", "smoke",
                *session.posargs)


@nox.session
def bench(session: nox.Session) -> None:
    """Speed figures for this machine: raw env steps/s, collector steps/s, gradient steps/s."""
    session.run(PY, "bench/env_speed.py")
    session.run(PY, "bench/collect_speed.py")
    session.run(PY, "bench/grad_steps.py")
