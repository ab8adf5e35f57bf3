"""Does a trained ML1 policy go to each task's goal, or along one path for all of them?

Rebuilds each finished run's trained agent from its checkpoint (weights only, refused unless it holds the
run's config), meta-tests it once on every test task with the run's own protocol, and records where the
thing that must reach the goal went in each scored episode: the fingers' centre on ``reach`` (success:
within 0.05 m of the goal), the object elsewhere (plate-slide: within 0.07 m; push: 0.05 m), radii from
`harness.suites.inference.SUCCESS_RADIUS_M`. Prints per run

- **success**: the scored episodes' success rate on this meta-test (the run's own streams differ, so it can
  differ from the last logged evaluation by a few tasks);
- **first episode**: the success of each trial's first episode, played on the prior belief (no context
  yet); where it equals **success**, the exploration episodes added nothing;
- **own / other goal**: the closest the path of task i came to goal i, and to the goals j ≠ i of the other
  test tasks (mean over pairs). A policy that uses the task comes closer to its own goal than to the others;
  one that ignores it is as close to every goal;
- **hit other**: the share of pairs (i, j ≠ i) where the path of task i passes within the success radius of
  goal j. Where this equals **success**, the successes are goals that happen to lie on a goal-independent
  path, not inferred ones;
- **end spread / goal spread**: the mean distance between the endpoints of two tasks' paths, against that
  between their goals: 0 means one endpoint for every task. A goal spread near the success radius means
  one well-placed path succeeds on many tasks whatever the policy infers.

With ``--swap`` (runs with a sampled belief z only: PEARL, MetaCARD, SFC, CCM's z), a second meta-test on
the same streams plays every trial's exploration episodes unchanged and then scores task i on the belief
inferred for task i+1 (cyclically). Two more columns:

- **success, swapped z**: the scored success with another task's belief. Equal to **success**: the policy
  does not use what z carries (or z carries nothing); lower: z carries the task and the policy follows it;
- **hit z's goal**: the share of tasks whose swapped path passes within the success radius of the goal of
  the task its z came from. A policy that follows its belief goes where the belief says, not to the goal
  of the env it is in.

On the runs measured so far **hit own goal** equalled the env's own success rate on every run: the recorded
positions are the ones Meta-World scores.

    python bench/goal_paths.py results/small/reach/*/seed0.json --checkpoints /work/campaign/wt/checkpoints

Costs one meta-test per run (test tasks × episodes per trial episodes; about a minute of one core on reach),
two with ``--swap``; ``--trials K`` repeats each K times on their own streams and prints the means (ten test
tasks make one meta-test's rates steps of 0.1).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from harness.latents import read_agent_state, rebuild_agent  # noqa: E402
from harness.reproduce import config_of  # noqa: E402
from harness.suites import make_suite  # noqa: E402
from harness.suites.inference import OBJECT_SLICE, SUCCESS_RADIUS_M  # noqa: E402
from harness.training.protocol import evaluate  # noqa: E402
from harness.training.vec_env import VecMetaEnv, VecStep  # noqa: E402
from metacard.core.seeding import numpy_stream, torch_stream  # noqa: E402

TRACKED = {"reach": "tcp"}
"""What must reach the goal: the fingers' centre on reach (``tcp_center``, which Meta-World scores, not the
observed end-effector position a few cm above it), the first object (``obs[4:7]``) on the other tasks
of `SUCCESS_RADIUS_M`, whose radius each is measured against."""


def position(env: object, obs: np.ndarray, what: str) -> np.ndarray:
    """Where the tracked thing of a Meta-World env is now (``obs``: the observation it just returned)."""
    return env.tcp if what == "tcp" else np.asarray(obs[OBJECT_SLICE], dtype=np.float64)


STREAMS = ("goal_paths", "goal_paths_act")


def streams(trial: int) -> tuple[str, str]:
    """The env and acting stream names of meta-test ``trial`` (0: `STREAMS`, so one trial keeps its numbers)."""
    return STREAMS if trial == 0 else (f"{STREAMS[0]}/{trial}", f"{STREAMS[1]}/{trial}")


class SwappedBelief:
    """The agent, except that once every slot has ended its ``explore`` exploration episodes the sampled
    beliefs move one slot down: the scored episode of slot i acts on the z drawn for slot i+1 (the last on
    slot 0's). Everything else, including each slot's own context and its `belief_mean`, is the agent's."""

    def __init__(self, agent: object, explore: int) -> None:
        self._agent, self._explore = agent, explore

    def __getattr__(self, name: str) -> object:
        return getattr(self._agent, name)

    def reset(self, num_envs: int, generator: object) -> None:
        self._agent.reset(num_envs, generator)
        self._ended = np.zeros(num_envs, np.int64)
        self._swapped = False

    def end_episode(self, slots: np.ndarray, infer: bool) -> None:
        self._agent.end_episode(slots, infer)
        self._ended[slots] += 1
        if not self._swapped and (self._ended == self._explore).all():
            self._agent.z = torch.roll(self._agent.z, shifts=-1, dims=1)  # z: [K, E, Z], slot i <- slot i+1
            self._swapped = True


def swappable(agent: object) -> bool:
    """Whether the agent acts on a sampled belief z [K, E, Z] of nonzero width that `SwappedBelief` can move."""
    z = getattr(agent, "z", None)
    return isinstance(z, torch.Tensor) and z.dim() == 3 and z.shape[-1] > 0


@dataclass
class Episode:
    task: int
    number: int
    """0-based episode of its trial: the scored one is ``num_exploration_episodes``."""
    goal: np.ndarray
    points: list[np.ndarray] = field(default_factory=list)


class RecordingVec(VecMetaEnv):
    """`VecMetaEnv` that keeps, per episode, the tracked position at every step and the slot's goal."""

    def __init__(self, envs: list, horizon: int, tracked: str) -> None:
        super().__init__(envs, horizon)
        self.tracked = tracked
        self.episodes: list[Episode] = []
        self._open: dict[int, Episode] = {}
        self._task = [-1] * len(envs)
        self._count = [0] * len(envs)

    def set_tasks(self, tasks: list) -> None:
        super().set_tasks(tasks)
        for slot, task in enumerate(tasks):
            self._task[slot], self._count[slot] = task.index, 0

    def reset(self, slot: int, seed: int) -> np.ndarray:
        obs = super().reset(slot, seed)
        goal = self.envs[slot].goal
        start = position(self.envs[slot], obs, self.tracked)
        self._open[slot] = Episode(self._task[slot], self._count[slot], goal, [start])
        self._count[slot] += 1
        self.episodes.append(self._open[slot])
        return obs

    def step(self, actions: np.ndarray, active: np.ndarray) -> VecStep:
        out = super().step(actions, active)
        for slot in np.flatnonzero(active):
            self._open[slot].points.append(position(self.envs[slot], out.next_obs[slot], self.tracked))
        return out


@dataclass
class MetaTest:
    first: list[Episode]
    """Each test task's first (prior-belief) episode."""
    scored: list[Episode]
    """Each test task's scored episode."""
    success: float
    """The scored episodes' success rate."""
    radius: float
    """The task's success radius."""


def meta_test_paths(record: dict, checkpoints: Path, *, swap: bool = False, trial: int = 0) -> MetaTest | None:
    """One meta-test of the run's trained agent on the streams of ``trial`` (``swap``: under `SwappedBelief`;
    None where the agent has no belief to swap)."""
    cfg = config_of(record)
    found = sorted(checkpoints.glob(f"*/{cfg.config_hash}/checkpoint.pt"))
    if not found:
        raise SystemExit(f"error: no checkpoint of config {cfg.config_hash} under {checkpoints}")
    torch.set_num_threads(1)
    state = read_agent_state(cfg, found[0])
    tracked, radius = TRACKED.get(cfg.env, "object"), SUCCESS_RADIUS_M[cfg.env]
    env_stream, act_stream = streams(trial)
    suite = make_suite(cfg.env, cfg.seed, cfg.suite)
    tasks = suite.test_tasks
    vec = RecordingVec([suite.make_env() for _ in tasks], cfg.horizon, tracked)
    try:
        agent = rebuild_agent(cfg, vec.obs_dim, vec.act_dim, state)
        protocol = replace(cfg.protocol, num_trials=1)
        if swap:
            agent.reset(len(tasks), torch_stream(cfg.seed, act_stream))  # builds z: the width to check
            if not swappable(agent) or protocol.num_exploration_episodes == 0:
                return None
            agent = SwappedBelief(agent, protocol.num_exploration_episodes)
        result = evaluate(
            agent, vec, tasks, protocol, numpy_stream(cfg.seed, env_stream), torch_stream(cfg.seed, act_stream)
        )
    finally:
        vec.close()
    in_task_order = sorted(vec.episodes, key=lambda ep: ep.task)  # stable: one episode per (task, number)
    first = [ep for ep in in_task_order if ep.number == 0]
    scored = [ep for ep in in_task_order if ep.number == protocol.num_exploration_episodes]
    return MetaTest(first, scored, float(result.success_rate), radius)


def path_table(scored: list[Episode], radius: float) -> dict[str, float]:
    """The columns of the printed table from the scored episodes (one per test task, in task order);
    ``hit_next``: the share of paths i within the radius of goal i+1 (cyclically), the goal of the task
    whose belief a `SwappedBelief` meta-test gave path i."""
    paths = [np.asarray(ep.points) for ep in scored]
    goals = np.asarray([ep.goal for ep in scored])
    # closest[i, j]: the closest path i came to goal j
    closest = np.asarray([[np.linalg.norm(p - g, axis=1).min() for g in goals] for p in paths])
    off = ~np.eye(len(goals), dtype=bool)
    ends = np.asarray([p[-1] for p in paths])

    def spread(points: np.ndarray) -> float:  # mean distance between two different tasks' points
        return float(np.linalg.norm(points[:, None] - points[None], axis=-1)[off].mean())

    return {
        "own": float(np.diag(closest).mean()),
        "other": float(closest[off].mean()),
        "hit_own": float((np.diag(closest) <= radius).mean()),
        "hit_other": float((closest[off] <= radius).mean()),
        "hit_next": float((np.roll(closest, -1, axis=1).diagonal() <= radius).mean()),
        "end_spread": spread(ends),
        "goal_spread": spread(goals),
    }


def trial_columns(record: dict, checkpoints: Path, swap: bool, trial: int) -> dict[str, float] | None:
    """One meta-test's columns (`path_table`, plus success, first episode), or None where ``swap`` finds no belief."""
    test = meta_test_paths(record, checkpoints, swap=swap, trial=trial)
    if test is None:
        return None
    return {
        **path_table(test.scored, test.radius),
        "success": test.success,
        "first": path_table(test.first, test.radius)["hit_own"],
    }


def row(record: dict, checkpoints: Path, swap: bool, trials: int) -> str:
    """One run's row of the printed table: each column's mean over ``trials`` meta-tests on their own streams."""

    def mean(columns: list[dict[str, float]], key: str) -> float:
        return float(np.mean([c[key] for c in columns]))

    plain = [trial_columns(record, checkpoints, False, t) for t in range(trials)]
    cells = [f"{record['method']} {record['env']} s{record['seed']}"]
    cells += [f"{mean(plain, k):.2f}" for k in ("success", "first", "hit_own", "hit_other")]
    cells += [f"{mean(plain, k):.3f}" for k in ("own", "other", "end_spread", "goal_spread")]
    if swap:
        swapped = [trial_columns(record, checkpoints, True, t) for t in range(trials)]
        if None in swapped:
            cells += ["no belief", "no belief"]
        else:
            cells += [f"{mean(swapped, k):.2f}" for k in ("success", "hit_next")]
    return "| " + " | ".join(cells) + " |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+", type=Path, help="results files of finished ML1 runs")
    parser.add_argument("--checkpoints", type=Path, default=Path("checkpoints"), help="the runs' checkpoint root")
    parser.add_argument("--swap", action="store_true", help="also score each task on the next task's belief")
    parser.add_argument("--trials", type=int, default=1, help="meta-tests per run, each on its own streams (means)")
    args = parser.parse_args()
    if args.trials < 1:
        parser.error("--trials must be >= 1")
    head = ["run", "success", "first episode", "hit own goal", "hit other goal", "own goal, m", "other goal, m"]
    head += ["end spread, m", "goal spread, m"] + (["success, swapped z", "hit z's goal"] if args.swap else [])
    print("| " + " | ".join(head) + " |")
    print("|---|" + "---:|" * (len(head) - 1))
    for path in args.files:
        record = json.loads(path.read_text(encoding="utf-8"))
        if record["env"] not in SUCCESS_RADIUS_M:
            raise SystemExit(f"error: {path}: env {record['env']} is not one of {', '.join(SUCCESS_RADIUS_M)}")
        print(row(record, args.checkpoints, args.swap, args.trials), flush=True)


if __name__ == "__main__":
    main()
