"""Task suites on the real simulators: build, step, determinism, task switching, rewards."""

from __future__ import annotations

import pickle
import warnings
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from harness.suites import ALL_ENVS, ML1_ENVS, MUJOCO_ENVS, SuiteOptions, Task, TaskSuite, make_suite
from harness.suites.base import MetaEnv

SEED = 0
DYNAMICS_ENVS = (
    "half-cheetah-mass",
    "walker-rand-params",
    "half-cheetah-dir-mass",
    "half-cheetah-dir-damp",
    "point-robot-wind",
)
REWARD_ONLY_ENVS = ("half-cheetah-dir", "ant-goal", "point-robot")
DEFAULT_HORIZONS = {"metaworld-ml1": 150, "mujoco": 200, "toy": 20}
SPARSE_ENV = "handle-press"
"""An ML1 env whose scripted Meta-World policy succeeds within ~50 steps."""


@pytest.fixture(scope="module")
def suite() -> Iterator[Callable[[str], TaskSuite]]:
    """Seed-0 default-option suites, each built once per module (ML1 takes ~1.2 s)."""
    cache: dict[str, TaskSuite] = {}

    def get(name: str) -> TaskSuite:
        if name not in cache:
            cache[name] = make_suite(name, SEED)
        return cache[name]

    yield get


@pytest.fixture(scope="module")
def sparse_suite() -> tuple[TaskSuite, bool]:
    """``SPARSE_ENV`` with the sparse reward and 5 test tasks, and whether building it left the global RNG alone."""
    before = np.random.get_state()[1].copy()  # noqa: NPY002 (inspecting, not drawing)
    built = make_suite(SPARSE_ENV, SEED, SuiteOptions(ml1_reward="sparse", ml1_num_test_tasks=5))
    untouched = bool(np.array_equal(before, np.random.get_state()[1]))  # noqa: NPY002
    return built, untouched


def _actions(env: MetaEnv, n: int, seed: int = 123) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1.0, 1.0, size=(n, env.act_dim)).astype(np.float32)


def _rollout(env: MetaEnv, task: Task, actions: np.ndarray, seed: int = 7) -> tuple[np.ndarray, np.ndarray]:
    """Obs [T+1, obs_dim] and rewards [T] of an open-loop action sequence (termination ignored)."""
    env.set_task(task)
    obs = [env.reset(seed)]
    rewards = []
    for a in actions:
        step = env.step(a)
        obs.append(step.obs)
        rewards.append(step.reward)
    return np.stack(obs), np.array(rewards)


def _rand_vecs(tasks: list[Task]) -> np.ndarray:
    return np.array([[v for _, v in t.params] for t in tasks])


@pytest.mark.parametrize("name", ALL_ENVS)
def test_builds_resets_and_steps(name: str, suite: Callable[[str], TaskSuite]) -> None:
    s = suite(name)
    assert s.info.env == name
    assert s.info.horizon == DEFAULT_HORIZONS[s.info.suite]
    assert s.train_tasks and s.test_tasks
    for split, tasks in (("train", s.train_tasks), ("test", s.test_tasks)):
        assert [(t.env, t.split, t.index) for t in tasks] == [(name, split, i) for i in range(len(tasks))]
    pickle.loads(pickle.dumps(s.train_tasks[0]))

    env = s.make_env()
    try:
        for task in (s.train_tasks[0], s.test_tasks[-1]):
            env.set_task(task)
            obs = env.reset(SEED)
            assert obs.shape == (env.obs_dim,) and obs.dtype == np.float32 and np.isfinite(obs).all()
            for a in _actions(env, 10):
                step = env.step(a)
                assert step.obs.shape == (env.obs_dim,) and step.obs.dtype == np.float32
                assert np.isfinite(step.obs).all() and np.isfinite(step.reward)
                assert step.success in (0.0, 1.0)
                assert not step.truncated
    finally:
        env.close()


@pytest.mark.parametrize("name", [n for n in ALL_ENVS if n not in ML1_ENVS])
def test_task_lists_are_seeded(name: str, suite: Callable[[str], TaskSuite]) -> None:
    again = make_suite(name, SEED)
    assert [t.params for t in again.train_tasks + again.test_tasks] == [
        t.params for t in suite(name).train_tasks + suite(name).test_tasks
    ]
    other = make_suite(name, SEED + 1)
    if name != "half-cheetah-dir":  # PEARL's two fixed tasks
        assert [t.params for t in other.train_tasks] != [t.params for t in again.train_tasks]


def test_ml1_task_lists_are_seeded(suite: Callable[[str], TaskSuite], sparse_suite: tuple[TaskSuite, bool]) -> None:
    rebuilt, rng_untouched = sparse_suite
    reference = suite(SPARSE_ENV)
    assert rng_untouched
    assert [t.payload.data for t in rebuilt.train_tasks] == [t.payload.data for t in reference.train_tasks]
    assert [t.payload.data for t in rebuilt.test_tasks] == [t.payload.data for t in reference.test_tasks[:5]]
    assert len(rebuilt.test_tasks) == 5 and len(reference.test_tasks) == 10 and len(reference.train_tasks) == 50


@pytest.mark.parametrize("name", ML1_ENVS)
def test_ml1_train_and_test_goals_differ(name: str, suite: Callable[[str], TaskSuite]) -> None:
    s = suite(name)
    train, test = _rand_vecs(s.train_tasks), _rand_vecs(s.test_tasks)
    assert len({tuple(v) for v in train}) == 50
    assert not {tuple(v) for v in train} & {tuple(v) for v in test}


def test_ml1_is_deterministic(suite: Callable[[str], TaskSuite]) -> None:
    s = suite("door-close")
    env = s.make_env()
    actions = _actions(env, 30)
    first = _rollout(env, s.train_tasks[3], actions)
    _rollout(env, s.test_tasks[0], actions)
    again = _rollout(env, s.train_tasks[3], actions)
    np.testing.assert_array_equal(first[0], again[0])
    np.testing.assert_array_equal(first[1], again[1])
    env.close()


@pytest.mark.filterwarnings("ignore:Constant")
def test_ml1_sparse_reward_only_on_success(
    suite: Callable[[str], TaskSuite], sparse_suite: tuple[TaskSuite, bool]
) -> None:
    import metaworld.policies

    dense_env, sparse_env = suite(SPARSE_ENV).make_env(), sparse_suite[0].make_env()
    policy = metaworld.policies.SawyerHandlePressV3Policy()
    task = suite(SPARSE_ENV).train_tasks[0]
    dense_env.set_task(task)
    sparse_env.set_task(sparse_suite[0].train_tasks[0])
    obs_d = dense_env.reset(SEED)
    sparse_env.reset(SEED)
    successes = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(80):
            action = policy.get_action(obs_d.astype(np.float64))
            d, s = dense_env.step(action), sparse_env.step(action)
            np.testing.assert_array_equal(d.obs, s.obs)
            assert d.success == s.success and d.success in (0.0, 1.0)
            assert s.reward == (d.reward if d.success else 0.0)
            successes.append(d.success)
            obs_d = d.obs
    assert 0.0 in successes and 1.0 in successes
    dense_env.close()
    sparse_env.close()


@pytest.mark.parametrize("name", DYNAMICS_ENVS)
def test_dynamics_tasks_change_trajectories_without_compounding(name: str, suite: Callable[[str], TaskSuite]) -> None:
    s = suite(name)
    assert s.info.changes in ("dynamics", "both")
    env = s.make_env()
    actions = _actions(env, 25)
    task_a, task_b = s.train_tasks[0], s.train_tasks[1]
    obs_a, rew_a = _rollout(env, task_a, actions)
    obs_a2, rew_a2 = _rollout(env, task_a, actions)
    obs_b, _ = _rollout(env, task_b, actions)
    obs_a3, rew_a3 = _rollout(env, task_a, actions)
    assert not np.allclose(obs_a, obs_b)
    np.testing.assert_array_equal(obs_a, obs_a2)
    np.testing.assert_array_equal(obs_a, obs_a3)
    np.testing.assert_array_equal(rew_a, rew_a3)
    env.close()


@pytest.mark.parametrize("name", REWARD_ONLY_ENVS)
def test_reward_tasks_change_only_rewards(name: str, suite: Callable[[str], TaskSuite]) -> None:
    s = suite(name)
    assert s.info.changes == "reward"
    env = s.make_env()
    actions = _actions(env, 25)
    obs_a, rew_a = _rollout(env, s.train_tasks[0], actions)
    obs_b, rew_b = _rollout(env, s.train_tasks[1], actions)
    np.testing.assert_array_equal(obs_a, obs_b)
    assert not np.allclose(rew_a, rew_b)
    env.close()


def test_cheetah_dir_reward_is_signed_velocity(suite: Callable[[str], TaskSuite]) -> None:
    s = suite("half-cheetah-dir")
    assert [t.params for t in s.train_tasks] == [(("dir", -1.0),), (("dir", 1.0),)]
    assert [t.params for t in s.test_tasks] == [t.params for t in s.train_tasks]
    env = s.make_env()
    actions = _actions(env, 25)
    obs, rew_back = _rollout(env, s.train_tasks[0], actions)
    _, rew_fwd = _rollout(env, s.train_tasks[1], actions)
    ctrl_cost = 0.05 * np.square(actions).sum(axis=1)
    # r(+1) - r(-1) = 2 v and the average of the two is -ctrl_cost.
    np.testing.assert_allclose((rew_fwd + rew_back) / 2, -ctrl_cost, atol=1e-9)
    # Summed velocity × dt is the x displacement (the torso xyz in obs lags by one substep).
    displacement = ((rew_fwd - rew_back) / 2).sum() * 0.05
    assert abs(displacement - (obs[-1, -3] - obs[0, -3])) < 0.05
    env.close()


@pytest.mark.parametrize("name", MUJOCO_ENVS)
def test_mujoco_default_params_restored(name: str, suite: Callable[[str], TaskSuite]) -> None:
    s = suite(name)
    env = s.make_env()
    for task in s.train_tasks[:3]:
        env.set_task(task)
        env.reset(SEED)
    for field, default in env.defaults.items():  # type: ignore[attr-defined]
        mult = s.train_tasks[min(2, len(s.train_tasks) - 1)].payload.multipliers.get(field)
        expected = default if mult is None else default * mult
        np.testing.assert_array_equal(getattr(env.model, field), expected)  # type: ignore[attr-defined]
    env.close()


def test_walker_terminates_when_fallen(suite: Callable[[str], TaskSuite]) -> None:
    s = suite("walker-rand-params")
    env = s.make_env()
    env.set_task(s.train_tasks[0])
    env.reset(SEED)
    terminated = [env.step(a).terminated for a in _actions(env, 200)]
    assert any(terminated)
    env.close()


def test_point_robot_success_at_goal(suite: Callable[[str], TaskSuite]) -> None:
    s = suite("point-robot")
    env = s.make_env()
    task = s.train_tasks[0]
    goal = np.array([v for _, v in task.params])
    env.set_task(task)
    env.reset(SEED)
    for _ in range(10):  # unit goal, 0.1 per step: reached in 10 steps
        step = env.step(goal.astype(np.float32))
    assert step.success == 1.0 and step.reward > -0.1
    assert np.allclose(step.obs, goal, atol=1e-5)


def test_horizon_option_overrides_default() -> None:
    assert make_suite("point-robot", SEED, SuiteOptions(horizon=7)).info.horizon == 7
    assert make_suite("half-cheetah-dir", SEED, SuiteOptions(horizon=50)).info.horizon == 50
