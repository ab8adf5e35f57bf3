"""stdout carries only the product's output: a study's summary and Table 1, no log lines of any process."""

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
