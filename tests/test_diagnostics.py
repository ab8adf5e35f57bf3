"""The run diagnostics (replay return, belief, Meta-World progress, the stuck-run and learned-then-lost
hints) pinned on hand-made data (docs/metrics.md, Diagnostics)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from harness.config.run_config import resolve
from harness.store.tracking import metric_history, open_experiment
from harness.suites import make_suite
from harness.training.collect import rollout
from harness.training.diagnostics import ReplayReturn, log_pi_above_uniform, reduce_episode, returns_to_go
from harness.training.protocol import eval_metrics, evaluate
from harness.training.vec_env import VecMetaEnv
from metacard.core.types import Belief
from reports.hints import (
    collapse_hint,
    flat_return_hint,
    no_success_hint,
    overestimation_hint,
    run_hints,
    verdict,
)


def test_returns_to_go_restart_at_each_episode() -> None:
    # two episodes, lengths 3 and 2, γ = 0.5: G = [1 + .5·2 + .25·4, 2 + .5·4, 4] and [1 + .5·1, 1]
    g = returns_to_go(np.array([1.0, 2.0, 4.0, 1.0, 1.0]), [3, 2], 0.5)
    np.testing.assert_allclose(g, [3.0, 4.0, 4.0, 1.5, 1.0])
    with pytest.raises(ValueError, match="sum to 4"):
        returns_to_go(np.ones(5), [2, 2], 0.5)


def test_replay_return_is_scaled_and_averages_tasks_as_batches_sample_them() -> None:
    rr = ReplayReturn(num_tasks=3, reward_scale=2.0, discount=0.5)
    assert math.isnan(rr.mean())
    rr.add(0, np.array([1.0, 1.0]), [2])  # scaled G = [2 + .5·2, 2] = [3, 2], task mean 2.5
    rr.add(2, np.array([1.0, 0.0, 0.0, 0.0]), [4])  # G = [2, 0, 0, 0], task mean 0.5
    assert rr.mean() == pytest.approx((2.5 + 0.5) / 2)  # task 1 has no data; tasks weigh equally
    clone = ReplayReturn(3, 2.0, 0.5)
    clone.load_state_dict(rr.state_dict())
    assert clone.mean() == rr.mean()


def test_belief_diagnostics_are_unweighted_kl_and_mean_sigma() -> None:
    b = Belief(torch.tensor([[1.0, 0.0], [0.0, 0.0]]), torch.tensor([[1.0, 4.0], [1.0, 1.0]]))
    d = b.diagnostics()
    # task 0: ½[(1 + 1 − 1 − 0) + (4 + 0 − 1 − log 4)]; task 1: 0
    kl0 = 0.5 * (1.0 + 3.0 - math.log(4.0))
    assert d["kl"].item() == pytest.approx(kl0 / 2)
    assert d["posterior_std_mean"].item() == pytest.approx((1 + 2 + 1 + 1) / 4)


def test_episode_reductions_and_verdict() -> None:
    red = reduce_episode({"obj_to_target": [0.3, 0.1, 0.2], "near_object": [0.0, 1.0, 0.0], "other": [1.0, 3.0]})
    assert red == {"min_obj_to_target": 0.1, "max_near_object": 1.0, "mean_other": 2.0}
    assert log_pi_above_uniform(-4 * math.log(2.0), 4) == pytest.approx(0.0)
    stuck = verdict({"diag/log_pi_above_uniform": 0.05, "train/q_mean": 1500.0, "diag/replay_return": 100.0})
    assert stuck is not None and "near-uniform" in stuck and "Q far from returns" in stuck
    assert "Q far" in verdict({"train/q_mean": 5.0, "diag/replay_return": 100.0})  # Q stuck at its start
    # Q ≈ 4 G is what a learning critic shows on truncated returns (handle-press, small): no hint
    assert verdict({"diag/log_pi_above_uniform": 8.0, "train/q_mean": 460.0, "diag/replay_return": 119.0}) is None
    # MetaCARD half-cheetah-dir at small (deebadfe4347648b), learning: prior-belief episodes keep G below 0
    assert verdict({"diag/log_pi_above_uniform": 3.0, "train/q_mean": 738.5, "diag/replay_return": -61.0}) is None
    assert "Q far" in verdict({"train/q_mean": 1001.0, "diag/replay_return": 100.0})  # just over 10 G
    # sac half-cheetah-mass at small (456dbde62eb730c4), learning: the buffer's G crossed 0 during the run
    hc_mass = {"train/q_mean": 357.0, "diag/replay_return": 26.4}
    assert verdict(hc_mass, [(18_000, -36.1), (78_000, 2.4), (116_000, 26.4)]) is None
    assert "Q far" in verdict(hc_mass, [(18_000, 3.0), (116_000, 26.4)])  # G positive throughout: judged
    assert "Q far" in verdict(hc_mass)  # no history given
    assert "Q far" in verdict({"train/q_mean": 5.0, "diag/replay_return": 100.0}, [(0, -1.0)])  # Q below G / 10


def _curve(values: list[float], every: int = 7_500) -> list[tuple[int, float]]:
    return [(22_500 + i * every, v) for i, v in enumerate(values)]


def test_collapse_hint_flags_a_learned_then_lost_success_curve() -> None:
    # PEARL faucet-close at small, seed 0 (3fa78f5d59acd879, docs/budgets.md): 1.0 first at 45k, 0.1 and 0.0 at the end
    pearl = _curve([0.0, 0.8, 0.9, 1.0, 1.0, 1.0, 1.0, 0.9, 0.8, 0.7, 0.2, 0.3, 0.1, 0.0])
    assert collapse_hint(pearl) == (
        "test success fell from 1.00 at 45,000 env steps to 0.05 over the last two evaluations (learned, then lost)"
    )
    # MetaCARD button-press at small: a dip mid-run, 1.0 at the end — no hint
    assert collapse_hint(_curve([0.1, 0.8, 0.8, 0.0, 0.2, 1.0, 1.0, 1.0, 1.0, 0.9, 1.0, 1.0])) is None
    assert collapse_hint(_curve([0.0, 0.4, 0.1, 0.0])) is None  # never reached 0.5
    assert collapse_hint(_curve([0.0, 0.8, 0.5, 0.4])) is None  # 0.45 is more than half of 0.8
    assert collapse_hint(_curve([0.0, 0.8, 0.3, 0.5])) == (
        "test success fell from 0.80 at 30,000 env steps to 0.40 over the last two evaluations (learned, then lost)"
    )
    assert collapse_hint(_curve([0.0, 0.2, 1.0, 0.0])) is None  # the peak is one of the last two
    assert collapse_hint(_curve([1.0, 0.0])) is None  # too short to call


def test_collapse_hint_with_the_episodes_per_evaluation_wants_a_fall_beyond_two_binomial_standard_errors() -> None:
    # 10 episodes: 1.0 -> 0.4 (pooled 0.6, 2 SE = 2 sqrt(0.24 * 1.5 / 10) = 0.379) is a collapse; 0.5 -> 0.25
    # (pooled 1/3, 2 SE = 0.365) is 2.5 episodes of 10, within the noise (reach at small, 3 of 6 hints)
    fell = "over the last two evaluations (learned, then lost)"
    assert collapse_hint(_curve([0.0, 1.0, 0.5, 0.3]), episodes=10).endswith(fell)
    assert collapse_hint(_curve([0.0, 0.5, 0.3, 0.2]), episodes=10) is None
    assert collapse_hint(_curve([0.0, 0.5, 0.3, 0.2])).endswith(fell)  # episodes unknown: the shape alone
    assert collapse_hint(_curve([0.0, 0.5, 0.3, 0.2]), episodes=40).endswith(fell)  # 2 SE = 0.18 at 40
    assert collapse_hint(_curve([0.0, 0.6, 0.3, 0.3]), episodes=10) is None  # 0.6 -> 0.3: 2 SE = 0.38
    assert collapse_hint(_curve([0.0, 0.6, 0.0, 0.0]), episodes=10).endswith(fell)  # 0.6 -> 0: 2 SE = 0.31


def test_metric_history_reads_a_finished_runs_curve_in_step_order(mlflow_uri: str) -> None:
    client, experiment_id = open_experiment(mlflow_uri, "history")
    run_id = client.create_run(experiment_id).info.run_id
    for step, value in [(30_000, 0.8), (15_000, 0.0), (45_000, 0.1)]:
        client.log_metric(run_id, "eval/test/success_rate", value, step=step)
    assert metric_history(mlflow_uri, run_id, "eval/test/success_rate") == [(15_000, 0.0), (30_000, 0.8), (45_000, 0.1)]
    assert metric_history(mlflow_uri, run_id, "eval/test/return") == []


class _Uniform:
    """A stand-in policy for the protocol (the env is the real Meta-World one)."""

    latent_dim = 1

    def __init__(self, act_dim: int) -> None:
        self.act_dim, self.rng = act_dim, np.random.default_rng(0)

    def reset(self, n: int, generator: torch.Generator) -> None:
        self.n = n

    def act(self, obs: np.ndarray, deterministic: bool, active: np.ndarray | None = None) -> np.ndarray:
        return self.rng.uniform(-1, 1, (obs.shape[0], self.act_dim)).astype(np.float32)

    def observe(self, *args: object) -> None: ...

    def end_episode(self, slots: np.ndarray, infer: bool) -> None: ...

    def belief_mean(self) -> np.ndarray:
        return np.zeros((self.n, 1), np.float32)


def test_ml1_eval_reports_metaworld_progress_per_scored_episode() -> None:
    cfg = resolve("pearl", "button-press", budget="smoke", overrides={"suite.horizon": 10})
    suite = make_suite("button-press", 0, cfg.suite)
    vec = VecMetaEnv([suite.make_env() for _ in range(2)], horizon=10)
    agent = _Uniform(vec.act_dim)
    vec.set_tasks(suite.test_tasks[:2])
    agent.reset(2, torch.Generator())
    out = rollout(vec, agent, np.random.default_rng(0), num_slots=2, deterministic=True, num_episodes=1)
    d = out.episodes[0][0].diagnostics
    assert set(d) == {"min_obj_to_target", "max_near_object", "max_grasp_success"}
    assert 0.0 < d["min_obj_to_target"] < 1.0 and d["max_near_object"] in (0.0, 1.0)
    res = evaluate(agent, vec, suite.test_tasks[:2], cfg.protocol, np.random.default_rng(1), torch.Generator())
    m = eval_metrics({"test": res})
    assert 0.0 < m["eval/test/min_obj_to_target"] < 1.0


def test_offpolicy_iteration_logs_the_diagnostics() -> None:
    from harness.config.registry import get_method
    from harness.training.trainer import make_trainer
    from metacard.core.seeding import torch_stream

    cfg = resolve("pearl", "point-robot", budget="smoke")
    suite = make_suite("point-robot", 0, cfg.suite)
    probe = suite.make_env()
    agent = get_method("pearl").build(cfg.algo, probe.obs_dim, probe.act_dim, torch_stream(0, "train"))
    trainer = make_trainer([cfg], [suite], agent)
    m = trainer.run_iteration(lambda: 0.0)[0].metrics
    trainer.close()
    for key in ("train/alpha", "train/log_pi_mean", "train/q_mean", "train/kl", "train/posterior_std_mean"):
        assert np.isfinite(m[key]), key
    # the replayed data's scaled discounted return, recomputed from the buffers by hand
    scale, gamma = cfg.algo.sac.reward_scale, cfg.algo.sac.discount
    per_task = []
    buffer = trainer.seeds[0].rl_buffer
    for t in range(buffer.num_tasks):
        rew = buffer.rows(t)["rew"][:, 0]
        lengths = [cfg.horizon] * (len(rew) // cfg.horizon)  # toy episodes never terminate early
        per_task.append(returns_to_go(scale * rew, lengths, gamma).mean())
    assert m["diag/replay_return"] == pytest.approx(np.mean(per_task), rel=1e-6)
    assert m["diag/log_pi_above_uniform"] == pytest.approx(m["train/log_pi_mean"] + probe.act_dim * math.log(2.0))


def test_ml1_logs_only_the_diagnostics_a_task_measures() -> None:
    # door-close hard-codes near_object = 0 and grasp_success = 1 (metaworld/envs/sawyer_door_close_v3.py):
    # logging them read as "grasped without reaching"; faucet-close hard-codes grasp_success only
    seen = {}
    for env in ("door-close", "faucet-close", "button-press"):
        suite = make_suite(env, 0)
        one = suite.make_env()
        one.set_task(suite.test_tasks[0])
        one.reset(0)
        seen[env] = set(one.step(np.zeros(4, np.float32)).diagnostics)
        one.close()
    assert seen == {
        "door-close": {"obj_to_target"},
        "faucet-close": {"obj_to_target", "near_object"},
        "button-press": {"obj_to_target", "near_object", "grasp_success"},
    }


def _steps(values: list[float]) -> list[tuple[int, float]]:
    return [(1_000 * (i + 1), v) for i, v in enumerate(values)]


def test_overestimation_hint_flags_a_critic_that_runs_away_from_the_returns() -> None:
    g = _steps([100.0] * 8)
    # Q/G: 2.5 2.8 2.9 3.0 | 2.9 4.0 5.5 6.5 -> the second half's lowest 2.9 (at 5,000), the end 6.5 >= 2 x 2.9
    runaway = _steps([250.0, 280.0, 290.0, 300.0, 290.0, 400.0, 550.0, 650.0])
    assert overestimation_hint(runaway, g) == (
        "mean Q rose from 2.9× the replayed discounted return at 5,000 env steps to 6.5× at the end"
        " (critic overestimation)"
    )
    # Q rising with G at ~3x (a learning critic, reach and plate-slide at small): no hint
    learning = _steps([3.0 * r for r in (20.0, 40.0, 60.0, 80.0, 100.0, 120.0, 140.0, 160.0)])
    assert overestimation_hint(learning, _steps([20.0, 40.0, 60.0, 80.0, 100.0, 120.0, 140.0, 160.0])) is None
    # above 5x at the end but not twice the second half's low (3.5 -> 6.0): no hint
    assert overestimation_hint(_steps([300.0, 300, 300, 300, 350, 400, 500, 600]), g) is None
    # ratios only where G > 1: with G = 0.5 at the last step, the end ratio is the seventh, 5.5 < 2 x 2.9
    assert overestimation_hint(runaway, g[:-1] + [(8_000, 0.5)]) is None
    assert overestimation_hint(runaway[:3], g[:3]) is None  # too short a history


def test_no_success_hint_names_the_stage_a_never_successful_run_stopped_at() -> None:
    zeros = _curve([0.0] * 4)
    head = "test success 0 at all 4 evaluations"
    # oracle plate-slide-back at small, seed 0 (03242038b5f25f8f): puck reached, 0.157 -> 0.133 m (0.85 of its start)
    assert no_success_hint(zeros, _curve([0.157, 0.157, 0.150, 0.133]), _curve([0.0, 1.0, 0.2, 0.0])) == (
        f"{head}; the gripper reached the object (max_near_object up to 1.00) but the object stayed near its start"
        " distance from the target: closest 0.133 m (at 45,000 env steps), 0.157 m at the first evaluation"
    )
    # PEARL plate-slide-back (b3b518f04966a418): the puck never moved at all
    assert no_success_hint(zeros, _curve([0.157, 0.1565, 0.157, 0.157]), _curve([0.0, 0.9, 1.0, 0.0])) == (
        f"{head}; the gripper reached the object (max_near_object up to 1.00) but the object stayed near its start"
        " distance from the target: never closer than the first evaluation's 0.157 m"
    )
    assert no_success_hint(zeros, _curve([0.2, 0.2, 0.2, 0.2]), _curve([0.0] * 4)) == (
        f"{head}; the gripper never came near the object (max_near_object 0 at every evaluation)"
    )
    # 0.15 -> 0.10 m is 0.67 of the start, under UNMOVED_FRACTION: moved; no near_object where the task has none
    assert no_success_hint(zeros, _curve([0.15, 0.12, 0.10, 0.11])) == (
        f"{head}; the object moved toward its target but never within the success radius: closest 0.100 m"
        " (at 37,500 env steps), 0.150 m at the first evaluation"
    )
    assert no_success_hint(zeros) == head  # a task without progress diagnostics
    assert no_success_hint(_curve([0.0, 0.0, 0.1, 0.0]), _curve([0.2] * 4)) is None  # one success
    assert no_success_hint(_curve([0.0])) is None  # too short to call


def test_flat_return_hint_flags_a_return_curve_whose_best_barely_clears_its_first_evaluation() -> None:
    # PEARL ant-goal at small, seed 0 (4e19c029e42e57fd): -555 -> best -527, a rise of 0.05 of |first|
    pearl_ant = _curve([-555.2, -549.4, -535.9, -560.8, -537.5, -539.3, -527.0, -533.8, -579.7, -560.2])
    assert flat_return_hint(pearl_ant) == (
        "test return flat: -555.2 at the first evaluation, best -527.0 (at 67,500 env steps), -560.2 at the last"
    )
    # the boundary: a rise of 0.1 of |first| is not flat
    assert flat_return_hint(_curve([-500.0, -450.0, -520.0])) is None
    assert flat_return_hint(_curve([-500.0, -450.5, -520.0])) is not None
    # near 0 the floor of 10 applies: sac half-cheetah-dir (0.7 -> best 0.8) is flat, a rise of 1 is not
    assert flat_return_hint(_curve([0.7, -3.2, 0.8])) is not None
    assert flat_return_hint(_curve([0.0, 1.0, -2.0])) is None
    # MetaCARD half-cheetah-dir at small, seed 0 (deebadfe4347648b) learns; two evaluations judge nothing
    assert flat_return_hint(_curve([-4.6, -54.1, 150.3, 278.1, 521.6])) is None
    assert flat_return_hint(_curve([-555.0, -556.0])) is None


def test_run_hints_applies_each_hint_to_the_metrics_the_run_logged() -> None:
    histories = {
        "eval/test/success_rate": _curve([0.0, 0.6, 0.0, 0.0]),
        "train/q_mean": _steps([250.0, 280.0, 290.0, 300.0, 290.0, 400.0, 550.0, 650.0]),
        "diag/replay_return": _steps([100.0] * 8),
    }
    last = {"eval/test/success_rate": 0.0, "train/q_mean": 650.0, "diag/replay_return": 100.0}
    hints = run_hints(last, lambda key: histories.get(key, []))
    assert [h.split(" ")[:3] for h in hints] == [["test", "success", "fell"], ["mean", "Q", "rose"]]
    never = {"eval/test/success_rate": _curve([0.0] * 3)}
    assert run_hints({"eval/test/success_rate": 0.0}, lambda key: never.get(key, [])) == [
        "test success 0 at all 3 evaluations"
    ]
    # no success metric logged (MuJoCo): the success hints are not asked for, whatever the history says
    assert run_hints({"train/q_mean": 300.0}, lambda key: never.get(key, [])) == []
    # a return-scored run (MuJoCo) gets the flat-return hint, a success-scored one never does
    flat = {"eval/test/return": _curve([-550.0, -540.0, -560.0]), "eval/test/success_rate": _curve([0.2] * 3)}
    assert run_hints({"eval/test/return": -560.0}, lambda key: flat.get(key, [])) == [
        "test return flat: -550.0 at the first evaluation, best -540.0 (at 30,000 env steps), -560.0 at the last"
    ]
    assert run_hints({"eval/test/return": -560.0, "eval/test/success_rate": 0.2}, lambda k: flat.get(k, [])) == []
    assert run_hints({"diag/log_pi_above_uniform": 0.05}, lambda key: []) == [
        "policy still near-uniform (mean log π +0.05 nats from the uniform policy's)"
    ]
