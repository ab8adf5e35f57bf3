"""PEARL's gradient routing (oyster: encoder gradients from the Q loss and the KL only), and the
device contract of its update (docs/device.md; the checks are tests/device_checks.py's)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from harness.config.registry import get_method
from harness.config.run_config import resolve
from metacard.core.pearl import actor_losses, critic_losses
from tests.device_checks import (
    assert_bf16_update_close_to_fp32,
    assert_networks_placed_on_the_device,
    assert_update_names_every_device,
    assert_update_reads_nothing_back,
)
from tests.helpers import reached, smoke_agent, train_batch

NETS = ("encoder", "policy", "qf", "vf", "target_vf")


@pytest.fixture
def agent():
    cfg = resolve("pearl", "point-robot", budget="smoke")
    return get_method("pearl").build(cfg.algo, 2, 2, torch.Generator().manual_seed(0))


def test_q_loss_reaches_encoder_and_q_only(agent) -> None:
    critic, _ = critic_losses(agent, train_batch(agent))
    assert reached(agent, critic.q, NETS) == {"encoder", "qf"}


def test_kl_reaches_only_the_encoder(agent) -> None:
    critic, _ = critic_losses(agent, train_batch(agent))
    assert critic.kl.item() > 0
    assert reached(agent, critic.kl, NETS) == {"encoder"}


def test_value_and_policy_losses_never_reach_the_encoder_or_targets(agent) -> None:
    batch = train_batch(agent)
    _, z = critic_losses(agent, batch)
    actor = actor_losses(agent, batch.rl.flat().obs, z.detach(), agent.cfg.sac, agent.generators)
    assert reached(agent, actor.v, NETS) == {"vf"}
    # the policy loss flows through Q into the action, so Q gets gradients here, but update()
    # steps only the policy on it (backward(inputs=policy parameters))
    assert reached(agent, actor.policy, NETS) == {"policy", "qf"}


def test_update_steps_every_network_but_never_gives_targets_gradients(agent) -> None:
    before = {
        n: [p.detach().clone() for p in getattr(agent, n).parameters()]
        for n in ("encoder", "policy", "qf", "vf", "target_vf")
    }
    stats = agent.update(train_batch(agent))
    assert all(np.isfinite(float(v)) for v in stats.values())
    for n, old in before.items():
        changed = any(not torch.equal(a, b) for a, b in zip(old, getattr(agent, n).parameters()))
        assert changed, n  # target_vf changes by the Polyak update, not by gradients
    assert all(p.grad is None for p in agent.target_vf.parameters())


def test_bellman_target_uses_reward_scale_and_stops_at_terminals(agent) -> None:
    from metacard.core.sac import bellman_target

    y = bellman_target(
        torch.tensor([[1.0], [1.0]]), torch.tensor([[0.0], [1.0]]), torch.tensor([[10.0], [10.0]]), 5.0, 0.9
    )
    assert y.flatten().tolist() == pytest.approx([5.0 + 9.0, 5.0])


def test_learned_temperature_trains_only_log_alpha_and_scales_the_entropy_terms() -> None:
    cfg = resolve(
        "pearl",
        "point-robot",
        budget="smoke",
        overrides={"algo.sac.learn_temperature": True, "algo.sac.init_temperature": 0.5},
    )
    agent = get_method("pearl").build(cfg.algo, 2, 2, torch.Generator().manual_seed(0))
    batch = train_batch(agent)
    _, z = critic_losses(agent, batch)
    actor = actor_losses(agent, batch.rl.flat().obs, z.detach(), agent.cfg.sac, agent.generators)
    agent.temperature.log_alpha.grad = None
    assert reached(agent, actor.temperature, NETS) == set()
    actor.temperature.backward()
    assert agent.temperature.log_alpha.grad is not None
    before = agent.temperature.value.item()
    assert before == pytest.approx(0.5)
    stats = agent.update(batch)
    assert float(stats["alpha"]) != pytest.approx(before)


# ---- the device contract (docs/device.md) ---------------------------------------------------------


@pytest.mark.parametrize("learn_temperature", [False, True])
def test_update_reads_nothing_back_to_the_host(learn_temperature: bool) -> None:
    agent = smoke_agent("pearl", {"algo.sac.learn_temperature": learn_temperature})
    stats = assert_update_reads_nothing_back(agent, train_batch(agent))
    assert {"loss/q", "loss/kl", "loss/v", "loss/policy", "alpha", "kl"} <= stats.keys()


def test_update_creates_every_tensor_on_the_agents_device() -> None:
    agent = smoke_agent("pearl")
    assert_update_names_every_device(agent, train_batch(agent))


def test_every_network_and_the_temperature_are_moved_to_the_agents_device(monkeypatch: pytest.MonkeyPatch) -> None:
    assert_networks_placed_on_the_device(lambda: smoke_agent("pearl"), monkeypatch)


def test_bf16_update_is_finite_close_to_fp32_and_keeps_fp32_weights() -> None:
    agent = smoke_agent("pearl")
    assert_bf16_update_close_to_fp32(lambda: smoke_agent("pearl"), train_batch(agent))


def test_a_generator_state_from_another_device_type_is_reseeded_not_refused() -> None:
    agent = smoke_agent("pearl")
    agent.update(train_batch(agent))
    state = agent.state_dict()
    state["generators"] = [torch.arange(16, dtype=torch.uint8)]  # the size of a CUDA (Philox) generator state
    draws = []
    for _ in range(2):
        clone = smoke_agent("pearl", {"algo.sac.discount": 0.9})
        clone.load_state_dict(state)
        draws.append(torch.randn(4, generator=clone.generators[0]))
        for a, b in zip(agent.qf.parameters(), clone.qf.parameters(), strict=True):
            assert torch.equal(a, b)
    torch.testing.assert_close(draws[0], draws[1], rtol=0, atol=0)  # determined by the checkpoint
