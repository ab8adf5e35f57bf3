"""The shared building blocks: buffers, posterior algebra, seeding streams, configs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from metacard.core.buffers import MultiTaskReplay
from metacard.core.config import DataConfig, EncoderConfig, flatten, with_overrides
from metacard.core.encoders import product_of_gaussians
from metacard.core.seeding import numpy_stream, torch_stream
from metacard.core.types import Belief


def _transitions(task: int, episode: int, n: int) -> dict[str, np.ndarray]:
    """Transitions whose every field encodes (task, episode, step), so a sample reveals its origin."""
    step = np.arange(n, dtype=np.float32)
    tag = np.full(n, 1000 * task + 100 * episode, np.float32) + step
    return {
        "obs": np.stack([tag, tag], 1),
        "act": tag[:, None],
        "rew": tag[:, None],
        "next_obs": np.stack([tag + 0.5, tag + 0.5], 1),
        "terminated": (step == n - 1).astype(np.float32)[:, None],
    }


def _fields(batch) -> dict[str, np.ndarray]:
    return {k: getattr(batch, k).numpy() for k in ("obs", "act", "rew", "next_obs", "terminated")}


def test_samples_come_only_from_the_requested_task_and_never_span_episodes() -> None:
    buf = MultiTaskReplay(num_tasks=3, obs_dim=2, act_dim=1, capacity=1000)
    for task in range(3):
        buf.add_many([task] * 4, [_transitions(task, episode, 7) for episode in range(4)])
    for ids in (np.array([2, 0, 2, 1]), torch.tensor([2, 0, 2, 1])):  # host ids and device-drawn ids
        out = _fields(buf.sample(ids, 50, torch.Generator().manual_seed(0)))
        assert out["obs"].shape == (4, 50, 2) and out["terminated"].shape == (4, 50, 1)
        assert np.all(out["obs"][:, :, 0] // 1000 == np.array([2, 0, 2, 1])[:, None])
        # a transition's next_obs belongs to the same stored row as its obs (no episode crossing)
        np.testing.assert_array_equal(out["next_obs"], out["obs"] + 0.5)
        assert np.all(out["rew"][..., 0] == out["obs"][..., 0])
    # uniform over a task's 28 rows: 28,000 draws cover every row, each about 1000 times
    counts = np.bincount(
        _fields(buf.sample(np.array([1]), 28_000, torch.Generator().manual_seed(1)))["act"][0, :, 0].astype(int) % 1000
    )
    assert (counts > 0).sum() == 28 and counts.max() < 1200


def test_ring_buffer_keeps_the_newest_transitions_and_clear_empties_one_task() -> None:
    buf = MultiTaskReplay(1, obs_dim=2, act_dim=1, capacity=10)
    buf.add(0, _transitions(0, 0, 7))
    buf.add(0, _transitions(0, 1, 7))
    assert buf.size(0) == 10
    kept = set(buf.rows(0)["act"][:, 0].tolist())
    assert kept == {4.0, 5.0, 6.0, *(100.0 + s for s in range(7))}  # 0..3 overwritten
    buf.add(0, _transitions(0, 2, 25))  # more than the capacity at once: the newest 10 stay
    assert set(buf.rows(0)["act"][:, 0].tolist()) == {200.0 + s for s in range(15, 25)}
    multi = MultiTaskReplay(2, 2, 1, 10)
    multi.add(0, _transitions(0, 0, 5))
    multi.add(1, _transitions(1, 0, 5))
    multi.clear(0)
    assert multi.size(0) == 0 and multi.size(1) == 5
    with pytest.raises(ValueError, match="empty task buffer .task 0"):
        multi.sample(np.array([0]), 1, torch.Generator())
    with pytest.raises(ValueError, match="empty"):  # device ids cannot be read: every task must hold data
        multi.sample(torch.tensor([1]), 1, torch.Generator())


def test_one_add_may_list_a_task_several_times() -> None:
    # tasks are drawn with replacement (half-cheetah-dir has 2 train tasks for 5 slots): the storage must
    # grow for the sum of a task's batches, and the batches land in order
    buf = MultiTaskReplay(2, 2, 1, capacity=5000)
    buf.add_many([0, 1, 0, 0], [_transitions(0, e, 600) for e in range(4)])
    assert buf.size(0) == 1800 and buf.size(1) == 600
    act = buf.rows(0)["act"][:, 0]
    np.testing.assert_array_equal(act[:600], 0 + np.arange(600))
    np.testing.assert_array_equal(act[600:1200], 200 + np.arange(600))
    np.testing.assert_array_equal(act[1200:], 300 + np.arange(600))


def test_buffer_state_round_trip() -> None:
    buf = MultiTaskReplay(2, 2, 1, 10)
    buf.add(1, _transitions(1, 2, 13))
    buf.add(0, _transitions(0, 0, 3))
    other = MultiTaskReplay(2, 2, 1, 10)
    other.load_state_dict(buf.state_dict())
    a = _fields(buf.sample(np.array([0, 1]), 20, torch.Generator().manual_seed(1)))
    b = _fields(other.sample(np.array([0, 1]), 20, torch.Generator().manual_seed(1)))
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    other.add(1, _transitions(1, 3, 1))  # the write position survived the round trip
    assert other.rows(1)["act"][3, 0] == 1300.0


def test_product_of_gaussians_by_hand() -> None:
    # two factors N(1, 1) and N(3, 3): precision 1 + 1/3 = 4/3 -> var 3/4; mean 3/4 (1/1 + 3/3) = 1.5
    mu = torch.tensor([[[1.0], [3.0]]])
    var = torch.tensor([[[1.0], [3.0]]])
    post = product_of_gaussians(mu, var)
    assert post.var.item() == pytest.approx(0.75)
    assert post.mean.item() == pytest.approx(1.5)


def test_kl_to_standard_normal_by_hand() -> None:
    # KL(N(1, 4) || N(0, 1)) = 0.5 (4 + 1 - 1 - ln 4) per dim; two dims summed
    b = Belief(torch.tensor([[1.0, 0.0]]), torch.tensor([[4.0, 1.0]]))
    assert b.kl_to_standard_normal().item() == pytest.approx(0.5 * (4 - math.log(4)))


def test_named_streams_are_reproducible_and_independent() -> None:
    assert numpy_stream(3, "replay").integers(1 << 30) == numpy_stream(3, "replay").integers(1 << 30)
    assert numpy_stream(3, "replay").integers(1 << 30) != numpy_stream(3, "eval").integers(1 << 30)
    assert numpy_stream(3, "replay").integers(1 << 30) != numpy_stream(4, "replay").integers(1 << 30)
    a = torch.randn(3, generator=torch_stream(0, "x"))
    assert torch.equal(a, torch.randn(3, generator=torch_stream(0, "x")))


def test_overrides_are_typed_and_refuse_unknown_keys() -> None:
    cfg = with_overrides(EncoderConfig(), {"hidden": "64,32", "kl_weight": "0.5", "use_next_obs": "true"})
    assert cfg.hidden == (64, 32) and cfg.kl_weight == 0.5 and cfg.use_next_obs is True
    with pytest.raises(ValueError, match="unknown config key 'kl_wieght'"):
        with_overrides(EncoderConfig(), {"kl_wieght": 1})
    with pytest.raises(ValueError, match="kl_weight must be >= 0"):
        with_overrides(EncoderConfig(), {"kl_weight": -1})
    with pytest.raises(ValueError, match="must be an int"):
        with_overrides(DataConfig(), {"meta_batch": "many"})
    assert flatten(DataConfig())["meta_batch"] == 16
