"""MLflow tracking: one MLflow run per harness run, resumable without duplicated metric steps.

Uses `MlflowClient` directly (no global active run), so parallel processes and Dask
workers can log to one store. Metrics go in one ``log_batch`` per iteration.

A tracking server's calls end within ``$HARNESS_TRACKING_DEADLINE_S`` (`apply_deadline` fits MLflow's HTTP
retry variables to it); one that fails past its retries raises `TrackingError` naming the server and the call.
"""

from __future__ import annotations

import getpass
import math
import os
import sys
import tempfile
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import requests
from mlflow.entities import Metric, Param, RunTag
from mlflow.exceptions import MlflowException
from mlflow.tracking import MlflowClient

from harness.store.locks import FileLock, LockBusy
from harness.store.provenance import SOURCE_ENV, git_sha  # noqa: F401 - git_sha is part of this module's API

MAX_BATCH = 1000  # MLflow's log_batch limit on metrics
MAX_PARAMS = 100  # and on params


class TrackingError(RuntimeError):
    """The tracking store cannot be used (unreachable server, bad URI)."""


DEADLINE_ENV = "HARNESS_TRACKING_DEADLINE_S"
DEFAULT_DEADLINE_S = 60.0
"""Longest one request to a tracking server may take, retries included, before the harness gives up on it.
MLflow's own defaults (7 retries, 120 s timeout, back-off up to 120 s) wait minutes on a server that answers
503, silently."""
MIN_DEADLINE_S = 2.0
"""One attempt with MLflow's smallest timeout (1 s, an int) to connect and 1 s for the answer."""
BACKOFF_FACTOR_S = 1
"""MLflow's ``MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR`` (an int)."""
BACKOFF_JITTER_S = 1.0
"""Spreads the retries of many workers hitting one server."""
MIN_REQUEST_TIMEOUT_S = 5
"""Retries are given up before the timeout of one attempt drops below this."""


def tracking_deadline_s() -> float:
    """``$HARNESS_TRACKING_DEADLINE_S``, else `DEFAULT_DEADLINE_S`."""
    raw = os.environ.get(DEADLINE_ENV, "").strip()
    if not raw:
        return DEFAULT_DEADLINE_S
    try:
        value = float(raw)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value >= MIN_DEADLINE_S):
        raise TrackingError(f"${DEADLINE_ENV} must be a number of seconds >= {MIN_DEADLINE_S:g}, got {raw!r}")
    return value


@dataclass(frozen=True)
class HttpRetries:
    """MLflow's retry policy for one request to a tracking server (``mlflow.utils.rest_utils.http_request``)."""

    max_retries: int
    backoff_factor_s: int
    backoff_jitter_s: float
    timeout_s: int
    """requests' timeout: to connect, and again for each read of the answer."""

    def worst_case_s(self) -> float:
        """Longest a request takes before MLflow gives up on a server that never answers: every attempt waits
        ``timeout_s`` to connect and as long for the answer; urllib3 sleeps nothing before the first retry and
        ``backoff_factor_s * 2**(i-1)`` plus up to ``backoff_jitter_s`` before retry i >= 2
        (``urllib3.util.Retry.get_backoff_time``). Retry-After headers are not followed (`apply_deadline`)."""
        sleeps_s = sum(
            self.backoff_factor_s * 2 ** (i - 1) + self.backoff_jitter_s for i in range(2, self.max_retries + 1)
        )
        return (self.max_retries + 1) * 2 * self.timeout_s + sleeps_s

    def env(self) -> dict[str, str]:
        """As MLflow's environment variables."""
        return {
            "MLFLOW_HTTP_REQUEST_MAX_RETRIES": str(self.max_retries),
            "MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR": str(self.backoff_factor_s),
            "MLFLOW_HTTP_REQUEST_BACKOFF_JITTER": f"{self.backoff_jitter_s:g}",
            "MLFLOW_HTTP_REQUEST_TIMEOUT": str(self.timeout_s),
            # a Retry-After header is slept in full, however long (urllib3's Retry.sleep_for_retry)
            "MLFLOW_HTTP_RESPECT_RETRY_AFTER_HEADER": "false",
        }


def http_retries(deadline_s: float) -> HttpRetries:
    """The most retries (3 at most) whose `HttpRetries.worst_case_s` fits ``deadline_s`` with a timeout of
    `MIN_REQUEST_TIMEOUT_S` or more, the timeout as long as fits; else one attempt, half the deadline each wait.
    60 s: 3 retries, 6 s timeout, 4 x 2 x 6 s + (2 + 1) s + (4 + 1) s = 56 s."""
    for retries in (3, 2, 1):
        knobs = HttpRetries(retries, BACKOFF_FACTOR_S, BACKOFF_JITTER_S, 0)
        timeout_s = int((deadline_s - knobs.worst_case_s()) // (2 * (retries + 1)))
        if timeout_s >= MIN_REQUEST_TIMEOUT_S:
            return HttpRetries(retries, BACKOFF_FACTOR_S, BACKOFF_JITTER_S, timeout_s)
    return HttpRetries(0, BACKOFF_FACTOR_S, BACKOFF_JITTER_S, max(1, int(deadline_s // 2)))


def is_server(uri: str) -> bool:
    """An MLflow tracking server's URI (http, https), not a database or a folder."""
    return uri.lower().startswith(("http://", "https://"))


def apply_deadline(uri: str) -> None:
    """For a tracking server: MLflow's HTTP retry variables that are not set already, fitted to
    `tracking_deadline_s`. Set in ``os.environ``: MLflow reads them at every request, and worker
    processes started from here inherit them. A variable the user set stays (and may break the deadline)."""
    if not is_server(uri):
        return
    for name, value in http_retries(tracking_deadline_s()).env().items():
        os.environ.setdefault(name, value)


def client(uri: str) -> MlflowClient:
    """An `MlflowClient` of ``uri`` whose HTTP calls end within the deadline (`apply_deadline`): every client
    outside a run's own tracker (study embeddings, tuning bookkeeping) is made here."""
    apply_deadline(uri)
    return MlflowClient(tracking_uri=uri)


_T = TypeVar("_T")
RETRIED_STATUS = frozenset({408, 429})


def _server_failed(e: BaseException) -> bool:
    """The server, or the way to it, failed (no answer, 5xx, 408, 429), rather than refused a request (4xx)."""
    if isinstance(e, MlflowException):  # MLflow wraps a transport failure as INTERNAL_ERROR (500)
        status = e.get_http_status_code()
    elif isinstance(e, requests.HTTPError) and e.response is not None:  # artifact uploads
        status = e.response.status_code
    else:
        return isinstance(e, (requests.RequestException, OSError))
    return status >= 500 or status in RETRIED_STATUS


def call_store(uri: str, fn: Callable[..., _T], *args: Any, **kwargs: Any) -> _T:
    """``fn(*args, **kwargs)``, a call to the store at ``uri``. A tracking server that fails it after MLflow's
    retries (bounded by `apply_deadline`) raises `TrackingError` naming the server and ``fn``."""
    start = time.monotonic()
    try:
        return fn(*args, **kwargs)
    except Exception as e:
        if not (is_server(uri) and _server_failed(e)):
            raise
        raise TrackingError(
            f"tracking server {uri} failed on {getattr(fn, '__name__', 'a call')} after"
            f" {time.monotonic() - start:.1f} s: {_failure(e)}; rerun the same command once it answers:"
            " the run resumes from its last checkpoint"
        ) from e


def _failure(e: BaseException) -> str:
    """The gist of MLflow's message: urllib3's cause of giving up (``ResponseError('too many 503 error
    responses')``, a refused connection) rather than the URL it repeats three times, else its first line."""
    text = str(e).strip()
    first = text.splitlines()[0] if text else type(e).__name__
    _, sep, cause = first.partition("(Caused by ")
    return (cause.removesuffix(")") if sep else first)[:500]


def default_tracking_uri() -> str:
    """``--tracking-uri`` falls back to MLflow's own variable, then a local SQLite store in the cwd."""
    return os.environ.get("MLFLOW_TRACKING_URI") or f"sqlite:///{Path.cwd() / 'mlflow.db'}"


DATABASE_SCHEMES = ("sqlite", "postgresql", "mysql", "mssql")
"""SQLAlchemy stores MLflow opens (``mysql+pymysql://`` and other ``+driver`` forms included)."""
URI_HINT = "use sqlite:///path/mlflow.db or http://host:port"


def check_uri(uri: str) -> None:
    """Refuse, in one line, a tracking URI MLflow cannot open, before anything is built or imported
    (without it ``foo://bar`` printed MLflow's traceback and exited 1; ``sqlite:/x`` and ``http://``
    with no host failed deep inside SQLAlchemy or urllib). Syntax only: `check_reachable` probes."""
    scheme, sep, rest = uri.partition(":")
    if not sep or not scheme:
        raise TrackingError(f"tracking URI {uri!r} has no scheme; {URI_HINT}")
    scheme = scheme.lower()
    if scheme.split("+")[0] in DATABASE_SCHEMES:
        if not rest.startswith("//"):
            raise TrackingError(f"malformed tracking URI {uri!r}: a database URI starts {scheme}://; {URI_HINT}")
        if scheme == "sqlite" and not rest.removeprefix("///").partition("?")[0]:
            raise TrackingError(f"malformed tracking URI {uri!r}: no database file after sqlite:///; {URI_HINT}")
        if scheme == "sqlite" and not rest.startswith("///"):
            raise TrackingError(f"malformed tracking URI {uri!r}: a SQLite file is sqlite:///path; {URI_HINT}")
    elif scheme in ("http", "https"):
        try:
            host = urllib.parse.urlsplit(uri).hostname
        except ValueError as e:  # e.g. an unclosed [ of an IPv6 host, a non-numeric port
            raise TrackingError(f"malformed tracking URI {uri!r}: {e}; {URI_HINT}") from None
        if not host:
            raise TrackingError(f"malformed tracking URI {uri!r}: no host; {URI_HINT}")
    elif scheme not in ("file", "databricks"):  # the other stores MLflow registers itself
        raise TrackingError(f"unsupported tracking URI scheme {scheme!r} in {uri!r}; {URI_HINT}")


def check_reachable(uri: str, timeout_s: float = 5.0) -> None:
    """Fail fast with one clear line instead of MLflow's long retry loops (minutes for a server that
    answers 503, or for a SQLite store in a read-only folder). The URI's syntax first."""
    check_uri(uri)
    if uri.startswith(("http://", "https://")):
        base = uri.rstrip("/")
        _probe(f"{base}/health", uri, "/health", timeout_s)
        # /health can answer while the API behind it fails (e.g. 503 from a proxy or a broken backend)
        _probe(f"{base}/api/2.0/mlflow/experiments/search?max_results=1", uri, "its REST API", timeout_s)
    elif uri.startswith("sqlite:///"):
        _check_sqlite_writable(sqlite_path(uri))


def _probe(url: str, uri: str, what: str, timeout_s: float) -> None:
    try:
        with urllib.request.urlopen(url, timeout=timeout_s) as r:
            status = r.status
    except urllib.error.HTTPError as e:
        status = e.code
    except (urllib.error.URLError, OSError) as e:
        reason = getattr(e, "reason", e)
        raise TrackingError(f"cannot reach MLflow tracking server at {uri}: {reason}") from None
    if status != 200:
        raise TrackingError(f"MLflow tracking server at {uri} answered HTTP {status} on {what}")


def sqlite_path(uri: str) -> Path:
    """The database file of a ``sqlite:///`` URI (query string dropped)."""
    return Path(uri.removeprefix("sqlite:///").partition("?")[0])


def _check_sqlite_writable(path: Path) -> None:
    """SQLite writes its journal beside the database: the folder and the file must both be writable."""
    parent = path.parent
    if not parent.is_dir():
        raise TrackingError(f"folder of the SQLite tracking store does not exist: {parent}")
    try:
        tempfile.TemporaryFile(dir=parent).close()
    except OSError as e:
        raise TrackingError(f"folder of the SQLite tracking store is not writable: {parent} ({e.strerror})") from None
    if path.exists():
        try:
            open(path, "r+b").close()  # noqa: SIM115 - opened for the permission check only
        except OSError as e:
            raise TrackingError(f"SQLite tracking store {path} is not writable ({e.strerror})") from None


def _artifact_location(uri: str, experiment: str) -> str | None:
    """Keep a SQLite store's artifacts beside it (MLflow's default is ./mlruns of whatever the cwd is)."""
    if not uri.startswith("sqlite:///"):
        return None  # a tracking server chooses its own artifact store
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in experiment)
    # resolved: a relative store (sqlite:///mlflow.db, as the README writes it) has no file URI
    return (sqlite_path(uri).parent.resolve() / "mlartifacts" / safe).as_uri()


def source_name() -> str:
    """What MLflow shows as a run's Source (tag ``mlflow.source.name``): the harness command that made
    it ("harness run", "harness study tsne", "harness tune"), else the script's name (e.g. "pytest")."""
    if os.environ.get(SOURCE_ENV):
        return os.environ[SOURCE_ENV]
    script = Path(sys.argv[0] if sys.argv and sys.argv[0] else "python")
    return script.parent.name if script.name == "__main__.py" else script.name  # python -m pkg: the package


def user_name() -> str:
    """MLflow's Created-by (tag ``mlflow.user``)."""
    try:
        return getpass.getuser()
    except (KeyError, OSError):  # a container user with no passwd entry and no $USER
        return "unknown"


def provenance_tags() -> dict[str, str]:
    """The tags MLflow's UI reads for Source, Created by and the git commit; ``MlflowClient.create_run``
    sets none of them (only ``mlflow.start_run`` does), so every run the harness creates carries these."""
    tags = {"mlflow.source.name": source_name(), "mlflow.source.type": "LOCAL", "mlflow.user": user_name()}
    if (sha := git_sha()) != "unknown":
        tags["mlflow.source.git.commit"] = sha
    return tags


def create_run(client: MlflowClient, experiment_id: str, name: str, tags: Mapping[str, str]) -> str:
    """A new run of ``experiment_id`` named ``name``, carrying `provenance_tags` and then ``tags``
    (which win on a clash); its id. Harness runs, tuning studies and trials and study report runs
    are created here, so none lacks MLflow's Source or Created by."""
    return str(client.create_run(experiment_id, run_name=name, tags={**provenance_tags(), **tags}).info.run_id)


EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
EXPERIMENT_TAGS = {EXPERIMENT_KIND_TAG: "custom_model_development"}
"""Set on every experiment the harness creates: the kind MLflow 3 records for a training experiment. MLflow
3.18's UI does not pick its view from it: the view is a per-browser switch ("GenAI" / "Model training" in the
sidebar, or ``?workflowType=machine_learning`` in the URL, as README.md's link has)."""
STORE_LOCK_TIMEOUT_S = 120.0
"""Longest wait for another process creating the same new SQLite store (its migrations take ~2 s)."""
END_REASON_TAG = "harness.end_reason"
"""Why the harness ended a run other than FINISHED (killed, stale, unusable checkpoint)."""
INTERRUPTED_TAG = "harness.last_interruption"
"""A resumed run's former `END_REASON_TAG`."""


def open_experiment(uri: str, experiment: str) -> tuple[MlflowClient, str]:
    """A client and the id of ``experiment``, created if missing; safe against concurrent creators.

    Two processes creating one new SQLite store crash in MLflow's Alembic migrations ("Online
    migration expected to match one row", "duplicate column name"), so a SQLite store is first
    opened under a file lock beside it; two creators of one new experiment race in
    ``create_experiment`` (IntegrityError / RESOURCE_ALREADY_EXISTS), so a failed create is
    followed by a get (create-or-get with retry).
    """
    check_reachable(uri)
    apply_deadline(uri)
    if not uri.startswith("sqlite:///"):
        client = MlflowClient(tracking_uri=uri)
        return client, _create_or_get(client, uri, experiment)
    db = sqlite_path(uri)
    lock = FileLock(db.with_name(db.name + ".lock"))
    try:
        lock.acquire(STORE_LOCK_TIMEOUT_S)
    except LockBusy as e:
        raise TrackingError(f"SQLite tracking store {db} stayed locked by {e.holder} while being created") from None
    try:
        client = MlflowClient(tracking_uri=uri)  # opens the store, migrating a new one
        return client, _create_or_get(client, uri, experiment)
    finally:
        lock.release()


def metric_history(uri: str, run_id: str, key: str) -> list[tuple[int, float]]:
    """A finished run's (step, value) of metric ``key`` in step order (empty where it was never logged)."""
    apply_deadline(uri)
    history = call_store(uri, MlflowClient(tracking_uri=uri).get_metric_history, run_id, key)
    return sorted((m.step, m.value) for m in history)


def _create_or_get(client: MlflowClient, uri: str, experiment: str, attempts: int = 5) -> str:
    for attempt in range(attempts):
        exp = call_store(uri, client.get_experiment_by_name, experiment)
        if exp is not None:
            return exp.experiment_id
        try:
            return call_store(
                uri,
                client.create_experiment,
                experiment,
                artifact_location=_artifact_location(uri, experiment),
                tags=EXPERIMENT_TAGS,
            )
        except TrackingError:
            raise  # the server failed: another try would wait another deadline
        except Exception:  # noqa: BLE001 - a concurrent creator won (MLflow's error type depends on the store)
            if attempt == attempts - 1:
                raise
            time.sleep(0.1 * (attempt + 1))
    raise AssertionError("unreachable")


REPORT_EXPERIMENT_SUFFIX = "-reports"
REPORT_EXPERIMENT_TAG = "harness.report_experiment"
"""Tag of a study's experiment: the name of the experiment holding its report runs."""
BENCHMARK_EXPERIMENT_TAG = "harness.benchmark_experiment"
"""Tag of a report experiment: the experiment whose runs its reports render."""
DESCRIPTION_TAG = "mlflow.note.content"
"""What MLflow's UI shows as an experiment's (or a run's) description."""


def report_experiment_name(experiment: str) -> str:
    """Where the report runs of a study in ``experiment`` live: ``paper-table-ml1-reports``."""
    return experiment + REPORT_EXPERIMENT_SUFFIX


def open_report_experiment(uri: str, experiment: str) -> tuple[MlflowClient, str]:
    """A client and the id of ``report_experiment_name(experiment)``, created if missing (artifacts
    beside a SQLite store, as `open_experiment`), the two experiments tagged with each other's name.

    A sibling experiment, not the study's own: MLflow's UI, grouping runs by a tag (``method``),
    puts every run without that tag into one "Unassigned" group whose runs it charts one by one
    (MLflow 3.18's group-row utilities, ``isRemainingRunsGroup``; mlflow/mlflow#21129), so a report
    run there is an entry of every grouped chart. No tag or metric of a run keeps it out
    of a grouping; another experiment does. It stays findable: it sorts next to the study's
    experiment in the UI's list, and the study's experiment says where it is, in its description
    (unless it has one already) and in tag `REPORT_EXPERIMENT_TAG`.
    """
    client, benchmark_id = open_experiment(uri, experiment)
    name = report_experiment_name(experiment)
    report_id = _create_or_get(client, uri, name)
    benchmark = call_store(uri, client.get_experiment, benchmark_id)
    call_store(uri, client.set_experiment_tag, benchmark_id, REPORT_EXPERIMENT_TAG, name)
    if not benchmark.tags.get(DESCRIPTION_TAG):  # a user's description stays
        call_store(
            uri,
            client.set_experiment_tag,
            benchmark_id,
            DESCRIPTION_TAG,
            f"Runs of `harness study` (tag kind=run). The tables and figures rendered from them are the "
            f"report runs of experiment `{name}`.",
        )
    call_store(uri, client.set_experiment_tag, report_id, BENCHMARK_EXPERIMENT_TAG, experiment)
    call_store(
        uri,
        client.set_experiment_tag,
        report_id,
        DESCRIPTION_TAG,
        f"Report runs (tag kind=report) of experiment `{experiment}`: the tables and figures of a study, "
        "one run per study selection, a record per render in renders/render-N.json.",
    )
    return client, report_id


SYSTEM_METRICS_INTERVAL_S = 10.0
"""Seconds between system-metric samples (MLflow's ``$MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL`` overrides it)."""
SYSTEM_METRICS_SAMPLES = 1
"""Samples averaged into one logged point (a point every 10 s; ``$MLFLOW_SYSTEM_METRICS_SAMPLES_BEFORE_LOGGING``)."""
SYSTEM_METRICS_TAG = "harness.system_metrics"
SYSTEM_PREFIX = "system/"


def system_metrics_enabled() -> bool:
    """System metrics (``system/*``: CPU, memory, disk, network; GPU where pynvml is installed) are on
    unless ``$MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING`` is set false (MLflow's own switch, whose unset
    default, off, only applies to ``mlflow.start_run``, which the harness does not use)."""
    from mlflow.environment_variables import MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING as switch

    return bool(switch.get()) if switch.defined else True


class Tracker:
    """The MLflow side of one run. Every store call goes through `call_store`: a tracking server that fails
    one raises `TrackingError` within the deadline (`apply_deadline`)."""

    def __init__(self, uri: str, experiment: str) -> None:
        self.uri = uri
        self.experiment_name = experiment
        self.client, self.experiment_id = open_experiment(uri, experiment)
        self.run_id: str | None = None
        self._logged_until = -1
        self._monitor: Any = None

    def _call(self, fn: Callable[..., _T], *args: Any, **kwargs: Any) -> _T:
        return call_store(self.uri, fn, *args, **kwargs)

    def _start_system_metrics(self, resumed: bool) -> None:
        """MLflow's `SystemMetricsMonitor` for this run (its thread stops when the run ends or
        `_stop_system_metrics` runs); a run shorter than one logging period logs no point."""
        if not system_metrics_enabled():
            self.set_tags({SYSTEM_METRICS_TAG: "off ($MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING=false)"})
            return
        from mlflow.system_metrics.system_metrics_monitor import SystemMetricsMonitor

        self._monitor = SystemMetricsMonitor(
            self.run_id,
            sampling_interval=SYSTEM_METRICS_INTERVAL_S,
            samples_before_logging=SYSTEM_METRICS_SAMPLES,
            resume_logging=resumed,
            tracking_uri=self.uri,
        )
        every = self._monitor.sampling_interval * self._monitor.samples_before_logging
        self.set_tags({SYSTEM_METRICS_TAG: f"on (a point every {every:g} s)"})
        self._monitor.start()

    def _stop_system_metrics(self) -> None:
        if self._monitor is not None:
            self._monitor.finish()  # before the run ends: its last points land while it is RUNNING
            self._monitor = None

    def find_finished(self, config_hash: str) -> str | None:
        """The id of a FINISHED run with this config hash, if any."""
        runs = self.find_runs(config_hash, "FINISHED", max_results=1)
        return runs[0].info.run_id if runs else None

    def find_runs(self, config_hash: str, status: str, max_results: int = 100) -> list[Any]:
        """Runs of this experiment with this config hash and status, oldest first."""
        return list(
            self._call(
                self.client.search_runs,
                [self.experiment_id],
                f"tags.config_hash = '{config_hash}' and attributes.status = '{status}'",
                max_results=max_results,
                order_by=["attributes.start_time ASC"],
            )
        )

    def start(self, name: str, tags: Mapping[str, str], params: Mapping[str, str]) -> str:
        self.run_id = self._call(create_run, self.client, self.experiment_id, name, tags)
        items = [Param(k, v[:6000]) for k, v in sorted(params.items())]
        for i in range(0, len(items), MAX_PARAMS):
            self._call(self.client.log_batch, self.run_id, params=items[i : i + MAX_PARAMS])
        self._start_system_metrics(resumed=False)
        return self.run_id

    def resume(self, run_id: str) -> None:
        """Reattach to ``run_id``; metrics at steps already logged are skipped (they would be duplicates)."""
        run = self._call(self.client.get_run, run_id)
        self.run_id = run_id
        self._call(self.client.update_run, run_id, status="RUNNING")
        if END_REASON_TAG in run.data.tags:  # it runs again: keep why it stopped, under another name
            self._call(self.client.set_tag, run_id, INTERRUPTED_TAG, run.data.tags[END_REASON_TAG])
            self._call(self.client.delete_tag, run_id, END_REASON_TAG)
        # system/* metrics count their own steps (0, 1, ...), not env steps
        keys = [key for key in run.data.metrics if not key.startswith(SYSTEM_PREFIX)]
        steps = [m.step for key in keys for m in self._call(self.client.get_metric_history, run_id, key)]
        self._logged_until = max(steps, default=-1)
        self._start_system_metrics(resumed=True)

    def log_metrics(self, metrics: dict[str, float], step: int) -> None:
        if step <= self._logged_until:
            return
        now = int(time.time() * 1000)
        items = [Metric(k, float(v), now, step) for k, v in sorted(metrics.items())]
        for i in range(0, len(items), MAX_BATCH):
            self._call(self.client.log_batch, self.run_id, metrics=items[i : i + MAX_BATCH])
        self._logged_until = step

    def set_tags(self, tags: Mapping[str, str]) -> None:
        self._call(self.client.log_batch, self.run_id, tags=[RunTag(k, v) for k, v in tags.items()])

    def log_artifact(self, path: Path, artifact_path: str | None = None) -> None:
        self._call(self.client.log_artifact, self.run_id, str(path), artifact_path)

    def log_dict(self, data: Any, name: str) -> None:
        self._call(self.client.log_dict, self.run_id, data, name)

    def finish(self, status: str = "FINISHED") -> None:
        self._stop_system_metrics()
        self._call(self.client.set_terminated, self.run_id, status=status)

    def end(self, run_id: str, status: str, reason: str) -> None:
        """End ``run_id`` as ``status`` (KILLED, FAILED) with the reason in tag `END_REASON_TAG`."""
        if run_id == self.run_id:
            self._stop_system_metrics()
        self._call(self.client.set_tag, run_id, END_REASON_TAG, reason[:5000])
        self._call(self.client.set_terminated, run_id, status=status)

    def run_info(self, run_id: str) -> tuple[str, str] | None:
        """(status, experiment id) of ``run_id``; None if this store has no such (live) run."""
        try:
            run = self._call(self.client.get_run, run_id)
        except TrackingError:
            raise  # a failing server is no answer: taken for a deleted run, it would start the run over
        except Exception:  # noqa: BLE001 - MLflow raises its own exception types per store
            return None
        if run.info.lifecycle_stage != "active":
            return None  # deleted: as good as missing
        return run.info.status, run.info.experiment_id
