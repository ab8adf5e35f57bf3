"""stdout carries only the product's output: a study's summary and Table 1, a tuning study's result, no log lines of
any process (the tuning workers' included)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).parents[1]


def test_a_study_redirected_to_a_file_holds_only_its_summary_and_table(tmp_path: Path) -> None:
    env = {**os.environ, "MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING": "true"}  # its monitor logs INFO lines
    args = ["study", "paper_table", "--budget", "smoke", "--seeds", "0", "--methods", "sac", "--envs", "point-robot"]
    args += ["--set", "schedule.num_iterations=1", "--no-progress", "--tracking-uri", f"sqlite:///{tmp_path / 'm.db'}"]
    args += ["--out", str(tmp_path / "out")]
    done = subprocess.run(
        [sys.executable, "-m", "harness.cli", *args], capture_output=True, text=True, cwd=tmp_path, env=env, check=True
    )
    lines = done.stdout.splitlines()
    assert lines[0].startswith("study paper_table: 1 cells")
    assert "| Method | Point-Robot Train | Point-Robot Test |" in lines
    assert not [line for line in lines if "INFO" in line or "WARNING" in line or "mlflow." in line]
    assert "INFO mlflow" in done.stderr  # the log lines exist, on stderr


def test_tune_with_two_worker_processes_keeps_their_log_lines_off_stdout(tmp_path: Path) -> None:
    import optuna

    env = {**os.environ, "MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING": "true"}
    storage = f"sqlite:///{tmp_path / 'optuna.db'}"
    args = ["tune", "--env", "point-robot", "--trials", "2", "--workers", "2", "--budget", "smoke", "--no-progress"]
    args += ["--set", "schedule.num_iterations=1", "--set", "schedule.num_train_steps_per_itr=2"]
    args += ["--tracking-uri", f"sqlite:///{tmp_path / 'm.db'}", "--storage", storage]
    done = subprocess.run(
        [sys.executable, "-m", "harness.cli", *args], capture_output=True, text=True, cwd=tmp_path, env=env, check=True
    )
    trials = optuna.load_study(study_name="metacard-point-robot-smoke", storage=storage).trials
    assert sorted(t.user_attrs["worker"] for t in trials) == [0, 1]  # the spawned worker ran one trial
    lines = done.stdout.splitlines()
    assert lines[0] == f"study metacard-point-robot-smoke in {storage}: complete 2"
    assert len(lines) == 3 and lines[1].startswith("  best trial ") and lines[2].startswith("  MLflow parent run ")
    assert not [line for line in lines if "INFO" in line or "[I " in line or "mlflow." in line or "Trial" in line]
    assert "INFO mlflow" in done.stderr and "Trial 1 finished" in done.stderr  # the log lines exist, on stderr
