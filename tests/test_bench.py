"""The plain-torch SAC update that bench/grad_steps.py times the methods against really is a learning
SAC update: a yardstick that computed nothing useful would make every method look slow."""

from __future__ import annotations

import copy
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

_spec = importlib.util.spec_from_file_location("grad_steps", Path(__file__).parents[1] / "bench" / "grad_steps.py")
grad_steps = importlib.util.module_from_spec(_spec)
sys.modules.setdefault("grad_steps", grad_steps)  # dataclasses look their module up there
_spec.loader.exec_module(grad_steps)

CPU = torch.device("cpu")
SIZES = grad_steps.ReferenceSizes(
    obs_dim=3, act_dim=2, latent_dim=2, hidden=(32, 32), encoder_hidden=(32,), use_next_obs=True, lr=1e-3
)


def _reference_and_batch(seed: int = 0):
    torch.manual_seed(seed)
    ref = grad_steps.ReferenceSAC(SIZES, CPU, torch.Generator().manual_seed(seed))
    gen = torch.Generator().manual_seed(seed + 1)
    context = grad_steps.random_transitions(4, 16, SIZES.obs_dim, SIZES.act_dim, CPU, gen)
    rl = grad_steps.random_transitions(4, 32, SIZES.obs_dim, SIZES.act_dim, CPU, gen)
    return ref, context, rl


def test_reference_update_fits_a_fixed_batch():
    ref, context, rl = _reference_and_batch()
    # terminal transitions with a reward that is a function of s: the Q targets are a fixed regression
    rl = {**rl, "rew": rl["obs"][..., :1], "terminated": torch.ones_like(rl["terminated"])}
    history = [ref.update(context, rl) for _ in range(100)]

    def mean(name: str, steps: slice) -> float:
        return float(torch.stack([h[name] for h in history[steps]]).mean())

    q_start, q_end = mean("loss/q", slice(0, 5)), mean("loss/q", slice(-5, None))
    assert q_end < 0.2 * q_start, f"Bellman loss {q_start:.3f} -> {q_end:.3f}"
    # V chases min Q - log pi, which moves once Q learns: its fall is measured while Q is still near its start
    v_start, v_early = mean("loss/v", slice(0, 5)), mean("loss/v", slice(25, 30))
    assert v_early < 0.7 * v_start, f"value loss {v_start:.3f} -> {v_early:.3f}"


def test_reference_target_value_moves_by_tau_towards_the_stepped_value_network():
    ref, context, rl = _reference_and_batch()
    target_before = copy.deepcopy(ref.v_target)
    ref.update(context, rl)
    for before, now, source in zip(
        target_before.parameters(), ref.v_target.parameters(), ref.v.parameters(), strict=True
    ):
        torch.testing.assert_close(now, (1 - SIZES.tau) * before + SIZES.tau * source)
        assert not torch.equal(now, before)


def test_on_policy_bench_trials_have_the_trial_batch_layout():
    trials = grad_steps.random_trials(3, 2, 5, SIZES.obs_dim, SIZES.act_dim, CPU, seeds=2)
    assert trials.obs.shape == (2, 3, 10, SIZES.obs_dim) and trials.raw_act.shape == (2, 3, 10, SIZES.act_dim)
    assert trials.rew.shape == trials.mask.shape == (2, 3, 10)
    assert trials.episode_end.sum(-1).eq(2).all() and trials.episode_end[..., 4::5].eq(1).all()
    assert trials.act.abs().max() <= 1.0 < trials.raw_act.abs().max()


@pytest.mark.parametrize("method", ["rl2", "varibad"])
def test_on_policy_bench_times_a_learn_call_of_every_seed(method: str):
    # the bench once built trials without the seed axis and every on-policy row failed
    dims = grad_steps.DimsCache(None, None)
    name, trials, length, epochs, _, timer = grad_steps.bench_onpolicy(method, "point-robot", "smoke", dims, CPU, 1, 2)
    cfg = grad_steps.resolve(method, "point-robot", budget="smoke")
    assert (name, trials, epochs) == (method, cfg.schedule.num_tasks, cfg.schedule.num_epochs)
    assert length == cfg.schedule.episodes_per_trial * cfg.horizon
    assert timer.steps == 1 and timer.wall > 0


def _goal_paths():
    spec = importlib.util.spec_from_file_location("goal_paths", Path(__file__).parents[1] / "bench" / "goal_paths.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("goal_paths", module)
    spec.loader.exec_module(module)
    return module


def test_goal_paths_table_against_hand_computed_distances():
    gp = _goal_paths()
    origin, far = np.zeros(3), np.array([0.3, 0.0, 0.0])
    # task 0's path passes through both goals; task 1's stays at the origin (goal 0) and never nears goal 1
    scored = [
        gp.Episode(task=0, number=3, goal=origin, points=[np.array([0.1, 0, 0]), np.array([0.28, 0, 0])]),
        gp.Episode(task=1, number=3, goal=far, points=[np.array([0.0, 0.04, 0]), np.array([0.0, 0.0, 0.0])]),
    ]
    t = gp.path_table(scored, radius=0.05)
    # closest: path 0 to goal 0 = 0.1, to goal 1 = 0.02; path 1 to goal 0 = 0, to goal 1 = 0.3
    assert t["own"] == pytest.approx((0.1 + 0.3) / 2)
    assert t["other"] == pytest.approx((0.02 + 0.0) / 2)
    assert t["hit_own"] == 0.0
    assert t["hit_other"] == 1.0
    assert t["end_spread"] == pytest.approx(0.28)  # endpoints (0.28, 0, 0) and the origin
    assert t["goal_spread"] == pytest.approx(0.3)


def test_goal_paths_hit_next_reads_the_goal_of_the_following_task():
    gp = _goal_paths()
    goals = [np.array([0.0, 0, 0]), np.array([0.2, 0, 0]), np.array([0.4, 0, 0])]
    # path 0 ends at goal 1, path 1 at goal 1 (its own), path 2 at goal 0: hits of goal i+1 are 0 and 2
    ends = [goals[1], goals[1], goals[0]]
    scored = [gp.Episode(task=i, number=2, goal=g, points=[e]) for i, (g, e) in enumerate(zip(goals, ends))]
    t = gp.path_table(scored, radius=0.05)
    assert t["hit_next"] == pytest.approx(2 / 3)
    assert t["hit_own"] == pytest.approx(1 / 3)


class _Beliefs:
    """The part of a set-encoder agent `SwappedBelief` touches: z [K, E, Z], redrawn at each episode's end."""

    latent_dim = 1

    def reset(self, num_envs, generator):
        self.z = torch.zeros(1, num_envs, 1)

    def end_episode(self, slots, infer):
        for s in slots:
            self.z[0, s, 0] = 10.0 * float(s) + (1.0 if infer else 0.5)


def test_swapped_belief_moves_the_scored_z_one_slot_down_after_exploration():
    gp = _goal_paths()
    agent = gp.SwappedBelief(_Beliefs(), explore=2)
    agent.reset(3, None)
    assert gp.swappable(agent)
    agent.end_episode(np.arange(3), infer=False)  # after episode 1: not yet
    assert agent.z[0, :, 0].tolist() == [0.5, 10.5, 20.5]
    agent.end_episode(np.array([0, 1]), infer=True)  # slot 2 has not ended its second episode: not yet
    assert agent.z[0, :, 0].tolist() == [1.0, 11.0, 20.5]
    agent.end_episode(np.array([2]), infer=True)  # all three explored: slot i acts on slot i+1's z
    assert agent.z[0, :, 0].tolist() == [11.0, 21.0, 1.0]
    assert agent.latent_dim == 1  # everything else is the agent's


def test_a_memoryless_agent_has_no_belief_to_swap():
    gp = _goal_paths()

    class Memoryless:
        z = torch.zeros(1, 3, 0)

    assert not gp.swappable(Memoryless())


def test_goal_paths_trial_zero_keeps_the_single_meta_test_streams_and_others_get_their_own():
    gp = _goal_paths()
    assert gp.streams(0) == gp.STREAMS
    assert len({gp.streams(t) for t in range(3)}) == 3
