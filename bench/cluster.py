"""The cluster path end to end on one machine, over loopback: PostgreSQL, an MLflow tracking server on it,
a Dask scheduler with two workers, a study on that cluster, a tuning study on PostgreSQL, and one SQLite
store written by many processes at once (docs/studies.md, "A cluster on several machines (tested)").

    python bench/cluster.py                    # 8 study cells, 8 trials, 8 concurrent runs (about 20 min)
    python bench/cluster.py --quick            # point-robot, 2 cells, 3 trials, 3 runs: a check of the bench
    python bench/cluster.py --cells 4 --trials 4 --sqlite-runs 4 --parts study tune
    nox -s cluster                             # the same, arguments after --

What it starts, in a temporary folder it removes at exit (also on a failure or Ctrl-C; ``--keep`` keeps it):

1. PostgreSQL (``initdb``, ``pg_ctl``; as the ``postgres`` user through ``runuser`` when run as root, since
   PostgreSQL refuses to run as root) on a free loopback port, with password authentication, a role
   ``harness`` and the databases ``mlflow`` and ``optuna``;
2. ``mlflow server`` with that database as its backend store and a local ``--artifacts-destination``;
3. ``dask scheduler`` and two ``dask worker --nthreads 1 --no-nanny`` processes.

What it checks, printing a PASS/FAIL table at the end (exit code 1 if any check fails, 2 when psycopg2 or
the PostgreSQL programs are missing):

- ``study``: ``harness study paper_table`` over the cells ``--study-methods`` × ``--study-envs`` × seeds
  (at least ``--cells``) at the smoke budget on the Dask cluster, into the server. Once a cell has
  logged an iteration, the worker running it (the pid in its run lock) is killed with SIGKILL and a third
  worker is started. Then: the study exits 0; every cell has exactly one run in the server, FINISHED;
  the killed cell finished in the MLflow run it started in; no metric key of any run has a step twice;
  the killed run has the same steps per key as a sibling run that was not killed; ``python -m reports
  table`` renders Table 1 from the server.
- ``tune``: ``harness tune --workers 2`` of ``--trials`` trials (pruner off) on the PostgreSQL storage. Once
  a trial of the second worker process has reported an intermediate value, that process is killed with
  SIGKILL. After the heartbeat grace period the same command tops the study up to ``--trials`` complete
  trials. Then: the killed trial is FAIL in Optuna and its MLflow runs FAILED with tag ``stale=true``;
  its parameters were queued once and completed; ``--trials`` trials are COMPLETE, none twice, none left
  RUNNING or WAITING, one FINISHED MLflow trial run each.
- ``sqlite``: ``--sqlite-runs`` ``harness run`` processes started at once on one new SQLite store: every
  one exits 0, none prints "database is locked", all their runs FINISHED, no metric step twice.

``--set-study`` and ``--set-tune`` lengthen the cells and trials (more iterations) so that the kills land
mid-cell and mid-trial; the cells still run at the smoke budget (the runs' ``budget`` tag).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import json
import math
import os
import platform
import pwd
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
PG_BIN = {name: Path("/usr/local/bin") / name for name in ("initdb", "pg_ctl", "postgres")}
PSQL = Path("/usr/bin/psql")
PG_USER = "postgres"
"""The OS user PostgreSQL runs as when this bench runs as root."""
DB_ROLE = "harness"
EXPERIMENT = "cluster-bench"
TUNE_EXPERIMENT = "cluster-bench-tune"
SQLITE_EXPERIMENT = "cluster-bench-sqlite"
TUNE_STUDY = "cluster-bench"
SYSTEM_PREFIX = "system/"
LOCKED = "database is locked"
DEFAULT_GRACE_S = 180.0
"""The tuning heartbeat's grace period, when the harness module holding it cannot be imported."""
T0 = time.monotonic()


def say(msg: str) -> None:
    print(f"[cluster {time.monotonic() - T0:7.1f} s] {msg}", flush=True)


# ---- what was checked -----------------------------------------------------------------------


@dataclass
class Check:
    part: str
    name: str
    ok: bool
    detail: str


@dataclass
class Report:
    checks: list[Check] = field(default_factory=list)

    def add(self, part: str, name: str, ok: bool, detail: str) -> bool:
        self.checks.append(Check(part, name, bool(ok), detail))
        say(f"{'PASS' if ok else 'FAIL'} {part}: {name}: {detail}")
        return bool(ok)

    def table(self) -> str:
        width = max([len(f"{c.part}: {c.name}") for c in self.checks] + [5])
        lines = [f"{'check':<{width}}  result  detail", f"{'-' * width}  ------  ------"]
        for c in self.checks:
            lines.append(f"{f'{c.part}: {c.name}':<{width}}  {'PASS' if c.ok else 'FAIL':<6}  {c.detail}")
        return "\n".join(lines)

    @property
    def ok(self) -> bool:
        return bool(self.checks) and all(c.ok for c in self.checks)


class BenchError(RuntimeError):
    """A service of the bench could not be started; the parts after it cannot run."""


# ---- processes ------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def port_open(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(1.0)
        return s.connect_ex(("127.0.0.1", port)) == 0


def tail(path: Path, lines: int = 25) -> str:
    try:
        text = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        return "(no output)"
    return "\n".join("    " + line for line in text[-lines:])


@dataclass
class Proc:
    name: str
    popen: subprocess.Popen[bytes]
    log: Path

    @property
    def pid(self) -> int:
        return self.popen.pid

    def alive(self) -> bool:
        return self.popen.poll() is None


class Services:
    """Every process this bench starts, each in a process group of its own, stopped in reverse order."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.logs = root / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.procs: list[Proc] = []
        self.stops: list[tuple[str, Any]] = []
        """(what, callable) run at exit after the processes, last added first (PostgreSQL)."""

    def env(self, **extra: str) -> dict[str, str]:
        env = dict(os.environ)
        env.pop("MLFLOW_TRACKING_URI", None)  # every command gets its store explicitly
        env.update(
            PYTHONUNBUFFERED="1",
            MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR="false",
            OMP_NUM_THREADS="1",
            MKL_NUM_THREADS="1",
            OPENBLAS_NUM_THREADS="1",
        )
        env.update(extra)
        return env

    def start(self, name: str, cmd: Sequence[str], cwd: Path | None = None, **env: str) -> Proc:
        log = self.logs / f"{name}.log"
        with log.open("ab") as out:
            popen = subprocess.Popen(
                [str(c) for c in cmd],
                cwd=cwd or self.root,
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                env=self.env(**env),
                start_new_session=True,  # its own group: Ctrl-C reaches us only, and we stop it in order
            )
        proc = Proc(name, popen, log)
        self.procs.append(proc)
        return proc

    def stop_all(self) -> None:
        for proc in reversed(self.procs):
            if not proc.alive():
                continue
            # SIGINT first: a harness command marks its MLflow runs KILLED (resumable), as on Ctrl-C
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGINT)
            for sig, wait_s in ((signal.SIGTERM, 20.0), (signal.SIGKILL, 10.0)):
                try:
                    proc.popen.wait(wait_s)
                    break
                except subprocess.TimeoutExpired:
                    with contextlib.suppress(ProcessLookupError):
                        os.killpg(proc.pid, sig)
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.popen.wait(5)
        for what, stop in reversed(self.stops):
            try:
                stop()
            except Exception as e:  # noqa: BLE001 - the rest must still stop
                say(f"could not stop {what}: {e}")


def stop_if_running(report: Report, part: str, check: str, proc: Proc, timeout: float) -> None:
    """A command still running past its timeout fails ``check`` and gets Ctrl-C, then 60 s to stop."""
    if not proc.alive():
        return
    report.add(part, check, False, f"still running after {timeout:.0f} s; stopped")
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGINT)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.popen.wait(60)


def run_quiet(cmd: Sequence[str], timeout_s: float, **kwargs: Any) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=timeout_s, **kwargs)


# ---- PostgreSQL -----------------------------------------------------------------------------


@dataclass
class Postgres:
    data: Path
    port: int
    password: str
    as_user: list[str]
    """``runuser -u postgres --`` when this process is root, else nothing."""

    def url(self, database: str) -> str:
        # the driver named: SQLAlchemy 2.1 maps a bare postgresql:// to psycopg (3), not psycopg2
        return f"postgresql+psycopg2://{DB_ROLE}:{self.password}@127.0.0.1:{self.port}/{database}"

    def psql(self, sql: str, database: str = "postgres", timeout_s: float = 60) -> str:
        res = run_quiet(
            [PSQL, "-h", "127.0.0.1", "-p", self.port, "-U", PG_USER, "-d", database, "-At", "-v", "ON_ERROR_STOP=1"]
            + ["-c", sql],
            timeout_s,
            env={**os.environ, "PGPASSWORD": self.password, "PGCONNECT_TIMEOUT": "10"},
        )
        if res.returncode != 0:
            raise BenchError(f"psql {sql!r} failed: {res.stderr.strip()}")
        return res.stdout.strip()

    def stop(self) -> None:
        res = run_quiet([*self.as_user, PG_BIN["pg_ctl"], "-D", self.data, "stop", "-m", "fast", "-w", "-t", "60"], 90)
        if res.returncode != 0 and (self.data / "postmaster.pid").exists():
            pid = int((self.data / "postmaster.pid").read_text().split()[0])
            say(f"pg_ctl stop failed ({res.stderr.strip()}); SIGQUIT to postmaster {pid}")
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGQUIT)


def start_postgres(services: Services, timeout_s: float) -> Postgres:
    root = services.root / "postgres"
    root.mkdir()
    as_user: list[str] = []
    if os.geteuid() == 0:  # PostgreSQL refuses to run as root
        user = pwd.getpwnam(PG_USER)
        os.chown(root, user.pw_uid, user.pw_gid)
        as_user = ["runuser", "-u", PG_USER, "--"]
    password = secrets.token_hex(12)
    pwfile = root / "pwfile"
    pwfile.write_text(password + "\n", encoding="utf-8")
    if as_user:
        os.chown(pwfile, pwd.getpwnam(PG_USER).pw_uid, -1)
    pwfile.chmod(0o600)
    data = root / "data"
    init = [PG_BIN["initdb"], "-D", data, "-U", PG_USER, f"--pwfile={pwfile}", "-E", "UTF8", "--no-locale"]
    init += ["--auth-host=scram-sha-256", "--auth-local=peer", "--no-sync"]
    res = run_quiet([*as_user, *init], timeout_s, cwd=root)
    pwfile.unlink()
    if res.returncode != 0:
        raise BenchError(f"initdb failed: {res.stderr.strip() or res.stdout.strip()}")
    port = free_port()
    opts = f"-c listen_addresses=127.0.0.1 -p {port} -k {root} -c max_connections=200"
    start = [PG_BIN["pg_ctl"], "-D", data, "-l", root / "postgres.log", "-o", opts, "-w", "-t", str(int(timeout_s))]
    pg = Postgres(data, port, password, as_user)
    res = run_quiet([*as_user, *start, "start"], timeout_s + 30, cwd=root)
    services.stops.append(("PostgreSQL", pg.stop))  # also after a failed start: pg_ctl may have left it up
    if res.returncode != 0:
        raise BenchError(f"pg_ctl start failed: {res.stderr.strip()}\n{tail(root / 'postgres.log')}")
    pg.psql(f"CREATE ROLE {DB_ROLE} LOGIN PASSWORD '{password}'")
    for db in ("mlflow", "optuna"):
        pg.psql(f"CREATE DATABASE {db} OWNER {DB_ROLE}")
    return pg


# ---- MLflow server and Dask -----------------------------------------------------------------


def venv_tool(name: str) -> list[str]:
    """The console script of this Python's environment (``mlflow``, ``dask``), else ``python -m``."""
    script = Path(sys.executable).parent / name
    if script.exists():
        return [str(script)]
    return [sys.executable, "-m", {"mlflow": "mlflow", "dask": "dask"}[name]]


def start_mlflow(services: Services, backend: str, timeout_s: float) -> str:
    port = free_port()
    cmd = [*venv_tool("mlflow"), "server", "--backend-store-uri", backend]
    cmd += ["--artifacts-destination", services.root / "mlflow-artifacts", "--host", "127.0.0.1", "--port", port]
    cmd += ["--workers", "2"]
    proc = services.start("mlflow-server", cmd, MLFLOW_SERVER_ENABLE_JOB_EXECUTION="false")
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not proc.alive():
            raise BenchError(f"mlflow server exited with {proc.popen.returncode}:\n{tail(proc.log)}")
        with contextlib.suppress(OSError):
            with urllib.request.urlopen(f"{url}/health", timeout=5) as r:
                if r.status == 200:
                    return url
        time.sleep(2)
    raise BenchError(f"mlflow server gave no /health in {timeout_s:.0f} s:\n{tail(proc.log)}")


@dataclass
class Dask:
    address: str
    workers: list[Proc]
    services: Services
    count: int = 0

    def add_worker(self) -> Proc:
        self.count += 1
        name = f"dask-worker-{self.count}"
        local = self.services.root / "dask" / name
        local.mkdir(parents=True)
        cmd = [*venv_tool("dask"), "worker", self.address, "--nthreads", "1", "--no-nanny", "--name", name]
        cmd += ["--host", "127.0.0.1", "--no-dashboard", "--local-directory", local]
        proc = self.services.start(name, cmd, cwd=ROOT)
        self.workers.append(proc)
        return proc

    def wait_for_workers(self, n: int, timeout_s: float) -> None:
        from distributed import Client

        with Client(self.address, timeout=30) as client:
            client.wait_for_workers(n, timeout=timeout_s)

    def alive_pids(self) -> dict[int, Proc]:
        return {w.pid: w for w in self.workers if w.alive()}


def start_dask(services: Services, timeout_s: float) -> Dask:
    port = free_port()
    cmd = [*venv_tool("dask"), "scheduler", "--host", "127.0.0.1", "--port", port, "--no-dashboard"]
    proc = services.start("dask-scheduler", cmd)
    deadline = time.monotonic() + timeout_s
    while not port_open(port):
        if not proc.alive() or time.monotonic() > deadline:
            raise BenchError(f"dask scheduler did not start:\n{tail(proc.log)}")
        time.sleep(1)
    dask = Dask(f"tcp://127.0.0.1:{port}", [], services)
    for _ in range(2):
        dask.add_worker()
    try:
        dask.wait_for_workers(2, timeout_s)
    except Exception as e:  # noqa: BLE001 - a timeout of distributed's own type
        logs = "\n".join(tail(w.log, 10) for w in dask.workers)
        raise BenchError(f"2 dask workers did not connect in {timeout_s:.0f} s ({e}):\n{logs}") from None
    return dask


# ---- MLflow queries -------------------------------------------------------------------------


def all_runs(client: Any, experiment: str, query: str = "") -> list[Any]:
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return []
    runs: list[Any] = []
    token = None
    while True:
        page = client.search_runs([exp.experiment_id], query, max_results=1000, page_token=token)
        runs += list(page)
        token = page.token
        if not token:
            return runs


@dataclass
class Steps:
    runs: int = 0
    keys: int = 0
    points: int = 0
    duplicates: list[str] = field(default_factory=list)
    """``run key step xN`` for each step logged more than once."""
    by_run: dict[str, dict[str, list[int]]] = field(default_factory=dict)
    """run id -> key -> sorted steps (keys outside system/*)."""


def metric_steps(client: Any, runs: Sequence[Any]) -> Steps:
    """Every metric history of ``runs``, through the store's API (``get_metric_history`` per key)."""
    out = Steps(runs=len(runs))
    for run in runs:
        rid = run.info.run_id
        out.by_run[rid] = {}
        for key in sorted(run.data.metrics):
            steps = [m.step for m in client.get_metric_history(rid, key)]
            out.keys += 1
            out.points += len(steps)
            out.duplicates += [f"{run.info.run_name} {key} step {s} x{n}" for s, n in Counter(steps).items() if n > 1]
            if not key.startswith(SYSTEM_PREFIX):
                out.by_run[rid][key] = sorted(steps)
    return out


def cell_of(run: Any) -> tuple[str, str, str, str]:
    t = run.data.tags
    return (t.get("method", "?"), t.get("variant", "?"), t.get("env", "?"), t.get("seed", "?"))


def check_cells(
    report: Report, part: str, runs: Sequence[Any], expected: set[tuple[str, str, str, str]]
) -> dict[tuple[str, str, str, str], Any]:
    """Exactly one run per expected cell, FINISHED, and no other run; the FINISHED run of each cell."""
    by_cell: dict[tuple[str, str, str, str], list[Any]] = {}
    for run in runs:
        by_cell.setdefault(cell_of(run), []).append(run)
    finished = {c: [r for r in rs if r.info.status == "FINISHED"] for c, rs in by_cell.items()}
    once = [c for c in expected if len(finished.get(c, [])) == 1]
    problems = [f"{'/'.join(c)}: none" for c in sorted(expected) if c not in by_cell]
    problems += [
        f"{'/'.join(c)}: " + ", ".join(f"{r.info.run_id[:8]} {r.info.status}" for r in rs)
        for c, rs in sorted(by_cell.items())
        if len(rs) != 1 or rs[0].info.status != "FINISHED" or c not in expected
    ]
    detail = f"{len(once)}/{len(expected)} cells FINISHED once; {len(runs)} runs in the store"
    report.add(part, "every cell FINISHED exactly once, no duplicated run", not problems, detail)
    for p in problems[:10]:
        say(f"  {p}")
    return {c: rs[0] for c, rs in finished.items() if len(rs) == 1}


def check_steps(report: Report, part: str, client: Any, runs: Sequence[Any]) -> Steps:
    steps = metric_steps(client, runs)
    detail = f"{steps.runs} runs, {steps.keys} metric keys, {steps.points} points, {len(steps.duplicates)} duplicated"
    report.add(part, "no duplicated metric step (get_metric_history per key)", not steps.duplicates, detail)
    for d in steps.duplicates[:10]:
        say(f"  {d}")
    return steps


# ---- part 1: a study on the Dask cluster --------------------------------------------------------


@dataclass
class Kill:
    at: float
    detail: str
    run_id: str = ""
    trial: int = -1


def study_grid(cells: int, methods: Sequence[str], envs: Sequence[str]) -> tuple[list[str], list[str], list[int]]:
    """Methods × envs × seeds with at least ``cells`` cells (fewer methods and envs for a small count)."""
    methods, envs = list(methods), list(envs)
    while len(methods) * len(envs) > cells and len(envs) > 1:
        envs.pop()
    while len(methods) * len(envs) > cells and len(methods) > 1:
        methods.pop()
    seeds = list(range(math.ceil(cells / (len(methods) * len(envs)))))
    return methods, envs, seeds


def find_cell_to_kill(client: Any, dask: Dask) -> tuple[Any, Proc] | None:
    """A RUNNING cell that has logged an iteration, and the Dask worker whose pid holds its run lock."""
    workers = dask.alive_pids()
    for run in all_runs(client, EXPERIMENT, "attributes.status = 'RUNNING'"):
        if not any(not k.startswith(SYSTEM_PREFIX) for k in run.data.metrics):
            continue  # still before its first logged iteration
        ckpt = run.data.tags.get("harness.checkpoint")
        if not ckpt:
            continue
        try:
            holder = json.loads((Path(ckpt).parent / "run.lock").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        if holder.get("pid") in workers:
            return run, workers[holder["pid"]]
    return None


def part_study(report: Report, services: Services, args: argparse.Namespace, tracking: str, dask: Dask) -> None:
    from mlflow.tracking import MlflowClient

    part = "study"
    methods, envs, seeds = study_grid(args.cells, args.study_methods, args.study_envs)
    expected = {(m, "default", e, str(s)) for m in methods for e in envs for s in seeds}
    say(f"study: {len(expected)} cells: methods {' '.join(methods)} x envs {' '.join(envs)} x seeds {seeds}")
    cmd = [sys.executable, "-m", "harness.cli", "study", "paper_table", "--budget", "smoke"]
    cmd += ["--methods", *methods, "--envs", *envs, "--seeds", *map(str, seeds)]
    cmd += ["--scheduler", dask.address, "--tracking-uri", tracking, "--experiment", EXPERIMENT]
    cmd += ["--checkpoint-dir", services.root / "checkpoints", "--out", services.root / "study-out", "--progress"]
    for kv in args.set_study:
        cmd += ["--set", kv]
    work = services.root / "study-cwd"
    work.mkdir()
    proc = services.start("harness-study", cmd, cwd=work)
    client = MlflowClient(tracking_uri=tracking)
    timeout = args.timeout_scale * (600 + 300 * len(expected) / 2)
    deadline = time.monotonic() + timeout
    kill: Kill | None = None
    last_note = 0.0
    while proc.alive() and time.monotonic() < deadline:
        time.sleep(2)
        if kill is None:
            found = find_cell_to_kill(client, dask)
            if found is not None:
                run, worker = found
                logged = {k: client.get_metric_history(run.info.run_id, k)[-1].step for k in run.data.metrics}
                step = max((s for k, s in logged.items() if not k.startswith(SYSTEM_PREFIX)), default=-1)
                os.kill(worker.pid, signal.SIGKILL)
                worker.popen.wait(30)
                kill = Kill(
                    time.monotonic(),
                    f"{worker.name} (pid {worker.pid}) running {run.info.run_name}, last step {step}",
                    run.info.run_id,
                )
                say(f"study: SIGKILL to {kill.detail}")
                new = dask.add_worker()
                say(f"study: started {new.name} (pid {new.pid}) in its place")
        if time.monotonic() - last_note > 60:
            last_note = time.monotonic()
            done = len(all_runs(client, EXPERIMENT, "attributes.status = 'FINISHED'"))
            say(f"study: {done}/{len(expected)} cells FINISHED so far")
    stop_if_running(report, part, "harness study exits", proc, timeout)
    rc = proc.popen.returncode
    output = proc.log.read_text(encoding="utf-8", errors="replace")
    summary = [line for line in output.splitlines() if line.startswith("  finished")]
    say("study: harness study printed:\n" + tail(proc.log, 40))
    report.add(part, "harness study exit code 0", rc == 0, f"exit {rc}; {' / '.join(s.strip() for s in summary)}")
    report.add(
        part,
        "a Dask worker killed (SIGKILL) mid-cell, replaced",
        kill is not None,
        kill.detail if kill else "no cell was caught running with a logged iteration",
    )

    runs = all_runs(client, EXPERIMENT, "tags.kind = 'run'")
    finished = check_cells(report, part, runs, expected)
    if kill is not None:
        killed = client.get_run(kill.run_id)
        cell = cell_of(killed)
        same = finished.get(cell) is not None and finished[cell].info.run_id == kill.run_id
        note = killed.data.tags.get("harness.last_interruption", "no harness.last_interruption tag")
        report.add(
            part,
            "killed cell resumed and FINISHED in its own MLflow run",
            same and killed.info.status == "FINISHED" and "harness.last_interruption" in killed.data.tags,
            f"run {kill.run_id[:8]} {killed.info.status}; {note}",
        )
    steps = check_steps(report, part, client, runs)
    if kill is not None and kill.run_id in steps.by_run:
        killed = client.get_run(kill.run_id)
        method, variant, env, seed = cell_of(killed)
        siblings = [
            r for r in finished.values() if cell_of(r)[:3] == (method, variant, env) and r.info.run_id != kill.run_id
        ]
        if siblings:
            mine, theirs = steps.by_run[kill.run_id], steps.by_run[siblings[0].info.run_id]
            differ = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
            report.add(
                part,
                "killed run has every step of an unkilled sibling",
                not differ,
                f"{len(mine)} keys vs {len(theirs)} of seed {cell_of(siblings[0])[3]};"
                f" differing: {differ[:5] or 'none'}",
            )

    table_out = services.root / "table-from-server"
    res = run_quiet(
        [sys.executable, "-m", "reports", "table", "--tracking-uri", tracking, "--experiment", EXPERIMENT]
        + ["--budget", "smoke", "--out", table_out],
        args.timeout_scale * 600,
        cwd=work,
        env=services.env(),
    )
    table = table_out / "table1.md"
    rows = [ln for ln in table.read_text(encoding="utf-8").splitlines() if ln.startswith("|")] if table.exists() else []
    ok = res.returncode == 0 and len(rows) >= 2 + len(methods)
    report.add(part, "Table 1 renders from the server (python -m reports table)", ok, f"exit {res.returncode}, {table}")
    if table.exists():
        say("study: Table 1 from the server:\n" + table.read_text(encoding="utf-8").rstrip())
    elif res.returncode != 0:
        say("study: reports table printed:\n" + (res.stdout + res.stderr)[-3000:])


# ---- part 2: a tuning study on PostgreSQL ---------------------------------------------------


def heartbeat_grace_s() -> float:
    for module in ("harness.studies.tuning.storage", "harness.tuning.storage"):
        with contextlib.suppress(ImportError):
            return float(importlib.import_module(module).HEARTBEAT_GRACE_S)
    return DEFAULT_GRACE_S


def tune_worker_child(parent_pid: int) -> int | None:
    """The pid of the worker process ``harness tune --workers 2`` spawned (not its resource tracker)."""
    import psutil

    try:
        children = psutil.Process(parent_pid).children()
    except psutil.NoSuchProcess:
        return None
    for child in children:
        with contextlib.suppress(psutil.Error):
            if "spawn_main" in " ".join(child.cmdline()):
                return child.pid
    return None


def part_tune(report: Report, services: Services, args: argparse.Namespace, tracking: str, pg: Postgres) -> None:
    import optuna
    from mlflow.tracking import MlflowClient
    from optuna.trial import TrialState

    part = "tune"
    storage = pg.url("optuna")
    label = storage.replace(pg.password, "***")
    grace = heartbeat_grace_s()
    work = services.root / "tune-cwd"
    work.mkdir()

    def command(trials: int) -> list[Any]:
        cmd = [sys.executable, "-m", "harness.cli", "tune", "--method", "metacard", "--env", args.tune_env]
        cmd += ["--seeds", "0", "--budget", "smoke", "--trials", trials, "--workers", min(2, trials)]
        cmd += ["--storage", storage, "--study-name", TUNE_STUDY, "--pruner", "none", "--sampler-seed", "0"]
        cmd += ["--tracking-uri", tracking, "--experiment", TUNE_EXPERIMENT, "--no-progress"]
        for kv in args.set_tune:
            cmd += ["--set", kv]
        return cmd

    say(f"tune: {args.trials} trials of metacard on {args.tune_env}, 2 worker processes, storage {label}")
    proc = services.start("harness-tune-1", command(args.trials), cwd=work)
    timeout = args.timeout_scale * (600 + 120 * args.trials)
    deadline = time.monotonic() + timeout
    kill: Kill | None = None
    while proc.alive() and time.monotonic() < deadline:
        time.sleep(1)
        if kill is not None:
            continue
        try:
            study = optuna.load_study(study_name=TUNE_STUDY, storage=storage)
        except KeyError:
            continue  # not created yet
        running = [
            t
            for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))
            if t.user_attrs.get("worker") == 1 and t.intermediate_values
        ]
        child = tune_worker_child(proc.pid)
        if running and child is not None:
            trial = running[0]
            os.kill(child, signal.SIGKILL)
            kill = Kill(
                time.monotonic(),
                f"worker 1 (pid {child}) in trial {trial.number} after {len(trial.intermediate_values)}"
                " intermediate value(s)",
                trial=trial.number,
            )
            say(f"tune: SIGKILL to {kill.detail}")
    stop_if_running(report, part, "first harness tune exits", proc, timeout)
    say("tune: first harness tune printed:\n" + tail(proc.log, 15))
    report.add(
        part,
        "a tuning worker killed (SIGKILL) mid-trial",
        kill is not None,
        kill.detail if kill else "no trial of worker 1 was caught running with an intermediate value",
    )
    rc1 = proc.popen.returncode
    report.add(part, "first harness tune reports the dead worker (exit 1)", rc1 == 1, f"exit {rc1}")
    if kill is None:
        return
    study = optuna.load_study(study_name=TUNE_STUDY, storage=storage)
    complete = len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)))
    left = args.trials - complete
    wait = kill.at + grace + 10 - time.monotonic()
    if left > 0 and wait > 0:
        say(f"tune: {complete} complete; waiting {wait:.0f} s for the heartbeat grace period ({grace:.0f} s)")
        time.sleep(wait)
    rc2 = 0
    if left > 0:
        say(f"tune: the same command again with --trials {left}")
        proc2 = services.start("harness-tune-2", command(left), cwd=work)
        try:
            rc2 = proc2.popen.wait(args.timeout_scale * (600 + 120 * left))
        except subprocess.TimeoutExpired:
            rc2 = -1
        say("tune: second harness tune printed:\n" + tail(proc2.log, 15))
    report.add(part, "second harness tune (top-up) exit code 0", rc2 == 0, f"exit {rc2}, {max(left, 0)} trials added")

    study = optuna.load_study(study_name=TUNE_STUDY, storage=storage)
    trials = study.get_trials(deepcopy=False)
    states = Counter(t.state.name for t in trials)
    killed = next(t for t in trials if t.number == kill.trial)
    client = MlflowClient(tracking_uri=tracking)
    trial_runs = all_runs(client, TUNE_EXPERIMENT, "tags.tune_role = 'trial'")
    harness_runs = all_runs(client, TUNE_EXPERIMENT, "tags.tune_role = 'run'")
    killed_run = client.get_run(killed.user_attrs["mlflow_run_id"]) if "mlflow_run_id" in killed.user_attrs else None
    killed_children = [
        r for r in harness_runs if r.data.tags.get("mlflow.parentRunId") == killed.user_attrs.get("mlflow_run_id")
    ]
    mlflow_ok = (
        killed_run is not None
        and killed_run.info.status == "FAILED"
        and killed_run.data.tags.get("stale") == "true"
        and all(r.info.status == "FAILED" and r.data.tags.get("stale") == "true" for r in killed_children)
    )
    report.add(
        part,
        "killed trial FAIL in Optuna, its MLflow runs FAILED stale=true",
        killed.state == TrialState.FAIL and mlflow_ok,
        f"trial {killed.number} {killed.state.name}; MLflow trial run "
        f"{killed_run.info.status if killed_run else 'missing'}, "
        + ", ".join(f"harness run {r.info.status}" for r in killed_children),
    )
    retries = [t for t in trials if t.user_attrs.get("retry_of") == kill.trial]
    report.add(
        part,
        "killed trial's parameters re-queued once and completed",
        len(retries) == 1 and retries[0].state == TrialState.COMPLETE and retries[0].params == killed.params,
        ", ".join(f"trial {t.number} {t.state.name} (same params: {t.params == killed.params})" for t in retries)
        or "no trial with retry_of",
    )
    complete_trials = [t for t in trials if t.state == TrialState.COMPLETE]
    report.add(
        part,
        f"{args.trials} trials COMPLETE, none RUNNING or WAITING",
        len(complete_trials) == args.trials and not states.get("RUNNING") and not states.get("WAITING"),
        ", ".join(f"{n.lower()} {c}" for n, c in sorted(states.items())),
    )
    params = Counter(tuple(sorted(t.params.items())) for t in complete_trials)
    retry_of = Counter(t.user_attrs["retry_of"] for t in trials if "retry_of" in t.user_attrs)
    mlflow_ids = Counter(t.user_attrs.get("mlflow_run_id") for t in trials)
    finished_runs = [r for r in trial_runs if r.info.status == "FINISHED"]
    numbers = Counter(r.data.tags.get("optuna_trial_number") for r in trial_runs)
    per_trial = Counter(r.data.tags.get("mlflow.parentRunId") for r in harness_runs if r.info.status == "FINISHED")
    expected_runs = 1  # one env, one seed per trial
    dupes = [
        *(f"params {p} x{n}" for p, n in params.items() if n > 1),
        *(f"trial {k} re-queued x{n}" for k, n in retry_of.items() if n > 1),
        *(f"MLflow run {k} for {n} trials" for k, n in mlflow_ids.items() if n > 1),
        *(f"MLflow trial-{k} x{n}" for k, n in numbers.items() if n > 1),
        *(
            f"trial run {r.info.run_name}: {per_trial.get(r.info.run_id, 0)} FINISHED harness runs"
            for r in finished_runs
            if per_trial.get(r.info.run_id, 0) != expected_runs
        ),
    ]
    running = [r.info.run_name for r in [*trial_runs, *harness_runs] if r.info.status == "RUNNING"]
    report.add(
        part,
        "no duplicate trial or MLflow run, none left RUNNING",
        not dupes and not running and len(finished_runs) == args.trials and len(trial_runs) == len(trials),
        f"{len(trials)} Optuna trials, {len(trial_runs)} MLflow trial runs ({len(finished_runs)} FINISHED), "
        f"{len(harness_runs)} harness runs; duplicates: {dupes[:3] or 'none'}; RUNNING: {running[:3] or 'none'}",
    )
    check_steps(report, part, client, harness_runs)


# ---- part 3: one SQLite store, many writers --------------------------------------------------


def part_sqlite(report: Report, services: Services, args: argparse.Namespace) -> None:
    from mlflow.tracking import MlflowClient

    part = "sqlite"
    folder = services.root / "sqlite"
    folder.mkdir()
    uri = f"sqlite:///{folder / 'mlflow.db'}"
    n = args.sqlite_runs
    say(f"sqlite: {n} harness run processes at once, metacard on {args.sqlite_env} seeds 0-{n - 1}, into {uri}")
    procs = []
    for seed in range(n):
        cmd = [sys.executable, "-m", "harness.cli", "run", "--method", "metacard", "--env", args.sqlite_env]
        cmd += ["--seed", seed, "--budget", "smoke", "--tracking-uri", uri, "--experiment", SQLITE_EXPERIMENT]
        cmd += ["--checkpoint-dir", folder / "checkpoints", "--no-progress"]
        procs.append(services.start(f"harness-run-s{seed}", cmd, cwd=folder))
    deadline = time.monotonic() + args.timeout_scale * (600 + 90 * n)
    codes: dict[str, int | None] = {}
    for p in procs:
        try:
            codes[p.name] = p.popen.wait(max(1.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            codes[p.name] = None
    bad = {k: v for k, v in codes.items() if v != 0}
    report.add(
        part,
        f"{n} concurrent harness run exit 0",
        not bad,
        f"exit codes {sorted(Counter(codes.values()).items(), key=str)}",
    )
    for p in procs:
        if codes[p.name] != 0:
            say(f"sqlite: {p.name} printed:\n{tail(p.log, 15)}")
    locked = [p.name for p in procs if LOCKED in p.log.read_text(encoding="utf-8", errors="replace")]
    report.add(part, f'no "{LOCKED}"', not locked, f"in {len(locked)} of {n} outputs {locked[:3] or ''}".rstrip())
    client = MlflowClient(tracking_uri=uri)
    runs = all_runs(client, SQLITE_EXPERIMENT, "tags.kind = 'run'")
    check_cells(report, part, runs, {("metacard", "default", args.sqlite_env, str(s)) for s in range(n)})
    check_steps(report, part, client, runs)


# ---- versions and main ----------------------------------------------------------------------


def versions(pg: Postgres | None) -> list[tuple[str, str]]:
    out = [("python", platform.python_version())]
    res = run_quiet([PG_BIN["postgres"], "--version"], 30)
    out.append(("postgres (binary)", res.stdout.strip()))
    if pg is not None:
        with contextlib.suppress(BenchError, subprocess.TimeoutExpired):
            out.append(("postgres (server)", pg.psql("SHOW server_version")))
    for name in ("mlflow", "optuna", "dask", "distributed", "psycopg2", "sqlalchemy", "torch"):
        try:
            out.append((name, str(importlib.import_module(name).__version__).split()[0]))
        except ImportError:
            out.append((name, "not installed"))
    return out


def missing_requirements() -> str | None:
    try:
        import psycopg2  # noqa: F401
    except ImportError:
        return "psycopg2 is not installed: pip install -c constraints/cpu.txt -e '.[cluster]'"
    needed = [*PG_BIN.values(), PSQL]
    absent = [str(p) for p in needed if not (p.exists() and os.access(p, os.X_OK))]
    if absent:
        return f"PostgreSQL programs missing: {' '.join(absent)}"
    if os.geteuid() == 0:
        try:
            pwd.getpwnam(PG_USER)
        except KeyError:
            return f"running as root needs an OS user {PG_USER!r} for PostgreSQL (it refuses to run as root)"
        if shutil.which("runuser") is None:
            return "running as root needs runuser to start PostgreSQL as another user"
    return None


PARTS = ("study", "tune", "sqlite")


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--cells", type=int, default=8, help="study cells, at least (default: 8)")
    p.add_argument("--trials", type=int, default=8, help="tuning trials to complete (default: 8)")
    p.add_argument("--sqlite-runs", type=int, default=8, help="concurrent runs on one SQLite store (default: 8)")
    p.add_argument("--parts", nargs="+", choices=PARTS, default=list(PARTS), help="what to run (default: all)")
    p.add_argument("--study-methods", nargs="+", default=["metacard", "pearl"])
    p.add_argument("--study-envs", nargs="+", default=["door-close", "button-press"])
    p.add_argument(
        "--set-study",
        nargs="*",
        default=["schedule.num_iterations=4"],
        help="--set of every study cell (default: schedule.num_iterations=4, room to kill mid-cell)",
    )
    p.add_argument("--tune-env", default="point-robot")
    p.add_argument(
        "--set-tune",
        nargs="*",
        default=["schedule.num_iterations=10"],
        help="--set of every trial (default: schedule.num_iterations=10, room to kill mid-trial)",
    )
    p.add_argument("--sqlite-env", default="door-close")
    p.add_argument("--quick", action="store_true", help="point-robot, 2 cells, 3 trials, 3 runs: a check of the bench")
    p.add_argument("--timeout-scale", type=float, default=1.0, help="multiply every timeout (default: 1)")
    p.add_argument("--keep", action="store_true", help="keep the temporary folder (logs, stores) and say where")
    args = p.parse_args(argv)
    if args.quick:
        args.cells, args.trials, args.sqlite_runs = min(args.cells, 2), min(args.trials, 3), min(args.sqlite_runs, 3)
        args.study_methods, args.study_envs, args.sqlite_env = ["metacard"], ["point-robot"], "point-robot"
        args.set_study = ["schedule.num_iterations=6"]
    if min(args.cells, args.trials, args.sqlite_runs) < 1:
        p.error("--cells, --trials and --sqlite-runs must be >= 1")
    if "tune" in args.parts and args.trials < 2:
        p.error("--trials must be >= 2: one worker process is killed mid-trial")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    missing = missing_requirements()
    if missing:
        print(f"cluster bench: {missing}", file=sys.stderr)
        return 2
    from harness.studies.tune import sigterm_as_interrupt  # SIGTERM as Ctrl-C: the same cleanup path

    root = Path(tempfile.mkdtemp(prefix="harness-cluster-"))
    root.chmod(0o711)  # the postgres user must reach its folder inside
    services = Services(root)
    report = Report()
    pg: Postgres | None = None
    interrupted = False
    say(f"working folder {root}")
    try:
        with sigterm_as_interrupt():
            pg = start_postgres(services, 120 * args.timeout_scale)
            say(f"PostgreSQL on 127.0.0.1:{pg.port}, databases mlflow and optuna (role {DB_ROLE})")
            tracking = start_mlflow(services, pg.url("mlflow"), 300 * args.timeout_scale)
            say(f"mlflow server at {tracking} (backend postgresql+psycopg2://{DB_ROLE}:***@127.0.0.1:{pg.port}/mlflow)")
            dask = start_dask(services, 180 * args.timeout_scale)
            say(f"dask scheduler at {dask.address}, 2 workers --nthreads 1")
            report.add("setup", "PostgreSQL, mlflow server, Dask scheduler and 2 workers up", True, tracking)
            for name in args.parts:
                start = time.monotonic()
                if name == "study":
                    part_study(report, services, args, tracking, dask)
                elif name == "tune":
                    part_tune(report, services, args, tracking, pg)
                else:
                    part_sqlite(report, services, args)
                say(f"{name}: {time.monotonic() - start:.0f} s")
    except BenchError as e:
        report.add("setup", "services start", False, str(e).splitlines()[0])
        say(str(e))
    except KeyboardInterrupt:
        interrupted = True
        say("interrupted: stopping everything")
    finally:
        # a second Ctrl-C must not leave PostgreSQL or a server behind: stopping takes under a minute
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)
        vers = versions(pg)
        say("stopping every process started here, then PostgreSQL")
        services.stop_all()
        if args.keep:
            say(f"kept {root}")
        else:
            shutil.rmtree(root, ignore_errors=True)
    print("\nversions:")
    for name, v in vers:
        print(f"  {name:<18} {v}")
    print(f"\n{report.table()}\n")
    print(f"cluster bench: {'PASS' if report.ok and not interrupted else 'FAIL'} ({time.monotonic() - T0:.0f} s)")
    if interrupted:
        return 130
    return 0 if report.ok else 1


if __name__ == "__main__":
    sys.exit(main())
