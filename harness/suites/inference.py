"""How much of the task parameter an env's first observation reveals, measured on its own tasks.

A task that the first observation reveals needs no task inference: a memoryless policy can read it, so
`sac` (no context) can match any method there, and `oracle` is an upper reference for inference only
where the observation hides the task (docs/environments.md, Task inference).

- **ML1.** Each task's goal (Meta-World's ``_target_pos`` after reset) against the first object's
  position ``obs[4:7]``: when goal − object is the same on every task (``REVEALED_STD_M``), the goal
  is a fixed offset of what the observation shows.
- **One-point share (hidden-goal ML1 tasks).** The largest share of the tasks whose goal lies within
  the task's success radius of one of the goals: a memoryless policy that brings the tracked thing
  (the fingers on reach, the object elsewhere) to that point succeeds on that share without inferring
  anything. Where it is high the goal box is small against the radius, and the task cannot show much
  inference gap at any budget (plate-slide: 0.7). It is not a ceiling on memoryless success: success is
  Meta-World's any-step success, so a path that sweeps the goal box can score more.
- **MuJoCo.** The task parameters (`Task.params`: direction, goal, mass/damping scales) are never part
  of the observation (`harness.suites.mujoco`), whatever their spread.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from harness.suites import ML1_TASKS, MUJOCO_ENVS, make_suite, suite_kind

Verdict = Literal["revealed", "hidden", "hidden (never observed)"]

DEFAULT_NUM_TASKS = 30
"""Train tasks measured per env (fewer where the suite has fewer, e.g. half-cheetah-dir's 2)."""
REVEALED_STD_M = 0.005
"""Largest per-axis std over tasks of goal − obs[4:7] (metres) that still counts as revealed: a quarter
of Meta-World's tightest success radius on these tasks (0.02 m: door-unlock, button-press, door-lock), so
a policy that reads the object position lands within tolerance of every task's goal. Measured: ≤ 0.001 m
on the revealed tasks, ≥ 0.05 m on the hidden ones (docs/environments.md)."""
OBJECT_SLICE = slice(4, 7)
"""Meta-World's observation: the first object's xyz (after hand xyz and gripper opening)."""
SUCCESS_RADIUS_M = {"reach": 0.05, "push": 0.05, "plate-slide": 0.07, "plate-slide-back": 0.07}
"""Distance of the tracked thing to the goal within which each hidden-goal ML1 task succeeds (metres):
``evaluate_state`` of metaworld/envs/sawyer_reach_v3.py (fingers' centre), sawyer_push_v3.py
(``TARGET_RADIUS``), sawyer_plate_slide_v3.py and sawyer_plate_slide_back_v3.py (object)."""
GOAL_REVEALED_ENVS = frozenset(
    {"door-unlock", "faucet-close", "door-close", "button-press", "handle-press", "door-lock"}
)
"""ML1 tasks whose goal the first observation reveals (`measure(env).verdict == "revealed"`, pinned by
tests/test_inference.py); every other ML1 task and every MuJoCo family hides its task."""


@dataclass(frozen=True)
class InferenceRow:
    """What the first observation of ``env`` reveals of its task, measured over ``num_tasks`` train tasks."""

    env: str
    suite: str
    num_tasks: int
    goal_std_m: tuple[float, ...] = ()
    """ML1: per-axis (x, y, z) std over tasks of the goal, metres; empty for MuJoCo."""
    goal_minus_object_std_m: tuple[float, ...] = ()
    """ML1: per-axis std over tasks of goal − obs[4:7], metres; empty for MuJoCo."""
    param_std: tuple[tuple[str, float], ...] = ()
    """MuJoCo: std over tasks of each `Task.params` entry (in its own unit); empty for ML1."""
    verdict: Verdict = "hidden"
    one_point_share: float | None = None
    """Hidden-goal ML1 tasks: the largest share of the tasks whose goal is within `SUCCESS_RADIUS_M` of one
    of the goals (what one fixed end point scores without inference); None elsewhere."""

    @property
    def revealed(self) -> bool:
        return self.verdict == "revealed"


def measure(env: str, num_tasks: int = DEFAULT_NUM_TASKS, seed: int = 0) -> InferenceRow:
    """Measure ``env`` (an ML1 task or a MuJoCo family) on the first ``num_tasks`` train tasks at ``seed``."""
    kind = suite_kind(env)
    if kind == "metaworld-ml1":
        return _measure_ml1(env, num_tasks, seed)
    if kind == "mujoco":
        return _measure_mujoco(env, num_tasks, seed)
    raise ValueError(f"inference is measured on ML1 and MuJoCo envs, not {env!r}")


def _measure_ml1(env: str, num_tasks: int, seed: int) -> InferenceRow:
    suite = make_suite(env, seed)
    tasks = suite.train_tasks[:num_tasks]
    meta_env = suite.make_env()
    goals, offsets = [], []
    try:
        for task in tasks:
            meta_env.set_task(task)
            obs = meta_env.reset(seed)
            goal = meta_env.goal
            goals.append(goal)
            offsets.append(goal - obs[OBJECT_SLICE].astype(np.float64))
    finally:
        meta_env.close()
    goal_std = np.std(goals, axis=0)  # [3] over tasks
    offset_std = np.std(offsets, axis=0)  # [3]
    radius = SUCCESS_RADIUS_M.get(env)
    return InferenceRow(
        env=env,
        suite="metaworld-ml1",
        num_tasks=len(tasks),
        goal_std_m=tuple(float(v) for v in goal_std),
        goal_minus_object_std_m=tuple(float(v) for v in offset_std),
        verdict="revealed" if offset_std.max() < REVEALED_STD_M else "hidden",
        one_point_share=None if radius is None else one_point_share(np.asarray(goals), radius),
    )


def one_point_share(goals: np.ndarray, radius: float) -> float:
    """The largest share of ``goals`` ([T, 3]) within ``radius`` of one of them (each counts itself)."""
    within = np.linalg.norm(goals[:, None] - goals[None], axis=-1) <= radius  # [T, T]
    return float(within.mean(axis=1).max())


def _measure_mujoco(env: str, num_tasks: int, seed: int) -> InferenceRow:
    tasks = make_suite(env, seed).train_tasks[:num_tasks]
    names = [name for name, _ in tasks[0].params]
    values = np.array([[v for _, v in task.params] for task in tasks])  # [T, P]
    spread = tuple((name, float(s)) for name, s in zip(names, values.std(axis=0)))
    return InferenceRow(
        env=env, suite="mujoco", num_tasks=len(tasks), param_std=spread, verdict="hidden (never observed)"
    )


def measure_all(num_tasks: int = DEFAULT_NUM_TASKS, seed: int = 0) -> list[InferenceRow]:
    """Every ML1 task (the paper's eight, then the controls), then the MuJoCo families."""
    return [measure(env, num_tasks, seed) for env in ML1_TASKS + MUJOCO_ENVS]


def _xyz(values: tuple[float, ...]) -> str:
    return ", ".join(f"{v:.3f}" for v in values) if values else "–"


def inference_table(rows: list[InferenceRow]) -> str:
    """The rows as one markdown table (docs/environments.md prints ``harness envs --inference``)."""
    lines = [
        "| env | suite | tasks | goal std x, y, z (m) | goal − obs[4:7] std x, y, z (m) | task-parameter std"
        " | verdict | one-point share |",
        "|---|---|---|---|---|---|---|---:|",
    ]
    for r in rows:
        params = ", ".join(f"{name} {s:.3f}" for name, s in r.param_std) or "–"
        lines.append(
            f"| {r.env} | {r.suite} | {r.num_tasks} | {_xyz(r.goal_std_m)} | {_xyz(r.goal_minus_object_std_m)}"
            f" | {params} | {r.verdict} | {'–' if r.one_point_share is None else f'{r.one_point_share:.2f}'} |"
        )
    lines.append(f"\nrevealed: max per-axis std of goal − obs[4:7] < {REVEALED_STD_M} m")
    radii = ", ".join(f"{env} {m} m" for env, m in SUCCESS_RADIUS_M.items())
    lines.append(f"one-point share: the most goals within the success radius ({radii}) of one goal")
    return "\n".join(lines)
