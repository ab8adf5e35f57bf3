"""One run, end to end: build, train, evaluate, track, checkpoint, resume.

The same command resumes a killed run: its checkpoint (under ``checkpoint_dir``, keyed by
experiment and config hash) names the MLflow run to continue, and metric steps already
logged are not logged again. A run already FINISHED with the same config hash is reused.

Safety (issue #16): a lock per run folder admits one writer; the first checkpoint is written at
iteration 0, before any training; a checkpoint is resumed only if its config hash, format and
experiment match, and a RUNNING run whose lock is free (its process died) is marked KILLED,
then resumed. Runs the harness ends early carry the reason in tag ``harness.end_reason``.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import tempfile
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from harness import checkpoint
from harness.checkpoint import CheckpointError
from harness.config import RunConfig
from harness.locks import FileLock, LockBusy
from harness.registry import get_method
from harness.suites import make_suite, suite_kind
from harness.tracking import Tracker, git_sha
from harness.trainer import IterationLog, Trainer, make_trainer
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
    """Called after every logged iteration (Optuna reports and prunes here; raising stops the run as FAILED)."""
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
        # the run's Description in MLflow's UI: its charts' x-axis reads "Step" (issue #15)
        "mlflow.note.content": f"{cfg.method} ({cfg.variant}) on {cfg.env}, seed {cfg.seed}, budget {cfg.budget}."
        " Metric steps (the charts' Step axis) are training environment steps summed over tasks; docs/metrics.md.",
        "kind": "run",
        "method": cfg.method,
        "variant": cfg.variant,
        "env": cfg.env,
        "suite": suite_kind(cfg.env),
        "seed": str(cfg.seed),
        "budget": cfg.budget,
        "config_hash": cfg.config_hash,
        "git_sha": git_sha(),
        "torch_threads": str(cfg.threads),
    }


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

    One writer per run (issue #16): the run's lock (`harness.locks.FileLock` beside the checkpoint)
    is held for the whole run; a second identical command raises `RunBusyError` without touching
    anything, unless ``opts.wait_for_lock``.
    """
    device = resolve_device(opts.device)  # an unavailable device fails here, before the store is touched
    torch.set_num_threads(cfg.threads)
    if device.type == "cpu":
        torch.use_deterministic_algorithms(True)
    else:  # CUDA: same seed, close numbers; bit-identity would cost cuBLAS workspaces and slow scatter kernels
        torch.use_deterministic_algorithms(False)
    configure_matmul(device, cfg.precision)
    tracker = Tracker(opts.tracking_uri, opts.experiment)
    if not opts.fresh and (done := tracker.find_finished(cfg.config_hash)):
        return RunOutcome(done, "reused", {})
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
    try:
        return _run_locked(cfg, opts, tracker, folder / checkpoint.FILE_NAME, device)
    finally:
        lock.release()


def _run_locked(
    cfg: RunConfig, opts: RunOptions, tracker: Tracker, ckpt_path: Path, device: torch.device
) -> RunOutcome:
    # re-checked under the lock: the process that held it may just have finished this config
    if not opts.fresh and (done := tracker.find_finished(cfg.config_hash)):
        return RunOutcome(done, "reused", {})
    found = None if opts.fresh or not ckpt_path.exists() else _checked_checkpoint(cfg, tracker, ckpt_path)
    if isinstance(found, str):
        return RunOutcome(found, "reused", {})

    if opts.progress:  # building an ML1 suite, its env workers and the agent takes ~10-25 s before the first bar
        label = SUITE_LABELS[suite_kind(cfg.env)]
        print(f"harness: building {cfg.env} ({label}) and the {cfg.method} agent …", file=sys.stderr, flush=True)
    suite = make_suite(cfg.env, cfg.seed, cfg.suite)
    spec = get_method(cfg.method)
    probe = suite.make_env()
    agent = spec.build_seeds(cfg.algo, probe.obs_dim, probe.act_dim, [cfg.seed], device)
    probe.close()
    trainer = make_trainer(cfg, suite, agent)
    try:
        if found is not None:
            meta, state = found
            try:
                trainer.load_state_dict(state)
            except Exception as e:  # noqa: BLE001 - shapes or keys of another code version
                reason = f"checkpoint {ckpt_path} does not fit this code version: {type(e).__name__}: {_first_line(e)}"
                tracker.end(meta.run_id, "KILLED", reason)
                raise CheckpointError(f"{reason}; the run stays KILLED; rerun with --fresh") from None
            tracker.resume(meta.run_id)
            tracker.set_tags(_device_tags(device, cfg))  # the device it resumed on (may differ from the first)
        else:
            _end_orphans(tracker, cfg, ckpt_path)
            tags = {**_tags(cfg), **_device_tags(device, cfg), CHECKPOINT_TAG: str(ckpt_path.resolve()), **opts.tags}
            tracker.start(f"{cfg.method}-{cfg.env}-s{cfg.seed}", tags, {**cfg.params(), "device": str(device)})
            # iteration 0 before any training: a kill from here on leaves a resumable run, never an orphan
            _save(cfg, tracker, trainer, ckpt_path)
            tracker.log_dict(json.loads(to_json(cfg)), "config.json")
        metrics = _train(cfg, opts, trainer, tracker, ckpt_path)
    except KeyboardInterrupt:
        if tracker.run_id is not None:
            tracker.end(tracker.run_id, "KILLED", "interrupted (SIGINT); rerun the same command to resume")
        raise
    except CheckpointError as e:
        if tracker.run_id is not None:  # e.g. a full or read-only checkpoint folder: resumable later
            tracker.end(tracker.run_id, "KILLED", str(e))
        raise
    except Exception as e:
        if tracker.run_id is not None:
            tracker.end(tracker.run_id, "FAILED", f"{type(e).__name__}: {_first_line(e)}")
        raise
    finally:
        trainer.close()
    tracker.log_artifact(ckpt_path, "checkpoints")
    tracker.finish("FINISHED")
    return RunOutcome(tracker.run_id, "finished" if found is None else "resumed-finished", metrics)


def _checked_checkpoint(
    cfg: RunConfig, tracker: Tracker, path: Path
) -> tuple[checkpoint.Meta, dict[str, Any]] | str | None:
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
    return meta, state


def _end_orphans(tracker: Tracker, cfg: RunConfig, ckpt_path: Path) -> None:
    """RUNNING runs of this config and checkpoint with no checkpoint to resume (killed before format 2
    wrote one at iteration 0, or between creating the run and that write) end as KILLED."""
    for orphan in tracker.find_runs(cfg.config_hash, "RUNNING"):
        if orphan.data.tags.get(CHECKPOINT_TAG) == str(ckpt_path.resolve()):
            tracker.end(orphan.info.run_id, "KILLED", f"killed before its first checkpoint; superseded by {_me()}")


def _save(cfg: RunConfig, tracker: Tracker, trainer: Trainer, path: Path) -> None:
    assert tracker.run_id is not None
    meta = checkpoint.Meta(
        tracker.run_id, cfg.config_hash, to_json(cfg), tracker.experiment_name, trainer.iteration, trainer.env_steps
    )
    checkpoint.save(path, meta, trainer.state_dict())


def _me() -> str:
    return f"pid {os.getpid()}, host {socket.gethostname()}"


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else ""


def _train(cfg: RunConfig, opts: RunOptions, trainer: Trainer, tracker: Tracker, ckpt_path: Path) -> dict[str, float]:
    sch = cfg.schedule
    bar = tqdm(
        total=trainer.total_env_steps(),
        initial=trainer.env_steps,
        unit="step",
        disable=not opts.progress,
        file=sys.stderr,
        dynamic_ncols=True,
        desc=f"{cfg.method} {cfg.env}",
    )
    last: dict[str, float] = {}
    while trainer.iteration < sch.num_iterations:
        log = trainer.run_iteration(time.perf_counter)
        tracker.log_metrics(log.metrics, log.env_steps)
        last.update(log.metrics)
        if log.evals:
            _log_latents(tracker, log)
        if opts.on_iteration is not None:
            opts.on_iteration(log)
        if log.iteration % sch.checkpoint_every == 0 or log.iteration == sch.num_iterations:
            _save(cfg, tracker, trainer, ckpt_path)
        bar.update(log.env_steps - bar.n)
        ev = {k.split("/")[1]: v for k, v in last.items() if k.endswith(("/success_rate",)) and k.startswith("eval/")}
        bar.set_postfix(
            it=f"{log.iteration}/{sch.num_iterations}",
            **{f"{k}_succ": f"{v:.2f}" for k, v in ev.items()},
            test_ret=f"{last.get('eval/test/return', float('nan')):.1f}",
        )
    bar.close()
    return last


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
