"""One run, end to end: build, train, evaluate, track, checkpoint, resume.

The same command resumes a killed run: its checkpoint (under ``checkpoint_dir``, keyed by
experiment and config hash) names the MLflow run to continue, and metric steps already
logged are not logged again. A run already FINISHED with the same config hash is reused.

Safety: a lock per run folder admits one writer; the first checkpoint is written at
iteration 0, before any training; a checkpoint is resumed only if its config hash, format and
experiment match, and a RUNNING run whose lock is free (its process died) is marked KILLED,
then resumed. Runs the harness ends early carry the reason in tag ``harness.end_reason``. A tracking
server that fails mid-run (`harness.store.tracking.TrackingError`, past ``$HARNESS_TRACKING_DEADLINE_S``) stops
the run unmarked: ending it would wait on the same server; it stays RUNNING with a free lock, and the same
command resumes it from its last checkpoint.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from harness.config.registry import get_method
from harness.config.run_config import RunConfig
from harness.store import checkpoint
from harness.store.checkpoint import CheckpointError
from harness.store.locks import FileLock, LockBusy
from harness.store.provenance import provenance
from harness.store.tracking import Tracker, TrackingError, git_sha
from harness.suites import make_suite, suite_kind
from harness.training.trainer import IterationLog, Trainer, make_trainer
from metacard.core.config import json_hash, to_json
from metacard.core.device import configure_matmul, resolve_device, uses_tf32

LOCK_NAME = "run.lock"
CHECKPOINT_TAG = "harness.checkpoint"
"""Absolute path of the run's checkpoint: tells this checkpoint's orphans from runs of another folder."""


@dataclass(frozen=True)
class RunOptions:
    tracking_uri: str
    experiment: str = "metacard-bench"
    checkpoint_dir: Path = Path("checkpoints")
    fresh: bool = False
    """Ignore (and overwrite) an existing checkpoint and start a new MLflow run."""
    progress: bool = True
    tags: Mapping[str, str] = field(default_factory=dict)
    """Extra MLflow tags, e.g. ``{"mlflow.parentRunId": ...}`` to nest the run under a study's parent run."""
    on_iteration: Callable[[IterationLog], None] | None = None
    """Called after every logged iteration of every seed (Optuna reports and prunes here; raising stops the
    run as FAILED)."""
    wait_for_lock: bool = False
    """If another process runs this config, wait for it to end (then reuse or resume) instead of refusing."""
    device: str = "cpu"
    """auto, cpu, cuda or cuda:N (docs/device.md): logged as a param and tag, not part of the config hash,
    so a checkpoint resumes on another device."""


@dataclass(frozen=True)
class RunOutcome:
    run_id: str
    status: str
    """"finished", "reused" (an identical run had finished) or "resumed-finished"."""
    metrics: dict[str, float]


SUITE_LABELS = {"metaworld-ml1": "Meta-World ML1", "mujoco": "MuJoCo", "toy": "toy task"}
"""For the status line; reports' display names live in reports/labels.py (the harness does not import reports)."""


def _tags(cfg: RunConfig) -> dict[str, str]:
    # kind: what the run is for, so reports pick benchmark runs only (docs/reports.md);
    # tuning passes kind=trial through RunOptions.tags, which override these
    return {
        # the run's Description in MLflow's UI: its charts' x-axis reads "Step"
        "mlflow.note.content": f"{cfg.method} ({cfg.variant}) on {cfg.env}, seed {cfg.seed}, budget {cfg.budget}."
        " Metric steps (the charts' Step axis) are training environment steps summed over tasks; docs/metrics.md.",
        "kind": "run",
        # group by cell in MLflow's UI for one line per method and variant of one env (README)
        "cell": f"{cfg.env}/{cfg.method}/{cfg.variant}",
        "method": cfg.method,
        "variant": cfg.variant,
        "env": cfg.env,
        "suite": suite_kind(cfg.env),
        "seed": str(cfg.seed),
        "budget": cfg.budget,
        "config_hash": cfg.config_hash,
        "git_sha": git_sha(),
        "torch_threads": str(cfg.threads),
        **provenance(),
    }


def run_name(cfg: RunConfig) -> str:
    """``metacard-no-lcard-door-close-s0``: method, variant unless default, env and seed."""
    variant = "" if cfg.variant == "default" else f"-{cfg.variant}"
    return f"{cfg.method}{variant}-{cfg.env}-s{cfg.seed}"


def _device_tags(device: torch.device, cfg: RunConfig) -> dict[str, str]:
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    return {"device": str(device), "device_name": name, "tf32": str(uses_tf32(device, cfg.precision)).lower()}


class RunBusyError(RuntimeError):
    """Another live process holds this run's lock (the same config in the same experiment and checkpoint folder)."""


def run_folder(cfg: RunConfig, opts: RunOptions) -> Path:
    """Where the run's checkpoint and lock live: keyed by experiment and config hash."""
    return Path(opts.checkpoint_dir) / opts.experiment / cfg.config_hash


def run(cfg: RunConfig, opts: RunOptions) -> RunOutcome:
    """Train ``cfg`` to the end, resuming its checkpoint if there is one; reuse an identical FINISHED run.

    One writer per run: the run's lock (`harness.store.locks.FileLock` beside the checkpoint)
    is held for the whole run; a second identical command raises `RunBusyError` without touching
    anything, unless ``opts.wait_for_lock``.
    """
    return run_seeds([cfg], opts)[0]


def run_seeds(cfgs: Sequence[RunConfig], opts: RunOptions) -> list[RunOutcome]:
    """`run` for configs that differ only in their seed, trained together in one process.

    Every seed is its own MLflow run, config hash, checkpoint and lock, exactly as if run alone; seeds
    with a FINISHED run are reused and not trained; the others train as one batched agent (K seeds),
    in groups by the iteration their checkpoints resume from (seeds killed together resume together).
    Outcomes are in the order of ``cfgs``.
    """
    _check_batchable(cfgs)
    device = resolve_device(opts.device)  # an unavailable device fails here, before the store is touched
    configure_torch(cfgs[0], device)
    trackers = [Tracker(opts.tracking_uri, opts.experiment) for _ in cfgs]
    outcomes: dict[int, RunOutcome] = {}
    for i, (c, tracker) in enumerate(zip(cfgs, trackers, strict=True)):
        if not opts.fresh and (done := tracker.find_finished(c.config_hash)):
            outcomes[i] = RunOutcome(done, "reused", {})
    todo = [i for i in range(len(cfgs)) if i not in outcomes]
    locks: list[FileLock] = []
    try:
        for i in sorted(todo, key=lambda i: cfgs[i].seed):  # one order for every process: no lock cycle
            locks.append(_lock(cfgs[i], opts))
        outcomes.update(_run_locked([cfgs[i] for i in todo], todo, opts, [trackers[i] for i in todo], device))
    finally:
        for lock in locks:
            lock.release()
    return [outcomes[i] for i in range(len(cfgs))]


def configure_torch(cfg: RunConfig, device: torch.device) -> None:
    """Threads, determinism and matmul precision of a run on ``device``."""
    torch.set_num_threads(cfg.threads)
    if device.type == "cpu":
        torch.use_deterministic_algorithms(True)
    else:  # CUDA: same seed, close numbers; bit-identity would cost cuBLAS workspaces and slow scatter kernels
        torch.use_deterministic_algorithms(False)
    configure_matmul(device, cfg.precision)


def build_trainer(cfgs: Sequence[RunConfig], device: torch.device) -> Trainer:
    """The suites, the batched agent and the loop of seeds ``cfgs``, fresh (nothing restored)."""
    cfg = cfgs[0]
    suites = [make_suite(c.env, c.seed, c.suite) for c in cfgs]
    probe = suites[0].make_env()
    agent = get_method(cfg.method).build_seeds(cfg.algo, probe.obs_dim, probe.act_dim, [c.seed for c in cfgs], device)
    probe.close()
    return make_trainer(cfgs, suites, agent)


def _check_batchable(cfgs: Sequence[RunConfig]) -> None:
    if not cfgs:
        raise ValueError("no seeds to run")
    seeds = [c.seed for c in cfgs]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"each seed once: got {seeds}")
    if len({c.cell_key for c in cfgs}) != 1:
        raise ValueError("seeds trained together must share every config value but the seed")


def _lock(cfg: RunConfig, opts: RunOptions) -> FileLock:
    folder = run_folder(cfg, opts)
    lock = FileLock(folder / LOCK_NAME)
    try:
        lock.acquire(None if opts.wait_for_lock else 0)
    except LockBusy as e:
        raise RunBusyError(
            f"already running ({e.holder}): {cfg.method} {cfg.env} seed {cfg.seed}, config {cfg.config_hash}"
            f" of experiment {opts.experiment} (lock {e.path})"
        ) from None
    except OSError as e:
        raise CheckpointError(f"cannot lock the run in checkpoint folder {folder}: {e.strerror or e}") from None
    return lock


@dataclass(frozen=True)
class Resume:
    """A checkpoint to resume: its `checkpoint.Meta` (run id, iteration, ...) and the state of one seed."""

    meta: checkpoint.Meta
    state: dict[str, Any]


@dataclass(frozen=True)
class SeedJob:
    """One seed of a training batch: its place in the caller's order, config, tracker, checkpoint path and the
    checkpoint it resumes (None: a new MLflow run)."""

    index: int
    cfg: RunConfig
    tracker: Tracker
    path: Path
    resume: Resume | None

    @property
    def iteration(self) -> int:
        """The iteration the seed starts from: its checkpoint's, or 0."""
        return 0 if self.resume is None else self.resume.meta.iteration


def _run_locked(
    cfgs: list[RunConfig], index: list[int], opts: RunOptions, trackers: list[Tracker], device: torch.device
) -> dict[int, RunOutcome]:
    """Train the seeds whose locks we hold: every refusal (a foreign checkpoint, another experiment) happens
    for all seeds before any is changed; then one batch per resume iteration."""
    outcomes: dict[int, RunOutcome] = {}
    jobs: list[SeedJob] = []
    for i, c, tracker in zip(index, cfgs, trackers, strict=True):
        # re-checked under the lock: the process that held it may just have finished this config
        if not opts.fresh and (done := tracker.find_finished(c.config_hash)):
            outcomes[i] = RunOutcome(done, "reused", {})
            continue
        path = run_folder(c, opts) / checkpoint.FILE_NAME
        got = None if opts.fresh or not path.exists() else _checked_checkpoint(c, tracker, path)
        if isinstance(got, str):
            outcomes[i] = RunOutcome(got, "reused", {})
        else:
            jobs.append(SeedJob(i, c, tracker, path, got))
    for batch in _batches_by_iteration(jobs):
        outcomes.update(_train_batch(batch, opts, device))
    return outcomes


def _batches_by_iteration(jobs: list[SeedJob]) -> list[list[SeedJob]]:
    """The seeds grouped by the iteration they start from, in iteration order (seeds killed together resume
    together); each group in the order of ``jobs``."""
    groups: dict[int, list[SeedJob]] = {}
    for job in jobs:
        groups.setdefault(job.iteration, []).append(job)
    return [groups[iteration] for iteration in sorted(groups)]


def _train_batch(jobs: list[SeedJob], opts: RunOptions, device: torch.device) -> dict[int, RunOutcome]:
    """Build one agent for the batch's seeds, resume or start each seed's MLflow run, train all together."""
    cfgs = [job.cfg for job in jobs]
    if opts.progress:
        _announce_build(cfgs)
    trainer = build_trainer(cfgs, device)
    started: list[Tracker] = []
    try:
        states = _restore(trainer, jobs)
        for job in jobs:
            _open_run(job, opts, device)
            started.append(job.tracker)
        _save_first_checkpoints(jobs, trainer)
        metrics = _train(jobs, opts, trainer, sum(int(st["env_steps"]) for st in states))
    except TrackingError:
        raise  # no tracker.end: the server is failing; the checkpoint predates the iteration that failed to log
    except (KeyboardInterrupt, Exception) as e:
        _end_started(started, e)
        raise
    finally:
        trainer.close()
    return _finish(jobs, metrics)


def _announce_build(cfgs: list[RunConfig]) -> None:
    """One line before the first bar: building an ML1 suite, its env workers and the agent takes ~10-25 s."""
    cfg = cfgs[0]
    label = SUITE_LABELS[suite_kind(cfg.env)]
    seeds = "seed " + " ".join(str(c.seed) for c in cfgs)
    print(f"harness: building {cfg.env} ({label}) and the {cfg.method} agent, {seeds} …", file=sys.stderr, flush=True)


def _restore(trainer: Trainer, jobs: list[SeedJob]) -> list[dict[str, Any]]:
    """Load each seed's checkpoint, or its fresh state, into ``trainer``; the states loaded, in seed order."""
    fresh = trainer.state_dicts()
    states = [fresh[k] if job.resume is None else job.resume.state for k, job in enumerate(jobs)]
    try:
        trainer.load_state_dicts(states)
    except Exception as e:  # noqa: BLE001 - shapes or keys of another code version
        raise _misfit(jobs, e) from None
    return states


def _misfit(jobs: list[SeedJob], error: Exception) -> CheckpointError:
    """End every resumed seed's run KILLED, with why its checkpoint does not fit this code; the error naming the
    first of them."""
    reasons = []
    for job in jobs:
        if job.resume is not None:
            reasons.append(
                f"checkpoint {job.path} does not fit this code version: {type(error).__name__}: {_first_line(error)}"
            )
            job.tracker.end(job.resume.meta.run_id, "KILLED", reasons[-1])
    more = f" (and {len(reasons) - 1} more seed(s))" if len(reasons) > 1 else ""
    return CheckpointError(f"{reasons[0]}{more}; the run stays KILLED; rerun with --fresh")


def _open_run(job: SeedJob, opts: RunOptions, device: torch.device) -> None:
    """Continue the seed's MLflow run; or end its orphans and start a new one."""
    tracker, cfg = job.tracker, job.cfg
    if job.resume is not None:
        tracker.resume(job.resume.meta.run_id)
        tracker.set_tags(_device_tags(device, cfg))  # the device it resumed on (may differ from the first)
        return
    _end_orphans(tracker, cfg, job.path)
    tags = {**_tags(cfg), **_device_tags(device, cfg), CHECKPOINT_TAG: str(job.path.resolve()), **opts.tags}
    tracker.start(run_name(cfg), tags, {**cfg.params(), "device": str(device)})


def _save_first_checkpoints(jobs: list[SeedJob], trainer: Trainer) -> None:
    """Iteration 0 of every new run before any training (a kill from here on leaves a resumable run, never an
    orphan), then its ``config.json``."""
    _save_all(jobs, trainer, only=[job.resume is None for job in jobs])
    for job in jobs:
        if job.resume is None:
            job.tracker.log_dict(json.loads(to_json(job.cfg)), "config.json")


def _end_started(trackers: list[Tracker], error: BaseException) -> None:
    """End the runs already started or resumed with the status and reason that ``error`` calls for."""
    status, reason = _end_status(error)
    for tracker in trackers:
        tracker.end(tracker.run_id, status, reason)


def _end_status(error: BaseException) -> tuple[str, str]:
    """KILLED, resumable by rerunning the same command, after an interrupt or a checkpoint error (e.g. a full or
    read-only checkpoint folder); FAILED after anything else."""
    if isinstance(error, KeyboardInterrupt):
        return "KILLED", "interrupted (SIGINT); rerun the same command to resume"
    if isinstance(error, CheckpointError):
        return "KILLED", str(error)
    return "FAILED", f"{type(error).__name__}: {_first_line(error)}"


def _finish(jobs: list[SeedJob], metrics: list[dict[str, float]]) -> dict[int, RunOutcome]:
    """Log each seed's last checkpoint as an artifact and end its run FINISHED; the outcomes by the caller's index."""
    out = {}
    for job, m in zip(jobs, metrics, strict=True):
        job.tracker.log_artifact(job.path, "checkpoints")
        job.tracker.finish("FINISHED")
        out[job.index] = RunOutcome(job.tracker.run_id, "finished" if job.resume is None else "resumed-finished", m)
    return out


def _checked_checkpoint(cfg: RunConfig, tracker: Tracker, path: Path) -> Resume | str | None:
    """The checkpoint to resume, the id of its run if that FINISHED, or None if its run was deleted.

    Every refusal happens before anything is changed (checkpoint and MLflow run untouched).
    """
    meta, state = checkpoint.load(path)
    if json_hash(meta.config) != meta.config_hash or meta.config_hash != cfg.config_hash:
        raise CheckpointError(
            f"checkpoint {path} holds config {meta.config_hash} (stored JSON hashes to"
            f" {json_hash(meta.config)}), not this run's config {cfg.config_hash}; nothing was changed;"
            " move it away or rerun with --fresh"
        )
    info = tracker.run_info(meta.run_id)
    if info is None:
        return None  # the run was deleted from this store: start over
    status, experiment_id = info
    if experiment_id != tracker.experiment_id:
        raise CheckpointError(
            f"checkpoint {path} belongs to MLflow run {meta.run_id} of another experiment (id {experiment_id});"
            " nothing was changed; move it away or rerun with --fresh"
        )
    if status == "FINISHED":
        return meta.run_id
    if status == "RUNNING":  # we hold its lock, so the process that ran it is dead
        tracker.end(meta.run_id, "KILLED", f"its process died (lock free); resumed by {_me()}")
    return Resume(meta, state)


def _end_orphans(tracker: Tracker, cfg: RunConfig, ckpt_path: Path) -> None:
    """RUNNING runs of this config and checkpoint with no checkpoint to resume (killed before format 2
    wrote one at iteration 0, or between creating the run and that write) end as KILLED."""
    for orphan in tracker.find_runs(cfg.config_hash, "RUNNING"):
        if orphan.data.tags.get(CHECKPOINT_TAG) == str(ckpt_path.resolve()):
            tracker.end(orphan.info.run_id, "KILLED", f"killed before its first checkpoint; superseded by {_me()}")


def _save_all(jobs: list[SeedJob], trainer: Trainer, only: list[bool] | None = None) -> None:
    """Each seed's checkpoint (or those ``only`` marks), from one read of the batched agent's state."""
    for k, state in enumerate(trainer.state_dicts()):
        if only is not None and not only[k]:
            continue
        tracker, cfg = jobs[k].tracker, jobs[k].cfg
        assert tracker.run_id is not None
        meta = checkpoint.Meta(
            tracker.run_id,
            cfg.config_hash,
            to_json(cfg),
            tracker.experiment_name,
            trainer.iteration,
            state["env_steps"],
        )
        checkpoint.save(jobs[k].path, meta, state)


def _me() -> str:
    return f"pid {os.getpid()}, host {socket.gethostname()}"


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else ""


def _train(jobs: list[SeedJob], opts: RunOptions, trainer: Trainer, env_steps: int) -> list[dict[str, float]]:
    """Iterate to the end from ``env_steps`` (all seeds' so far); log every seed's metrics to its own run;
    the last metrics per seed."""
    sch = jobs[0].cfg.schedule
    bar = _progress_bar([job.cfg for job in jobs], opts, trainer, env_steps)
    last: list[dict[str, float]] = [{} for _ in jobs]
    try:
        while trainer.iteration < sch.num_iterations:
            wall0, cpu0 = time.perf_counter(), time.process_time()
            logs = trainer.run_iteration(time.perf_counter)
            spent = {
                "time/iteration_s": time.perf_counter() - wall0,
                "time/iteration_cpu_s": time.process_time() - cpu0,
            }
            _log_iteration(jobs, logs, last, spent, opts)
            iteration = logs[0].iteration
            if iteration % sch.checkpoint_every == 0 or iteration == sch.num_iterations:
                _save_all(jobs, trainer)
            bar.update(sum(log.env_steps for log in logs) - bar.n)
            bar.set_postfix(**_bar_postfix(last[0], iteration, sch.num_iterations))
    finally:
        bar.close()  # before a failure's one line (harness/cli.py), which then starts a line of its own
    return last


def _progress_bar(cfgs: list[RunConfig], opts: RunOptions, trainer: Trainer, env_steps: int) -> tqdm:
    """The env-step bar of all seeds together, from ``env_steps``; disabled without ``opts.progress``."""
    cfg, k = cfgs[0], len(cfgs)
    seeds = f" seed {cfg.seed}" if k == 1 else f" seeds {','.join(str(c.seed) for c in cfgs)}"
    return tqdm(
        total=trainer.total_env_steps() * k,
        initial=env_steps,
        unit="step",
        disable=not opts.progress,
        file=sys.stderr,
        dynamic_ncols=True,
        desc=f"{cfg.method} {cfg.env}" + ("" if k == 1 else seeds),
    )


def _log_iteration(
    jobs: list[SeedJob],
    logs: list[IterationLog],
    last: list[dict[str, float]],
    spent: dict[str, float],
    opts: RunOptions,
) -> None:
    """Every seed's metrics of one iteration to its own run (and into its ``last``), latents where it evaluated."""
    for job, log, seen in zip(jobs, logs, last, strict=True):
        log.metrics.update(spent)  # the batch's wall and process-CPU time: K batched seeds share them
        job.tracker.log_metrics(log.metrics, log.env_steps)
        seen.update(log.metrics)
        if log.evals:
            _log_latents(job.tracker, log)
        if opts.on_iteration is not None:
            opts.on_iteration(log)


def _bar_postfix(metrics: dict[str, float], iteration: int, num_iterations: int) -> dict[str, str]:
    """The bar's iteration, success rate per evaluated split and test return, from the first seed's metrics."""
    ev = {k.split("/")[1]: v for k, v in metrics.items() if k.endswith("/success_rate") and k.startswith("eval/")}
    return {
        "it": f"{iteration}/{num_iterations}",
        **{f"{k}_succ": f"{v:.2f}" for k, v in ev.items()},
        "test_ret": f"{metrics.get('eval/test/return', float('nan')):.1f}",
    }


def _log_latents(tracker: Tracker, log: IterationLog) -> None:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "latents.npz"
        res = log.evals
        np.savez(
            path,
            z=np.concatenate([r.latents for r in res.values()]),
            task_index=np.concatenate([r.task_index for r in res.values()]),
            split=np.concatenate([np.full(len(r.task_index), s) for s, r in res.items()]),
            env_steps=np.asarray(log.env_steps),
        )
        tracker.log_artifact(path)
