"""PEARL's gradient routing (oyster: encoder gradients from the Q loss and the KL only), and the
device contract of its update (docs/device.md), with checks that SFC, CCM and the reference rows reuse."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest
import torch
from torch import nn

from harness.config.registry import get_method
from harness.config.run_config import resolve
from metacard.core.acting import SetEncoderAgent
from metacard.core.device import autocast
from metacard.core.seeding import seed_torch_init
from metacard.core.types import TrainBatch, TransitionBatch
from tests.device_checks import default_device_meta, host_reads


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
    one_seed = TrainBatch(
        torch.arange(spec.meta_batch),
        _batch(spec.meta_batch, spec.context_size, 2, 2),
        _batch(spec.meta_batch, spec.batch_size, 2, 2, seed=1),
    )
    return TrainBatch.stack([one_seed])  # the seed axis, K = 1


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
    assert float(stats["alpha"]) != pytest.approx(before)


# ---- the device contract (docs/device.md), shared with SFC, CCM and the reference rows -----------


def assert_update_reads_nothing_back(agent, batch: TrainBatch) -> dict:
    """One update makes no host read and returns one value per seed [K] without gradient (or config floats)."""
    with host_reads() as calls:
        stats = agent.update(batch)
    assert calls == []
    k_seeds = batch.task_ids.shape[0]
    for k, v in stats.items():
        is_per_seed = isinstance(v, torch.Tensor) and v.shape == (k_seeds,) and not v.requires_grad
        assert isinstance(v, float) or is_per_seed, k
    return stats


def assert_update_names_every_device(agent, batch: TrainBatch) -> None:
    """With torch's default device set to meta, a tensor made without ``device=`` is a meta tensor
    and fails against the agent's CPU tensors."""
    with default_device_meta():
        stats = agent.update(batch)
    assert all(not isinstance(v, torch.Tensor) or v.device == agent.device for v in stats.values())
    assert np.isfinite([float(v) for v in stats.values()]).all()


def assert_networks_placed_on_the_device(build: Callable[[], object], monkeypatch: pytest.MonkeyPatch) -> None:
    """Every network an agent holds goes through ``on_device``: with it moving to meta, no CPU parameter is left."""
    monkeypatch.setattr(SetEncoderAgent, "on_device", lambda self, module: module.to("meta"))
    agent = build()
    agents = [agent, *(v for v in vars(agent).values() if isinstance(v, SetEncoderAgent))]  # CCM's explorer
    modules = {f"{i}.{n}": m for i, a in enumerate(agents) for n, m in vars(a).items() if isinstance(m, nn.Module)}
    assert {"0.encoder", "0.policy", "0.qf", "0.vf", "0.target_vf", "0.temperature"} <= modules.keys()
    for name, module in modules.items():
        assert all(t.device.type == "meta" for t in (*module.parameters(), *module.buffers())), name
    for a in agents:
        assert all(p.device.type == "meta" for o in a.optimizers.values() for g in o.param_groups for p in g["params"])


def assert_bf16_update_close_to_fp32(build: Callable[[], object], batch: TrainBatch) -> None:
    """One update under CPU bf16 autocast: finite statistics, losses within bf16's error of fp32's on the
    same batch and weights, and fp32 parameters and gradients (the master weights)."""
    stats = {}
    for precision in ("fp32", "bf16"):
        agent = build()
        with autocast(torch.device("cpu"), precision):
            stats[precision] = {k: float(v) for k, v in agent.update(batch).items()}
        params = [p for m in vars(agent).values() if isinstance(m, nn.Module) for p in m.parameters()]
        assert all(p.dtype == torch.float32 for p in params)
        assert all(p.grad.dtype == torch.float32 for p in params if p.grad is not None)
    assert stats["fp32"].keys() == stats["bf16"].keys()
    assert np.isfinite(list(stats["bf16"].values())).all()
    for k, want in stats["fp32"].items():
        if k.startswith(("loss/", "explore/loss/")):  # bf16 keeps ~3 significant digits; the policy's noise
            assert stats["bf16"][k] == pytest.approx(want, rel=0.15, abs=0.02), k  # is drawn in bf16 too


def _fresh_agent(overrides: dict | None = None):
    cfg = resolve("pearl", "point-robot", budget="smoke", overrides=overrides)
    seed_torch_init(0)
    return get_method("pearl").build(cfg.algo, 2, 2, torch.Generator().manual_seed(0))


@pytest.mark.parametrize("learn_temperature", [False, True])
def test_update_reads_nothing_back_to_the_host(learn_temperature: bool) -> None:
    agent = _fresh_agent({"algo.sac.learn_temperature": learn_temperature})
    stats = assert_update_reads_nothing_back(agent, _train_batch(agent))
    assert {"loss/q", "loss/kl", "loss/v", "loss/policy", "alpha", "kl"} <= stats.keys()


def test_update_creates_every_tensor_on_the_agents_device() -> None:
    agent = _fresh_agent()
    assert_update_names_every_device(agent, _train_batch(agent))


def test_every_network_and_the_temperature_are_moved_to_the_agents_device(monkeypatch: pytest.MonkeyPatch) -> None:
    assert_networks_placed_on_the_device(_fresh_agent, monkeypatch)


def test_bf16_update_is_finite_close_to_fp32_and_keeps_fp32_weights() -> None:
    agent = _fresh_agent()
    assert_bf16_update_close_to_fp32(_fresh_agent, _train_batch(agent))


def test_a_generator_state_from_another_device_type_is_reseeded_not_refused() -> None:
    agent = _fresh_agent()
    agent.update(_train_batch(agent))
    state = agent.state_dict()
    state["generators"] = [torch.arange(16, dtype=torch.uint8)]  # the size of a CUDA (Philox) generator state
    draws = []
    for _ in range(2):
        clone = _fresh_agent({"algo.sac.discount": 0.9})
        clone.load_state_dict(state)
        draws.append(torch.randn(4, generator=clone.generators[0]))
        for a, b in zip(agent.qf.parameters(), clone.qf.parameters(), strict=True):
            assert torch.equal(a, b)
    torch.testing.assert_close(draws[0], draws[1], rtol=0, atol=0)  # determined by the checkpoint
