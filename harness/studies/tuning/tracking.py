"""MLflow bookkeeping of a study: one parent run per study, found again by the tag ``optuna_study_uid``;
one nested run per trial; under it the harness runs with the curves."""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import optuna
from mlflow.entities import Param, RunTag
from mlflow.tracking import MlflowClient

# the race-safe one (store lock, create-or-get, artifacts beside a SQLite store): tuning workers
# start at once and would otherwise race MLflow's migrations and create_experiment
from harness.store.tracking import create_run, open_experiment
from harness.studies.tuning.space import TuneSpec

__all__ = ["child_runs", "create_run", "now_ms", "open_experiment", "parent_run", "set_tags"]


def now_ms() -> int:
    return int(time.time() * 1000)


def parent_run(client: MlflowClient, experiment_id: str, study: optuna.Study, spec: TuneSpec, storage: str) -> str:
    """The study's parent MLflow run (found by the tag ``optuna_study_uid``), created on first use;
    ``storage`` is the storage URL without its password (what the run is tagged with)."""
    uid = study.user_attrs["tune_uid"]
    query = f"tags.optuna_study_uid = '{uid}'"

    def find() -> list[Any]:
        return client.search_runs([experiment_id], query, order_by=["attributes.start_time ASC"], max_results=50)

    runs = find()
    if not runs:
        tags = {
            "tune_role": "study",
            "optuna_study_uid": uid,
            "optuna_study_name": study.study_name,
            "optuna_storage": storage,
            "method": spec.method,
            "budget": spec.budget,
        }
        mine = create_run(client, experiment_id, f"study-{study.study_name}", tags)
        sig = spec.signature()
        params = [Param(k, str(v)) for k, v in sig.items() if k not in ("space", "set")]
        params += [Param(f"space.{k}", v) for k, v in sig["space"].items()]
        params += [Param(f"set.{k}", v) for k, v in sig["set"].items()]
        client.log_batch(mine, params=params[:100])
        client.log_dict(mine, sig, "study.json")
        runs = find()
        for extra in runs[1:]:  # two commands raced to create it: the oldest wins
            if extra.info.run_id == mine:
                client.delete_run(mine)
    run_id: str = runs[0].info.run_id
    client.update_run(run_id, status="RUNNING")
    study.set_user_attr("mlflow_parent_run_id", run_id)
    return run_id


def set_tags(client: MlflowClient, run_id: str, tags: Mapping[str, str]) -> None:
    client.log_batch(run_id, tags=[RunTag(k, v) for k, v in tags.items()])


def child_runs(client: MlflowClient, run_id: str, status: str | None = None) -> list[Any]:
    exp = client.get_run(run_id).info.experiment_id
    query = f"tags.mlflow.parentRunId = '{run_id}'" + (f" and attributes.status = '{status}'" if status else "")
    return client.search_runs([exp], query, max_results=1000)
