"""Where a report's runs come from: an MLflow store, the results dataset, or both together.

Every source gives the same three things: the runs frame of `reports.collect.load_runs` (``RUN_COLUMNS``),
their curves (``CURVE_COLUMNS``) and an artifact by run id (``latents.npz`` for Fig. 6). Tables and figures
read a source, so a user's new method in their own store renders beside the published rows of ``results/``
(`Combined`); a configuration in both resolves like any duplicate (`collect.resolve_duplicates`: the latest
FINISHED run).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import pandas as pd

from reports.collect import (
    CURVE_COLUMNS,
    EVAL_METRICS,
    RUN_COLUMNS,
    download_artifact,
    load_curves,
    load_runs,
)
from reports.results import TSNE_ARTIFACT, TSNE_FIELD, final_value, latents_arrays, load_records, tsne_arrays

RESULTS_EXPERIMENT = "results"
"""The ``experiment`` column of dataset runs."""
RESULTS_RUN_PREFIX = "results:"
"""Dataset runs' ``run_id``: this prefix and the file's path, unique beside any store's ids."""


class RunSource(Protocol):
    def describe(self) -> str:
        """Where the runs are, for error messages ("the store", "results/small")."""

    def runs(self) -> pd.DataFrame:
        """One row per run, ``collect.RUN_COLUMNS``."""

    def curves(self, runs: pd.DataFrame) -> pd.DataFrame:
        """The evaluation histories of exactly ``runs`` (a filtered `runs` frame), ``collect.CURVE_COLUMNS``."""

    def artifact(self, run_id: str, name: str, dst_dir: Path) -> Path | None:
        """Artifact ``name`` of run ``run_id`` written under ``dst_dir``; None if the run has none."""


@dataclass(frozen=True)
class StoreSource:
    tracking_uri: str
    experiments: Sequence[str] | None = None
    include_unfinished: bool = False
    kinds: Sequence[str] | None = ("run",)

    def describe(self) -> str:
        return f"experiments {list(self.experiments)}" if self.experiments else "the store"

    def runs(self) -> pd.DataFrame:
        return load_runs(self.tracking_uri, self.experiments, self.include_unfinished, self.kinds)

    def curves(self, runs: pd.DataFrame) -> pd.DataFrame:
        return load_curves(self.tracking_uri, runs=runs)

    def artifact(self, run_id: str, name: str, dst_dir: Path) -> Path | None:
        return download_artifact(self.tracking_uri, run_id, name, dst_dir)


@dataclass(frozen=True)
class ResultsSource:
    """The committed dataset (`reports.results`): one or more folders or files."""

    roots: Sequence[Path]
    kinds: Sequence[str] | None = ("run",)
    _records: dict[str, dict[str, Any]] = field(default_factory=dict, init=False, repr=False, compare=False)

    def describe(self) -> str:
        return ", ".join(str(root) for root in self.roots)

    def records(self) -> dict[str, dict[str, Any]]:
        """Run id -> record, read and checked once."""
        if not self._records:
            for path, record in load_records(self.roots):
                self._records[f"{RESULTS_RUN_PREFIX}{path.as_posix()}"] = record
        return self._records

    def runs(self) -> pd.DataFrame:
        rows = []
        for run_id, record in self.records().items():
            if self.kinds is not None and record.get("kind", "run") not in self.kinds:
                continue
            row: dict[str, Any] = {
                "run_id": run_id,
                "experiment": RESULTS_EXPERIMENT,
                "status": "FINISHED",
                "kind": record.get("kind", "run"),
                "start_time": record["source"]["start_time"],
                "end_time": record["source"]["end_time"],
            }
            row.update({name: record.get(name) for name in RUN_COLUMNS if name in record and name not in row})
            row.update({key: final_value(record, key) for key in EVAL_METRICS})
            rows.append(row)
        frame = pd.DataFrame(rows, columns=list(RUN_COLUMNS))
        frame["seed"] = frame["seed"].astype(int)
        return frame.sort_values(["method", "variant", "env", "seed", "budget"], ignore_index=True)

    def curves(self, runs: pd.DataFrame) -> pd.DataFrame:
        parts = []
        records = self.records()
        for run in runs.to_dict("records"):
            record = records[run["run_id"]]
            columns = record["evaluations"]
            for key in EVAL_METRICS:
                if key not in columns["metrics"]:
                    continue
                _, split, metric = key.split("/")
                points = [(s, v) for s, v in zip(columns["env_steps"], columns["metrics"][key], strict=True)]
                points = [(s, v) for s, v in points if v is not None]
                tags = {c: run[c] for c in ("run_id", "method", "variant", "env", "suite", "seed", "budget")}
                parts.append(pd.DataFrame(points, columns=["step", "value"]).assign(**tags, split=split, metric=metric))
        if not parts:
            return pd.DataFrame(columns=list(CURVE_COLUMNS))
        return pd.concat(parts, ignore_index=True)[list(CURVE_COLUMNS)]

    def artifact(self, run_id: str, name: str, dst_dir: Path) -> Path | None:
        """``latents.npz`` from a record's ``latents``, ``latents_tsne.npz`` from its `TSNE_FIELD`."""
        record = self.records().get(run_id)
        field, to_arrays = {"latents.npz": ("latents", latents_arrays), TSNE_ARTIFACT: (TSNE_FIELD, tsne_arrays)}.get(
            name, (None, None)
        )
        if record is None or field is None or record.get(field) is None:
            return None
        dst_dir.mkdir(parents=True, exist_ok=True)
        path = dst_dir / name
        np.savez(path, **to_arrays(record[field]))
        return path


@dataclass(frozen=True)
class Combined:
    """The union of several sources; each run's curves and artifacts come from the source that holds it."""

    sources: Sequence[RunSource]

    def describe(self) -> str:
        return " and ".join(source.describe() for source in self.sources)

    def runs(self) -> pd.DataFrame:
        frames = [source.runs() for source in self.sources]
        frames = [frame for frame in frames if not frame.empty]
        if not frames:
            return self.sources[0].runs()
        frame = pd.concat(frames, ignore_index=True)
        return frame.sort_values(["method", "variant", "env", "seed", "budget"], ignore_index=True)

    def _owner(self, run_id: str) -> RunSource:
        store = [s for s in self.sources if not isinstance(s, ResultsSource)]
        if run_id.startswith(RESULTS_RUN_PREFIX):
            return next(s for s in self.sources if isinstance(s, ResultsSource) and run_id in s.records())
        return store[0]

    def curves(self, runs: pd.DataFrame) -> pd.DataFrame:
        parts = []
        for source in self.sources:
            mine = runs[[self._owner(run_id) is source for run_id in runs["run_id"]]]
            if not mine.empty:
                parts.append(source.curves(mine))
        if not parts:
            return pd.DataFrame(columns=list(CURVE_COLUMNS))
        return pd.concat(parts, ignore_index=True)

    def artifact(self, run_id: str, name: str, dst_dir: Path) -> Path | None:
        return self._owner(run_id).artifact(run_id, name, dst_dir)


def make_source(
    tracking_uri: str | None,
    results: Sequence[Path] | None,
    experiments: Sequence[str] | None = None,
    include_unfinished: bool = False,
    kinds: Sequence[str] | None = ("run",),
) -> RunSource:
    """The source of ``--tracking-uri`` and/or ``--results`` (both: their union)."""
    sources: list[RunSource] = []
    if tracking_uri is not None:
        sources.append(StoreSource(tracking_uri, experiments, include_unfinished, kinds))
    if results:
        sources.append(ResultsSource(tuple(Path(r) for r in results), kinds))
    if not sources:
        raise ValueError("a report needs --tracking-uri or --results")
    return sources[0] if len(sources) == 1 else Combined(sources)
