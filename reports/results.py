"""The results dataset: one JSON file per finished benchmark run, committed under ``results/``.

A record holds everything a table, a curve, a t-SNE panel or a rerun needs, and nothing of the store it
came from that a reader could not check: the resolved config and its hash, the run's tags (method,
variant, env, suite, seed, budget, code commit), where it ran (CPU model, library versions), its wall
and CPU time, every evaluation point with its diagnostics, and the latest latent means.

Layout: ``<root>/<budget>/<env>/<method>[-<variant>]/seed<k>.json`` (`record_path`); the variant
``default`` adds no suffix. A file is written by `dumps`, one top-level key per line and one metric
per line, so a diff of two versions names the values that changed.

Reading (`load_records`) checks every file before any is used: an unknown schema version, a truncated
file or a config that does not hash to its ``config_hash`` raises `ResultsError` (one line, naming the
file), so an import or a table never starts from a half-valid dataset.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from reports.errors import ReportInputError

SCHEMA = "metacard-bench/result"
SCHEMA_VERSION = 1
"""Bumped when a field changes meaning; readers refuse versions they do not know."""

TAG_FIELDS: tuple[str, ...] = ("method", "variant", "env", "suite", "budget", "config_hash", "git_sha", "kind")
"""Run tags copied as top-level fields (``seed`` is stored as an int)."""
HOST_TAGS: dict[str, str] = {
    "cpu_model": "host.cpu_model",
    "python": "host.python",
    "device": "device",
    "device_name": "device_name",
    "torch_threads": "torch_threads",
}
"""Where the run ran: record field -> run tag."""
VERSION_TAG_PREFIX = "version."
DIAGNOSTIC_KEYS: tuple[str, ...] = (
    "train/alpha",
    "train/log_pi_mean",
    "train/q_mean",
    "train/kl",
    "train/posterior_std_mean",
)
"""Per-iteration diagnostics of docs/metrics.md kept at each evaluation, beside every ``eval/*`` and ``diag/*``
key and MetaCARD's ``train/card/*``, ``train/grad/*`` and ``train/weight/*``."""
DIAGNOSTIC_PREFIXES: tuple[str, ...] = ("eval/", "diag/", "train/card/", "train/grad/", "train/weight/")
TIME_KEYS = ("time/iteration_s", "time/iteration_cpu_s")
"""Summed over a run's iterations into its ``wall_s`` and ``cpu_s``."""
IMPORT_TAG_PREFIX = "results."
"""Tags an imported run carries so that exporting it again writes the same file (`record_from_run`)."""
LATENT_DECIMALS = 6
TSNE_ARTIFACT = "latents_tsne.npz"
"""The t-SNE study's re-embedding of a run (written by `harness.studies.study`), exported into `TSNE_FIELD`."""
TSNE_FIELD = "latents_tsne"
"""Optional record field: the t-SNE study's re-embedding of the run (``latents_tsne.npz``), present only once
the run was embedded (`tsne_field`); records without it read as before."""
TSNE_TRIAL_TAGS = ("tsne.trials", "tsne.tasks")
"""The run tags that name an embedding's trials per task and test tasks (`harness.studies.study`)."""


class ResultsError(ReportInputError):
    """A results file or folder that cannot be used (one line, naming the file)."""


def config_hash(config: Mapping[str, Any]) -> str:
    """The harness's config hash (`metacard.core.config.json_hash` of `to_json`): 16 hex digits of the SHA-256
    of the config's canonical JSON (sorted keys)."""
    return hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()[:16]


def record_path(record: Mapping[str, Any]) -> Path:
    """``<budget>/<env>/<method>[-<variant>]/seed<k>.json``, relative to the dataset's root."""
    cell = record["method"] if record["variant"] == "default" else f"{record['method']}-{record['variant']}"
    return Path(record["budget"], record["env"], cell, f"seed{record['seed']}.json")


def command(config: Mapping[str, Any]) -> str:
    """The ``harness run`` command line of a config's method, env, seed, budget, variant, threads and precision;
    values the budget does not set (``--set``) are in ``config``, which ``harness reproduce`` reruns exactly."""
    parts = ["harness run", f"--method {config['method']}", f"--env {config['env']}", f"--seed {config['seed']}"]
    parts.append(f"--budget {config['budget']}")
    if config["variant"] != "default":
        parts.append(f"--variant {config['variant']}")
    parts.append(f"--threads {config['threads']}")
    if config.get("precision", "fp32") != "fp32":
        parts.append(f"--precision {config['precision']}")
    return " ".join(parts)


def grad_steps_per_iteration(config: Mapping[str, Any]) -> int:
    """Gradient steps of one training iteration (`harness.config.schedule`): SAC-family ``num_train_steps_per_itr``
    updates, or PPO's epochs × minibatches."""
    schedule = config["schedule"]
    if "num_train_steps_per_itr" in schedule:
        return int(schedule["num_train_steps_per_itr"])
    return int(schedule["num_epochs"]) * int(schedule["num_minibatches"])


def _finite(value: float) -> float | None:
    return None if math.isnan(value) or math.isinf(value) else float(value)


def _kept(key: str) -> bool:
    return key.startswith(DIAGNOSTIC_PREFIXES) or key in DIAGNOSTIC_KEYS


def evaluations(histories: Mapping[str, Sequence[tuple[int, float]]], config: Mapping[str, Any]) -> dict[str, Any]:
    """The evaluation points of a run, column-wise: ``env_steps``, ``iteration``, ``grad_steps`` and one list per
    kept metric (None where a key was not logged at that step). Evaluation steps are those of ``eval/*`` keys;
    ``histories`` maps a key to its (step, value) points (a step logged twice keeps its last value)."""
    last = {key: dict(points) for key, points in histories.items()}
    steps = sorted({step for key, points in last.items() if key.startswith("eval/") for step in points})
    iterations = [last.get("progress/iteration", {}).get(step) for step in steps]
    per_iteration = grad_steps_per_iteration(config)
    metrics = {
        key: [_finite(points[step]) if step in points else None for step in steps]
        for key, points in sorted(last.items())
        if _kept(key)
    }
    metrics = {key: values for key, values in metrics.items() if any(v is not None for v in values)}
    return {
        "env_steps": steps,
        "iteration": [None if i is None else int(i) for i in iterations],
        "grad_steps": [None if i is None else int(i) * per_iteration for i in iterations],
        "metrics": metrics,
    }


def latents_field(npz: Mapping[str, np.ndarray] | None) -> dict[str, Any] | None:
    """The compact form of a ``latents.npz`` (z rounded to `LATENT_DECIMALS`)."""
    if npz is None:
        return None
    z = np.asarray(npz["z"], dtype=np.float64)
    return {
        "env_steps": int(np.asarray(npz["env_steps"])),
        "split": [str(s) for s in np.asarray(npz["split"])],
        "task_index": [int(i) for i in np.asarray(npz["task_index"])],
        "z": [[round(float(v), LATENT_DECIMALS) for v in row] for row in z.reshape(len(z), -1)],
    }


def _rounded(rows: np.ndarray) -> list[list[float]]:
    rows = np.asarray(rows, dtype=np.float64)
    return [[round(float(v), LATENT_DECIMALS) for v in row] for row in rows.reshape(len(rows), -1)]


def tsne_field(npz: Mapping[str, np.ndarray] | None, tags: Mapping[str, str]) -> dict[str, Any] | None:
    """The compact form of a ``latents_tsne.npz``: ``trials`` and ``tasks`` (its run's tags, else counted
    from ``task_index``), ``split``,
    ``task_index``, ``z`` and the untrained encoder's ``z_untrained`` (6 decimals). The raw context
    features of the npz are left out: [K, 2·O + A + 1] numbers would be most of the dataset's bytes."""
    if npz is None:
        return None
    task_index = [int(i) for i in np.asarray(npz["task_index"])]
    tasks = len(set(task_index))  # an embedding logged without the tags: its own counts
    field: dict[str, Any] = {
        "trials": int(tags.get(TSNE_TRIAL_TAGS[0], len(task_index) // max(tasks, 1))),
        "tasks": int(tags.get(TSNE_TRIAL_TAGS[1], tasks)),
        "split": [str(s) for s in np.asarray(npz["split"])],
        "task_index": task_index,
        "z": _rounded(npz["z"]),
    }
    if "z_untrained" in npz:
        field["z_untrained"] = _rounded(npz["z_untrained"])
    return field


def tsne_arrays(field: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """The arrays of a ``latents_tsne.npz`` from a record's `TSNE_FIELD` (no context features)."""
    arrays = {
        "z": np.asarray(field["z"], dtype=np.float64),
        "task_index": np.asarray(field["task_index"], dtype=np.int64),
        "split": np.asarray(field["split"]),
    }
    if "z_untrained" in field:
        arrays["z_untrained"] = np.asarray(field["z_untrained"], dtype=np.float64)
    return arrays


def latents_arrays(field: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """The arrays of ``latents.npz`` (`harness.run`) from a record's ``latents``."""
    return {
        "z": np.asarray(field["z"], dtype=np.float64),
        "task_index": np.asarray(field["task_index"], dtype=np.int64),
        "split": np.asarray(field["split"]),
        "env_steps": np.asarray(field["env_steps"]),
    }


def build_record(
    tags: Mapping[str, str],
    config: Mapping[str, Any],
    histories: Mapping[str, Sequence[tuple[int, float]]],
    source: Mapping[str, Any],
    latents: Mapping[str, np.ndarray] | None,
    latents_tsne: Mapping[str, np.ndarray] | None = None,
) -> dict[str, Any]:
    """One record from what a store holds of a run: its tags, ``config.json``, metric histories and ``latents.npz``
    (and `TSNE_FIELD` where the run holds a ``latents_tsne.npz``).

    ``source``: ``run_id``, ``experiment``, ``start_time``, ``end_time`` (ms). An imported run's
    ``results.*`` tags (`IMPORT_TAG_PREFIX`) win over the store's own, so a round trip writes the same file.
    """
    imported = {k.removeprefix(IMPORT_TAG_PREFIX): v for k, v in tags.items() if k.startswith(IMPORT_TAG_PREFIX)}
    times = {key: sum(v for _, v in dict(histories.get(key, [])).items()) for key in TIME_KEYS}
    if "wall_s" in imported:
        wall, cpu = float(imported["wall_s"]), (None if imported["cpu_s"] == "none" else float(imported["cpu_s"]))
    elif histories.get(TIME_KEYS[0]):
        wall, cpu = times[TIME_KEYS[0]], times[TIME_KEYS[1]] if histories.get(TIME_KEYS[1]) else None
    else:  # runs logged before the per-iteration times: the MLflow run's span (a resumed run's downtime included)
        wall, cpu = (source["end_time"] - source["start_time"]) / 1000.0, None
    record: dict[str, Any] = {"schema": SCHEMA, "schema_version": SCHEMA_VERSION}
    record.update({name: tags.get(name) for name in TAG_FIELDS})
    record["kind"] = record["kind"] or "run"
    record["seed"] = int(tags["seed"])
    record["command"] = command(config)
    record["source"] = {
        "run_id": imported.get("source_run_id", source["run_id"]),
        "experiment": imported.get("source_experiment", source["experiment"]),
        "start_time": int(source["start_time"]),
        "end_time": int(source["end_time"]),
    }
    record["host"] = {name: tags.get(tag) for name, tag in HOST_TAGS.items()}
    record["versions"] = {
        k.removeprefix(VERSION_TAG_PREFIX): v for k, v in sorted(tags.items()) if k.startswith(VERSION_TAG_PREFIX)
    }
    record["wall_s"] = round(wall, 3)
    record["cpu_s"] = None if cpu is None else round(cpu, 3)
    record["config"] = dict(config)
    record["evaluations"] = evaluations(histories, config)
    record["latents"] = latents_field(latents)
    if latents_tsne is not None:
        record[TSNE_FIELD] = tsne_field(latents_tsne, tags)
    return record


def dumps(record: Mapping[str, Any]) -> str:
    """A record as text: sorted top-level keys, one per line; the config on one line; one evaluation
    column per line. Deterministic, so the same run always gives the same bytes."""

    def one(value: Any) -> str:
        return json.dumps(value, sort_keys=True, allow_nan=False, separators=(",", ":"))

    lines = ["{"]
    keys = sorted(record)
    for n, key in enumerate(keys):
        comma = "," if n < len(keys) - 1 else ""
        value = record[key]
        if key == "evaluations":
            inner = sorted(value)
            lines.append(f'  "{key}": {{')
            for m, sub in enumerate(inner):
                sub_comma = "," if m < len(inner) - 1 else ""
                if sub == "metrics":
                    lines.append('    "metrics": {')
                    names = list(value["metrics"])
                    for j, name in enumerate(sorted(names)):
                        end = "," if j < len(names) - 1 else ""
                        lines.append(f"      {one(name)}: {one(value['metrics'][name])}{end}")
                    lines.append(f"    }}{sub_comma}")
                else:
                    lines.append(f"    {one(sub)}: {one(value[sub])}{sub_comma}")
            lines.append(f"  }}{comma}")
        else:
            lines.append(f"  {one(key)}: {one(value)}{comma}")
    lines.append("}")
    return "\n".join(lines) + "\n"


REQUIRED_FIELDS: tuple[str, ...] = (
    "schema_version",
    "method",
    "variant",
    "env",
    "suite",
    "seed",
    "budget",
    "config_hash",
    "config",
    "evaluations",
)


def check_record(record: Any, where: str) -> dict[str, Any]:
    """The record if it is one this code reads, else `ResultsError` naming ``where``."""
    if not isinstance(record, dict):
        raise ResultsError(f"{where}: not a results record (a JSON object expected)")
    version = record.get("schema_version")
    if version != SCHEMA_VERSION:
        raise ResultsError(f"{where}: unknown schema_version {version!r} (this code reads {SCHEMA_VERSION})")
    missing = [name for name in REQUIRED_FIELDS if name not in record]
    if missing:
        raise ResultsError(f"{where}: missing field(s) {', '.join(missing)}")
    actual = config_hash(record["config"])
    if actual != record["config_hash"]:
        raise ResultsError(f"{where}: its config hashes to {actual}, not its config_hash {record['config_hash']}")
    columns = record["evaluations"]
    n = len(columns.get("env_steps", []))
    short = [key for key, values in columns.get("metrics", {}).items() if len(values) != n]
    if short:
        raise ResultsError(f"{where}: metric(s) {', '.join(short[:3])} do not have one value per evaluation ({n})")
    return record


def read_record(path: Path) -> dict[str, Any]:
    """One checked record (`check_record`); a truncated or non-JSON file raises `ResultsError`."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as error:
        raise ResultsError(f"{path}: cannot read: {error.strerror or error}") from None
    try:
        record = json.loads(text)
    except json.JSONDecodeError as error:
        raise ResultsError(f"{path}: not valid JSON (truncated?): {error.msg} at line {error.lineno}") from None
    return check_record(record, str(path))


def result_files(root: Path) -> list[Path]:
    """Every ``*.json`` under ``root`` (a folder) or ``root`` itself (one file), sorted."""
    if root.is_file():
        return [root]
    if not root.is_dir():
        raise ResultsError(f"no results dataset at {root}")
    return sorted(root.rglob("*.json"))


def load_records(roots: Iterable[Path]) -> list[tuple[Path, dict[str, Any]]]:
    """(path, record) for every file under ``roots``, all checked before any is returned; duplicate config hashes
    across files are refused (one file per run)."""
    found: list[tuple[Path, dict[str, Any]]] = []
    seen: dict[str, Path] = {}
    for root in roots:
        for path in result_files(Path(root)):
            record = read_record(path)
            other = seen.setdefault(record["config_hash"], path)
            if other != path:
                raise ResultsError(f"{path}: config {record['config_hash']} is also in {other}; one file per run")
            found.append((path, record))
    return found


def history(record: Mapping[str, Any], key: str) -> list[tuple[int, float]]:
    """The (env step, value) evaluations of ``key`` in a record, in step order (empty where it was not kept)."""
    columns = record["evaluations"]
    values = columns["metrics"].get(key, [])
    return [(int(step), float(v)) for step, v in zip(columns["env_steps"], values, strict=False) if v is not None]


def final_value(record: Mapping[str, Any], key: str) -> float:
    """The value of ``key`` at the last evaluation that logged it (what MLflow shows as the run's metric), else NaN."""
    values = record["evaluations"]["metrics"].get(key, [])
    logged = [v for v in values if v is not None]
    return float(logged[-1]) if logged else float("nan")
