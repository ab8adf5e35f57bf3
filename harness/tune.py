"""Hyperparameter search for MetaCARD's λ, α and β with Optuna, tracked in MLflow (docs/tuning.md).

One *trial* trains and meta-tests the method once per (env, seed) of the study, in that fixed
order (env-major), with the trial's parameters. Its value, which the study maximises, is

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

import math
import multiprocessing
import re
import signal
import sys
import tempfile
import threading
import time
import uuid
import warnings
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import optuna
from mlflow.entities import Metric, Param, RunTag
from mlflow.tracking import MlflowClient
from optuna.trial import FrozenTrial, TrialState

from harness.config import resolve
from harness.registry import get_method
from harness.suites import suite_kind
from harness.tracking import TrackingError, check_reachable, default_tracking_uri

HEARTBEAT_INTERVAL_S = 60
"""How often a running trial records that its process is alive."""
HEARTBEAT_GRACE_S = 180
"""A RUNNING trial without a heartbeat for this long belongs to a dead process: it is failed and retried."""
MAX_RETRIES = 1
"""How often the parameters of a trial whose process died are re-queued."""
PRUNERS = ("median", "hyperband", "halving", "none")
OBJECTIVE_METRIC = {"metaworld-ml1": "eval/test/success_rate", "mujoco": "eval/test/return", "toy": "eval/test/return"}


@dataclass(frozen=True)
class Range:
    """A searched parameter: uniform on [low, high], or log-uniform when ``log``."""

    low: float
    high: float
    log: bool = False

    def describe(self) -> str:
        return f"{self.low:g}:{self.high:g}" + (":log" if self.log else "")

    def midpoint(self) -> float:
        return math.sqrt(self.low * self.high) if self.log else (self.low + self.high) / 2


@dataclass(frozen=True)
class Fixed:
    """A parameter held at one value (not searched)."""

    value: float

    def describe(self) -> str:
        return f"{self.value:g}"


@dataclass(frozen=True)
class SearchParam:
    config_key: str
    """The dotted config key the value goes to."""
    default: Range
    bounds: tuple[float, float]
    """Values the method accepts; a range must lie inside."""


SEARCH_PARAMS: dict[str, SearchParam] = {
    # λ of Eq. 9 (weight of L_aux in L_dynamics); the paper only says λ ∈ [0, 1]
    "lambda": SearchParam("algo.lam", Range(0.0, 1.0), (0.0, 1.0)),
    # α of Eq. 15 (KL weight of the encoder), PEARL's kl_lambda = 0.1 in the middle of a log range
    "alpha": SearchParam("algo.encoder.kl_weight", Range(1e-3, 10.0, log=True), (0.0, math.inf)),
    # β of Eq. 15 (weight of L_CARD); the paper's 0.01 in the middle of a log range
    "beta": SearchParam("algo.beta", Range(1e-4, 1.0, log=True), (0.0, math.inf)),
}
Space = Mapping[str, "Range | Fixed"]


def default_space() -> dict[str, Range | Fixed]:
    return {name: p.default for name, p in SEARCH_PARAMS.items()}


def _number(name: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"--space {name}: {text!r} is not a number") from None
    if not math.isfinite(value):
        raise ValueError(f"--space {name}: {text!r} is not a finite number")
    return value


def parse_space(items: list[str]) -> dict[str, Range | Fixed]:
    """``["lambda=0:1", "alpha=1e-3:10:log", "beta=0.01"]`` -> the search space; unnamed parameters keep
    their default range. ``NAME=LOW:HIGH[:log]`` searches, ``NAME=VALUE`` fixes, ``NAME=off`` leaves the
    method's own value. Bad input raises one line."""
    space = default_space()
    seen: set[str] = set()
    for item in items:
        name, sep, value = (s.strip() for s in item.partition("="))
        if not sep or not name or not value:
            raise ValueError(f"--space expects NAME=LOW:HIGH[:log], NAME=VALUE or NAME=off, got {item!r}")
        if name not in SEARCH_PARAMS:
            raise ValueError(f"unknown search parameter {name!r} in --space; valid: {', '.join(SEARCH_PARAMS)}")
        if name in seen:
            raise ValueError(f"--space names {name!r} twice")
        seen.add(name)
        if value == "off":  # e.g. PEARL has no λ or β
            del space[name]
            continue
        parts = value.split(":")
        lo_ok, hi_ok = SEARCH_PARAMS[name].bounds
        if len(parts) == 1:
            v = _number(name, parts[0])
            if not lo_ok <= v <= hi_ok:
                raise ValueError(f"--space {name}: value must lie in [{lo_ok:g}, {hi_ok:g}], got {v:g}")
            space[name] = Fixed(v)
            continue
        if len(parts) not in (2, 3) or (len(parts) == 3 and parts[2] not in ("log", "linear")):
            raise ValueError(f"--space expects NAME=LOW:HIGH[:log], NAME=VALUE or NAME=off, got {item!r}")
        low, high = _number(name, parts[0]), _number(name, parts[1])
        log = len(parts) == 3 and parts[2] == "log"
        if low >= high:
            raise ValueError(f"--space {name}: low must be < high, got {low:g}:{high:g}")
        if log and low <= 0:
            raise ValueError(f"--space {name}: a log range needs low > 0, got {low:g}:{high:g}")
        if low < lo_ok or high > hi_ok:
            raise ValueError(f"--space {name}: range must lie in [{lo_ok:g}, {hi_ok:g}], got {low:g}:{high:g}")
        space[name] = Range(low, high, log)
    return space


@dataclass(frozen=True)
class TuneSpec:
    """What a study optimises: the method, the (env, seed) runs of one trial, and the search space."""

    method: str
    envs: tuple[str, ...]
    seeds: tuple[int, ...] = (0,)
    budget: str = "smoke"
    variant: str = "default"
    space: Space = field(default_factory=default_space)
    overrides: Mapping[str, Any] = field(default_factory=dict)
    """Fixed dotted overrides (``--set``) applied to every run, before the trial's parameters."""

    @property
    def kind(self) -> str:
        return suite_kind(self.envs[0])

    @property
    def metric(self) -> str:
        return OBJECTIVE_METRIC[self.kind]

    @property
    def searched(self) -> dict[str, Range]:
        return {n: r for n, r in self.space.items() if isinstance(r, Range)}

    def param_overrides(self, params: Mapping[str, float]) -> dict[str, float]:
        """Dotted overrides of the fixed parameters and the trial's ``params`` (Optuna names)."""
        values = {n: v.value for n, v in self.space.items() if isinstance(v, Fixed)} | dict(params)
        return {SEARCH_PARAMS[n].config_key: float(v) for n, v in values.items()}

    def run_overrides(self, params: Mapping[str, float]) -> dict[str, Any]:
        return {**self.overrides, **self.param_overrides(params)}

    def signature(self) -> dict[str, Any]:
        """What must not change between the commands working on one study."""
        return {
            "method": self.method,
            "envs": list(self.envs),
            "seeds": list(self.seeds),
            "budget": self.budget,
            "variant": self.variant,
            "space": {n: r.describe() for n, r in sorted(self.space.items())},
            "set": {k: str(v) for k, v in sorted(self.overrides.items())},
            "metric": self.metric,
        }

    def default_study_name(self) -> str:
        variant = "" if self.variant == "default" else f"-{self.variant}"
        return f"{self.method}{variant}-{'+'.join(self.envs)}-{self.budget}"


@dataclass(frozen=True)
class StudyOptions:
    """How to run a study: storage, sampler, pruner, workers, tracking and export."""

    trials: int
    """Trials this command adds (split over the workers)."""
    storage: str | None = None
    """Optuna RDB URL; None: ``sqlite:///optuna.db`` in the cwd."""
    study_name: str | None = None
    workers: int = 1
    sampler_seed: int | None = 0
    startup_trials: int = 10
    """Random trials before TPE models the results (TPE's ``n_startup_trials``)."""
    pruner: str = "median"
    pruner_startup_trials: int = 5
    """Median pruner: completed trials needed before any trial is pruned."""
    pruner_warmup: float = 0.25
    """Fraction of a trial's evaluations before it may be pruned (hyperband/halving: their minimum resource)."""
    tracking_uri: str | None = None
    experiment: str = "metacard-tune"
    export_best: str | None = None
    presets_dir: Path | None = None
    progress: bool = False

    def __post_init__(self) -> None:
        if self.trials < 0:
            raise ValueError(f"--trials must be >= 0, got {self.trials}")
        if not 1 <= self.workers <= 64:
            raise ValueError(f"--workers must be in [1, 64], got {self.workers}")
        if self.pruner not in PRUNERS:
            raise ValueError(f"unknown pruner {self.pruner!r}; valid: {', '.join(PRUNERS)}")
        if not 0 <= self.pruner_warmup <= 1:
            raise ValueError(f"--pruner-warmup must be in [0, 1], got {self.pruner_warmup}")
        if self.pruner_startup_trials < 0 or self.startup_trials < 0:
            raise ValueError("--pruner-startup-trials and --startup-trials must be >= 0")
        if self.sampler_seed is not None and self.sampler_seed < 0:
            raise ValueError(f"--sampler-seed must be >= 0, got {self.sampler_seed}")
        if self.study_name is not None and not re.fullmatch(r"[\w.+@:=-]+", self.study_name):
            raise ValueError(f"bad --study-name {self.study_name!r}: use letters, digits and . _ + @ : = -")


@dataclass(frozen=True)
class TuneResult:
    study_name: str
    storage: str
    """The storage URL with any password hidden."""
    states: dict[str, int]
    """Trials of the study by state name."""
    best_value: float | None
    best_params: dict[str, float]
    best_trial: int | None
    parent_run_id: str
    tracking_uri: str
    preset: Path | None
    failed_workers: tuple[int, ...]


# ---------------------------------------------------------------- validation


def validate(spec: TuneSpec) -> int:
    """Refuse a spec that cannot run (one line each) before anything is created; return the
    number of evaluations of one trial (what the pruner's steps count)."""
    get_method(spec.method)
    if not spec.envs:
        raise ValueError("--env needs at least one task")
    for what, values in (("--env", spec.envs), ("--seeds", spec.seeds)):
        dup = sorted({str(v) for v in values if list(values).count(v) > 1})
        if dup:
            raise ValueError(f"{what} lists {', '.join(dup)} more than once")
    kinds = {e: suite_kind(e) for e in spec.envs}
    if len({OBJECTIVE_METRIC[k] for k in kinds.values()}) > 1:
        raise ValueError(
            "--env mixes Meta-World ML1 tasks (objective: success rate) with MuJoCo/toy tasks (objective: return);"
            " tune them in separate studies"
        )
    if not spec.seeds:
        raise ValueError("--seeds needs at least one seed")
    for name in spec.space:
        key = SEARCH_PARAMS[name].config_key
        if key in spec.overrides:
            raise ValueError(f"--set {key} conflicts with search parameter {name!r}; fix it with --space {name}=VALUE")
    mid = {n: r.midpoint() for n, r in spec.searched.items()}
    evals = 0
    for env in spec.envs:
        for seed in spec.seeds:
            cfg = _resolve_explained(spec, env, seed, mid)
            evals += _num_evaluations(cfg.schedule)
    for name, r in spec.searched.items():
        for end, value in (("low", r.low), ("high", r.high)):
            try:
                resolve(
                    spec.method,
                    spec.envs[0],
                    spec.seeds[0],
                    spec.budget,
                    spec.variant,
                    spec.run_overrides(mid | {name: value}),
                )
            except ValueError as e:
                raise ValueError(f"--space {name}: {end} end {value:g} is refused by the config: {e}") from None
    return evals


def _resolve_explained(spec: TuneSpec, env: str, seed: int, params: Mapping[str, float]) -> Any:
    try:
        return resolve(spec.method, env, seed, spec.budget, spec.variant, spec.run_overrides(params))
    except ValueError as e:
        for name in spec.space:
            key = SEARCH_PARAMS[name].config_key
            if f"'{key}'" in str(e):
                raise ValueError(
                    f"search parameter {name!r} ({key}) does not apply to {spec.method} (drop it with --space"
                    f" {name}=off): {e}"
                ) from None
        raise


def _num_evaluations(schedule: Any) -> int:
    """Evaluations of one run: every ``eval_every`` iterations, and always after the last one."""
    n, every = schedule.num_iterations, getattr(schedule, "eval_every", 1)
    return n // every + (n % every != 0)


# ---------------------------------------------------------------- storage, sampler, pruner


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
            f"--storage expects a database URL like sqlite:///optuna.db or postgresql://host/db, got {url!r}"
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
                heartbeat_stale_trial_callback=_on_stale_trial,
            )
    except Exception as e:  # noqa: BLE001 - sqlalchemy and driver errors vary by backend
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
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


# ---------------------------------------------------------------- MLflow


def _now_ms() -> int:
    return int(time.time() * 1000)


def _tracking(uri: str, experiment: str) -> tuple[MlflowClient, str]:
    check_reachable(uri)
    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(experiment)
    return client, exp.experiment_id if exp else client.create_experiment(experiment)


def parent_run(client: MlflowClient, experiment_id: str, study: optuna.Study, spec: TuneSpec, url: str) -> str:
    """The study's parent MLflow run (found by the tag ``optuna_study_uid``), created on first use."""
    uid = study.user_attrs["tune_uid"]
    query = f"tags.optuna_study_uid = '{uid}'"

    def find() -> list[Any]:
        return client.search_runs([experiment_id], query, order_by=["attributes.start_time ASC"], max_results=50)

    runs = find()
    if not runs:
        tags = {
            "tune_role": "study",
            "optuna_study_uid": uid,
            "optuna_study_name": study.study_name,
            "optuna_storage": storage_label(url),
            "method": spec.method,
            "budget": spec.budget,
        }
        mine = client.create_run(experiment_id, run_name=f"study-{study.study_name}", tags=tags).info.run_id
        sig = spec.signature()
        params = [Param(k, str(v)) for k, v in sig.items() if k not in ("space", "set")]
        params += [Param(f"space.{k}", v) for k, v in sig["space"].items()]
        params += [Param(f"set.{k}", v) for k, v in sig["set"].items()]
        client.log_batch(mine, params=params[:100])
        client.log_dict(mine, sig, "study.json")
        runs = find()
        for extra in runs[1:]:  # two commands raced to create it: the oldest wins
            if extra.info.run_id == mine:
                client.delete_run(mine)
    run_id: str = runs[0].info.run_id
    client.update_run(run_id, status="RUNNING")
    study.set_user_attr("mlflow_parent_run_id", run_id)
    return run_id


def _set_tags(client: MlflowClient, run_id: str, tags: Mapping[str, str]) -> None:
    client.log_batch(run_id, tags=[RunTag(k, v) for k, v in tags.items()])


def _children(client: MlflowClient, run_id: str, status: str | None = None) -> list[Any]:
    exp = client.get_run(run_id).info.experiment_id
    query = f"tags.mlflow.parentRunId = '{run_id}'" + (f" and attributes.status = '{status}'" if status else "")
    return client.search_runs([exp], query, max_results=1000)


def _on_stale_trial(study: optuna.Study, trial: FrozenTrial) -> None:
    """A trial whose process died: mark its MLflow runs FAILED, then re-queue its parameters."""
    run_id = trial.user_attrs.get("mlflow_run_id")
    uri = study.user_attrs.get("mlflow_tracking_uri")
    if run_id and uri:
        try:
            client = MlflowClient(tracking_uri=uri)
            for r in [client.get_run(run_id), *_children(client, run_id, "RUNNING")]:
                if r.info.status == "RUNNING":
                    _set_tags(client, r.info.run_id, {"optuna_state": "FAIL", "stale": "true"})
                    client.set_terminated(r.info.run_id, "FAILED")
        except Exception as e:  # noqa: BLE001 - MLflow bookkeeping must not stop the study
            print(f"harness tune: could not mark the MLflow runs of trial {trial.number} failed: {e}", file=sys.stderr)
    _requeue(study, trial.number, trial.params, trial.user_attrs)


def _requeue(study: optuna.Study, number: int, params: Mapping[str, Any], user_attrs: Mapping[str, Any]) -> None:
    """Queue the parameters of a trial that was stopped unfinished, at most `MAX_RETRIES` times in a row."""
    retries = int(user_attrs.get("retries", 0))
    if retries < MAX_RETRIES:
        study.enqueue_trial(dict(params), user_attrs={"retry_of": number, "retries": retries + 1})


class _Intermediate:
    """Reports intermediate values of one trial (see the module docstring) and prunes."""

    def __init__(self, trial: optuna.Trial, client: MlflowClient, trial_run: str, metric: str) -> None:
        self.trial, self.client, self.trial_run, self.metric = trial, client, trial_run, metric
        self.finals: list[float] = []
        self.step = 0

    def __call__(self, log: Any) -> None:
        if self.metric not in log.metrics:
            return  # not an evaluation iteration
        value = float(np.mean([*self.finals, float(log.metrics[self.metric])]))
        self.trial.report(value, self.step)
        self.client.log_batch(
            self.trial_run,
            metrics=[
                Metric("objective_intermediate", value, _now_ms(), self.step),
                Metric("env_steps", log.env_steps, _now_ms(), self.step),
            ],
        )
        self.step += 1
        if self.trial.should_prune():
            raise optuna.TrialPruned(f"intermediate value {value:.4g} at evaluation {self.step - 1}")


class Objective:
    """One trial: the (env, seed) runs in order, each a harness run nested under the trial's MLflow run."""

    def __init__(self, spec: TuneSpec, opts: StudyOptions, tracking_uri: str, parent_id: str, worker: int) -> None:
        self.spec, self.opts, self.uri, self.parent_id, self.worker = spec, opts, tracking_uri, parent_id, worker
        self.client, self.experiment_id = _tracking(tracking_uri, opts.experiment)

    def __call__(self, trial: optuna.Trial) -> float:
        from harness.run import RunOptions, run

        params = {n: trial.suggest_float(n, r.low, r.high, log=r.log) for n, r in self.spec.searched.items()}
        overrides = self.spec.run_overrides(params)
        common = {"optuna_study_name": trial.study.study_name, "optuna_trial_number": str(trial.number)}
        trial_run = self.client.create_run(
            self.experiment_id,
            run_name=f"trial-{trial.number}",
            tags={"mlflow.parentRunId": self.parent_id, "tune_role": "trial", "optuna_state": "RUNNING", **common},
        ).info.run_id
        trial.set_user_attr("mlflow_run_id", trial_run)
        trial.set_user_attr("worker", self.worker)
        fixed = {n: v.value for n, v in self.spec.space.items() if isinstance(v, Fixed)}
        self.client.log_batch(
            trial_run,
            params=[Param(k, repr(v)) for k, v in {**params, **fixed, **self.spec.param_overrides(params)}.items()],
        )
        report = _Intermediate(trial, self.client, trial_run, self.spec.metric)
        finals: dict[str, float] = {}
        runs: dict[str, str] = {}
        try:
            with tempfile.TemporaryDirectory(prefix=f"tune-trial{trial.number}-") as ckpt:
                for env in self.spec.envs:
                    for seed in self.spec.seeds:
                        cfg = resolve(self.spec.method, env, seed, self.spec.budget, self.spec.variant, overrides, 1)
                        run_opts = RunOptions(
                            self.uri,
                            self.opts.experiment,
                            Path(ckpt),  # fresh runs: a trial never reuses another trial's run or checkpoint
                            fresh=True,
                            progress=self.opts.progress,
                            tags={"mlflow.parentRunId": trial_run, "tune_role": "run", **common},
                            on_iteration=report,
                        )
                        out = run(cfg, run_opts)
                        if self.spec.metric not in out.metrics:
                            raise RuntimeError(f"run {out.run_id} logged no {self.spec.metric}")
                        finals[f"{env}/s{seed}"] = float(out.metrics[self.spec.metric])
                        runs[f"{env}/s{seed}"] = out.run_id
                        report.finals.append(finals[f"{env}/s{seed}"])
        except optuna.TrialPruned:
            for r in [*_children(self.client, trial_run, "FAILED"), self.client.get_run(trial_run)]:
                _set_tags(self.client, r.info.run_id, {"pruned": "true", "optuna_state": "PRUNED"})
                self.client.set_terminated(r.info.run_id, "KILLED")
            raise
        except BaseException as e:
            _set_tags(self.client, trial_run, {"optuna_state": "FAIL", "error": repr(e)[:500]})
            self.client.set_terminated(trial_run, "KILLED" if isinstance(e, KeyboardInterrupt) else "FAILED")
            if isinstance(e, KeyboardInterrupt):  # stopped, not broken: the next command retries these parameters
                _requeue(trial.study, trial.number, trial.params, trial.user_attrs)
            raise
        finally:
            trial.set_user_attr("finals", finals)
            trial.set_user_attr("runs", runs)
        value = float(np.mean(list(finals.values())))
        metrics = [Metric("objective", value, _now_ms(), 0)]
        metrics += [Metric(f"final/{k}", v, _now_ms(), 0) for k, v in finals.items()]
        self.client.log_batch(trial_run, metrics=metrics)
        _set_tags(self.client, trial_run, {"optuna_state": "COMPLETE" if math.isfinite(value) else "FAIL"})
        self.client.set_terminated(trial_run, "FINISHED" if math.isfinite(value) else "FAILED")
        return value  # NaN: Optuna records the trial as FAIL


def _log_best(client: MlflowClient, parent_id: str, study: optuna.Study) -> FrozenTrial | None:
    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    if not complete:
        return None
    best = study.best_trial
    step = len(complete)
    metrics = [Metric("best/value", float(best.value), _now_ms(), step)]
    metrics += [Metric(f"best/{n}", float(v), _now_ms(), step) for n, v in best.params.items()]
    client.log_batch(parent_id, metrics=metrics, tags=[RunTag("best_trial", str(best.number))])
    return best


def _after_trial(client: MlflowClient, parent_id: str) -> Any:
    def callback(study: optuna.Study, trial: FrozenTrial) -> None:
        if trial.state == TrialState.COMPLETE:
            _log_best(client, parent_id, study)

    return callback


def summarise(client: MlflowClient, parent_id: str, study: optuna.Study, spec: TuneSpec, seed: int | None) -> None:
    """Best parameters, parameter importances and Optuna's plots on the parent run."""
    trials = study.get_trials(deepcopy=False)
    counts = {s.name.lower(): sum(t.state == s for t in trials) for s in TrialState}
    client.log_batch(parent_id, metrics=[Metric(f"trials/{k}", v, _now_ms(), len(trials)) for k, v in counts.items()])
    best = _log_best(client, parent_id, study)
    if best is None:
        return
    client.log_dict(
        parent_id,
        {
            "trial": best.number,
            "value": best.value,
            "metric": spec.metric,
            "params": best.params,
            "overrides": spec.param_overrides(best.params),
        },
        "best_params.json",
    )
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    importances: dict[str, float] = {}
    if len(complete) >= 2 and spec.searched:
        try:
            evaluator = optuna.importance.FanovaImportanceEvaluator(seed=seed)
            importances = optuna.importance.get_param_importances(study, evaluator=evaluator)
        except (ValueError, RuntimeError) as e:
            print(f"harness tune: parameter importances skipped: {e}", file=sys.stderr)
        if importances:
            client.log_batch(
                parent_id,
                metrics=[Metric(f"importance/{n}", float(v), _now_ms(), len(complete)) for n, v in importances.items()],
            )
            client.log_dict(parent_id, importances, "importance.json")
    _log_plots(client, parent_id, study, len(complete), bool(importances), any(t.intermediate_values for t in trials))


def _log_plots(
    client: MlflowClient, parent_id: str, study: optuna.Study, num_complete: int, importances: bool, curves: bool
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from optuna.visualization import matplotlib as vis

    plots = {"optimization_history": (vis.plot_optimization_history, num_complete >= 1)}
    plots["intermediate_values"] = (vis.plot_intermediate_values, curves)
    plots["parallel_coordinate"] = (vis.plot_parallel_coordinate, num_complete >= 2)
    plots["param_importances"] = (vis.plot_param_importances, importances)
    with tempfile.TemporaryDirectory() as d, warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        for name, (plot, enough) in plots.items():
            if not enough:
                continue
            try:
                ax = plot(study)
            except (ValueError, RuntimeError) as e:
                print(f"harness tune: plot {name} skipped: {e}", file=sys.stderr)
                continue
            fig = ax.figure if hasattr(ax, "figure") else np.asarray(ax).flat[0].figure
            path = Path(d) / f"{name}.png"
            fig.savefig(path, dpi=100, bbox_inches="tight")
            plt.close(fig)
            client.log_artifact(parent_id, str(path), "plots")


def export_best(study: optuna.Study, spec: TuneSpec, name: str, directory: Path | None, url: str) -> Path:
    """Write the best trial's parameters as preset ``name`` (harness/presets.py)."""
    from harness.presets import save_preset

    if not study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
        raise ValueError(f"study {study.study_name!r} has no completed trial yet; nothing to export")
    best = study.best_trial
    source = {
        "study": study.study_name,
        "storage": storage_label(url),
        "trial": best.number,
        "value": best.value,
        "metric": spec.metric,
        **{k: v for k, v in spec.signature().items() if k != "metric"},
    }
    return save_preset(name, spec.param_overrides(best.params), method=spec.method, source=source, directory=directory)


# ---------------------------------------------------------------- driver


@contextmanager
def _sigterm_as_interrupt() -> Iterator[None]:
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
    study.optimize(objective, n_trials=share.num_trials, callbacks=[_after_trial(objective.client, share.parent_id)])


def _worker_entry(share: _Share) -> None:
    """Entry point of a spawned worker: one line on stderr and a non-zero exit code on failure."""
    import torch

    torch.set_num_threads(1)
    try:
        with _sigterm_as_interrupt():
            _work(share)
    except KeyboardInterrupt:
        sys.exit(130)
    except (ValueError, TrackingError) as e:
        print(f"harness tune: worker {share.worker}: error: {e}", file=sys.stderr)
        sys.exit(2)


def tune(spec: TuneSpec, opts: StudyOptions) -> TuneResult:
    """Run ``opts.trials`` more trials of the study over ``opts.workers`` processes, then summarise."""
    evals = validate(spec)
    url = opts.storage or default_storage()
    name = opts.study_name or spec.default_study_name()
    uri = opts.tracking_uri or default_tracking_uri()
    study = open_study(
        spec, url, name, make_sampler(opts.sampler_seed, 0, 0, opts.startup_trials), make_pruner(opts, evals)
    )
    client, experiment_id = _tracking(uri, opts.experiment)
    parent_id = parent_run(client, experiment_id, study, spec, url)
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
        with _sigterm_as_interrupt():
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
