"""How one ``harness tune`` command runs its study (``StudyOptions``) and what it reports back (``TuneResult``)."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

PRUNERS = ("median", "hyperband", "halving", "none")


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
    device: str = "cpu"
    """Where every trial's runs train (docs/device.md); not part of their config hashes."""
    trial_seeds: bool = False
    """Train the seeds of one trial and task together in one process as one batched agent
    (`harness.run.run_seeds`) instead of one after another. The objective is the same
    (up to float rounding), so it is not part of the study's signature; the intermediate values come in
    another order (docs/tuning.md)."""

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
