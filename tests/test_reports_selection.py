"""Which runs a report reads: benchmark runs (``kind=run``) only, duplicates of one
configuration resolved to the latest FINISHED run with a note, and the README's reports
command working on a store built by following the README (a run, a tuning study, a study
with its report run), with every experiment's artifacts beside the store."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from mlflow import MlflowClient
from mlflow.entities import Metric

from reports.cli import main as reports_main
from reports.collect import load_runs, resolve_duplicates

REPO = Path(__file__).parents[1]
TINY = ["--set", "schedule.num_iterations=1", "--set", "schedule.num_train_steps_per_itr=2"]


_CLOCK = iter(range(1_000_000, 2_000_000, 1_000))
"""End times 1 s apart, in creation order (MLflow's own are ms and may tie)."""


def _run(client: MlflowClient, experiment_id: str, tags: dict[str, str], success: float, status: str = "FINISHED"):
    run_id = client.create_run(experiment_id, tags=tags).info.run_id
    client.log_batch(run_id, metrics=[Metric(f"eval/{s}/success_rate", success, 0, 100) for s in ("train", "test")])
    client.set_terminated(run_id, status, end_time=next(_CLOCK))
    return run_id


def _tags(seed: int = 0, config_hash: str = "h0", **extra: str) -> dict[str, str]:
    base = {"method": "pearl", "variant": "default", "env": "door-close", "suite": "metaworld-ml1",
            "seed": str(seed), "budget": "small", "config_hash": config_hash}  # fmt: skip
    return {**base, **extra}


def test_reports_read_kind_run_and_treat_untagged_runs_as_runs_and_tune_roles_as_trials(mlflow_uri: str) -> None:
    client = MlflowClient(mlflow_uri)
    experiment_id = client.create_experiment("mixed")
    tagged = _run(client, experiment_id, _tags(kind="run"), 0.5)
    untagged = _run(client, experiment_id, _tags(seed=1), 0.6)  # logged before the kind tag existed
    _run(client, experiment_id, _tags(seed=2, kind="trial"), 0.9)
    _run(client, experiment_id, _tags(seed=3, tune_role="run"), 0.9)  # a tuning run of an older harness
    assert set(load_runs(mlflow_uri)["run_id"]) == {tagged, untagged}
    assert sorted(load_runs(mlflow_uri, kinds=None)["kind"]) == ["run", "run", "trial", "trial"]
    assert set(load_runs(mlflow_uri, kinds=["trial"])["seed"]) == {2, 3}


def test_same_config_duplicates_keep_the_latest_finished_run_and_say_so(mlflow_uri: str, tmp_path: Path, capsys):
    client = MlflowClient(mlflow_uri)
    first, second = client.create_experiment("first"), client.create_experiment("second")
    _run(client, first, _tags(), 0.1)
    latest = _run(client, second, _tags(), 0.7)  # the same configuration again, later
    _run(client, second, _tags(), 0.0, status="FAILED")  # later still, but not FINISHED
    _run(client, first, _tags(seed=1, config_hash="h1"), 0.3)
    frame, notes = resolve_duplicates(load_runs(mlflow_uri, include_unfinished=True))
    assert frame.loc[frame["seed"] == 0, "run_id"].tolist() == [latest]
    chosen = f"pearl/default/door-close/seed 0 with config h0: using the latest FINISHED, {latest} (second)"
    assert notes == [f"3 runs of {chosen}"]

    assert reports_main(["table", "--tracking-uri", mlflow_uri, "--out", str(tmp_path), "--reps", "50"]) == 0
    assert capsys.readouterr().err == f"reports: note: 2 runs of {chosen}\n"
    assert "| PEARL | 50.00 ± 20.00 | 50.00 ± 20.00 |" in (tmp_path / "table1.md").read_text(encoding="utf-8")

    _run(client, first, _tags(config_hash="other-budget", budget="smoke"), 0.2)  # another configuration, same cell
    assert reports_main(["table", "--tracking-uri", mlflow_uri, "--out", str(tmp_path)]) == 2
    assert "duplicate runs for pearl/default/door-close/seed 0 (2 runs)" in capsys.readouterr().err


def _harness(cwd: Path, *argv: str) -> None:
    """A harness command as the README writes it, in its own process (as a user runs it)."""
    done = subprocess.run(
        [Path(sys.executable).with_name("harness"), *argv], cwd=cwd, capture_output=True, text=True, check=False
    )
    assert done.returncode == 0, done.stderr[-3000:]


def test_readme_reports_command_works_on_a_store_built_by_following_the_readme(
    tmp_path: Path, _mlflow_template: Path
) -> None:
    shutil.copy(_mlflow_template, tmp_path / "mlflow.db")  # migrated already: saves ~2 s per process
    uri = "sqlite:///mlflow.db"  # relative, as in the README
    toy = ["--env", "point-robot", "--budget", "smoke", *TINY, "--tracking-uri", uri]
    _harness(tmp_path, "run", "--method", "pearl", "--seed", "0", "--threads", "1", "--no-progress", *toy)
    _harness(tmp_path, "tune", "--trials", "1", "--storage", "sqlite:///optuna.db", *toy)
    _harness(tmp_path, "study", "paper_table", "--methods", "pearl", "--envs", "point-robot", "--seeds", "0",
             "--budget", "smoke", "--workers", "1", *TINY, "--tracking-uri", uri)  # fmt: skip

    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    for experiment in client.search_experiments():  # every experiment keeps its artifacts beside the store
        if experiment.name != "Default":
            assert experiment.artifact_location.startswith((tmp_path / "mlartifacts").as_uri()), experiment.name
    assert not (tmp_path / "mlruns").exists()
    tune_runs = client.search_runs([client.get_experiment_by_name("metacard-tune").experiment_id])
    assert {r.data.tags.get("kind") for r in tune_runs if r.data.tags.get("tune_role") != "study"} == {"trial"}
    assert {(r.data.tags.get("method"), r.data.tags.get("budget")) for r in tune_runs} == {
        ("metacard", "smoke")
    }  # tune's default method

    readme = (REPO / "README.md").read_text(encoding="utf-8")
    command = next(line for line in readme.splitlines() if line.startswith("python -m reports table --tracking-uri"))
    argv = command.split("#")[0].split()[3:]  # after "python -m reports"
    done = subprocess.run(
        [sys.executable, "-m", "reports", *argv], cwd=tmp_path, capture_output=True, text=True, check=False,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    # the single run and the study's run share a configuration: one is kept, and the user is told
    assert done.stderr.count("reports: note: 2 runs of pearl/default/point-robot/seed 0") == 1
    table = (tmp_path / "reports" / "out" / "table1.md").read_text(encoding="utf-8")
    rows = [line.split(" | ")[0] for line in table.splitlines() if line.startswith("| ") and "---" not in line]
    assert rows == ["| Method", "| PEARL"]  # the tuning trial's MetaCARD run is not a benchmark row
    assert "average return" in table  # point-robot is scored by return, as it is tuned
