"""The Optuna side of a study: storage with heartbeats, sampler, pruner, creation/loading and retries.

A trial whose process died stops sending heartbeats, is marked FAIL after `HEARTBEAT_GRACE_S`
and re-queued once (`MAX_RETRIES`) with the same parameters.
"""

from __future__ import annotations

import math
import sys
import uuid
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import optuna
from optuna.trial import FrozenTrial

from harness.store.tracking import TrackingError
from harness.store.tracking import client as tracking_client
from harness.studies.tuning.options import StudyOptions
from harness.studies.tuning.space import TuneSpec
from harness.studies.tuning.tracking import child_runs, set_tags

HEARTBEAT_INTERVAL_S = 60
"""How often a running trial records that its process is alive."""
HEARTBEAT_GRACE_S = 180
"""A RUNNING trial without a heartbeat for this long belongs to a dead process: it is failed and retried."""
MAX_RETRIES = 1
"""How often the parameters of a trial whose process died are re-queued."""


def default_storage() -> str:
    return f"sqlite:///{Path.cwd() / 'optuna.db'}"


def storage_label(url: str) -> str:
    """The URL without its password (what we print and tag)."""
    from sqlalchemy.engine import make_url

    try:
        return make_url(url).render_as_string(hide_password=True)
    except Exception:  # noqa: BLE001 - a URL sqlalchemy cannot parse is refused later with its own message
        return url


def open_storage(url: str) -> optuna.storages.RDBStorage:
    """An RDB storage with heartbeats; a dead worker's RUNNING trial is failed, then re-queued."""
    if "://" not in url:
        raise ValueError(
            "--storage expects a database URL like sqlite:///optuna.db or postgresql+psycopg2://user@host/db,"
            f" got {url!r}"
        )
    engine_kwargs: dict[str, Any] = {}
    if url.startswith("sqlite:///"):
        folder = Path(url.removeprefix("sqlite:///")).parent
        if not folder.is_dir():
            raise TrackingError(f"folder of the SQLite Optuna storage does not exist: {folder}")
        engine_kwargs = {"connect_args": {"timeout": 60}}  # several workers wait on the file lock instead of failing
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)  # heartbeats: stable since 2.9
            return optuna.storages.RDBStorage(
                url,
                engine_kwargs=engine_kwargs,
                heartbeat_interval=HEARTBEAT_INTERVAL_S,
                grace_period=HEARTBEAT_GRACE_S,
                heartbeat_stale_trial_callback=on_stale_trial,
            )
    except Exception as e:  # noqa: BLE001 - sqlalchemy and driver errors vary by backend
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        if url.startswith("postgresql://") and "import" in first.lower():
            # SQLAlchemy 2.1 maps a bare postgresql:// to psycopg 3; the [cluster] extra installs psycopg2
            first += "; name the driver (postgresql+psycopg2://...) and install it: pip install -e '.[cluster]'"
        raise TrackingError(f"cannot open Optuna storage {storage_label(url)}: {first}") from None


def make_sampler(seed: int | None, num_existing: int, worker: int, startup_trials: int) -> optuna.samplers.TPESampler:
    """TPE; its seed mixes the user's seed with the trials already in the study and the worker index, so a
    fresh study repeats its first proposals while a restart or a second worker does not repeat them."""
    mixed = None if seed is None else int(np.random.SeedSequence([seed, num_existing, worker]).generate_state(1)[0])
    return optuna.samplers.TPESampler(
        seed=mixed, n_startup_trials=startup_trials, multivariate=True, constant_liar=True
    )


def make_pruner(opts: StudyOptions, evals_per_trial: int) -> optuna.pruners.BasePruner:
    warmup = math.ceil(opts.pruner_warmup * evals_per_trial)
    if opts.pruner == "median":
        return optuna.pruners.MedianPruner(n_startup_trials=opts.pruner_startup_trials, n_warmup_steps=warmup)
    if opts.pruner == "hyperband":
        return optuna.pruners.HyperbandPruner(
            min_resource=max(1, warmup), max_resource=max(evals_per_trial, 1), reduction_factor=3
        )
    if opts.pruner == "halving":
        return optuna.pruners.SuccessiveHalvingPruner(min_resource=max(1, warmup), reduction_factor=3)
    return optuna.pruners.NopPruner()


def open_study(spec: TuneSpec, url: str, name: str, sampler: Any, pruner: Any) -> optuna.Study:
    """Create the study, or load it after checking it was made by the same arguments."""
    storage = open_storage(url)
    sig = spec.signature()
    try:
        study = optuna.create_study(
            storage=storage, study_name=name, direction="maximize", sampler=sampler, pruner=pruner
        )
    except optuna.exceptions.DuplicatedStudyError:
        study = optuna.load_study(storage=storage, study_name=name, sampler=sampler, pruner=pruner)
    stored = study.user_attrs.get("harness_tune")
    if stored is None:
        if study.trials or study.direction != optuna.study.StudyDirection.MAXIMIZE:
            raise ValueError(
                f"study {name!r} in {storage_label(url)} was not created by harness tune; use another --study-name"
            )
        study.set_user_attr("harness_tune", sig)
        study.set_user_attr("tune_uid", uuid.uuid4().hex)
        return study
    if stored != sig:
        diff = "; ".join(f"{k}: {stored.get(k)} vs {sig[k]}" for k in sig if stored.get(k) != sig[k])
        raise ValueError(
            f"study {name!r} in {storage_label(url)} was created with other settings ({diff});"
            " rerun with the same arguments or choose another --study-name"
        )
    return study


def on_stale_trial(study: optuna.Study, trial: FrozenTrial) -> None:
    """A trial whose process died: mark its MLflow runs FAILED, then re-queue its parameters."""
    run_id = trial.user_attrs.get("mlflow_run_id")
    uri = study.user_attrs.get("mlflow_tracking_uri")
    if run_id and uri:
        try:
            client = tracking_client(uri)
            for r in [client.get_run(run_id), *child_runs(client, run_id, "RUNNING")]:
                if r.info.status == "RUNNING":
                    set_tags(client, r.info.run_id, {"optuna_state": "FAIL", "stale": "true"})
                    client.set_terminated(r.info.run_id, "FAILED")
        except Exception as e:  # noqa: BLE001 - MLflow bookkeeping must not stop the study
            print(f"harness tune: could not mark the MLflow runs of trial {trial.number} failed: {e}", file=sys.stderr)
    requeue(study, trial.number, trial.params, trial.user_attrs)


def requeue(study: optuna.Study, number: int, params: Mapping[str, Any], user_attrs: Mapping[str, Any]) -> None:
    """Queue the parameters of a trial that was stopped unfinished, at most `MAX_RETRIES` times in a row."""
    retries = int(user_attrs.get("retries", 0))
    if retries < MAX_RETRIES:
        study.enqueue_trial(dict(params), user_attrs={"retry_of": number, "retries": retries + 1})
