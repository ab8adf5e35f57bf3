"""``harness embed``: add Fig. 6's latents to a published run (docs/reports.md, "From the results dataset").

A results record holds the last evaluation's latents, one per task: too few for a separation score. This embeds
the run's checkpoint again, several trials per task (`embed_latents`, as the ``tsne`` study does), logs
``latents_tsne.npz`` to the run in its store, and rewrites the record from the store. Only ``latents_tsne`` may
change: a store whose run differs from the record in anything else is refused and the file is left as it was.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from harness.studies.report import read_record, store_record, write_record
from harness.studies.study import TSNE_TRIALS, TSNE_TRIALS_DEFAULT, EmbedJob, embed_latents

CHANGED_FIELD = "latents_tsne"
"""The one record field `embed_record` may change."""


@dataclass(frozen=True)
class EmbedRequest:
    file: Path
    """The run's results record (``results/<budget>/<env>/<method>/seed<k>.json``)."""
    tracking_uri: str
    """The store the run was tracked in: its checkpoint artifact is read, its new artifact written there."""
    num_trials: int | None = None
    """Latents per task; None: the ``tsne`` study's default for the record's budget (`TSNE_TRIALS`)."""
    num_tasks: int = 10
    """How many of the run's test tasks (the first ones)."""


def trials_for(request: EmbedRequest, budget: str) -> int:
    """``num_trials`` with the ``tsne`` study's default for ``budget`` resolved."""
    return request.num_trials if request.num_trials is not None else TSNE_TRIALS.get(budget, TSNE_TRIALS_DEFAULT)


def other_differences(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """The top-level fields, other than `CHANGED_FIELD`, in which two records differ (compared as written)."""
    new = json.loads(json.dumps(new))  # tuples as the lists the file holds
    return sorted(k for k in set(old) | set(new) if k != CHANGED_FIELD and old.get(k) != new.get(k))


def finished_run(uri: str, run_id: str, file: Path) -> None:
    """Refuse, in one line, a store that does not hold ``run_id`` as a finished run (a missing SQLite file is not
    created)."""
    from mlflow.exceptions import MlflowException

    from harness.store import tracking

    tracking.check_uri(uri)
    if uri.lower().startswith("sqlite") and not tracking.sqlite_path(uri).exists():
        raise ValueError(f"no store at {uri}: give the store run {run_id} of {file} ran in")
    try:
        status = tracking.call_store(uri, tracking.client(uri).get_run, run_id).info.status
    except MlflowException:
        raise ValueError(f"run {run_id} of {file} is not in {uri}: give the store it ran in") from None
    if status != "FINISHED":
        raise ValueError(f"run {run_id} of {file} is {status} in {uri}, not FINISHED")


def embed_record(request: EmbedRequest) -> dict[str, Any]:
    """Embed the run of ``request.file`` in its store and rewrite the file with the new ``latents_tsne``; the new
    record. Raises ValueError (one line) for a record without latents, a run the store lacks, or a store run that
    differs from the record."""
    from harness.reproduce import config_of

    record = read_record(request.file)
    latents = record.get("latents") or {}
    if not any(latents.get("z", [])):  # None, or z of width 0 (sac, oracle)
        raise ValueError(f"{request.file}: {record['method']} logs no latent context (latents.npz): nothing to embed")
    run_id = record["source"]["run_id"]
    finished_run(request.tracking_uri, run_id, request.file)
    trials = trials_for(request, record["budget"])
    embed_latents(EmbedJob(config_of(record), run_id, request.tracking_uri, trials, request.num_tasks))
    fresh = store_record(request.tracking_uri, run_id)
    differs = other_differences(record, fresh)
    if differs:
        raise ValueError(
            f"run {run_id} in {request.tracking_uri} differs from {request.file} in {', '.join(differs)}: the file"
            " was left as it was (the store's run has its latents_tsne.npz; `python -m reports export --force`"
            " writes the store's record)"
        )
    write_record(request.file, fresh)
    return fresh
