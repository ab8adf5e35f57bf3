"""Safe under concurrency and hostile files, against real SQLite MLflow stores and real runs:
one writer per run, weights-only checkpoints checked before a resume, claimed study cells, no
orphan runs, and one line with exit 2 for every failure."""

from __future__ import annotations

import json
import os
import pickle
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest
import torch
from mlflow.tracking import MlflowClient

from harness.cli import main
from harness.config.run_config import resolve
from harness.run import CHECKPOINT_TAG, RunOptions, run
from harness.store import checkpoint
from harness.store.tracking import END_REASON_TAG, INTERRUPTED_TAG
from tests.helpers import one_line_error

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(REPO)}
SLOW_TOY = ["--set", "schedule.num_iterations=5", "--set", "schedule.num_train_steps_per_itr=150"]
EXPERIMENT = "metacard-bench"


def _argv(uri: str, ckpt: Path, *extra: str) -> list[str]:
    return [
        "run",
        "--method",
        "pearl",
        "--env",
        "point-robot",
        "--tracking-uri",
        uri,
        "--checkpoint-dir",
        str(ckpt),
        "--no-progress",
        *extra,
    ]


def _runs(uri: str, experiment: str = EXPERIMENT) -> list:
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name(experiment)
    return [] if exp is None else client.search_runs([exp.experiment_id])


def _steps_once(uri: str, run_id: str) -> dict[str, list[int]]:
    """Logged steps per metric key, asserting that no step is logged twice."""
    client = MlflowClient(uri)
    out = {}
    for key in client.get_run(run_id).data.metrics:
        steps = [m.step for m in client.get_metric_history(run_id, key)]
        assert len(steps) == len(set(steps)), (key, steps)
        out[key] = steps
    return out


def _spawn(argv: list[str]) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "harness.cli", *argv]
    return subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _wait_for_checkpoint(root: Path, proc: subprocess.Popen, timeout_s: float = 120) -> Path:
    deadline = time.time() + timeout_s
    while time.time() < deadline and proc.poll() is None:
        found = list(root.rglob(checkpoint.FILE_NAME))
        if found:
            return found[0]
        time.sleep(0.02)
    raise AssertionError(f"no checkpoint appeared (exit code {proc.poll()})")


def _config_hash(**overrides: object) -> str:
    return resolve("pearl", "point-robot", overrides=dict(overrides)).config_hash


# ---- 1. one writer per run ------------------------------------------------------------------


@pytest.mark.timeout(300)
def test_second_identical_run_refuses_and_the_first_logs_every_step_once(
    capsys: pytest.CaptureFixture[str], mlflow_uri: str, tmp_path: Path
) -> None:
    ckpt = tmp_path / "ck"
    first = _spawn(_argv(mlflow_uri, ckpt, *SLOW_TOY))
    path = _wait_for_checkpoint(ckpt, first)
    before = path.read_bytes()
    err = one_line_error(capsys, _argv(mlflow_uri, ckpt, *SLOW_TOY))
    assert f"already running (pid {first.pid}, host {socket.gethostname()})" in err
    assert first.poll() is None, "the first run must still be running when the second is refused"
    assert first.wait(timeout=240) == 0
    (only,) = _runs(mlflow_uri)
    assert only.info.status == "FINISHED"
    steps = _steps_once(mlflow_uri, only.info.run_id)
    assert len(steps["progress/iteration"]) == 5
    assert path.read_bytes() != before  # the first process went on checkpointing
    assert not [p for p in path.parent.iterdir() if p.suffix == ".tmp"]


# ---- 2. checkpoints that cannot run code ----------------------------------------------------


class _Payload:
    """Unpickling this calls os.system: what a crafted checkpoint does under ``weights_only=False``."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):  # noqa: ANN204
        return (os.system, (f"touch {self.marker}",))


def test_malicious_checkpoint_is_refused_without_running_it(
    capsys: pytest.CaptureFixture[str], mlflow_uri: str, tmp_path: Path
) -> None:
    marker = tmp_path / "pwned"
    path = tmp_path / "ck" / EXPERIMENT / _config_hash() / checkpoint.FILE_NAME
    path.parent.mkdir(parents=True)
    torch.save({"format": checkpoint.FORMAT, "meta": {}, "trainer": _Payload(marker)}, path)
    err = one_line_error(capsys, _argv(mlflow_uri, tmp_path / "ck"))
    assert err.startswith(f"harness: error: refused checkpoint {path}") and "posix.system" in err
    assert not marker.exists()
    assert _runs(mlflow_uri) == []
    # a plain pickle (torch's legacy format) is not unpickled at all
    path.write_bytes(pickle.dumps(_Payload(marker)))
    assert "not a torch zip archive" in one_line_error(capsys, _argv(mlflow_uri, tmp_path / "ck"))
    assert not marker.exists()


def test_numpy_state_round_trips_bit_for_bit_through_a_weights_only_file(tmp_path: Path) -> None:
    state = {
        "buffer": {"obs": np.random.default_rng(0).standard_normal((7, 3)).astype(np.float32), "size": 7},
        "ints": np.arange(5, dtype=np.int64),
        "flags": np.array([True, False]),
        "count": np.float64(1 / 3),
        "rng": np.random.default_rng(1).bit_generator.state,
        "nets": [torch.arange(4.0)],
    }
    meta = checkpoint.Meta("r", "h", "{}", "e", 3, 30)
    checkpoint.save(tmp_path / "c.pt", meta, state)
    raw = torch.load(tmp_path / "c.pt", weights_only=True)  # loads without any allow-listed global
    assert raw["format"] == checkpoint.FORMAT == 4
    got_meta, got = checkpoint.load(tmp_path / "c.pt")
    assert got_meta == meta
    for key in ("ints", "flags"):
        assert got[key].dtype == state[key].dtype and np.array_equal(got[key], state[key])
    assert got["buffer"]["obs"].tobytes() == state["buffer"]["obs"].tobytes() and got["buffer"]["size"] == 7
    assert type(got["count"]) is np.float64 and got["count"] == state["count"]
    assert got["rng"] == state["rng"] and torch.equal(got["nets"][0], state["nets"][0])


# ---- 3. a checkpoint is checked against the run it resumes ----------------------------------


def test_checkpoint_of_another_config_or_format_is_refused_and_nothing_changes(
    capsys: pytest.CaptureFixture[str], mlflow_uri: str, tmp_path: Path
) -> None:
    ckpt = tmp_path / "ck"
    assert main(_argv(mlflow_uri, ckpt, "--seed", "0")) == 0
    (seed0,) = _runs(mlflow_uri)
    steps0 = _steps_once(mlflow_uri, seed0.info.run_id)
    own = ckpt / EXPERIMENT / _config_hash() / checkpoint.FILE_NAME
    misplaced = ckpt / EXPERIMENT / _config_hash(seed=1) / checkpoint.FILE_NAME
    misplaced.parent.mkdir()
    shutil.copy(own, misplaced)
    capsys.readouterr()
    err = one_line_error(capsys, _argv(mlflow_uri, ckpt, "--seed", "1"))
    assert f"holds config {_config_hash()}" in err and f"not this run's config {_config_hash(seed=1)}" in err
    assert misplaced.read_bytes() == own.read_bytes()
    (still,) = _runs(mlflow_uri)  # no new run, the seed-0 run untouched
    assert (still.info.run_id, still.info.status, still.data.tags["seed"]) == (seed0.info.run_id, "FINISHED", "0")
    assert _steps_once(mlflow_uri, seed0.info.run_id) == steps0
    # a checkpoint of another format (plain containers, so it loads) names both format numbers
    torch.save({"format": 1, "run_id": seed0.info.run_id, "config": {}, "trainer": {}}, misplaced)
    err = one_line_error(capsys, _argv(mlflow_uri, ckpt, "--seed", "1"))
    assert "has format 1, this version reads format 4" in err
    # this format without its run id
    meta, state = checkpoint.load(own)
    torch.save({"format": checkpoint.FORMAT, "meta": {"config_hash": meta.config_hash}, "trainer": {}}, misplaced)
    assert "incomplete" in one_line_error(capsys, _argv(mlflow_uri, ckpt, "--seed", "1"))


def test_checkpoint_that_does_not_fit_the_code_leaves_its_run_killed_with_a_reason(
    capsys: pytest.CaptureFixture[str], mlflow_uri: str, tmp_path: Path
) -> None:
    cfg = resolve("pearl", "point-robot")

    def stop(log) -> None:  # noqa: ANN001 - IterationLog
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run(cfg, RunOptions(mlflow_uri, EXPERIMENT, tmp_path / "ck", progress=False, on_iteration=stop))
    path = tmp_path / "ck" / EXPERIMENT / cfg.config_hash / checkpoint.FILE_NAME
    meta, state = checkpoint.load(path)
    nets = state["agent"]["nets"]["policy"]
    name = next(iter(nets))
    nets[name] = torch.zeros(*nets[name].shape[:-1], nets[name].shape[-1] + 1)  # another code version's shape
    checkpoint.save(path, meta, state)
    err = one_line_error(capsys, _argv(mlflow_uri, tmp_path / "ck"))
    assert "does not fit this code version: RuntimeError" in err and "--fresh" in err
    (killed,) = _runs(mlflow_uri)
    assert killed.info.status == "KILLED"
    assert killed.data.tags[END_REASON_TAG].startswith(f"checkpoint {path} does not fit this code version")


# ---- 4. claimed cells and concurrent store creation -----------------------------------------

STUDY = """
import json, sys
from pathlib import Path
from harness.studies.executors import LocalExecutor, run_grid
from harness.studies.grid import expand
from harness.run import RunOptions

if __name__ == "__main__":  # spawned workers import this file again
    uri, ckpt, out = sys.argv[1:4]
    cells = expand(["pearl"], ["point-robot"], [0, 1], overrides={"schedule.num_train_steps_per_itr": 40})
    res = run_grid(cells, RunOptions(uri, "race", Path(ckpt), progress=False), LocalExecutor(1))
    Path(out).write_text(json.dumps([[r.cell.name, r.status, r.run_id, r.error] for r in res]))
"""


@pytest.mark.timeout(400)
def test_two_concurrent_studies_on_a_new_store_train_every_cell_once(tmp_path: Path) -> None:
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"  # brand new: both studies create it at once
    script = tmp_path / "study.py"
    script.write_text(STUDY)
    procs = [
        subprocess.Popen(
            [sys.executable, str(script), uri, str(tmp_path / "ck"), str(tmp_path / f"out{i}.json")],
            env=ENV,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    for proc in procs:
        _, err = proc.communicate(timeout=380)
        assert proc.returncode == 0, err[-3000:]
    outs = [json.loads((tmp_path / f"out{i}.json").read_text()) for i in range(2)]
    assert [[err for *_, err in out] for out in outs] == [[None] * 2] * 2, outs
    runs = _runs(uri, "race")
    assert len(runs) == 2 and {r.info.status for r in runs} == {"FINISHED"}
    assert sorted(r.data.tags["seed"] for r in runs) == ["0", "1"]
    for cell in range(2):
        (a_name, a_status, a_run, a_err), (_, b_status, b_run, b_err) = outs[0][cell], outs[1][cell]
        assert a_err is None and b_err is None and a_run == b_run, (a_name, a_err, b_err)
        assert sorted([a_status, b_status]) == ["finished", "reused"], (a_name, a_status, b_status)


OPEN_STORE = """
import sys, time
from pathlib import Path
from harness.store.tracking import open_experiment

uri, barrier, me = sys.argv[1], Path(sys.argv[2]), sys.argv[3]
(barrier / me).touch()
while len(list(barrier.iterdir())) < 2:  # both processes imported everything: start together
    time.sleep(0.001)
print(open_experiment(uri, "new-experiment")[1])
"""


@pytest.mark.timeout(200)
def test_two_processes_create_one_new_store_and_experiment_at_once(tmp_path: Path) -> None:
    """Unlocked, this fails nearly every time: MLflow's migrations race ("Online migration expected to
    match one row", "duplicate column name"), then ``create_experiment`` raises IntegrityError."""
    script = tmp_path / "open.py"
    script.write_text(OPEN_STORE)
    uri = f"sqlite:///{tmp_path / 'new.db'}"
    barrier = tmp_path / "barrier"
    barrier.mkdir()
    cmd = [sys.executable, str(script), uri, str(barrier)]
    procs = [
        subprocess.Popen([*cmd, me], env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for me in ("a", "b")
    ]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [err[-2000:] for _, err in outs]
    assert len({out.strip() for out, _ in outs}) == 1  # one experiment, found by the process that did not create it


# ---- 5. no orphans ---------------------------------------------------------------------------


@pytest.mark.timeout(300)
def test_kill_before_the_first_iteration_then_rerun_gives_one_finished_run(mlflow_uri: str, tmp_path: Path) -> None:
    ckpt = tmp_path / "ck"
    proc = _spawn(_argv(mlflow_uri, ckpt, *SLOW_TOY))
    path = _wait_for_checkpoint(ckpt, proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    meta, _ = checkpoint.load(path)
    (killed,) = _runs(mlflow_uri)
    assert meta.iteration == 0 and meta.run_id == killed.info.run_id
    assert killed.info.status == "RUNNING" and "progress/iteration" not in killed.data.metrics
    assert main(_argv(mlflow_uri, ckpt, *SLOW_TOY)) == 0
    (done,) = _runs(mlflow_uri)
    assert (done.info.run_id, done.info.status) == (killed.info.run_id, "FINISHED")
    assert done.data.tags[INTERRUPTED_TAG].startswith("its process died")
    assert END_REASON_TAG not in done.data.tags
    client = MlflowClient(mlflow_uri)
    assert [m.value for m in client.get_metric_history(done.info.run_id, "progress/iteration")] == [1, 2, 3, 4, 5]
    _steps_once(mlflow_uri, done.info.run_id)


def test_running_run_without_checkpoint_or_live_lock_is_marked_killed(mlflow_uri: str, tmp_path: Path) -> None:
    """What a kill between creating the MLflow run and writing checkpoint 0 leaves behind."""
    cfg = resolve("pearl", "point-robot")
    client = MlflowClient(mlflow_uri)
    exp = client.create_experiment(EXPERIMENT)
    path = (tmp_path / "ck" / EXPERIMENT / cfg.config_hash / checkpoint.FILE_NAME).resolve()
    orphan = client.create_run(exp, tags={"config_hash": cfg.config_hash, CHECKPOINT_TAG: str(path)})
    elsewhere = client.create_run(exp, tags={"config_hash": cfg.config_hash, CHECKPOINT_TAG: "/other/folder"})
    assert main(_argv(mlflow_uri, tmp_path / "ck")) == 0
    status = {r.info.run_id: (r.info.status, r.data.tags.get(END_REASON_TAG, "")) for r in _runs(mlflow_uri)}
    assert status.pop(orphan.info.run_id)[0] == "KILLED"
    assert status.pop(elsewhere.info.run_id)[0] == "RUNNING"  # another checkpoint folder's run: not ours to end
    assert [s for s, _ in status.values()] == ["FINISHED"]


# ---- 6. one line and exit 2, without retrying ----------------------------------------------
# "Quickly" is asserted as behaviour, not wall time: the refusal comes from the harness's own check
# before MLflow touches the store, and a broken server is asked once, not through MLflow's retry loop
# (minutes of backoff). The pytest timeouts only guard against a hang.


def _read_only_cmd(folder: Path, cmd: list[str]) -> list[str]:
    """``cmd`` with ``folder`` read-only: by permissions, or for root (whom permissions do not stop)
    by a read-only bind mount in a private mount namespace that dies with the command."""
    if os.geteuid() != 0:
        folder.chmod(0o555)
        return cmd
    if shutil.which("unshare") is None:
        pytest.skip("root without unshare: cannot make a folder read-only")
    probe = subprocess.run(["unshare", "--mount", "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip("root without mount namespaces: cannot make a folder read-only")
    script = 'mount --bind -o ro "$0" "$0" && exec "$@"'
    return ["unshare", "--mount", "--propagation", "private", "sh", "-c", script, str(folder), *cmd]


@pytest.mark.timeout(120)
def test_read_only_store_is_refused_in_one_line_before_mlflow_opens_it(tmp_path: Path, _mlflow_template: Path) -> None:
    store = tmp_path / "store"
    store.mkdir()
    shutil.copy(_mlflow_template, store / "mlflow.db")
    argv = _argv(f"sqlite:///{store / 'mlflow.db'}", tmp_path / "ck")
    cmd = _read_only_cmd(store, [sys.executable, "-m", "harness.cli", *argv])
    before = (store / "mlflow.db").read_bytes()
    out = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=100)
    store.chmod(0o755)
    assert out.returncode == 2, out.stderr[-2000:]
    assert out.stderr.strip().count("\n") == 0, out.stderr
    assert out.stderr.startswith(f"harness: error: folder of the SQLite tracking store is not writable: {store}")
    assert sorted(p.name for p in store.iterdir()) == ["mlflow.db"]  # no journal: SQLite never opened it
    assert (store / "mlflow.db").read_bytes() == before


def _full_folder_cmd(folder: Path, cmd: list[str]) -> list[str]:
    """``cmd`` with ``folder`` a 64 KiB file system (root only: a tmpfs in a private mount namespace)."""
    if os.geteuid() != 0 or subprocess.run(["unshare", "--mount", "true"], capture_output=True).returncode != 0:
        pytest.skip("needs root with mount namespaces to fill a folder")
    script = 'mount -t tmpfs -o size=64k tmpfs "$0" && exec "$@"'
    return ["unshare", "--mount", "--propagation", "private", "sh", "-c", script, str(folder), *cmd]


@pytest.mark.timeout(200)
@pytest.mark.parametrize("trouble", ["read-only", "full"])
def test_unwritable_checkpoint_folder_is_one_line(mlflow_uri: str, tmp_path: Path, trouble: str) -> None:
    ckpt = tmp_path / "ck"
    ckpt.mkdir()
    cmd = [sys.executable, "-m", "harness.cli", *_argv(mlflow_uri, ckpt)]
    cmd = _read_only_cmd(ckpt, cmd) if trouble == "read-only" else _full_folder_cmd(ckpt, cmd)
    out = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=180)
    ckpt.chmod(0o755)
    assert out.returncode == 2, out.stderr[-2000:]
    assert out.stderr.strip().count("\n") == 0, out.stderr
    runs = _runs(mlflow_uri)
    if trouble == "read-only":  # refused before any MLflow run exists
        assert out.stderr.startswith("harness: error: cannot lock the run in checkpoint folder")
        assert runs == []
    else:  # the lock fits, checkpoint 0 does not: the run ends KILLED with the reason, resumable later
        assert out.stderr.startswith("harness: error: cannot write checkpoint") and "No space left" in out.stderr
        (killed,) = runs
        assert killed.info.status == "KILLED" and "No space left" in killed.data.tags[END_REASON_TAG]


class _HealthyButBroken(BaseHTTPRequestHandler):
    """A server whose /health answers while its REST API fails (a proxy in front of a dead backend).
    ``api_requests`` counts the REST calls it answered 503."""

    api_requests = 0

    def do_GET(self) -> None:
        if self.path != "/health":
            type(self).api_requests += 1
        self.send_response(200 if self.path == "/health" else 503)
        self.end_headers()
        self.wfile.write(b"OK" if self.path == "/health" else b"Service Unavailable")

    do_POST = do_GET

    def log_message(self, *args: object) -> None:
        pass


@pytest.mark.timeout(120)
def test_server_answering_503_on_its_api_is_one_line_without_retries(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    _HealthyButBroken.api_requests = 0
    server = ThreadingHTTPServer(("127.0.0.1", 0), _HealthyButBroken)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    uri = f"http://127.0.0.1:{server.server_address[1]}"
    try:
        err = one_line_error(capsys, _argv(uri, tmp_path / "ck"))
    finally:
        server.shutdown()
    assert err == f"harness: error: MLflow tracking server at {uri} answered HTTP 503 on its REST API"
    assert _HealthyButBroken.api_requests == 1  # one probe; MLflow's retry loop would ask again and again


@pytest.mark.parametrize(
    ("override", "needle"),
    [
        ("algo.sac.reward_scale=inf", "algo.sac.reward_scale must be finite, got inf"),
        ("algo.encoder.kl_weight=nan", "algo.encoder.kl_weight must be finite, got nan"),
        ("algo.sac.policy_mean_reg=-5", "sac.policy_mean_reg must be >= 0, got -5.0"),
        ("algo.net.hidden=a,b", "algo.net.hidden must be comma-separated int values, got 'a,b'"),
    ],
)
def test_bad_values_are_refused_naming_the_key(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, override: str, needle: str
) -> None:
    err = one_line_error(capsys, _argv("sqlite:///unused.db", tmp_path, "--set", override))
    assert needle in err


def test_usage_error_is_one_line_with_a_pointer_to_help(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as stop:
        main(["run", "--method", "pearl", "--env", "point-robot", "--seed", "abc"])
    assert stop.value.code == 2
    assert capsys.readouterr().err == (
        "harness: error: argument --seed: invalid int value: 'abc' (see harness run --help)\n"
    )
