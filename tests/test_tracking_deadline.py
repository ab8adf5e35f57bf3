"""A tracking server that fails mid-run: every call to it ends within ``$HARNESS_TRACKING_DEADLINE_S``, the run
stops with one line and exit 2, unmarked, and the same command resumes it once the server is back.

The end-to-end test puts a real ``mlflow server`` behind a proxy that can answer 503 to everything but the
``/health`` and experiments-search probes of `harness.store.tracking.check_reachable` (a load balancer in front of a
failing backend)."""

from __future__ import annotations

import http.client
import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest
import requests
from mlflow.exceptions import MlflowException
from mlflow.protos.databricks_pb2 import (
    INVALID_PARAMETER_VALUE,
    REQUEST_LIMIT_EXCEEDED,
    RESOURCE_DOES_NOT_EXIST,
    TEMPORARILY_UNAVAILABLE,
)
from mlflow.tracking import MlflowClient

from harness.store.tracking import (
    DEADLINE_ENV,
    DEFAULT_DEADLINE_S,
    HttpRetries,
    Tracker,
    TrackingError,
    apply_deadline,
    call_store,
    http_retries,
    tracking_deadline_s,
)

REPO = Path(__file__).resolve().parents[1]
HTTP_ENV = list(HttpRetries(0, 0, 0.0, 1).env())
"""MLflow's variables that `apply_deadline` sets."""
SPARED = ("/health", "/api/2.0/mlflow/experiments/search")
"""What the switched proxy still answers: `check_reachable`'s probes."""
HOP_BY_HOP = {"connection", "keep-alive", "transfer-encoding", "content-length", "server", "date"}


@pytest.fixture
def no_http_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """None of MLflow's HTTP retry variables nor the deadline set, and whatever `apply_deadline` sets undone."""
    for name in [*HTTP_ENV, DEADLINE_ENV]:
        monkeypatch.setenv(name, "")  # recorded, so that undo removes what the test sets
        monkeypatch.delenv(name)


# ---- the deadline's arithmetic ------------------------------------------------------------------------


def test_worst_case_counts_two_waits_per_attempt_and_backoff_from_the_second_retry() -> None:
    # 4 attempts x (6 s to connect + 6 s for the answer) + sleeps 0, 1*2+1, 1*4+1
    assert HttpRetries(3, 1, 1.0, 6).worst_case_s() == 4 * 12 + 3 + 5
    assert HttpRetries(0, 1, 1.0, 6).worst_case_s() == 12


def test_default_deadline_gives_three_retries_within_sixty_seconds() -> None:
    knobs = http_retries(DEFAULT_DEADLINE_S)
    assert (knobs.max_retries, knobs.backoff_factor_s, knobs.timeout_s) == (3, 1, 6)
    assert knobs.worst_case_s() == 56 <= DEFAULT_DEADLINE_S


@pytest.mark.parametrize("deadline_s", [2, 2.5, 5, 9.9, 10, 20, 30, 45, 60, 61, 300, 3600])
def test_every_deadline_bounds_mlflow_s_worst_case(deadline_s: float) -> None:
    knobs = http_retries(deadline_s)
    assert knobs.worst_case_s() <= deadline_s
    assert knobs.timeout_s >= 1 and 0 <= knobs.max_retries <= 3


def test_deadline_sets_only_unset_variables_and_only_for_a_server(
    no_http_env: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    apply_deadline("sqlite:///x.db")
    assert not any(os.environ.get(name) for name in HTTP_ENV)
    monkeypatch.setenv(DEADLINE_ENV, "20")
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_TIMEOUT", "300")  # the user's own choice stays
    apply_deadline("http://127.0.0.1:5000")
    assert os.environ["MLFLOW_HTTP_REQUEST_TIMEOUT"] == "300"
    assert os.environ["MLFLOW_HTTP_REQUEST_MAX_RETRIES"] == "1"
    assert os.environ["MLFLOW_HTTP_RESPECT_RETRY_AFTER_HEADER"] == "false"


@pytest.mark.parametrize("raw", ["soon", "1", "-5", "nan", "inf"])
def test_bad_deadline_is_refused_naming_the_variable(monkeypatch: pytest.MonkeyPatch, raw: str) -> None:
    monkeypatch.setenv(DEADLINE_ENV, raw)
    with pytest.raises(TrackingError, match=rf"\$HARNESS_TRACKING_DEADLINE_S must be .* got '{raw}'"):
        tracking_deadline_s()


@pytest.mark.parametrize(
    ("error", "server_failed"),
    [
        (MlflowException("no answer"), True),  # how MLflow wraps a refused connection or exhausted retries
        (MlflowException("busy", error_code=TEMPORARILY_UNAVAILABLE), True),
        (MlflowException("slow down", error_code=REQUEST_LIMIT_EXCEEDED), True),
        (requests.ConnectionError("reset"), True),
        (MlflowException("no such run", error_code=RESOURCE_DOES_NOT_EXIST), False),
        (MlflowException("bad value", error_code=INVALID_PARAMETER_VALUE), False),
        (ValueError("a bug here"), False),
    ],
)
def test_only_a_failing_server_becomes_a_tracking_error(error: Exception, server_failed: bool) -> None:
    def call() -> None:
        raise error

    with pytest.raises(TrackingError if server_failed else type(error)):
        call_store("http://127.0.0.1:5000", call)
    with pytest.raises(type(error)):  # a database store's errors stay MLflow's
        call_store("sqlite:///mlflow.db", call)


def test_server_gone_is_a_tracking_error_naming_the_call_and_the_refused_connection(
    no_http_env: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(DEADLINE_ENV, "20")
    uri = f"http://127.0.0.1:{_free_port()}"  # nothing listens there
    apply_deadline(uri)
    with pytest.raises(TrackingError) as failed:
        call_store(uri, MlflowClient(uri).get_run, "0123abcd")
    message = str(failed.value)
    assert message.startswith(f"tracking server {uri} failed on get_run after ") and "Connection refused" in message
    assert "rerun the same command" in message and message.count(uri) == 1, message  # not MLflow's URL thrice


class _ProbesOnly(BaseHTTPRequestHandler):
    """200 on `check_reachable`'s probes, 503 on everything else (the server of the measured 100 s hang)."""

    calls: Counter[str] = Counter()

    def do_GET(self) -> None:
        path = self.path.partition("?")[0]
        spared = path.startswith(SPARED)
        if not spared:
            type(self).calls[path] += 1
        body = b'{"experiments": []}' if spared else b"Service Unavailable"
        self.send_response(200 if spared else 503)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    do_POST = do_GET

    def log_message(self, *args: object) -> None:
        pass


@pytest.mark.timeout(60)
def test_server_failing_after_its_probes_is_a_tracking_error_after_bounded_retries(
    no_http_env: None, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(DEADLINE_ENV, "20")  # 1 retry, no sleep before it
    _ProbesOnly.calls = Counter()
    server = ThreadingHTTPServer(("127.0.0.1", 0), _ProbesOnly)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    uri = f"http://127.0.0.1:{server.server_address[1]}"
    start = time.monotonic()
    try:
        with pytest.raises(TrackingError) as failed:
            Tracker(uri, "metacard-bench")
    finally:
        server.shutdown()
    assert time.monotonic() - start < 20
    assert str(failed.value).startswith(f"tracking server {uri} failed on get_experiment_by_name after ")
    assert "503" in str(failed.value) and "rerun the same command" in str(failed.value)
    assert _ProbesOnly.calls == {"/api/2.0/mlflow/experiments/get-by-name": 2}  # the attempt and its 1 retry


# ---- a real server that fails mid-run, then comes back ----------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def mlflow_server(tmp_path: Path, _mlflow_template: Path) -> Iterator[str]:
    """A real MLflow tracking server on loopback (SQLite backend, proxied artifacts); its URI."""
    shutil.copy(_mlflow_template, tmp_path / "server.db")  # migrated already
    port = _free_port()
    cmd = [
        str(Path(sys.executable).parent / "mlflow"),
        "server",
        "--backend-store-uri",
        f"sqlite:///{tmp_path / 'server.db'}",
        "--artifacts-destination",
        str(tmp_path / "artifacts"),
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--workers",
        "1",
    ]
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
    log = (tmp_path / "server.log").open("wb")
    proc = subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    uri = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 90
        while True:
            try:
                conn = http.client.HTTPConnection("127.0.0.1", port, timeout=2)
                conn.request("GET", "/health")
                if conn.getresponse().status == 200:
                    break
            except OSError:
                pass
            assert proc.poll() is None, (tmp_path / "server.log").read_text()
            assert time.monotonic() < deadline, "mlflow server did not answer /health"
            time.sleep(0.2)
        yield uri
    finally:
        os.killpg(proc.pid, 15)  # the server and its worker processes
        proc.wait(30)
        log.close()


class _Switch(ThreadingHTTPServer):
    """Forwards to ``upstream``; once ``broken`` is set, answers 503 to all but `SPARED`. With
    ``break_on_iteration`` N it sets ``broken`` itself on the ``log_batch`` of iteration N's metrics (after
    forwarding those of iterations 1 to N-1), so that one fails to log."""

    daemon_threads = True

    def __init__(self, upstream_port: int) -> None:
        super().__init__(("127.0.0.1", 0), _Forward)
        self.upstream_port = upstream_port
        self.broken = threading.Event()
        self.break_on_iteration = 0
        self.iterations_seen = 0
        self.broken_at = 0.0
        self.refused: Counter[str] = Counter()
        self.lock = threading.Lock()

    @property
    def uri(self) -> str:
        return f"http://127.0.0.1:{self.server_address[1]}"


class _Forward(BaseHTTPRequestHandler):
    server: _Switch

    def _body(self) -> bytes:
        if self.headers.get("Transfer-Encoding", "").lower() == "chunked":
            chunks = []
            while size := int(self.rfile.readline().split(b";")[0], 16):
                chunks.append(self.rfile.read(size))
                self.rfile.readline()
            self.rfile.readline()
            return b"".join(chunks)
        return self.rfile.read(int(self.headers.get("Content-Length") or 0))

    def _reply(self, status: int, headers: list[tuple[str, str]], body: bytes) -> None:
        self.send_response(status)
        for k, v in headers:
            if k.lower() not in HOP_BY_HOP:
                self.send_header(k, v)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def _forward(self) -> None:
        switch, body = self.server, self._body()
        path = self.path.partition("?")[0]
        if switch.break_on_iteration and path.endswith("/runs/log-batch") and b"progress/iteration" in body:
            with switch.lock:
                switch.iterations_seen += 1
                if switch.iterations_seen == switch.break_on_iteration and not switch.broken.is_set():
                    switch.broken_at = time.monotonic()
                    switch.broken.set()
        if switch.broken.is_set() and not path.startswith(SPARED):
            with switch.lock:
                switch.refused[path] += 1
            self._reply(503, [("Content-Type", "text/plain")], b"Service Unavailable")
            return
        upstream = http.client.HTTPConnection("127.0.0.1", switch.upstream_port, timeout=60)
        headers = {k: v for k, v in self.headers.items() if k.lower() not in HOP_BY_HOP}
        headers["Host"] = f"127.0.0.1:{switch.upstream_port}"  # the server's own allowed host
        upstream.request(self.command, self.path, body=body, headers=headers)
        answer = upstream.getresponse()
        data = answer.read()
        upstream.close()
        self._reply(answer.status, answer.getheaders(), data)

    do_GET = do_POST = do_PUT = do_PATCH = do_DELETE = _forward

    def log_message(self, *args: object) -> None:
        pass


@pytest.fixture
def switch(mlflow_server: str) -> Iterator[_Switch]:
    proxy = _Switch(int(mlflow_server.rsplit(":", 1)[1]))
    threading.Thread(target=proxy.serve_forever, daemon=True).start()
    try:
        yield proxy
    finally:
        proxy.shutdown()
        proxy.server_close()


def _harness_run(proxy_uri: str, cwd: Path) -> tuple[subprocess.CompletedProcess[str], float]:
    cmd = [sys.executable, "-m", "harness.cli", "run", "--method", "sac", "--env", "point-robot"]
    cmd += ["--budget", "smoke", "--set", "schedule.num_iterations=4", "--tracking-uri", proxy_uri]
    env = {k: v for k, v in os.environ.items() if k not in HTTP_ENV}
    env.update({"PYTHONPATH": str(REPO), DEADLINE_ENV: "20", "MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING": "false"})
    done = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=240)
    return done, time.monotonic()


@pytest.mark.timeout(300)  # ~70 s on 2 busy cores: ~25 s of it the server's start
def test_server_failing_mid_run_exits_2_in_one_line_and_the_same_command_finishes_the_run(
    mlflow_server: str, switch: _Switch, tmp_path: Path
) -> None:
    switch.break_on_iteration = 2  # iteration 1 logged and checkpointed; iteration 2's metrics fail to log
    failed, ended = _harness_run(switch.uri, tmp_path)
    assert switch.broken.is_set(), failed.stderr
    errors = [line for line in failed.stderr.splitlines() if line.startswith("harness: error:")]
    assert failed.returncode == 2, failed.stderr
    assert len(errors) == 1 and "Traceback" not in failed.stderr, failed.stderr
    assert errors[0].startswith(f"harness: error: tracking server {switch.uri} failed on log_batch after "), errors
    assert "failed with error code 503" in errors[0] and "rerun the same command" in errors[0], errors
    assert ended - switch.broken_at < 40, errors  # the deadline is 20 s; MLflow's own retries took minutes
    # 20 s: 1 retry, so the log_batch was sent twice and nothing was sent after it (no FAILED, no KILLED)
    assert switch.refused == {"/api/2.0/mlflow/runs/log-batch": 2}, switch.refused

    client = MlflowClient(mlflow_server)
    experiment = client.get_experiment_by_name("metacard-bench")
    [run] = client.search_runs([experiment.experiment_id])
    assert run.info.status == "RUNNING"  # not marked: a dead server cannot be told; no FINISHED

    switch.break_on_iteration = 0
    switch.broken.clear()
    resumed, _ = _harness_run(switch.uri, tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    assert f"finished: MLflow run {run.info.run_id}" in resumed.stdout
    [again] = client.search_runs([experiment.experiment_id])
    assert (again.info.run_id, again.info.status) == (run.info.run_id, "FINISHED")
    for key in again.data.metrics:
        steps = [m.step for m in client.get_metric_history(run.info.run_id, key)]
        assert len(steps) == len(set(steps)), (key, steps)
    progress = sorted((m.step, m.value) for m in client.get_metric_history(run.info.run_id, "progress/iteration"))
    assert [v for _, v in progress] == [1, 2, 3, 4]
    returns = sorted(m.step for m in client.get_metric_history(run.info.run_id, "eval/test/return"))
    assert returns == [s for s, _ in progress]


def test_every_client_the_studies_make_carries_the_deadline(no_http_env: None, monkeypatch: pytest.MonkeyPatch) -> None:
    from harness.store.tracking import client

    monkeypatch.setenv(DEADLINE_ENV, "20")
    made = client("http://127.0.0.1:5000")
    assert made.tracking_uri == "http://127.0.0.1:5000"
    assert os.environ["MLFLOW_HTTP_REQUEST_MAX_RETRIES"] == "1"  # the retries `apply_deadline` fits to 20 s
    source = "\n".join(p.read_text() for p in (Path(__file__).parents[1] / "harness" / "studies").rglob("*.py"))
    assert "MlflowClient(" not in source  # made through `client`, never directly
