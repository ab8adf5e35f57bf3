"""Meta-World v3 ML1 suites, MetaCURE protocol: 50 train goals, the first N of the 50 test goals.

The ``metaworld.ML1`` benchmark object (≈ 1.2 s to build) is kept on the suite, so
``make_env`` only instantiates the env class (≈ 150 ms). Envs are built directly from
the benchmark's class, not through ``gym.make_vec`` (metaworld 3.1.1 returns the test
tasks from its ``ML1-train`` registration).
"""

from __future__ import annotations

import pickle
from typing import Any

import metaworld
import numpy as np

from harness.suites.base import Split, StepResult, SuiteInfo, SuiteOptions, Task

DEFAULT_HORIZON = 150
"""MetaCURE's ``max_path_length`` for Meta-World."""
OBS_DIM = 39
ACT_DIM = 4
STEP_DIAGNOSTICS = ("obj_to_target", "near_object", "grasp_success")
"""Meta-World's own progress signals, reduced per eval episode (docs/metrics.md)."""
NOT_MEASURED: dict[str, tuple[str, ...]] = {
    "door-close": ("near_object", "grasp_success"),  # both set to the constants 0.0 and 1.0
    "faucet-close": ("grasp_success",),  # 1.0
    "handle-press": ("grasp_success",),  # 1.0
    "plate-slide": ("grasp_success",),  # 0.0
    "plate-slide-back": ("grasp_success",),  # 0.0
    "reach": ("near_object", "grasp_success"),  # near_object is the hand-goal distance, grasp_success 1.0
}
"""Diagnostics a task's ``evaluate_state`` does not measure, so they are not logged for it: Meta-World 3.1.2,
``metaworld/envs/sawyer_<task>_v3.py`` (a constant, or on reach a distance under an indicator's name)."""
V1_REWARD_WARNING = (
    "suite.ml1_reward_version=v1: Meta-World's 2020 reward functions pay only while the fingers are within 0.05 m"
    " of the object, which v3's scripted experts mostly are not when they succeed, so the success-gated reward is"
    " <= 0 on some or all of their success steps on 7 of the 10 ML1 tasks (all of them on door-unlock,"
    " button-press, handle-press and plate-slide-back); success is still v3's (docs/environments.md)"
)
"""Printed once per resolved run that asks for v1 on an ML1 task (`harness.config.run_config.resolve`)."""


def _v3_name(name: str) -> str:
    return f"{name}-v3"


def _rand_vec(mw_task: Any) -> np.ndarray:
    """The task's frozen object/goal position vector (3 or 6 floats, metres)."""
    return np.asarray(pickle.loads(mw_task.data)["rand_vec"], dtype=np.float64)


def _wrap_tasks(env: str, split: Split, mw_tasks: list[Any]) -> list[Task]:
    tasks = []
    for i, mw_task in enumerate(mw_tasks):
        params = tuple((f"rand_vec_{k}", float(v)) for k, v in enumerate(_rand_vec(mw_task)))
        tasks.append(Task(env=env, split=split, index=i, params=params, payload=mw_task))
    return tasks


def _fully_observable(mw_task: Any) -> Any:
    """The same Meta-World task with its goal shown in ``obs[-3:]`` (ML1 hides it)."""
    data = pickle.loads(mw_task.data)
    data["partially_observable"] = False
    return mw_task._replace(data=pickle.dumps(data))


def _build_ml1(v3_name: str, seed: int) -> Any:
    # metaworld reseeds the global numpy RNG while sampling goals; it restores it
    # itself, but keep the guarantee here independent of that implementation detail.
    state = np.random.get_state()  # noqa: NPY002 (saving, not drawing)
    try:
        return metaworld.ML1(v3_name, seed=seed)
    finally:
        np.random.set_state(state)  # noqa: NPY002


class ML1Env:
    """One Meta-World env; obs [39] float32 (goal slice ``obs[-3:]`` zero), action [4] in [-1, 1].

    ``reward_mode="sparse"`` keeps the env reward only on steps with ``info["success"]``
    (MetaCURE's ``metaworld_sparse``); ``"dense"`` is Meta-World's reward of the suite's
    ``ml1_reward_version`` (v2: in [0, 10]), given to the env class at construction. Success and the
    diagnostics are always v2's (Meta-World v3's default): the v1 reward functions redefine them on
    some tasks (door-lock: a 3-D distance ≤ 0.02 m instead of the height; docs/environments.md).
    """

    obs_dim = OBS_DIM
    act_dim = ACT_DIM

    def __init__(
        self, env: Any, reward_mode: str, observe_task: bool = False, diagnostics: tuple[str, ...] = STEP_DIAGNOSTICS
    ) -> None:
        self._env = env
        self._sparse = reward_mode == "sparse"
        self._observe_task = observe_task
        self._diagnostics = diagnostics
        self._task_set = False

    def set_task(self, task: Task) -> None:
        self._env.set_task(_fully_observable(task.payload) if self._observe_task else task.payload)
        self._task_set = True

    def reset(self, seed: int) -> np.ndarray:
        if not self._task_set:
            raise RuntimeError("set_task must be called before reset")
        # Meta-World ignores reset(seed=...); env.seed is the only way in.
        self._env.seed(int(seed))
        obs, _ = self._env.reset()
        return obs.astype(np.float32)

    def step(self, action: np.ndarray) -> StepResult:
        obs, reward, terminated, truncated, info = self._env.step(action)
        if self._env.reward_function_version == "v1" and not self._env._did_see_sim_exception:
            info = self._v2_info(obs, action)
        success = float(info["success"])
        if self._sparse and success == 0.0:
            reward = 0.0
        return StepResult(
            obs=obs.astype(np.float32),
            reward=float(reward),
            terminated=bool(terminated),
            truncated=bool(truncated),
            success=success,
            diagnostics={k: float(info[k]) for k in self._diagnostics if k in info},
        )

    @property
    def goal(self) -> np.ndarray:
        """[3] the task's goal position as Meta-World scores it (its ``_target_pos``; set by ``reset``), float64.
        Hidden from the agent: the observation's goal slice is zero unless the task is observed."""
        return np.asarray(self._env._target_pos, dtype=np.float64).copy()

    @property
    def tcp(self) -> np.ndarray:
        """[3] the fingers' centre (Meta-World's ``tcp_center``, what reach's success measures), float64."""
        return np.asarray(self._env.tcp_center, dtype=np.float64).copy()

    def _v2_info(self, obs: np.ndarray, action: np.ndarray) -> dict[str, Any]:
        """Meta-World's v2 ``info`` of the state just stepped; the v2 reward branches only read the state."""
        self._env.reward_function_version = "v2"
        try:
            return self._env.evaluate_state(obs, action)[1]
        finally:
            self._env.reward_function_version = "v1"

    def close(self) -> None:
        self._env.close()


class ML1Suite:
    """An ML1 environment (``door-close`` → ``door-close-v3``) with MetaCURE's train/test split."""

    has_success = True  # Meta-World's info["success"]: the headline metric

    def __init__(self, name: str, seed: int, options: SuiteOptions) -> None:
        self._v3_name = _v3_name(name)
        self._options = options
        self._ml1 = _build_ml1(self._v3_name, seed)
        self.info = SuiteInfo(
            env=name,
            suite="metaworld-ml1",
            horizon=options.horizon or DEFAULT_HORIZON,
            metric="success_rate",
            changes="reward",
        )
        self.train_tasks = _wrap_tasks(name, "train", list(self._ml1.train_tasks))
        self.test_tasks = _wrap_tasks(name, "test", list(self._ml1.test_tasks[: options.ml1_num_test_tasks]))

    def make_env(self) -> ML1Env:
        # train_classes and test_classes are the same dict in ML1, so one class serves both splits.
        env_cls = self._ml1.train_classes[self._v3_name]
        env = env_cls(reward_function_version=self._options.ml1_reward_version)
        measured = tuple(k for k in STEP_DIAGNOSTICS if k not in NOT_MEASURED.get(self.info.env, ()))
        return ML1Env(env, self._options.ml1_reward, self._options.observe_task, measured)
