"""Hyperparameter search for MetaCARD's λ, α and β with Optuna, tracked in MLflow (docs/tuning.md).

One *trial* trains and meta-tests the method once per (env, seed) of the study, in that fixed
order (env-major), with the trial's parameters (with ``--trial-seeds`` the seeds of an env train
together, as one batched agent). Its value, which the study maximises, is

    objective = mean over the (env, seed) runs of the run's final meta-test evaluation,

the final evaluation being the one after the last training iteration (always evaluated) on the
meta-test tasks: ``eval/test/success_rate`` on Meta-World ML1, ``eval/test/return`` on MuJoCo and
the toy suite. Intermediate value ``k`` (reported to the pruner) is the same mean taken after the
trial's ``k``-th evaluation (counted from 0 across its runs in order), each run contributing its
latest evaluation, runs not yet started contributing nothing; the last one equals the objective.

Storage: every trial is in the Optuna study (parameters named ``lambda``, ``alpha``, ``beta``);
a trial whose process died stops sending heartbeats, is marked FAIL after `HEARTBEAT_GRACE_S`
and re-queued once with the same parameters. MLflow: one parent run per study, found again by the
tag ``optuna_study_uid``; one nested run per trial; under it the harness runs with the curves.
"""

from __future__ import annotations

import multiprocessing
import signal
import sys
import threading
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import optuna
from optuna.trial import TrialState

from harness.store.tracking import TrackingError, default_tracking_uri
from harness.studies.tuning.objective import Objective
from harness.studies.tuning.options import PRUNERS, StudyOptions, TuneResult
from harness.studies.tuning.reporting import after_trial, export_best, summarise
from harness.studies.tuning.space import (
    OBJECTIVE_METRIC,
    SEARCH_PARAMS,
    Fixed,
    Range,
    SearchParam,
    TuneSpec,
    drop_inert,
    parse_space,
    validate,
)
from harness.studies.tuning.storage import (
    HEARTBEAT_GRACE_S,
    HEARTBEAT_INTERVAL_S,
    MAX_RETRIES,
    default_storage,
    make_pruner,
    make_sampler,
    open_storage,
    open_study,
    storage_label,
)
from harness.studies.tuning.tracking import open_experiment, parent_run
from metacard.core.device import resolve_device

__all__ = [
    "HEARTBEAT_GRACE_S",
    "HEARTBEAT_INTERVAL_S",
    "MAX_RETRIES",
    "OBJECTIVE_METRIC",
    "PRUNERS",
    "SEARCH_PARAMS",
    "Fixed",
    "Objective",
    "Range",
    "SearchParam",
    "StudyOptions",
    "TuneResult",
    "TuneSpec",
    "drop_inert",
    "open_storage",
    "parse_space",
    "sigterm_as_interrupt",
    "storage_label",
    "tune",
    "validate",
]


@contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """``kill PID`` fails the running trial and marks its MLflow runs KILLED, like Ctrl-C."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


@dataclass(frozen=True)
class _Share:
    """What one worker process needs (picklable, for spawned processes)."""

    spec: TuneSpec
    opts: StudyOptions
    storage: str
    study_name: str
    tracking_uri: str
    parent_id: str
    worker: int
    num_trials: int
    num_existing: int
    """Trials in the study when the command started (mixed into the sampler seed)."""
    evals_per_trial: int


def _work(share: _Share) -> None:
    """One worker's share of the trials."""
    opts = share.opts
    sampler = make_sampler(opts.sampler_seed, share.num_existing, share.worker, opts.startup_trials)
    pruner = make_pruner(opts, share.evals_per_trial)
    study = open_study(share.spec, share.storage, share.study_name, sampler, pruner)
    objective = Objective(share.spec, opts, share.tracking_uri, share.parent_id, share.worker)
    study.optimize(objective, n_trials=share.num_trials, callbacks=[after_trial(objective.client, share.parent_id)])


def _worker_entry(share: _Share) -> None:
    """Entry point of a spawned worker: one line on stderr and a non-zero exit code on failure."""
    import torch

    torch.set_num_threads(1)
    try:
        with sigterm_as_interrupt():
            _work(share)
    except KeyboardInterrupt:
        sys.exit(130)
    except (ValueError, TrackingError) as e:
        print(f"harness tune: worker {share.worker}: error: {e}", file=sys.stderr)
        sys.exit(2)


def tune(spec: TuneSpec, opts: StudyOptions) -> TuneResult:
    """Run ``opts.trials`` more trials of the study over ``opts.workers`` processes, then summarise."""
    resolve_device(opts.device)  # an unavailable device is refused before any study or run exists
    evals = validate(spec)
    spec, notes = drop_inert(spec)  # before the study exists: its stored signature lists what is searched
    for note in notes:
        print(f"harness tune: note: {note}", file=sys.stderr)
    url = opts.storage or default_storage()
    name = opts.study_name or spec.default_study_name()
    uri = opts.tracking_uri or default_tracking_uri()
    study = open_study(
        spec, url, name, make_sampler(opts.sampler_seed, 0, 0, opts.startup_trials), make_pruner(opts, evals)
    )
    client, experiment_id = open_experiment(uri, opts.experiment)
    parent_id = parent_run(client, experiment_id, study, spec, storage_label(url))
    study.set_user_attr("mlflow_tracking_uri", uri)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        optuna.storages.fail_stale_trials(study)  # also when this command runs no trial itself
    num_existing = len(study.get_trials(deepcopy=False))
    shares = [
        _Share(spec, opts, url, name, uri, parent_id, i, n, num_existing, evals)
        for i in range(opts.workers)
        if (n := opts.trials // opts.workers + (i < opts.trials % opts.workers)) > 0
    ]
    ctx = multiprocessing.get_context("spawn")  # fork would share sqlite connections and torch's thread pools
    procs = {s.worker: ctx.Process(target=_worker_entry, args=(s,), name=f"tune-worker-{s.worker}") for s in shares[1:]}
    try:
        with sigterm_as_interrupt():
            for p in procs.values():
                p.start()
            if shares:
                _work(shares[0])  # this process is worker 0
            for p in procs.values():
                p.join()
    except BaseException as e:
        for p in procs.values():
            if p.is_alive():
                p.terminate()  # SIGTERM: the worker fails its trial cleanly
        for p in procs.values():
            p.join()
        client.set_terminated(parent_id, "KILLED" if isinstance(e, KeyboardInterrupt) else "FAILED")
        raise
    failed = tuple(i for i, p in procs.items() if p.exitcode != 0)
    summarise(client, parent_id, study, spec, opts.sampler_seed)
    client.set_terminated(parent_id, "FINISHED")
    preset = export_best(study, spec, opts.export_best, opts.presets_dir, url) if opts.export_best else None
    trials = study.get_trials(deepcopy=False)
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    best = study.best_trial if complete else None
    return TuneResult(
        study_name=name,
        storage=storage_label(url),
        states={s.name: sum(t.state == s for t in trials) for s in TrialState if any(t.state == s for t in trials)},
        best_value=None if best is None else float(best.value),
        best_params={} if best is None else dict(best.params),
        best_trial=None if best is None else best.number,
        parent_run_id=parent_id,
        tracking_uri=uri,
        preset=preset,
        failed_workers=failed,
    )
