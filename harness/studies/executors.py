"""Running a study's jobs in isolation: local worker processes, or a Dask distributed cluster.

Both executors run top-level functions on picklable items and return one `Outcome` per item:
an exception in a job, or the death of the process running it, fails that job only.
`run_grid` runs a grid's cells this way, all logging to one MLflow store: FINISHED cells are
reused without being dispatched, interrupted ones resume from their checkpoints (`harness.run`);
with ``batch_seeds`` the seeds of one cell are one job, trained together as one batched agent.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import time
import traceback
import uuid
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from harness.studies.grid import Cell

if TYPE_CHECKING:
    from harness.run import RunOptions, RunOutcome

SINGLE_THREAD_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


class ExecutorError(RuntimeError):
    """The executor itself cannot run (e.g. no Dask scheduler at the address given)."""


@dataclass(frozen=True)
class Outcome:
    """What became of one job."""

    name: str
    value: Any = None
    error: str | None = None
    """One line, ``"ExceptionType: message"``; None when the job succeeded."""
    traceback: str | None = None
    wall_s: float = 0.0

    @property
    def ok(self) -> bool:
        return self.error is None


def error_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0]}" if text else type(exc).__name__


def guarded(fn: Callable[[Any], Any], item: Any, name: str) -> Outcome:
    """Run ``fn(item)``; an exception becomes a failed `Outcome` (KeyboardInterrupt still stops the worker)."""
    start = time.perf_counter()
    try:
        value = fn(item)
    except Exception as exc:  # noqa: BLE001 - one failing job must not stop the others
        return Outcome(name, None, error_line(exc), traceback.format_exc(), time.perf_counter() - start)
    return Outcome(name, value, None, None, time.perf_counter() - start)


OnDone = Callable[[int, Outcome], None]


class _Reporter:
    """Calls ``on_done`` for every outcome, in this process. An exception it raises (a progress line
    to a closed pipe, a bug in a caller's hook) must not stop the jobs still running, whose results
    would be lost or left half-written: the first one is kept and re-raised by ``reraise`` once every
    job has ended. KeyboardInterrupt is not caught."""

    def __init__(self, on_done: OnDone | None) -> None:
        self.on_done = on_done
        self.error: Exception | None = None

    def __call__(self, index: int, outcome: Outcome) -> None:
        if self.on_done is None:
            return
        try:
            self.on_done(index, outcome)
        except Exception as exc:  # noqa: BLE001 - re-raised after the last job
            self.error = self.error or exc

    def reraise(self) -> None:
        if self.error is not None:
            raise self.error


class Executor(Protocol):
    description: str

    def map(
        self, fn: Callable[[Any], Any], items: Sequence[Any], names: Sequence[str], on_done: OnDone | None = None
    ) -> list[Outcome]:
        """``fn`` over ``items`` in isolation; outcomes in the order of ``items``; ``on_done(index, outcome)``
        is called in this process as each job ends (the first exception it raises is re-raised after the
        last job ends, never while jobs run)."""
        ...


def default_workers() -> int:
    """One worker per core available to this process."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


# ---- local processes ------------------------------------------------------------------------


def _worker_main(conn: Connection) -> None:
    """A local worker: one torch thread, jobs from ``conn`` until it sends None."""
    import torch

    torch.set_num_threads(1)
    try:
        while (job := conn.recv()) is not None:
            index, fn, item, name = job
            conn.send((index, guarded(fn, item, name)))
    except (KeyboardInterrupt, EOFError):  # Ctrl-C reaches every worker; the parent reports it
        return


@contextmanager
def _single_threaded_env() -> Iterator[None]:
    """BLAS/OpenMP pools of spawned workers read these at import: one thread each, like torch."""
    saved = {k: os.environ.get(k) for k in SINGLE_THREAD_ENV}
    os.environ.update(dict.fromkeys(SINGLE_THREAD_ENV, "1"))
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


class LocalExecutor:
    """``workers`` spawned processes (default: one per core), each running jobs one after another.

    Spawn, not fork: a forked child would share the parent's SQLite connections and torch thread
    pools. A worker that dies (segfault, out of memory) fails the job it was running and is
    replaced; the other jobs continue.
    """

    def __init__(self, workers: int | None = None) -> None:
        if workers is not None and workers < 1:
            raise ValueError(f"--workers must be >= 1, got {workers}")
        self.workers = workers or default_workers()
        self.description = f"{self.workers} local worker process{'es' if self.workers > 1 else ''}"

    def map(
        self, fn: Callable[[Any], Any], items: Sequence[Any], names: Sequence[str], on_done: OnDone | None = None
    ) -> list[Outcome]:
        results: list[Outcome | None] = [None] * len(items)
        todo = deque(range(len(items)))
        ctx = multiprocessing.get_context("spawn")
        running: dict[Connection, tuple[multiprocessing.process.BaseProcess, int]] = {}
        started: dict[int, float] = {}
        procs: list[multiprocessing.process.BaseProcess] = []
        report = _Reporter(on_done)

        def finish(index: int, outcome: Outcome) -> None:
            results[index] = outcome
            report(index, outcome)

        def dispatch(conn: Connection, proc: multiprocessing.process.BaseProcess) -> None:
            if not todo:
                conn.send(None)
                return
            index = todo.popleft()
            running[conn] = (proc, index)
            started[index] = time.perf_counter()
            conn.send((index, fn, items[index], names[index]))

        def start_worker() -> None:
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker_main, args=(child,), name=f"harness-worker-{uuid.uuid4().hex[:6]}")
            with _single_threaded_env():
                proc.start()
            procs.append(proc)
            child.close()
            dispatch(parent, proc)

        try:
            for _ in range(min(self.workers, len(items))):
                start_worker()
            while running:
                sentinels = {proc.sentinel: conn for conn, (proc, _) in running.items()}
                handled: set[Connection] = set()
                for ready in wait([*running, *sentinels]):
                    conn = sentinels.get(ready, ready)
                    if conn in handled or conn not in running:
                        continue  # its other handle was ready in this round too
                    handled.add(conn)
                    proc, index = running.pop(conn)
                    try:
                        got, outcome = conn.recv()  # a result, even if the worker exited right after
                    except (EOFError, OSError):
                        proc.join()
                        msg = f"worker process died (exit code {proc.exitcode})"
                        finish(index, Outcome(names[index], None, msg, None, time.perf_counter() - started[index]))
                    else:
                        finish(got, outcome)
                        if proc.is_alive():
                            dispatch(conn, proc)
                            continue
                    conn.close()
                    if todo:
                        start_worker()
        finally:
            _stop_workers(list(running.items()))
            for proc in procs:
                proc.join(5)
        report.reraise()
        return [r for r in results if r is not None]


def _stop_workers(workers: list[tuple[Connection, tuple[multiprocessing.process.BaseProcess, int]]]) -> None:
    """After an interrupt: let workers mark their MLflow runs KILLED (they saw Ctrl-C too), then stop them."""
    for conn, (proc, _) in workers:
        proc.join(5)
        if proc.is_alive() and proc.pid is not None:
            os.kill(proc.pid, signal.SIGINT)  # e.g. the parent alone was interrupted
            proc.join(10)
        if proc.is_alive():
            proc.terminate()
            proc.join()
        conn.close()


# ---- Dask -----------------------------------------------------------------------------------


class DaskExecutor:
    """Jobs as Dask tasks on the cluster whose scheduler listens at ``scheduler`` (``tcp://host:8786``).

    Workers must import this repository (same code, same environment). A worker that dies is
    retried by Dask on another worker (``distributed.scheduler.allowed-failures``), then fails that job.
    """

    def __init__(self, scheduler: str, connect_timeout_s: float = 10.0) -> None:
        self.scheduler = scheduler
        self.connect_timeout_s = connect_timeout_s
        self.description = f"Dask cluster at {scheduler}"

    def map(
        self, fn: Callable[[Any], Any], items: Sequence[Any], names: Sequence[str], on_done: OnDone | None = None
    ) -> list[Outcome]:
        from distributed import Client, as_completed

        if not items:
            return []
        try:
            client = Client(self.scheduler, timeout=self.connect_timeout_s)
        except (OSError, TimeoutError) as exc:
            raise ExecutorError(
                f"cannot connect to the Dask scheduler at {self.scheduler}: {error_line(exc)}"
            ) from None
        results: list[Outcome | None] = [None] * len(items)
        report = _Reporter(on_done)
        with client:
            futures = {
                client.submit(guarded, fn, item, name, key=f"{name}-{uuid.uuid4().hex[:8]}", pure=False): i
                for i, (item, name) in enumerate(zip(items, names, strict=True))
            }
            for future in as_completed(futures):
                i = futures[future]
                try:
                    outcome = future.result()
                except Exception as exc:  # noqa: BLE001 - e.g. KilledWorker: this job only
                    outcome = Outcome(names[i], None, f"dask: {error_line(exc)}")
                results[i] = outcome
                report(i, outcome)
        report.reraise()
        return [r for r in results if r is not None]


def make_executor(workers: int | None = None, scheduler: str | None = None) -> Executor:
    if scheduler is not None:
        if workers is not None:
            raise ValueError("--workers and --scheduler exclude each other (the cluster has its own workers)")
        return DaskExecutor(scheduler)
    return LocalExecutor(workers)


# ---- grids ----------------------------------------------------------------------------------


def absolute_tracking_uri(uri: str) -> str:
    """Every worker must reach the same store: a relative SQLite path is made absolute here
    (workers may run elsewhere); server and database URIs pass unchanged."""
    if uri.startswith("sqlite:///"):
        path, sep, query = uri.removeprefix("sqlite:///").partition("?")
        return f"sqlite:///{Path(path).resolve()}{sep}{query}"
    if uri.startswith(("file:", "sqlite:")) or "://" not in uri:
        raise ValueError(
            f"tracking URI {uri!r} cannot be shared by workers; use sqlite:///path/to/mlflow.db or http://host:port"
        )
    return uri


@dataclass(frozen=True)
class CellResult:
    cell: Cell
    status: str
    """"finished", "resumed-finished", "reused" (an identical run had FINISHED) or "failed"."""
    run_id: str | None = None
    error: str | None = None
    traceback: str | None = None
    wall_s: float = 0.0

    @property
    def failed(self) -> bool:
        return self.status == "failed"


def finished_runs(tracking_uri: str, experiment: str) -> dict[str, str]:
    """config_hash -> run id of the FINISHED runs of ``experiment``, creating the experiment if needed
    (here, once, rather than racing in every worker)."""
    from harness.store.tracking import Tracker

    tracker = Tracker(tracking_uri, experiment)
    found: dict[str, str] = {}
    token = None
    while True:
        page = tracker.client.search_runs(
            [tracker.experiment_id], "attributes.status = 'FINISHED'", max_results=1000, page_token=token
        )
        for run in page:
            if "config_hash" in run.data.tags:
                found.setdefault(run.data.tags["config_hash"], run.info.run_id)
        token = page.token
        if not token:
            return found


BUSY = "busy"
"""A job whose cells another process was running when this worker reached them (a run lock was taken)."""


def _run_cells(job: tuple[list[Any], RunOptions]) -> list[RunOutcome] | str:
    """One job: its configs (one cell, or seeds of one cell trained together) through `harness.run.run_seeds`;
    `BUSY` if a lock was taken."""
    from harness.run import RunBusyError, run_seeds

    configs, opts = job
    try:
        return run_seeds(configs, opts)
    except RunBusyError:  # claimed by another worker or study: come back to it at the end
        return BUSY


def seed_groups(cells: Sequence[Cell], indices: Sequence[int], batch_seeds: bool) -> list[list[int]]:
    """``indices`` as the jobs that run them: with ``batch_seeds``, the cells whose configs differ only in
    the seed form one group (docs/seeds.md); without, every cell is a group of its own. Groups in the order of
    their first cell, each in seed order: `harness.run.run_seeds` takes the locks in that order, so two
    grids waiting for each other's seeds (``wait_for_lock``) never hold one lock each."""
    groups: dict[Any, list[int]] = {}
    for i in indices:
        groups.setdefault(cells[i].config.cell_key if batch_seeds else i, []).append(i)
    return [sorted(group, key=lambda i: cells[i].seed) for group in groups.values()]


def group_name(cells: Sequence[Cell]) -> str:
    """A job's name: its cell's, or ``"pearl point-robot s0,1,2"`` for seeds trained together."""
    if len(cells) == 1:
        return cells[0].name
    head = cells[0].name.rpartition(" s")[0]  # `Cell.name` ends with the seed
    return f"{head} s{','.join(str(c.seed) for c in cells)}"


def run_grid(
    cells: Sequence[Cell],
    opts: RunOptions,
    executor: Executor,
    on_result: Callable[[CellResult], None] | None = None,
    batch_seeds: bool = False,
) -> list[CellResult]:
    """Run (or reuse, or resume) every cell; results in the order of ``cells``.

    ``opts`` applies to every cell; its tracking URI and checkpoint folder are made absolute first.
    With ``batch_seeds`` the cells to run that differ only in the seed are one
    job, trained together as one batched agent (`harness.run.run_seeds`; each seed still its own MLflow
    run, checkpoint and lock); a failing job fails each of its cells with its error, and its cells'
    ``wall_s`` is the job's. A cell is claimed by the run lock of whichever worker starts it (which also
    re-checks for a FINISHED run under that lock), so concurrent studies on one store split the
    cells instead of training them twice. Jobs that found a cell running elsewhere are run again after
    the others, waiting for the locks: then their cells are reused (or resumed, if that process died).
    Raises only for problems of the whole grid (store unreachable, bad URI, no scheduler).
    """
    opts = replace(
        opts,
        tracking_uri=absolute_tracking_uri(opts.tracking_uri),
        checkpoint_dir=Path(opts.checkpoint_dir).resolve(),
    )
    done = {} if opts.fresh else finished_runs(opts.tracking_uri, opts.experiment)
    results: list[CellResult | None] = [None] * len(cells)

    def publish(i: int, res: CellResult) -> None:
        results[i] = res
        if on_result is not None:
            on_result(res)

    todo = []
    for i, cell in enumerate(cells):
        run_id = done.get(cell.config.config_hash)
        if run_id is None:
            todo.append(i)
        else:
            publish(i, CellResult(cell, "reused", run_id))

    def dispatch(groups: list[list[int]], run_opts: RunOptions) -> list[list[int]]:
        """Run ``groups``, one job each; the groups found busy."""
        busy: list[list[int]] = []

        def record(k: int, outcome: Outcome) -> None:
            if outcome.ok and outcome.value == BUSY:
                busy.append(groups[k])
                return
            for j, i in enumerate(groups[k]):
                if outcome.ok:
                    out = outcome.value[j]
                    publish(i, CellResult(cells[i], out.status, out.run_id, wall_s=outcome.wall_s))
                else:
                    publish(i, CellResult(cells[i], "failed", None, outcome.error, outcome.traceback, outcome.wall_s))

        jobs = [([cells[i].config for i in group], run_opts) for group in groups]
        names = [group_name([cells[i] for i in group]) for group in groups]
        executor.map(_run_cells, jobs, names, record)
        return busy

    busy = dispatch(seed_groups(cells, todo, batch_seeds), opts)
    if busy:
        dispatch(sorted(busy), replace(opts, wait_for_lock=True, fresh=False))
    return [r for r in results if r is not None]


def print_progress(total: int) -> Callable[[CellResult], None]:
    """An ``on_result`` callback: one line per cell on stderr."""
    count = 0

    def show(res: CellResult) -> None:
        nonlocal count
        count += 1
        detail = f": {res.error}" if res.error else f" ({res.wall_s:.1f} s)" if res.status != "reused" else ""
        print(f"[{count:>{len(str(total))}}/{total}] {res.status:<16} {res.cell.name}{detail}", file=sys.stderr)

    return show
