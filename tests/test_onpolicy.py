"""The on-policy loop: trial batches, schedules per budget, determinism, bit-identical resume, tracking, devices."""

from __future__ import annotations

import copy
import io
import math
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from mlflow.tracking import MlflowClient

from harness.cli import main
from harness.config.budgets import schedule_for
from harness.config.run_config import resolve
from harness.store import checkpoint
from harness.training.collect import Episode, Rollout
from harness.training.onpolicy import TORCH_STREAMS, OnPolicySchedule, trials_from_rollout
from harness.training.trainer import Trainer
from metacard.core.device import fetch_means
from tests.device_checks import count_host_copies, host_reads
from tests.helpers import smoke_trainer

METHODS = ("rl2", "varibad")


def _build(method: str, env: str = "point-robot", seed: int = 0, **overrides: object) -> Trainer:
    """`smoke_trainer`'s loop, for three iterations."""
    return smoke_trainer(method, env, seed=seed, overrides={"schedule.num_iterations": 3, **overrides}).trainer


def _metrics(log) -> dict[str, float]:
    return {k: v for k, v in log.metrics.items() if not k.startswith("time/")}


def test_trials_from_rollout_pads_trials_and_marks_episode_ends() -> None:
    def slot(n: int, offset: float) -> dict[str, np.ndarray]:
        return {
            "obs": np.arange(n, dtype=np.float32)[:, None] + offset,
            "act": np.full((n, 1), 0.5, np.float32),
            "rew": np.arange(n, dtype=np.float32)[:, None],
            "next_obs": np.arange(1, n + 1, dtype=np.float32)[:, None] + offset,
            "terminated": np.zeros((n, 1), np.float32),
        }

    out = Rollout(
        [slot(5, 0.0), slot(3, 10.0)],
        [[Episode(0.0, False, 2), Episode(0.0, False, 3)], [Episode(0.0, False, 1), Episode(0.0, False, 2)]],
    )
    raw = [np.full((5, 1), 2.0, np.float32), np.full((3, 1), -2.0, np.float32)]
    trials = trials_from_rollout(out, raw)
    assert trials.obs.shape == (1, 2, 5, 1) and trials.rew.shape == (1, 2, 5)  # one seed
    assert trials.mask.tolist() == [[[1, 1, 1, 1, 1], [1, 1, 1, 0, 0]]]
    assert trials.episode_end.tolist() == [[[0, 1, 0, 0, 1], [1, 0, 1, 0, 0]]]
    assert trials.raw_act[0, 1, :, 0].tolist() == [-2, -2, -2, 0, 0] and trials.obs[0, 1, 2, 0] == 12.0
    assert trials.take(torch.tensor([[1]])).num_trials == 1
    two_seeds = trials_from_rollout(out, raw, num_seeds=2)  # seed-major slots: one trial per seed
    assert two_seeds.mask.tolist() == [[[1, 1, 1, 1, 1]], [[1, 1, 1, 0, 0]]]
    torch.testing.assert_close(two_seeds.take(torch.tensor([[0], [0]])).obs, two_seeds.obs)
    with pytest.raises(RuntimeError, match="recorded"):
        trials_from_rollout(out, [raw[0], raw[0]])
    on_device = trials_from_rollout(out, raw, 1, "meta")  # the agent's device, wherever that is
    assert {getattr(on_device, f).device.type for f in on_device.__dataclass_fields__} == {"meta"}


def test_schedules_match_the_protocol_and_the_paper_budget_uses_each_methods_values() -> None:
    for env in ("point-robot", "door-close", "half-cheetah-dir"):
        for budget in ("smoke", "small", "paper"):
            cfg = resolve("rl2", env, budget=budget)
            assert isinstance(cfg.schedule, OnPolicySchedule)
            assert cfg.schedule.episodes_per_trial == cfg.protocol.episodes_per_trial
    paper = schedule_for("varibad", "on-policy", "mujoco", "half-cheetah-dir", "paper", 200)
    assert (paper.num_tasks, paper.num_epochs, paper.num_minibatches) == (16, 16, 4)
    assert paper.num_iterations == math.ceil(1e8 / (16 * 3 * 200))
    rl2 = schedule_for("rl2", "on-policy", "mujoco", "half-cheetah-dir", "paper", 200)
    assert (rl2.num_epochs, rl2.num_minibatches) == (2, 4)  # variBAD-repo RL² cheetah-dir, not variBAD's 16 × 4
    assert schedule_for("varibad", "on-policy", "mujoco", "ant-goal", "paper", 200).num_epochs == 2
    with pytest.raises(ValueError, match="num_minibatches"):
        OnPolicySchedule(num_tasks=2, num_minibatches=4)
    with pytest.raises(ValueError, match="num_iterations"):
        OnPolicySchedule(num_iterations=0)


@pytest.mark.parametrize("method", METHODS)
def test_same_seed_gives_identical_metrics(method: str) -> None:
    runs = []
    for _ in range(2):
        trainer = _build(method)
        runs.append([_metrics(trainer.run_iteration(time.perf_counter)[0]) for _ in range(2)])
        trainer.close()
    assert runs[0] == runs[1]
    other = _build(method, seed=1)
    assert _metrics(other.run_iteration(time.perf_counter)[0]) != runs[0][0]
    other.close()


@pytest.mark.parametrize("method", METHODS)
def test_resume_from_a_checkpoint_is_bit_identical(method: str, tmp_path: Path) -> None:
    straight = _build(method)
    expected = [_metrics(straight.run_iteration(time.perf_counter)[0]) for _ in range(3)]
    straight.close()
    first = _build(method)
    first.run_iteration(time.perf_counter)
    meta = checkpoint.Meta("run", "hash", "{}", "exp", first.iteration, first.seeds[0].env_steps)
    (state,) = first.state_dicts()
    checkpoint.save(tmp_path / "ck.pt", meta, state)
    first.close()
    resumed = _build(method)  # a fresh process: new agent, new envs, then the checkpoint
    resumed.load_state_dicts([checkpoint.load(tmp_path / "ck.pt")[1]])
    assert resumed.iteration == 1
    got = [_metrics(resumed.run_iteration(time.perf_counter)[0]) for _ in range(2)]
    resumed.close()
    assert got == expected[1:]


@pytest.mark.parametrize("method", METHODS)
def test_harness_run_tracks_an_on_policy_run_like_any_other(method: str, mlflow_uri: str, tmp_path: Path) -> None:
    argv = [
        "run",
        "--method",
        method,
        "--env",
        "point-robot",
        "--budget",
        "smoke",
        "--tracking-uri",
        mlflow_uri,
        "--checkpoint-dir",
        str(tmp_path / "ck"),
        "--no-progress",
    ]
    assert main(argv) == 0
    client = MlflowClient(mlflow_uri)
    (run,) = client.search_runs([client.get_experiment_by_name("metacard-bench").experiment_id])
    assert run.info.status == "FINISHED" and run.data.tags["method"] == method
    assert run.data.params["schedule.episodes_per_trial"] == "3"
    for key in ("eval/train/success_rate", "eval/test/return", "train/loss/policy", "train/trial_return"):
        assert key in run.data.metrics, key
    steps = [m.step for m in client.get_metric_history(run.info.run_id, "eval/test/return")]
    assert len(steps) == 2 and steps == sorted(steps) and steps[0] > 0
    assert {"config.json", "latents.npz", "checkpoints"} <= {a.path for a in client.list_artifacts(run.info.run_id)}


@pytest.mark.parametrize("method", METHODS)
def test_the_loop_streams_live_on_the_agents_device_and_metrics_come_back_in_one_fetch(method: str) -> None:
    trainer = _build(method)
    assert {trainer.seeds[0].generators[n].device for n in TORCH_STREAMS} == {trainer.agent.device}
    with host_reads() as calls:
        [log] = trainer.run_iteration(time.perf_counter)
    trainer.close()
    learn_fetches = [c for c in calls if c.startswith("device.py")]
    assert [c.split()[-1] for c in learn_fetches] == ["cpu", "tolist"]  # fetch_means: all of learn's statistics
    assert all(isinstance(v, float) for v in log.metrics.values()) and "train/loss/policy" in log.metrics


@pytest.mark.parametrize("method", METHODS)
def test_a_generator_state_from_another_device_type_resumes_deterministically(method: str) -> None:
    """A CUDA checkpoint resumed on the CPU: its 16-byte Philox states cannot be set, the streams are reseeded."""
    first = _build(method)
    first.run_iteration(time.perf_counter)
    (state,) = first.state_dicts()
    first.close()
    foreign = torch.arange(16, dtype=torch.uint8)
    state["generators"] = {n: foreign for n in state["generators"]}
    state["agent"]["generators"] = [foreign]
    runs = []
    for _ in range(2):
        resumed = _build(method)
        resumed.load_state_dicts([copy.deepcopy(state)])  # Adam steps the loaded tensors in place
        runs.append(_metrics(resumed.run_iteration(time.perf_counter)[0]))
        resumed.close()
    assert runs[0] == runs[1]


@pytest.mark.parametrize("method", METHODS)
def test_acting_makes_one_host_to_device_copy_per_call(method: str, monkeypatch: pytest.MonkeyPatch) -> None:
    trainer = _build(method)
    trainer.close()
    agent = trainer.agent
    agent.reset(3, torch.Generator().manual_seed(1))
    obs = np.ones((3, trainer.vec.obs_dim), np.float32)
    with count_host_copies(monkeypatch) as copies:
        act = agent.act(obs, deterministic=False)
        agent.observe(obs, act, np.ones(3, np.float32), obs, np.array([True, False, True]))
    assert copies == ["act", "step_to_device"]


@pytest.mark.parametrize("method", METHODS)
def test_a_checkpointed_agent_loaded_from_cpu_tensors_learns_identically(method: str) -> None:
    trainer = _build(method)
    trainer.run_iteration(lambda: 0.0)  # weights, optimisers, normalisers, variBAD's VAE buffer, generator
    trials, _ = trainer.collect(trainer.sample_tasks())
    trainer.close()
    agent = trainer.agent
    buffer = io.BytesIO()
    torch.save(agent.state_dict(), buffer)
    buffer.seek(0)
    other = _build(method)
    other.close()
    clone = other.agent
    clone.load_state_dict(torch.load(buffer, map_location="cpu", weights_only=True))
    assert fetch_means(clone.learn(trials, 2, 1), 1) == fetch_means(agent.learn(trials, 2, 1), 1)
    mine, theirs = agent.state_dict(), clone.state_dict()
    assert _tensors(mine).keys() == _tensors(theirs).keys()
    for name, t in _tensors(mine).items():
        assert torch.equal(t, _tensors(theirs)[name]), name


def _tensors(state, prefix: str = "") -> dict[str, torch.Tensor]:
    """Every tensor of a nested state dict by its dotted path."""
    if isinstance(state, torch.Tensor):
        return {prefix: state}
    if isinstance(state, dict):
        return {k: v for key, sub in state.items() for k, v in _tensors(sub, f"{prefix}.{key}").items()}
    if isinstance(state, (list, tuple)):
        return {k: v for i, sub in enumerate(state) for k, v in _tensors(sub, f"{prefix}.{i}").items()}
    return {}
