"""What MLflow shows of a harness run: Source and Created-by, a description that says the
step axis counts env steps, system metrics on (or a tag saying they were switched off), and the status
line on stderr before the suite is built."""

from __future__ import annotations

import getpass
import os
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from harness.cli import main
from harness.store.tracking import SOURCE_ENV, SYSTEM_METRICS_TAG, Tracker

RUN = ["run", "--method", "pearl", "--env", "point-robot", "--set", "schedule.num_iterations=2"]


def _run_of_seed(uri: str, seed: int) -> object:
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name("metacard-bench").experiment_id
    (run,) = client.search_runs([exp], f"tags.seed = '{seed}'")
    return run


def test_a_run_carries_source_user_description_and_system_metrics(
    capsys: pytest.CaptureFixture[str], mlflow_uri: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING", raising=False)  # conftest switches them off
    # MLflow's own knobs: a point every 0.2 s, so a run of a few seconds logs some
    monkeypatch.setenv("MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL", "0.2")
    monkeypatch.setenv("MLFLOW_SYSTEM_METRICS_SAMPLES_BEFORE_LOGGING", "1")
    argv = [*RUN, "--tracking-uri", mlflow_uri, "--checkpoint-dir", str(tmp_path / "ck"), "--progress"]
    assert main([*argv, "--seed", "0"]) == 0
    assert "harness: building point-robot (toy task) and the pearl agent" in capsys.readouterr().err
    assert SOURCE_ENV not in os.environ  # restored after the command
    run = _run_of_seed(mlflow_uri, 0)
    tags = run.data.tags
    assert tags["mlflow.source.name"] == "harness run" and tags["mlflow.source.type"] == "LOCAL"
    assert tags["mlflow.user"] == getpass.getuser()
    assert tags["mlflow.source.git.commit"] == tags["git_sha"]
    assert "environment steps" in tags["mlflow.note.content"]
    assert tags[SYSTEM_METRICS_TAG] == "on (a point every 0.2 s)"
    system = {k for k in run.data.metrics if k.startswith("system/")}
    assert {"system/cpu_utilization_percentage", "system/system_memory_usage_megabytes"} <= system

    monkeypatch.setenv("MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING", "false")
    assert main([*argv, "--seed", "1", "--no-progress"]) == 0
    assert "harness: building" not in capsys.readouterr().err
    off = _run_of_seed(mlflow_uri, 1)
    assert off.data.tags[SYSTEM_METRICS_TAG].startswith("off") and "eval/test/return" in off.data.metrics
    assert not [k for k in off.data.metrics if k.startswith("system/")]


def test_resume_skips_env_steps_already_logged_whatever_the_system_metrics_steps(mlflow_uri: str) -> None:
    tracker = Tracker(mlflow_uri, "resume")
    run_id = tracker.client.create_run(tracker.experiment_id).info.run_id
    tracker.client.log_metric(run_id, "eval/test/return", 1.0, step=300)
    tracker.client.log_metric(run_id, "system/cpu_utilization_percentage", 5.0, step=900)
    tracker.resume(run_id)
    tracker.log_metrics({"eval/test/return": 2.0}, step=300)  # a duplicate: skipped
    tracker.log_metrics({"eval/test/return": 3.0}, step=600)  # new, though below the system metrics' step
    tracker.finish()
    history = tracker.client.get_metric_history(run_id, "eval/test/return")
    assert [(m.step, m.value) for m in history] == [(300, 1.0), (600, 3.0)]
