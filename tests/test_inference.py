"""What the first observation reveals of each task (`harness.suites.inference`): six of the paper's eight ML1 tasks
place the goal at a fixed offset of the observed object, plate-slide(-back) and the controls hide it, and the
MuJoCo task parameters are never observed; docs/environments.md prints the measured table.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from harness.cli import main
from harness.suites import ML1_TASKS, MUJOCO_ENVS
from harness.suites.inference import (
    GOAL_REVEALED_ENVS,
    REVEALED_STD_M,
    InferenceRow,
    inference_table,
    measure,
    measure_all,
    one_point_share,
)

ROOT = Path(__file__).resolve().parents[1]
TOLERANCE_M = 0.0015
"""The pinned spreads are rounded to 3 decimals (±0.0005 m) with as much again of slack."""
MEASURED = {
    # env: (verdict, goal std x, y, z, goal − obs[4:7] std x, y, z), metres, 30 train tasks at seed 0
    "door-unlock": ("revealed", (0.060, 0.014, 0.000), (0.000, 0.000, 0.000)),
    "faucet-close": ("revealed", (0.060, 0.014, 0.000), (0.000, 0.000, 0.000)),
    "door-close": ("revealed", (0.030, 0.028, 0.000), (0.000, 0.000, 0.000)),
    "button-press": ("revealed", (0.060, 0.014, 0.000), (0.000, 0.000, 0.000)),
    "plate-slide": ("hidden", (0.058, 0.015, 0.000), (0.058, 0.015, 0.000)),
    "door-lock": ("revealed", (0.060, 0.014, 0.000), (0.000, 0.000, 0.001)),
    "handle-press": ("revealed", (0.060, 0.028, 0.001), (0.000, 0.000, 0.000)),
    "plate-slide-back": ("hidden", (0.058, 0.000, 0.000), (0.058, 0.000, 0.000)),
    "reach": ("hidden", (0.051, 0.027, 0.068), (0.093, 0.032, 0.068)),
    "push": ("hidden", (0.051, 0.027, 0.000), (0.093, 0.032, 0.000)),
}
ONE_POINT = {"reach": 7 / 30, "push": 18 / 30, "plate-slide": 22 / 30, "plate-slide-back": 23 / 30}
"""Measured: the most of the 30 goals within the success radius of one goal (None on the revealed six)."""


@pytest.fixture(scope="module")
def rows() -> dict[str, InferenceRow]:
    """Every env's row at the defaults (30 train tasks, seed 0), measured once (≈ 25 s, the ML1 resets)."""
    return {r.env: r for r in measure_all()}


@pytest.mark.filterwarnings("ignore")
@pytest.mark.parametrize("env", ML1_TASKS)
def test_ml1_goal_spreads_and_verdicts_are_the_measured_ones(env: str, rows: dict[str, InferenceRow]) -> None:
    verdict, goal_std, offset_std = MEASURED[env]
    row = rows[env]
    assert (row.suite, row.num_tasks, row.verdict) == ("metaworld-ml1", 30, verdict)
    assert row.goal_std_m == pytest.approx(goal_std, abs=TOLERANCE_M)
    assert row.goal_minus_object_std_m == pytest.approx(offset_std, abs=TOLERANCE_M)
    assert max(row.goal_std_m) > 0.02  # the goal itself moves: the verdict is about the observation
    assert row.revealed == (env in GOAL_REVEALED_ENVS) == (max(row.goal_minus_object_std_m) < REVEALED_STD_M)


@pytest.mark.filterwarnings("ignore")
@pytest.mark.parametrize("env", ML1_TASKS)
def test_one_point_share_is_measured_on_the_hidden_goal_tasks_only(env: str, rows: dict[str, InferenceRow]) -> None:
    share = rows[env].one_point_share
    assert share == (None if env in GOAL_REVEALED_ENVS else pytest.approx(ONE_POINT[env]))


def test_one_point_share_counts_goals_within_the_radius_of_the_best_goal() -> None:
    goals = np.array([[0.0, 0, 0], [0.04, 0, 0], [0.085, 0, 0], [0.5, 0, 0]])
    # goal 1 has goals 0, 1, 2 within 0.05 (distances 0.04, 0, 0.045); goal 0 only 0 and 1
    assert one_point_share(goals, 0.05) == pytest.approx(3 / 4)
    assert one_point_share(goals, 0.03) == pytest.approx(1 / 4)


def test_the_revealed_set_is_six_of_the_papers_eight_and_no_control() -> None:
    assert GOAL_REVEALED_ENVS == {e for e, (verdict, _, _) in MEASURED.items() if verdict == "revealed"}
    assert len(GOAL_REVEALED_ENVS) == 6 and not GOAL_REVEALED_ENVS & {
        "plate-slide",
        "plate-slide-back",
        "reach",
        "push",
    }


@pytest.mark.parametrize("env", MUJOCO_ENVS)
def test_mujoco_task_parameters_are_never_observed(env: str, rows: dict[str, InferenceRow]) -> None:
    row = rows[env]
    assert row.verdict == "hidden (never observed)" and not row.revealed
    assert row.param_std and all(s > 0.05 for _, s in row.param_std)  # the tasks do differ
    assert row.goal_std_m == row.goal_minus_object_std_m == ()


def test_mujoco_rows_spread_each_task_parameter(rows: dict[str, InferenceRow]) -> None:
    cheetah = rows["half-cheetah-dir"]
    assert cheetah.num_tasks == 2 and cheetah.param_std == (("dir", 1.0),)  # PEARL's two tasks, -1 and +1
    assert [name for name, _ in rows["half-cheetah-dir-mass"].param_std] == ["dir", "mass_scale_mean"]
    assert [name for name, _ in rows["ant-goal"].param_std] == ["goal_x", "goal_y"]


def test_toys_are_not_measured() -> None:
    with pytest.raises(ValueError, match="ML1 and MuJoCo"):
        measure("point-robot")


def test_docs_print_the_measured_table(rows: dict[str, InferenceRow]) -> None:
    table = inference_table([rows[e] for e in ML1_TASKS + MUJOCO_ENVS])
    assert table in (ROOT / "docs" / "environments.md").read_text()
    assert "| door-lock | metaworld-ml1 | 30 | 0.060, 0.014, 0.000 | 0.000, 0.000, 0.001 | – | revealed | – |" in table


def test_envs_without_the_flag_lists_the_envs_by_suite(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["envs"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "envs:" and out[1].split(": ")[1].split() == [e for e in ML1_TASKS if e not in ("reach", "push")]
    assert out[-1].startswith("  toys:")
