"""The ML1 positive controls reach and push: the goal is hidden from the observation and independent of the
objects it shows, the oracle sees it, and both run end to end at the smoke budget."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mlflow import MlflowClient

from harness.config.run_config import resolve
from harness.run import RunOptions, run
from harness.suites import ML1_CONTROL_ENVS, ML1_ENVS, SuiteOptions, make_suite, suite_kind


def test_controls_are_ml1_tasks_outside_the_papers_table() -> None:
    assert ML1_CONTROL_ENVS == ("reach", "push")
    assert not set(ML1_CONTROL_ENVS) & set(ML1_ENVS)
    assert {suite_kind(env) for env in ML1_CONTROL_ENVS} == {"metaworld-ml1"}


@pytest.mark.parametrize("name", ML1_CONTROL_ENVS)
def test_goal_hidden_from_the_policy_and_shown_to_the_oracle(name: str) -> None:
    hidden, shown = make_suite(name, 0), make_suite(name, 0, SuiteOptions(observe_task=True))
    env, oracle = hidden.make_env(), shown.make_env()
    goals, objects = [], []
    for task in hidden.test_tasks[:5]:
        env.set_task(task)
        oracle.set_task(task)
        obs, seen = env.reset(0), oracle.reset(0)
        goal = env.goal  # the goal Meta-World scores, which the oracle observes
        assert np.all(obs[-3:] == 0.0)  # ML1 hides the goal slice
        np.testing.assert_allclose(seen[-3:], goal, atol=1e-6)
        goals.append(goal)
        objects.append(obs[4:7])
    offsets = np.asarray(goals) - np.asarray(objects)
    assert offsets[:, 0].std() > 0.02  # the goal is not a fixed offset of the object (cf. door-close: 0)
    env.close()
    oracle.close()


@pytest.mark.parametrize(("method", "name"), [("pearl", "reach"), ("sac", "push")])
def test_controls_run_at_smoke(method: str, name: str, tmp_path: Path, mlflow_uri: str) -> None:
    cfg = resolve(method, name, 0, "smoke")
    out = run(cfg, RunOptions(mlflow_uri, checkpoint_dir=tmp_path / "ckpt", progress=False))
    metrics = MlflowClient(mlflow_uri).get_run(out.run_id).data.metrics
    assert out.status == "finished"
    assert 0.0 <= metrics["eval/test/success_rate"] <= 1.0 and np.isfinite(metrics["eval/test/return"])
    # Meta-World's progress signals, as far as the task measures them (NOT_MEASURED: reach's near_object is the
    # hand-goal distance and its grasp_success a constant, so neither is logged); a distance within the table
    assert 0.0 < metrics["eval/test/min_obj_to_target"] < 1.0
    logged = {key for key in metrics if key.startswith("eval/test/max_")}
    measured = {"reach": set(), "push": {"eval/test/max_near_object", "eval/test/max_grasp_success"}}
    assert logged == measured[name]
