"""The paper budget's ML1 reward pays for success: Meta-World's scripted experts, run through the harness's
`ML1Env` at the paper budget's suite options on every ML1 task, succeed exactly where Meta-World's default
env says they do and earn a positive reward on every success step; the explicit v1 reward keeps v3's success
and warns once per resolved run (docs/environments.md, Paper-budget reward).
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any

import numpy as np
import pytest
from metaworld.policies import ENV_POLICY_MAP

from harness.config.budgets import paper_values, suite_options_for
from harness.config.run_config import resolve
from harness.suites import ML1_TASKS, SuiteOptions, make_suite
from harness.suites.metaworld_ml1 import ML1Env

NUM_GOALS = 2
"""Test goals per task (the first of the suite's 10 at seed 0)."""
HORIZON = 150
"""MetaCURE's episode length; every expert's first success comes by step 130."""


def _paper_options() -> SuiteOptions:
    rows = paper_values("pearl", "off-policy", "metaworld-ml1", "door-close", HORIZON)
    return suite_options_for("paper", rows)


@dataclasses.dataclass
class _Harness:
    """The harness's env on one task, behind the small interface `_expert_episode` drives."""

    env: ML1Env

    def reset(self) -> np.ndarray:
        return self.env.reset(0)

    def goal(self) -> np.ndarray:
        return self.env._env._target_pos

    def step(self, action: np.ndarray) -> tuple[float, float, np.ndarray]:
        s = self.env.step(action)
        return s.success, s.reward, s.obs


@dataclasses.dataclass
class _MetaWorld:
    """A bare Meta-World env (the default reward version unless told) on one task."""

    env: Any

    def reset(self) -> np.ndarray:
        self.env.seed(0)
        return self.env.reset()[0]

    def goal(self) -> np.ndarray:
        return self.env._target_pos

    def step(self, action: np.ndarray) -> tuple[float, float, np.ndarray]:
        obs, reward, _, _, info = self.env.step(action)
        return float(info["success"]), float(reward), obs


def _expert_episode(env: _Harness | _MetaWorld, policy: Any) -> tuple[np.ndarray, np.ndarray]:
    """(success [H], reward [H]) of the expert; it reads the goal from the env (ML1 zeroes it in obs[-3:])."""
    obs = env.reset()
    successes, rewards = [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the policies' own float-cast warnings
        for _ in range(HORIZON):
            seen = np.asarray(obs, dtype=np.float64).copy()
            seen[-3:] = env.goal()
            success, reward, obs = env.step(np.clip(policy.get_action(seen), -1.0, 1.0).astype(np.float32))
            successes.append(success)
            rewards.append(reward)
    return np.array(successes), np.array(rewards)


def _run(name: str, options: SuiteOptions, native_v1: bool = False) -> list[dict[str, np.ndarray]]:
    """Per goal: the expert's success and reward through the harness, its success on Meta-World's default env
    and, with ``native_v1``, on a bare v1 env (Meta-World's own v1 success test)."""
    suite = make_suite(name, 0, options)
    harness = _Harness(suite.make_env())
    env_cls = type(harness.env._env)
    others = {"default": _MetaWorld(env_cls())}
    if native_v1:
        others["native_v1"] = _MetaWorld(env_cls(reward_function_version="v1"))
    policy = ENV_POLICY_MAP[f"{name}-v3"]()
    out = []
    for task in suite.test_tasks[:NUM_GOALS]:
        harness.env.set_task(task)
        success, reward = _expert_episode(harness, policy)
        row = {"success": success, "reward": reward}
        for key, other in others.items():
            other.env.set_task(task.payload)
            row[key] = _expert_episode(other, policy)[0]
        out.append(row)
    for env in [harness.env, *(o.env for o in others.values())]:
        env.close()
    return out


def test_the_paper_budget_gates_the_v2_reward_on_success() -> None:
    options = _paper_options()
    assert (options.ml1_reward, options.ml1_reward_version) == ("sparse", "v2")
    row = next(
        r for r in paper_values("pearl", "off-policy", "metaworld-ml1", "door-close", HORIZON) if "version" in r.key
    )
    assert row.reference == "v1"  # MetaCURE's v1, a documented deviation


@pytest.mark.parametrize("name", ML1_TASKS)
def test_experts_succeed_as_on_metaworlds_default_env_and_every_success_step_pays(name: str) -> None:
    for goal in _run(name, _paper_options()):
        np.testing.assert_array_equal(goal["success"], goal["default"])
        assert goal["success"].any(), "the expert should solve every goal"
        paid = goal["reward"][goal["success"] == 1.0]
        assert paid.min() > 0.0
        assert (goal["reward"][goal["success"] == 0.0] == 0.0).all()  # the success gate


def test_the_v1_reward_keeps_v3_success_but_does_not_pay_for_it_on_door_lock() -> None:
    goals = _run("door-lock", dataclasses.replace(_paper_options(), ml1_reward_version="v1"), native_v1=True)
    for goal in goals:
        np.testing.assert_array_equal(goal["success"], goal["default"])
        assert goal["success"].any() and (goal["reward"][goal["success"] == 1.0] <= 0.0).any()
    # v1's own test is a 3-D distance <= 0.02 m instead of v3's height, so the harness must not take it
    assert any((goal["native_v1"] != goal["default"]).any() for goal in goals)


def test_an_explicit_v1_reward_warns_once_and_the_paper_default_does_not(capsys: pytest.CaptureFixture[str]) -> None:
    resolve("pearl", "door-close", budget="paper")
    resolve("pearl", "half-cheetah-dir", budget="paper", overrides={"suite.ml1_reward_version": "v1"})
    assert capsys.readouterr().err == ""
    resolve("pearl", "door-close", budget="paper", overrides={"suite.ml1_reward_version": "v1"})
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("harness: warning: suite.ml1_reward_version=v1")
