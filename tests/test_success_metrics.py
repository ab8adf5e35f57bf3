"""Success-rate metrics only where a suite defines success: Meta-World ML1, the point
robots and the bandit log ``eval/*/success_rate``; MuJoCo, whose steps always report 0, does not,
and reports show its return without reading a success rate it never logged."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from mlflow.tracking import MlflowClient

from harness.cli import main
from harness.config.protocol import ProtocolConfig
from harness.suites import SuiteOptions, make_suite, suite_kind
from harness.training.protocol import eval_metrics, evaluate_splits
from harness.training.vec_env import VecMetaEnv
from metacard.core.types import DataSpec
from reports.labels import score_spec
from reports.pipeline import render_all

HAS_SUCCESS = {
    "door-close": True,
    "half-cheetah-dir": False,
    "ant-goal": False,
    "point-robot": True,
    "point-robot-wind": True,
    "two-armed-bandit": True,
}
SUCCESS_KEYS = {"eval/train/success_rate", "eval/test/success_rate"}


class StillAgent:
    """Zero actions, a constant belief: enough to drive the protocol on any suite."""

    latent_dim = 1
    data_spec = DataSpec(1, 1, 1)

    def __init__(self, act_dim: int) -> None:
        self.act_dim = act_dim

    def reset(self, num_envs: int, generator: torch.Generator) -> None:
        self.num_envs = num_envs

    def act(self, obs: np.ndarray, deterministic: bool, active: np.ndarray | None = None) -> np.ndarray:
        return np.zeros((obs.shape[0], self.act_dim), np.float32)

    def observe(self, obs, act, rew, next_obs, active) -> None:  # noqa: ANN001
        pass

    def end_episode(self, slots: np.ndarray, infer: bool) -> None:
        pass

    def belief_mean(self) -> np.ndarray:
        return np.zeros((self.num_envs, 1), np.float32)


def _eval_metric_names(env: str, observe_task: bool = False) -> tuple[bool, set[str]]:
    suite = make_suite(env, 0, SuiteOptions(horizon=5, ml1_num_test_tasks=1, observe_task=observe_task))
    vec = VecMetaEnv([suite.make_env()], horizon=5)
    proto = ProtocolConfig(num_exploration_episodes=1, num_prior_episodes=1, max_train_tasks=1, max_test_tasks=1)
    try:
        evals = evaluate_splits(
            StillAgent(vec.act_dim), vec, suite, proto, np.random.default_rng(0), torch.Generator().manual_seed(0)
        )
    finally:
        vec.close()
    return suite.has_success, set(eval_metrics(evals))


@pytest.mark.parametrize("env", list(HAS_SUCCESS))
def test_success_rate_is_logged_only_where_the_suite_defines_success(env: str) -> None:
    has_success, names = _eval_metric_names(env)
    assert has_success is HAS_SUCCESS[env]
    assert {"eval/train/return", "eval/test/return", "eval/test/return_episode_2"} <= names
    assert (SUCCESS_KEYS <= names) is has_success and (SUCCESS_KEYS & names == set()) is not has_success
    if score_spec(suite_kind(env)).metric == "success_rate":  # reports score it by success: it must exist
        assert has_success


def test_observing_the_task_keeps_the_wrapped_suites_success_notion() -> None:
    for env in ("half-cheetah-dir", "point-robot"):
        has_success, names = _eval_metric_names(env, observe_task=True)
        assert has_success is HAS_SUCCESS[env] and (SUCCESS_KEYS <= names) is HAS_SUCCESS[env]


def test_a_mujoco_run_logs_no_success_rate_and_table1_reports_its_return(mlflow_uri: str, tmp_path: Path) -> None:
    tiny = ["--set", "schedule.num_iterations=1", "--set", "suite.horizon=10", "--set", "protocol.max_test_tasks=1"]
    for env in ("half-cheetah-dir", "point-robot"):
        argv = ["run", "--method", "sac", "--env", env, "--budget", "smoke", "--tracking-uri", mlflow_uri]
        assert main([*argv, "--checkpoint-dir", str(tmp_path / "ck"), "--no-progress", *tiny]) == 0
    client = MlflowClient(mlflow_uri)
    runs = {
        r.data.tags["env"]: r
        for r in client.search_runs([client.get_experiment_by_name("metacard-bench").experiment_id])
    }
    logged = {env: {k for k in r.data.metrics if k.startswith("eval/")} for env, r in runs.items()}
    assert SUCCESS_KEYS & logged["half-cheetah-dir"] == set() and "eval/test/return" in logged["half-cheetah-dir"]
    assert SUCCESS_KEYS <= logged["point-robot"]

    files = render_all(mlflow_uri, tmp_path / "out", reps=20, notify=None)
    lines = files["table1.md"].read_text(encoding="utf-8").splitlines()
    start = lines.index("## MuJoCo") + 2  # Table 1's MuJoCo block: its header, the rule, the first row
    header, _, row = lines[start : start + 3]
    columns = dict(zip(header.strip("| ").split(" | ")[1:], row.strip("| ").split(" | ")[1:], strict=True))
    cheetah_return = runs["half-cheetah-dir"].data.metrics["eval/test/return"]
    assert columns["Half-Cheetah-Dir Test"].startswith(f"{cheetah_return:.2f}")  # the return, not a 0 % success
    assert {"curves_mujoco.png", "curves_toy.png"} <= set(files)
