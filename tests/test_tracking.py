"""Runs tracked in a real SQLite MLflow store: content, kill -9 and resume, determinism."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mlflow.tracking import MlflowClient

from harness.cli import main
from harness.store.tracking import (
    BENCHMARK_EXPERIMENT_TAG,
    REPORT_EXPERIMENT_TAG,
    create_run,
    open_experiment,
    open_report_experiment,
    sqlite_path,
    user_name,
)

SLOW_TOY = ["--set", "schedule.num_iterations=5", "--set", "schedule.num_train_steps_per_itr=150"]


def _cli(mlflow_uri: str, ckpt: Path, *extra: str) -> list[str]:
    return [
        "run",
        "--method",
        "pearl",
        "--env",
        "point-robot",
        "--seed",
        "0",
        "--budget",
        "smoke",
        "--tracking-uri",
        mlflow_uri,
        "--checkpoint-dir",
        str(ckpt),
        "--no-progress",
        *extra,
    ]


def _history(client: MlflowClient, run_id: str) -> dict[str, list[tuple[int, float]]]:
    run = client.get_run(run_id)
    return {
        k: [(m.step, m.value) for m in client.get_metric_history(run_id, k)]
        for k in run.data.metrics
        if not k.startswith("time/")
    }


def _only_run(client: MlflowClient, experiment: str = "metacard-bench"):
    runs = client.search_runs([client.get_experiment_by_name(experiment).experiment_id])
    assert len(runs) == 1
    return runs[0]


def test_run_is_tracked_with_tags_params_metrics_and_artifacts(mlflow_uri: str, tmp_path: Path) -> None:
    assert main(_cli(mlflow_uri, tmp_path / "ck")) == 0
    client = MlflowClient(mlflow_uri)
    run = _only_run(client)
    assert run.info.status == "FINISHED"
    tags = run.data.tags
    assert {k: tags[k] for k in ("method", "env", "suite", "seed", "budget", "variant")} == {
        "method": "pearl",
        "env": "point-robot",
        "suite": "toy",
        "seed": "0",
        "budget": "smoke",
        "variant": "default",
    }
    assert len(tags["config_hash"]) == 16 and tags["git_sha"]
    assert run.data.params["algo.encoder.latent_dim"] == "5"
    assert run.data.params["schedule.num_iterations"] == "2"
    hist = _history(client, run.info.run_id)
    steps = [s for s, _ in hist["eval/test/success_rate"]]
    assert len(steps) == 2 and steps == sorted(steps) and steps[0] > 0
    for key in ("eval/train/return", "eval/test/return", "train/loss/q", "train/loss/kl"):
        assert key in hist
    artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert {"config.json", "latents.npz", "checkpoints"} <= artifacts
    cfg = json.loads(Path(client.download_artifacts(run.info.run_id, "config.json", str(tmp_path))).read_text())
    assert cfg["method"] == "pearl" and cfg["algo"]["encoder"]["latent_dim"] == 5
    lat = np.load(client.download_artifacts(run.info.run_id, "latents.npz", str(tmp_path)))
    assert lat["z"].shape == (4, 5) and set(lat["split"].tolist()) == {"train", "test"}


def test_rerunning_a_finished_run_reuses_it(mlflow_uri: str, tmp_path: Path, capsys) -> None:
    assert main(_cli(mlflow_uri, tmp_path / "ck")) == 0
    assert main(_cli(mlflow_uri, tmp_path / "ck")) == 0
    assert "already finished" in capsys.readouterr().out
    assert len(MlflowClient(mlflow_uri).search_runs(["1"])) == 1


def test_same_seed_gives_identical_metrics_and_another_seed_differs(mlflow_uri: str, tmp_path: Path) -> None:
    for exp in ("a", "b"):
        assert main(_cli(mlflow_uri, tmp_path / exp, "--experiment", exp)) == 0
    assert main(_cli(mlflow_uri, tmp_path / "c", "--experiment", "c", "--set", "seed=1")) == 0
    client = MlflowClient(mlflow_uri)
    a, b, c = (_history(client, _only_run(client, e).info.run_id) for e in ("a", "b", "c"))
    assert a == b
    assert a["train/loss/q"] != c["train/loss/q"]


@pytest.mark.timeout(300)
def test_killed_run_resumes_in_the_same_run_without_duplicate_steps(mlflow_uri: str, tmp_path: Path) -> None:
    ckpt = tmp_path / "ck"
    cmd = [sys.executable, "-m", "harness.cli", *_cli(mlflow_uri, ckpt, *SLOW_TOY)]
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not list(ckpt.rglob("checkpoint.pt")) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    client = MlflowClient(mlflow_uri)
    killed = _only_run(client)
    assert killed.info.status == "RUNNING"  # kill -9 leaves no chance to mark it
    assert subprocess.run(cmd, env=env, capture_output=True).returncode == 0
    resumed = _only_run(client)
    assert resumed.info.run_id == killed.info.run_id and resumed.info.status == "FINISHED"
    hist = _history(client, resumed.info.run_id)
    for key, points in hist.items():
        steps = [s for s, _ in points]
        assert len(steps) == len(set(steps)), key
    # the resumed run logged exactly what an uninterrupted run logs
    assert main(_cli(mlflow_uri, tmp_path / "fresh", "--experiment", "fresh", *SLOW_TOY)) == 0
    assert hist == _history(client, _only_run(client, "fresh").info.run_id)


def test_report_runs_live_in_a_sibling_experiment_that_the_study_experiment_names(mlflow_uri: str) -> None:
    client, study_id = open_experiment(mlflow_uri, "paper-table-ml1")
    client.set_experiment_tag(study_id, "mlflow.note.content", "my own notes")  # a user's description stays
    _, other_id = open_experiment(mlflow_uri, "ablation")
    _, report_id = open_report_experiment(mlflow_uri, "paper-table-ml1")
    assert open_report_experiment(mlflow_uri, "paper-table-ml1")[1] == report_id  # found again, not duplicated
    report = client.get_experiment(report_id)
    assert report.name == "paper-table-ml1-reports" and report.tags[BENCHMARK_EXPERIMENT_TAG] == "paper-table-ml1"
    assert "paper-table-ml1" in report.tags["mlflow.note.content"]
    assert report.artifact_location == (sqlite_path(mlflow_uri).parent / "mlartifacts" / report.name).as_uri()
    study = client.get_experiment(study_id)
    assert study.tags[REPORT_EXPERIMENT_TAG] == report.name and study.tags["mlflow.note.content"] == "my own notes"
    open_report_experiment(mlflow_uri, "ablation")
    assert "`ablation-reports`" in client.get_experiment(other_id).tags["mlflow.note.content"]

    run_id = create_run(client, report_id, "report-paper_table", {"kind": "report"})
    run = client.get_run(run_id)
    assert run.data.tags["mlflow.source.name"] and run.data.tags["mlflow.user"] == user_name()
    assert run.data.tags["kind"] == "report" and run.data.tags["mlflow.runName"] == "report-paper_table"
    # grouping the study's runs by method can only meet runs of the study's experiment
    assert client.search_runs([study_id]) == []
