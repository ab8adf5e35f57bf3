"""Which data reaches which loss and which score: the replay batch's context and RL rows come from the batch's
own tasks and buffers, the collection phases fill the buffers PEARL's schedule says, the posterior phases
condition on the slot's own task, a time-out is never stored as a terminal, the protocol reads the latent
after the exploration episodes only, and a set-encoder agent's z comes from the prior or the posterior as
``end_episode`` asks."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from harness.config.protocol import ProtocolConfig
from harness.suites import make_suite
from harness.suites.base import StepResult, Task
from harness.training.collect import rollout
from harness.training.protocol import evaluate
from harness.training.vec_env import VecMetaEnv
from metacard.core.encoders import context_features
from metacard.core.types import TransitionBatch
from tests.helpers import ScriptedAgent, SmokeRun, smoke_agent, smoke_trainer

ENC_TAG = 500.0  # encoder-buffer rows are tagged 1000·task + 500 + step, RL-buffer rows 1000·task + step


def _trainer(method: str, **schedule: int) -> SmokeRun:
    """`smoke_trainer` of ``method`` on point-robot with ``schedule.*`` overrides; CCM without pre-training."""
    overrides = {f"schedule.{k}": v for k, v in schedule.items()}
    if method == "ccm":
        overrides["algo.pretrain_steps"] = 0
    return smoke_trainer(method, overrides=overrides)


def _tagged(tag: float, n: int = 30) -> dict[str, np.ndarray]:
    step = np.arange(n, dtype=np.float32)
    x = (tag + step)[:, None]
    return {
        "obs": np.repeat(x, 2, 1),
        "act": np.zeros((n, 2)),
        "rew": x,
        "next_obs": np.repeat(x, 2, 1),
        "terminated": x * 0,
    }


@pytest.mark.parametrize("method", ["pearl", "ccm"])
def test_a_replay_batch_draws_context_from_the_encoder_buffer_and_rl_rows_from_the_rl_buffer_of_its_tasks(
    method: str,
) -> None:
    _, suite, _, trainer = _trainer(method)
    trainer.close()
    seed = trainer.seeds[0]
    n = len(suite.train_tasks)
    seed.rl_buffer.add_many(list(range(n)), [_tagged(1000.0 * t) for t in range(n)])
    seed.enc_buffer.add_many(list(range(n)), [_tagged(1000.0 * t + ENC_TAG) for t in range(n)])
    batch = trainer.sample_batch()
    tasks = batch.task_ids[0]  # [T]
    assert len(set(tasks.tolist())) > 1  # a batch of one task could not tell tasks apart
    draws = {"context": batch.context, "rl": batch.rl}
    if batch.context_extra is not None:  # CCM's second, independent context draw
        draws["context_extra"] = batch.context_extra
    for name, draw in draws.items():
        tag = draw.obs[0, :, :, 0]  # [T, N]
        torch.testing.assert_close(torch.div(tag, 1000, rounding_mode="floor"), tasks[:, None].float().expand_as(tag))
        from_encoder = tag % 1000 >= ENC_TAG
        assert bool(from_encoder.all()) if name != "rl" else not bool(from_encoder.any()), name
    if batch.context_extra is not None:
        assert not torch.equal(batch.context.obs, batch.context_extra.obs)


def _goal_consistent(suite, task_index: int, context: TransitionBatch) -> bool:
    """Whether every transition's reward is the point robot's −‖s' − goal‖ for this task's goal."""
    goal = torch.tensor(suite.train_tasks[task_index].payload.goal)
    want = -(context.next_obs - goal).norm(dim=-1)
    return bool(torch.allclose(context.rew[..., 0], want, atol=1e-5))


def test_collection_phases_fill_the_buffers_pearl_says_and_condition_on_the_slots_own_task() -> None:
    # iteration 0: 20 initial steps on every task (both buffers); then for the sampled tasks the encoder buffer
    # is emptied, the prior (20) and posterior (40) phases go to both buffers, the extra RL phase (40) to the
    # RL buffer only; the posterior phases draw each slot's context from its own task's encoder buffer
    cfg, suite, _, trainer = _trainer(
        "pearl", num_initial_steps=20, num_steps_prior=20, num_steps_posterior=40, num_extra_rl_steps_posterior=40
    )
    seed = trainer.seeds[0]
    calls: list[tuple[np.ndarray, TransitionBatch]] = []
    condition = trainer.agent.condition

    def recording(slots: np.ndarray, context: TransitionBatch) -> None:
        calls.append((np.array(slots), context))
        condition(slots, context)

    trainer.agent.condition = recording
    tasks_stream = np.random.Generator(np.random.PCG64())
    tasks_stream.bit_generator.state = seed.rngs["tasks"].bit_generator.state
    sampled = tasks_stream.integers(0, len(suite.train_tasks), cfg.schedule.num_tasks_sample)  # what it will draw
    assert len(set(sampled.tolist())) == len(sampled) == 2
    trainer.collect_iteration()
    trainer.close()
    for t in range(len(suite.train_tasks)):
        picked = t in sampled
        assert seed.enc_buffer.size(t) == (20 + 40 if picked else 20), t
        assert seed.rl_buffer.size(t) == (20 + 20 + 40 + 40 if picked else 20), t
    assert calls  # one condition per posterior episode after the first, in both posterior phases
    for slots, context in calls:
        for row, slot in enumerate(slots):
            drawn = TransitionBatch(*(f[row] for f in vars(context).values()))  # slot's context [N, *]
            assert _goal_consistent(suite, int(sampled[slot]), drawn)
            assert not _goal_consistent(suite, int(sampled[1 - slot]), drawn)


class _CountingEnv:
    """obs = (episode, step) of this env; terminates at step ``terminate_at`` (1-based) if given."""

    obs_dim, act_dim = 2, 1

    def __init__(self, terminate_at: int | None) -> None:
        self.terminate_at = terminate_at
        self.episode = -1

    def set_task(self, task: Task) -> None:
        pass

    def reset(self, seed: int) -> np.ndarray:
        self.episode += 1
        self.step_count = 0
        return np.array([self.episode, 0.0], np.float32)

    def step(self, action: np.ndarray) -> StepResult:
        self.step_count += 1
        done = self.step_count == self.terminate_at
        obs = np.array([self.episode, self.step_count], np.float32)
        return StepResult(obs=obs, reward=1.0, terminated=done, truncated=False, success=0.0)

    def close(self) -> None:
        pass


class _RecordingAgent:
    latent_dim = 1

    def __init__(self) -> None:
        self.observed: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def act(self, obs: np.ndarray, deterministic: bool, active: np.ndarray | None = None) -> np.ndarray:
        return np.zeros((len(obs), 1), np.float32)

    def observe(self, obs, act, rew, next_obs, active) -> None:  # noqa: ANN001
        self.observed.append((obs.copy(), next_obs.copy(), active.copy()))


def test_a_time_out_is_stored_as_a_cut_not_a_terminal_state() -> None:
    # horizon 4: env 0 terminates at its 3rd step, env 1 never does (time-out at 4), env 2 terminates exactly at
    # the horizon (a terminal, not a time-out)
    vec = VecMetaEnv([_CountingEnv(3), _CountingEnv(None), _CountingEnv(4)], horizon=4)
    agent = _RecordingAgent()
    out = rollout(vec, agent, np.random.default_rng(0), num_slots=3, deterministic=True, num_episodes=2)
    terminated = [tr["terminated"][:, 0].tolist() for tr in out.transitions]
    assert terminated == [[0, 0, 1] * 2, [0] * 8, [0, 0, 0, 1] * 2]
    assert [[ep.length for ep in eps] for eps in out.episodes] == [[3, 3], [4, 4], [4, 4]]
    # next_obs at an episode's end is its true last observation, and the agent observes what is stored
    np.testing.assert_array_equal(out.transitions[1]["next_obs"][3], [0.0, 4.0])
    for slot, tr in enumerate(out.transitions):
        seen = [(o[slot], n[slot]) for o, n, active in agent.observed if active[slot]]
        np.testing.assert_array_equal(np.stack([o for o, _ in seen]), tr["obs"])
        np.testing.assert_array_equal(np.stack([n for _, n in seen]), tr["next_obs"])
    vec.set_tasks([Task("counting", "train", 0)] * 3)
    for slot in range(3):
        vec.reset(slot, 0)
    for _ in range(3):
        vec.step(np.zeros((3, 1)), np.ones(3, bool))
    last = vec.step(np.zeros((3, 1)), np.array([False, True, True]))
    assert last.truncated.tolist() == [False, True, False] and last.terminated.tolist() == [False, False, True]


class _DeterminismAgent(ScriptedAgent):
    def __init__(self) -> None:
        super().__init__()
        self.deterministic: set[bool] = set()

    def act(self, obs: np.ndarray, deterministic: bool, active: np.ndarray | None = None) -> np.ndarray:
        self.deterministic.add(deterministic)
        return super().act(obs, deterministic, active)


@pytest.fixture
def point_robot():
    suite = make_suite("point-robot", 0)
    return suite, VecMetaEnv([suite.make_env() for _ in range(4)], horizon=20)


def test_the_latent_is_read_after_the_exploration_episodes_and_never_after_a_scored_one(point_robot) -> None:
    suite, vec = point_robot
    agent = ScriptedAgent()  # its belief is the number of steps it has observed
    proto = ProtocolConfig(num_exploration_episodes=1, num_prior_episodes=0, num_scored_episodes=2)
    res = evaluate(agent, vec, suite.test_tasks[:3], proto, np.random.default_rng(0), torch.Generator())
    np.testing.assert_array_equal(res.latents[:, 0], [20, 20, 20])  # one 20-step episode, not 40 or 60


@pytest.mark.parametrize("deterministic", [True, False])
def test_the_protocol_acts_with_the_configured_determinism(point_robot, deterministic: bool) -> None:
    suite, vec = point_robot
    agent = _DeterminismAgent()
    proto = ProtocolConfig(num_exploration_episodes=1, num_prior_episodes=0, deterministic=deterministic)
    evaluate(agent, vec, suite.test_tasks[:2], proto, np.random.default_rng(0), torch.Generator())
    assert agent.deterministic == {deterministic}


def test_end_episode_draws_z_from_the_prior_or_from_the_posterior_of_the_slots_active_steps() -> None:
    agent = smoke_agent("pearl")
    acting = torch.Generator().manual_seed(3)
    agent.reset(2, acting)
    rng = np.random.default_rng(0)
    rows = []
    for step in range(5):
        obs, act = rng.normal(size=(2, 2)).astype(np.float32), rng.uniform(-1, 1, (2, 2)).astype(np.float32)
        rew, nxt = rng.normal(size=2).astype(np.float32), rng.normal(size=(2, 2)).astype(np.float32)
        active = np.array([True, step % 2 == 0])  # slot 1 steps only at 0, 2, 4
        agent.observe(obs, act, rew, nxt, active)
        if active[1]:
            rows.append((obs[1], act[1], rew[1:2], nxt[1]))
    state = acting.get_state()
    agent.end_episode(np.array([0]), infer=False)
    eps = torch.randn((1, agent.latent_dim), generator=torch.Generator().set_state(state))
    torch.testing.assert_close(agent.z[0, 0], eps[0])  # the prior N(0, I)
    state = acting.get_state()
    agent.end_episode(np.array([1]), infer=True)
    eps = torch.randn((1, agent.latent_dim), generator=torch.Generator().set_state(state))
    context = TransitionBatch(*(torch.as_tensor(np.stack(c))[None] for c in zip(*rows)), torch.zeros(1, 3, 1))
    with torch.no_grad():
        belief = agent.encoder.infer(context_features(context, agent.use_next_obs)[None])
    want = belief.mean[0, 0] + belief.var[0, 0].sqrt() * eps[0]
    torch.testing.assert_close(agent.z[0, 1], want)  # q(z | the slot's 3 active transitions)
    assert math.isfinite(float(want.sum())) and not torch.allclose(want, eps[0])
