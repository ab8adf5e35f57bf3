"""What a researcher sees in MLflow's UI: experiments open in the model-training view, runs of one task group
by cell (env/method/variant), and run names carry the variant."""

from __future__ import annotations

from pathlib import Path

from mlflow import MlflowClient

from harness.config.run_config import resolve
from harness.run import RunOptions, run, run_name
from harness.store.tracking import EXPERIMENT_KIND_TAG


def test_run_names_carry_the_variant() -> None:
    assert run_name(resolve("metacard", "door-close", 0, "smoke", "no-lcard")) == "metacard-no-lcard-door-close-s0"
    assert run_name(resolve("metacard", "door-close", 3, "smoke")) == "metacard-door-close-s3"


def test_experiment_kind_and_cell_tag(tmp_path: Path, mlflow_uri: str) -> None:
    for variant in ("default", "no-lcard"):
        cfg = resolve("metacard", "point-robot", 0, "smoke", variant, {"schedule.num_iterations": 1})
        run(cfg, RunOptions(mlflow_uri, experiment="views", checkpoint_dir=tmp_path / "ckpt", progress=False))
    client = MlflowClient(mlflow_uri)
    experiment = client.get_experiment_by_name("views")
    assert experiment.tags[EXPERIMENT_KIND_TAG] == "custom_model_development"
    runs = client.search_runs([experiment.experiment_id])
    names = {r.data.tags["mlflow.runName"]: r.data.tags["cell"] for r in runs}
    assert names == {
        "metacard-point-robot-s0": "point-robot/metacard/default",
        "metacard-no-lcard-point-robot-s0": "point-robot/metacard/no-lcard",
    }
