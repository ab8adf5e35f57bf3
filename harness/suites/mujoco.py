"""MuJoCo meta-RL task families on Gymnasium v5 models and the official ``mujoco`` bindings.

Definitions follow PEARL (cheetah-dir, ant-goal) and rand_param_envs (walker-rand-params,
1.5^U(-3, 3) / 1.3^U(-3, 3) parameter scaling); see docs/environments.md for every
deviation. ``half-cheetah-mass``, ``half-cheetah-dir-mass`` and ``half-cheetah-dir-damp`` have
no public definition matching the paper's names; the constructions here are ours.

Gymnasium supplies the model, the reset distribution (its v5 reset noise, seeded by
``reset(seed)``) and nothing else: ``step`` drives ``mujoco.mj_step`` directly and
computes observation, reward and termination from ``data``. This keeps one code path for
all six families (one wrapper per robot, a small spec per family) and skips
Gymnasium's per-step reward/info bookkeeping.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import gymnasium
import mujoco
import numpy as np

from harness.suites.base import Split, StepResult, SuiteInfo, SuiteOptions, Task

DEFAULT_HORIZON = 200

ModelField = Literal["body_mass", "body_inertia", "dof_damping", "geom_friction"]
MODEL_FIELDS: tuple[ModelField, ...] = ("body_mass", "body_inertia", "dof_damping", "geom_friction")
_FIELD_PARAM = {
    "body_mass": "mass_scale_mean",
    "body_inertia": "inertia_scale_mean",
    "dof_damping": "damping_scale_mean",
    "geom_friction": "friction_scale_mean",
}
LOG_SCALE_LIMIT = 3.0
"""rand_param_envs: multiplier = base ** U(-3, 3)."""
MASS_BASE, INERTIA_BASE, FRICTION_BASE, DAMPING_BASE = 1.5, 1.5, 1.5, 1.3

CHEETAH_CTRL_COST = 0.05
ANT_CTRL_COST = 0.1
ANT_CONTACT_COST = 5e-4
ANT_GOAL_RADIUS = 3.0
WALKER_CTRL_COST = 1e-3
WALKER_ALIVE_BONUS = 1.0
WALKER_HEALTHY_Z = (0.8, 2.0)
WALKER_HEALTHY_ANGLE = (-1.0, 1.0)
WALKER_FRAME_SKIP = 8
"""8 × 0.002 s (walker2d_v5.xml) = dt 0.016 s, the reference's control period: rand_param_envs'
``RandomEnv.__init__`` passes frame_skip 4 to ``MujocoEnv`` (0.004 s × 4) and the walker's own 5
is ignored (dennisl88/rand_param_envs@4d1529d, the commit oyster pins: rand_param_envs/base.py)."""


@dataclass(frozen=True, eq=False)
class MujocoTask:
    """Payload of a MuJoCo task.

    ``direction``: +1 run forward, -1 backward. ``goal``: ant target (x, y) in metres.
    ``multipliers``: per-element factors on the stored default model arrays, keyed by
    ``mujoco.MjModel`` field name, each of that field's shape.
    """

    direction: float = 1.0
    goal: tuple[float, float] = (0.0, 0.0)
    multipliers: dict[str, np.ndarray] = field(default_factory=dict)


# --------------------------------------------------------------------------- envs


class _MujocoEnv:
    """Base wrapper: model-parameter tasks, seeded reset, raw ``mj_step`` stepping.

    Subclasses define ``_obs`` (float32 [obs_dim]) and ``_reward_terminated``.
    """

    gym_id: str = ""
    gym_kwargs: dict[str, object] = {}
    needs_contact_forces = False

    def __init__(self) -> None:
        self._gym = gymnasium.make(self.gym_id, **self.gym_kwargs).unwrapped
        self.model: mujoco.MjModel = self._gym.model
        self.data: mujoco.MjData = self._gym.data
        self._frame_skip: int = self._gym.frame_skip
        self.dt = float(self.model.opt.timestep * self._frame_skip)
        """Control period in seconds."""
        # Model arrays persist across reset(): tasks are always applied from these copies.
        self.defaults = {name: getattr(self.model, name).copy() for name in MODEL_FIELDS}
        """Copies of the model arrays as compiled, by ``MjModel`` field name."""
        self._torso = self.model.body("torso").id
        self.act_dim = int(self.model.nu)
        self._pending: MujocoTask | None = None
        self._task: MujocoTask | None = None
        self._direction = 1.0
        self.obs_dim = int(self._obs().shape[0])

    def set_task(self, task: Task) -> None:
        self._pending = task.payload

    def reset(self, seed: int) -> np.ndarray:
        """Apply a pending task, then reset with Gymnasium v5's reset noise drawn from ``seed``."""
        if self._pending is not None:
            self._apply(self._pending)
            self._task, self._pending = self._pending, None
        if self._task is None:
            raise RuntimeError("set_task must be called before reset")
        self._gym.reset(seed=int(seed))
        if self.needs_contact_forces:
            mujoco.mj_rnePostConstraint(self.model, self.data)
        return self._obs()

    def _apply(self, task: MujocoTask) -> None:
        for name in MODEL_FIELDS:
            default = self.defaults[name]
            mult = task.multipliers.get(name)
            getattr(self.model, name)[:] = default if mult is None else default * mult
        # Refresh derived constants (subtree masses, inverse weights used to scale
        # constraint softness) so that they match the new parameters.
        mujoco.mj_setConst(self.model, self.data)
        self._direction = task.direction

    def step(self, action: np.ndarray) -> StepResult:
        act = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)  # float64: exact costs for float32 actions
        x_before = float(self.data.qpos[0])
        self.data.ctrl[:] = act
        mujoco.mj_step(self.model, self.data, nstep=self._frame_skip)
        if self.needs_contact_forces:
            # cfrc_ext is only filled in by this call (as in Gymnasium's do_simulation).
            mujoco.mj_rnePostConstraint(self.model, self.data)
        x_velocity = (float(self.data.qpos[0]) - x_before) / self.dt
        reward, terminated = self._reward_terminated(x_velocity, act)
        return StepResult(obs=self._obs(), reward=reward, terminated=terminated, truncated=False, success=0.0)

    def _obs(self) -> np.ndarray:
        raise NotImplementedError

    def _reward_terminated(self, x_velocity: float, act: np.ndarray) -> tuple[float, bool]:
        raise NotImplementedError

    def close(self) -> None:
        self._gym.close()


class CheetahEnv(_MujocoEnv):
    """HalfCheetah-v5 model (dt 0.05 s), action [6].

    obs [20] = qpos[1:] (8) ‖ qvel (9) ‖ torso xyz (3), PEARL's layout.
    reward = direction · v_x − 0.05 ||a||²; never terminates.
    """

    gym_id = "HalfCheetah-v5"
    gym_kwargs = {"ctrl_cost_weight": CHEETAH_CTRL_COST}

    def _obs(self) -> np.ndarray:
        d = self.data
        return np.concatenate((d.qpos[1:], d.qvel, d.xpos[self._torso]), dtype=np.float32)

    def _reward_terminated(self, x_velocity: float, act: np.ndarray) -> tuple[float, bool]:
        return self._direction * x_velocity - CHEETAH_CTRL_COST * float(act @ act), False


class AntGoalEnv(_MujocoEnv):
    """Ant-v5 model (dt 0.05 s), action [8].

    obs [107] = qpos (15, incl. x, y) ‖ qvel (14) ‖ clip(cfrc_ext[1:], −1, 1) (13 × 6).
    reward = −||xy_torso − goal||₁ − 0.1 ||a||² − 5e-4 ||clip(cfrc_ext)||²; never terminates.
    """

    gym_id = "Ant-v5"
    gym_kwargs = {
        "terminate_when_unhealthy": False,
        "healthy_reward": 0.0,
        "ctrl_cost_weight": ANT_CTRL_COST,
        "contact_cost_weight": ANT_CONTACT_COST,
        "include_cfrc_ext_in_observation": True,
        "exclude_current_positions_from_observation": False,
    }
    needs_contact_forces = True

    def __init__(self) -> None:
        super().__init__()
        self._goal = np.zeros(2)

    def _apply(self, task: MujocoTask) -> None:
        super()._apply(task)
        self._goal = np.asarray(task.goal, dtype=np.float64)

    def _obs(self) -> np.ndarray:
        d = self.data
        forces = np.clip(d.cfrc_ext[1:], -1.0, 1.0).ravel()
        return np.concatenate((d.qpos, d.qvel, forces), dtype=np.float32)

    def _reward_terminated(self, x_velocity: float, act: np.ndarray) -> tuple[float, bool]:
        forces = np.clip(self.data.cfrc_ext, -1.0, 1.0)
        goal_dist = float(np.abs(self.data.xpos[self._torso, :2] - self._goal).sum())
        cost = ANT_CTRL_COST * float(act @ act) + ANT_CONTACT_COST * float(np.square(forces).sum())
        return -goal_dist - cost, False


class WalkerEnv(_MujocoEnv):
    """Walker2d-v5 model with frame_skip 8 (dt 0.016 s, as rand_param_envs), action [6].

    obs [17] = qpos[1:] (8) ‖ clip(qvel, −10, 10) (9).
    reward = v_x + 1 − 1e-3 ||a||² (alive bonus on every step, as rand_param_envs);
    terminated when height ∉ (0.8, 2) or torso angle ∉ (−1, 1).
    """

    gym_id = "Walker2d-v5"
    gym_kwargs = {"frame_skip": WALKER_FRAME_SKIP}

    def _obs(self) -> np.ndarray:
        d = self.data
        return np.concatenate((d.qpos[1:], np.clip(d.qvel, -10.0, 10.0)), dtype=np.float32)

    def _reward_terminated(self, x_velocity: float, act: np.ndarray) -> tuple[float, bool]:
        height, angle = float(self.data.qpos[1]), float(self.data.qpos[2])
        healthy = (
            WALKER_HEALTHY_Z[0] < height < WALKER_HEALTHY_Z[1]
            and WALKER_HEALTHY_ANGLE[0] < angle < WALKER_HEALTHY_ANGLE[1]
        )
        return x_velocity + WALKER_ALIVE_BONUS - WALKER_CTRL_COST * float(act @ act), not healthy


# --------------------------------------------------------------------------- families


@dataclass(frozen=True)
class _Family:
    """How one task family samples its tasks.

    ``scaled``: (model field, base) pairs; each element gets base ** U(-3, 3).
    ``directions``: "fixed" = PEARL's two tasks (-1, +1); "balanced" = half of each
    split runs each way, in random order; "forward" = always +1.
    """

    env_cls: type[_MujocoEnv]
    changes: Literal["reward", "dynamics", "both"]
    num_train: int
    num_test: int
    directions: Literal["fixed", "balanced", "forward"] = "forward"
    scaled: tuple[tuple[ModelField, float], ...] = ()
    goals: bool = False


FAMILIES: dict[str, _Family] = {
    "half-cheetah-dir": _Family(CheetahEnv, "reward", 2, 2, directions="fixed"),
    "ant-goal": _Family(AntGoalEnv, "reward", 150, 30, goals=True),
    "half-cheetah-mass": _Family(CheetahEnv, "dynamics", 40, 10, scaled=(("body_mass", MASS_BASE),)),
    "walker-rand-params": _Family(
        WalkerEnv,
        "dynamics",
        40,
        10,
        scaled=(
            ("body_mass", MASS_BASE),
            ("body_inertia", INERTIA_BASE),
            ("dof_damping", DAMPING_BASE),
            ("geom_friction", FRICTION_BASE),
        ),
    ),
    "half-cheetah-dir-mass": _Family(
        CheetahEnv, "both", 40, 10, directions="balanced", scaled=(("body_mass", MASS_BASE),)
    ),
    "half-cheetah-dir-damp": _Family(
        CheetahEnv, "both", 40, 10, directions="balanced", scaled=(("dof_damping", DAMPING_BASE),)
    ),
}


def _directions(family: _Family, n: int, rng: np.random.Generator) -> np.ndarray:
    if family.directions == "fixed":
        return np.array([-1.0, 1.0])[:n]
    if family.directions == "balanced":
        return rng.permutation(np.resize([-1.0, 1.0], n))
    return np.ones(n)


def _goals(n: int, rng: np.random.Generator) -> np.ndarray:
    """[n, 2] goals uniform on the disc of radius 3 (PEARL: θ ~ U(0, 2π), ρ = 3 √U)."""
    theta = rng.uniform(0.0, 2.0 * np.pi, size=n)
    rho = ANT_GOAL_RADIUS * np.sqrt(rng.uniform(0.0, 1.0, size=n))
    return np.stack((rho * np.cos(theta), rho * np.sin(theta)), axis=1)


def _geometric_mean(mult: np.ndarray, default: np.ndarray) -> float:
    """Geometric mean of the multipliers over elements that matter (nonzero default)."""
    active = default != 0
    return float(np.exp(np.log(mult[active]).mean())) if active.any() else 1.0


def _sample_split(
    env: str,
    split: Split,
    n: int,
    family: _Family,
    defaults: dict[str, np.ndarray],
    rng: np.random.Generator,
) -> list[Task]:
    directions = _directions(family, n, rng)
    goals = _goals(n, rng) if family.goals else np.zeros((n, 2))
    tasks = []
    for i in range(n):
        multipliers = {
            name: base ** rng.uniform(-LOG_SCALE_LIMIT, LOG_SCALE_LIMIT, size=defaults[name].shape)
            for name, base in family.scaled
        }
        params: list[tuple[str, float]] = []
        if family.directions != "forward":
            params.append(("dir", float(directions[i])))
        if family.goals:
            params += [("goal_x", float(goals[i, 0])), ("goal_y", float(goals[i, 1]))]
        params += [(_FIELD_PARAM[k], _geometric_mean(m, defaults[k])) for k, m in multipliers.items()]
        payload = MujocoTask(
            direction=float(directions[i]), goal=(float(goals[i, 0]), float(goals[i, 1])), multipliers=multipliers
        )
        tasks.append(Task(env=env, split=split, index=i, params=tuple(params), payload=payload))
    return tasks


class MujocoSuite:
    """One of the six MuJoCo families; tasks drawn from ``np.random.default_rng(seed)``."""

    has_success = False  # locomotion has no goal to reach: `_MujocoEnv.step` reports success 0

    def __init__(self, name: str, seed: int, options: SuiteOptions) -> None:
        if name not in FAMILIES:
            raise ValueError(f"MujocoSuite does not provide {name!r}")
        self._family = FAMILIES[name]
        self.info = SuiteInfo(
            env=name,
            suite="mujoco",
            horizon=options.horizon or DEFAULT_HORIZON,
            metric="return",
            changes=self._family.changes,
        )
        defaults = self._model_defaults() if self._family.scaled else {}
        rng = np.random.default_rng(seed)
        fam = self._family
        # For half-cheetah-dir ("fixed") both splits are PEARL's same two tasks (-1, +1).
        self.train_tasks = _sample_split(name, "train", fam.num_train, fam, defaults, rng)
        self.test_tasks = _sample_split(name, "test", fam.num_test, fam, defaults, rng)

    def _model_defaults(self) -> dict[str, np.ndarray]:
        """Default model arrays (for multiplier shapes and logged scale means); ≈ 5 ms."""
        env = self._family.env_cls()
        try:
            return env.defaults
        finally:
            env.close()

    def make_env(self) -> _MujocoEnv:
        return self._family.env_cls()
