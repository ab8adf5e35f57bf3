"""PEARL's gradient routing (oyster: encoder gradients from the Q loss and the KL only)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from harness.config import resolve
from harness.registry import get_method
from metacard.core.types import TrainBatch, TransitionBatch


def _batch(t: int, n: int, obs_dim: int, act_dim: int, seed: int = 0) -> TransitionBatch:
    g = torch.Generator().manual_seed(seed)
    return TransitionBatch(
        obs=torch.randn(t, n, obs_dim, generator=g),
        act=torch.rand(t, n, act_dim, generator=g) * 2 - 1,
        rew=torch.randn(t, n, 1, generator=g),
        next_obs=torch.randn(t, n, obs_dim, generator=g),
        terminated=torch.zeros(t, n, 1),
    )


@pytest.fixture
def agent():
    cfg = resolve("pearl", "point-robot", budget="smoke")
    return get_method("pearl").build(cfg.algo, 2, 2, torch.Generator().manual_seed(0))


def _train_batch(agent) -> TrainBatch:
    spec = agent.data_spec
    return TrainBatch(
        np.arange(spec.meta_batch),
        _batch(spec.meta_batch, spec.context_size, 2, 2),
        _batch(spec.meta_batch, spec.batch_size, 2, 2, seed=1),
    )


def _reached(agent, loss: torch.Tensor) -> set[str]:
    nets = ("encoder", "policy", "qf", "vf", "target_vf")
    for n in nets:
        for p in getattr(agent, n).parameters():
            p.grad = None
    loss.backward(retain_graph=True)
    return {
        n for n in nets if any(p.grad is not None and p.grad.abs().sum() > 0 for p in getattr(agent, n).parameters())
    }


def test_q_loss_reaches_encoder_and_q_only(agent) -> None:
    critic, _ = agent.critic_losses(_train_batch(agent))
    assert _reached(agent, critic.q) == {"encoder", "qf"}


def test_kl_reaches_only_the_encoder(agent) -> None:
    critic, _ = agent.critic_losses(_train_batch(agent))
    assert critic.kl.item() > 0
    assert _reached(agent, critic.kl) == {"encoder"}


def test_value_and_policy_losses_never_reach_the_encoder_or_targets(agent) -> None:
    batch = _train_batch(agent)
    _, z = agent.critic_losses(batch)
    actor = agent.actor_losses(batch.rl.flat().obs, z.detach())
    assert _reached(agent, actor.v) == {"vf"}
    # the policy loss flows through Q into the action, so Q gets gradients here, but update()
    # steps only the policy on it (backward(inputs=policy parameters))
    assert _reached(agent, actor.policy) == {"policy", "qf"}


def test_update_steps_every_network_but_never_gives_targets_gradients(agent) -> None:
    before = {
        n: [p.detach().clone() for p in getattr(agent, n).parameters()]
        for n in ("encoder", "policy", "qf", "vf", "target_vf")
    }
    stats = agent.update(_train_batch(agent))
    assert all(np.isfinite(v) for v in stats.values())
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
    batch = _train_batch(agent)
    _, z = agent.critic_losses(batch)
    actor = agent.actor_losses(batch.rl.flat().obs, z.detach())
    agent.temperature.log_alpha.grad = None
    assert _reached(agent, actor.temperature) == set()
    actor.temperature.backward()
    assert agent.temperature.log_alpha.grad is not None
    before = agent.temperature.value.item()
    assert before == pytest.approx(0.5)
    stats = agent.update(batch)
    assert stats["alpha"] != pytest.approx(before)
