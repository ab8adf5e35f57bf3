"""Routine tasks. Sessions run in the current environment (``venv_backend="none"``): install the
project first (README), then e.g. ``nox -s tests``, ``nox -s smoke``, ``nox -s bench``."""

from __future__ import annotations

import sys

import nox

nox.options.default_venv_backend = "none"
nox.options.sessions = ["lint", "tests"]
TSNE_ENVS = ("faucet-close", "plate-slide")
"""Fig. 6's tasks from the dataset: the paper's faucet-close, and plate-slide, whose goal the first observation
does not show (faucet-close's sits at a fixed offset of the faucet: docs/reports.md, "Which task")."""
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
    session.run(
        PY,
        "-m",
        "harness.cli",
        "run",
        "--method",
        "metacard",
        "--env",
        "door-close",
        "--budget",
        "smoke",
        *session.posargs,
    )


@nox.session
def paper_table(session: nox.Session) -> None:
    """Table 1 and Figs. 2-5: every method x ML1 tasks x seeds 0 1 2 (reused when finished); docs/studies.md.
    With ``-- --results results/small`` it trains nothing: Table 1, the adaptation gain, the curves and Fig. 7
    from the committed dataset (plus ``--tracking-uri`` to add a store), and Fig. 6 on each of `TSNE_ENVS` whose
    latents are in the dataset."""
    if "--results" not in session.posargs:
        session.run(PY, "-m", "harness.cli", "study", "paper_table", *session.posargs)
        return
    session.run(PY, "-m", "reports", "table", *session.posargs)
    tsne = [a for a in session.posargs if a not in ("--envs",)]
    results = tsne[tsne.index("--results") : tsne.index("--results") + 2]
    out = tsne[tsne.index("--out") : tsne.index("--out") + 2] if "--out" in tsne else []
    for env in TSNE_ENVS:  # exit 2: no run of that task in the dataset
        session.run(PY, "-m", "reports", "tsne", *results, *out, "--env", env, success_codes=[0, 2])


@nox.session
def ablation(session: nox.Session) -> None:
    """Fig. 7: MetaCARD with and without L_CARD on the ML1 tasks."""
    session.run(PY, "-m", "harness.cli", "study", "ablation", *session.posargs)


@nox.session
def tsne(session: nox.Session) -> None:
    """Fig. 6: t-SNE of latent contexts on plate-slide (``-- --envs faucet-close`` for the paper's task), with
    separation scores beside the untrained encoder's."""
    session.run(PY, "-m", "harness.cli", "study", "tsne", *session.posargs)


@nox.session
def tune(session: nox.Session) -> None:
    """Optuna search of MetaCARD's λ, α, β (docs/tuning.md), e.g. ``nox -s tune -- --env door-close --trials 20``."""
    session.run(PY, "-m", "harness.cli", "tune", *session.posargs)


@nox.session
def bench(session: nox.Session) -> None:
    """Speed figures for this machine: raw env steps/s, collector against raw stepping, gradient steps/s
    against a plain-torch SAC and PPO learn times, and what K seeds in one batched agent cost. Arguments
    go to bench/grad_steps.py; ``--quick`` (a few steps each, under a minute per script) also to the
    others and ``--device X`` to all but env_speed, e.g. ``nox -s bench -- --quick`` or
    ``nox -s bench -- --device cuda --precision bf16``."""
    args = session.posargs
    quick = ["--quick"] if "--quick" in args else []
    device = args[args.index("--device") : args.index("--device") + 2] if "--device" in args else []
    session.run(PY, "bench/env_speed.py", *quick)
    session.run(PY, "bench/collect_speed.py", *quick, *device)
    session.run(PY, "bench/grad_steps.py", *args)
    session.run(PY, "bench/seed_batch.py", *quick, *device)


@nox.session
def cluster(session: nox.Session) -> None:
    """The cluster path on this machine, over loopback (bench/cluster.py): PostgreSQL, an MLflow server on it, a
    Dask scheduler and workers; a study with a worker killed mid-cell, a tuning study on PostgreSQL with a worker
    killed mid-trial, concurrent runs on one SQLite store. Needs PostgreSQL's programs and the ``[cluster]`` extra;
    not part of ``tests``. About 20 min on 2 busy cores; ``nox -s cluster -- --quick`` checks the bench itself."""
    session.run(PY, "bench/cluster.py", *session.posargs)


@nox.session
def results_page(session: nox.Session) -> None:
    """docs/results.md from the committed results dataset (results/); ``-- --check`` only compares."""
    session.run(PY, "-m", "reports", "page", *session.posargs)
