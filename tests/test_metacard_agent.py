"""MetaCARDAgent: gradient routing (which loss reaches which network, where z is detached),
the MetaAgent contract, checkpoints and config validation."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from harness.config.run_config import resolve
from metacard.agent import METHOD, MetaCARDAgent
from metacard.core.protocols import MetaAgent
from metacard.core.types import TrainBatch, TransitionBatch

OBS, ACT = 2, 2
ALL_GROUPS = {"encoder", "policy", "phi", "w", "forward", "inverse", "psi", "psi_target", "temperature"}


def build(env: str = "point-robot-wind", variant: str = "default", seed: int = 0, **overrides: object) -> MetaCARDAgent:
    algo = {f"algo.{k}": v for k, v in overrides.items()}
    cfg = resolve("metacard", env, budget="smoke", variant=variant, overrides=algo)
    torch.manual_seed(seed)
    agent = METHOD.build(cfg.algo, OBS, ACT, torch.Generator().manual_seed(seed))
    assert isinstance(agent, MetaCARDAgent)
    return agent


def transitions(rng: np.random.Generator, tasks: int, n: int) -> TransitionBatch:
    return TransitionBatch.from_numpy(
        {
            "obs": rng.normal(size=(tasks, n, OBS)),
            "act": rng.uniform(-1, 1, size=(tasks, n, ACT)),
            "rew": rng.normal(size=(tasks, n, 1)),
            "next_obs": rng.normal(size=(tasks, n, OBS)),
            "terminated": (rng.uniform(size=(tasks, n, 1)) < 0.1).astype(np.float32),
        }
    )


def batch_for(agent: MetaCARDAgent, seed: int = 0) -> TrainBatch:
    """One seed's batch with the seed axis [1, ...] the agent trains on."""
    spec, rng = agent.data_spec, np.random.default_rng(seed)
    batch = TrainBatch(
        torch.arange(spec.meta_batch),
        transitions(rng, spec.meta_batch, spec.context_size),
        transitions(rng, spec.meta_batch, spec.batch_size),
    )
    return TrainBatch.stack([batch])


def reached_groups(agent: MetaCARDAgent, loss: torch.Tensor) -> set[str]:
    """Groups with a non-zero gradient after a plain ``backward`` of ``loss`` alone (per seed [K], summed)."""
    groups = agent.param_groups()
    for params in groups.values():
        for p in params:
            p.grad = None
    if loss.requires_grad:
        loss.sum().backward(retain_graph=True)
    return {n for n, ps in groups.items() if any(p.grad is not None and p.grad.abs().sum() > 0 for p in ps)}


# ---- gradient routing -------------------------------------------------------------------------

GRAPH_REACH = {
    # loss: groups its graph reaches (before the routing in update() restricts them)
    "r": {"phi", "w", "encoder"},  # Eq. 5 with z ~ g_η
    "aux": {"phi", "forward", "inverse", "encoder"},  # Eq. 8
    "dynamics": {"phi", "w", "forward", "inverse", "encoder"},  # Eq. 9
    "critic": {"psi", "w", "encoder"},  # Eq. 11: target detached (no φ, ψ̄, π), z kept in ψ(s,a,z)ᵀw(z)
    "log_p_q": {"psi", "w", "encoder"},
    "actor": {"policy", "psi"},  # Eq. 13 on z̄ and w(z̄): no encoder, no w
    "temperature": {"temperature"},
    "card": {"phi", "w", "psi", "encoder"},  # Eq. 14: L_r + |ψ(s,a,z) − ψ̂(z̄)|
    "kl": {"encoder"},
    "encoder": {"phi", "w", "psi", "encoder"},  # Eq. 15 with β > 0
}


@pytest.mark.parametrize("name", sorted(GRAPH_REACH))
def test_each_loss_reaches_exactly_its_networks(name: str) -> None:
    agent = build("point-robot-wind")  # φ(s, z) with forward and inverse models
    losses = agent.losses(batch_for(agent))
    assert reached_groups(agent, getattr(losses, name)) == GRAPH_REACH[name]


def test_reward_only_features_have_no_z_and_no_auxiliary_models() -> None:
    agent = build("point-robot")  # φ(s, a, s'), trained by L_r alone (paper, after Eq. 9)
    assert not agent.cfg.phi_uses_z
    assert "forward" not in agent.param_groups() and "inverse" not in agent.param_groups()
    losses = agent.losses(batch_for(agent))
    assert reached_groups(agent, losses.r) == {"phi", "w", "encoder"}
    assert losses.aux.item() == 0.0 and not losses.aux.requires_grad
    assert reached_groups(agent, losses.card) == {"phi", "w", "psi", "encoder"}


def test_encoder_gets_nothing_from_l_card_when_beta_is_zero() -> None:
    with_card, without = build(beta=0.01), build(variant="no-lcard")
    assert without.cfg.beta == 0.0
    assert reached_groups(without, without.losses(batch_for(without)).encoder) == {"w", "psi", "encoder"}
    assert "phi" in reached_groups(with_card, with_card.losses(batch_for(with_card)).encoder)


def test_targets_never_receive_gradients() -> None:
    agent = build()
    assert all(not p.requires_grad for p in agent.param_groups()["psi_target"])
    losses = agent.losses(batch_for(agent))
    for name in GRAPH_REACH:
        assert "psi_target" not in reached_groups(agent, getattr(losses, name))
    agent.update(batch_for(agent))
    assert all(p.grad is None for p in agent.param_groups()["psi_target"])


def twin(agent: MetaCARDAgent, **overrides: object) -> MetaCARDAgent:
    copy = build(**overrides)
    copy.load_state_dict(agent.state_dict())
    return copy


def grads(loss: torch.Tensor, params: list[torch.nn.Parameter]) -> list[torch.Tensor]:
    out = torch.autograd.grad(loss.sum(), params, retain_graph=True, allow_unused=True)
    return [torch.zeros_like(p) if g is None else g for g, p in zip(out, params)]


@pytest.mark.parametrize("beta", [0.01, 0.0])
def test_update_gives_each_network_exactly_the_gradient_of_its_own_loss(beta: float) -> None:
    agent = build(beta=beta)
    reference = twin(agent, beta=beta)  # same parameters and generator state: same z and noise
    batch = batch_for(agent)
    agent.update(batch)  # .grad keeps what the step used (computed at the pre-step parameters)
    losses = reference.losses(batch)
    groups = reference.param_groups()
    expected = {
        "phi": losses.dynamics,  # Alg. 1 line 11, not the β L_r of L_CARD
        "w": losses.dynamics,  # line 10: ∇_w L_dynamics = ∇_w L_r
        "forward": losses.dynamics,
        "inverse": losses.dynamics,
        "psi": losses.critic,  # line 12, not L_CARD nor the encoder's log p(Q) term
        "policy": losses.actor,  # line 13
        "temperature": losses.temperature,
        "encoder": losses.log_p_q + losses.kl + beta * losses.card,  # line 14, Eq. 15
    }
    assert set(expected) == ALL_GROUPS - {"psi_target"}  # every trained group is checked
    for name, loss in expected.items():
        for got, want in zip(agent.param_groups()[name], grads(loss, groups[name])):
            torch.testing.assert_close(got.grad, want, msg=f"{name}")
    card_only = grads(losses.card, groups["encoder"])
    assert sum(g.abs().sum() for g in card_only) > 0  # so β > 0 really changes the encoder's gradient


def test_encoder_critic_target_csf_uses_eq11_for_the_encoder() -> None:
    agent = build(encoder_critic_target="csf")
    losses = agent.losses(batch_for(agent))
    assert losses.log_p_q.item() == losses.critic.item()
    default = build()
    d = default.losses(batch_for(default))
    assert d.log_p_q.item() != pytest.approx(d.critic.item())


# ---- the MetaAgent contract ------------------------------------------------------------------


@pytest.mark.parametrize("env", ["point-robot", "point-robot-wind"])
def test_acting_calls_have_the_contract_shapes(env: str) -> None:
    agent = build(env)
    assert isinstance(agent, MetaAgent)
    rng = np.random.default_rng(0)
    agent.reset(3, torch.Generator().manual_seed(1))
    obs = rng.normal(size=(3, OBS)).astype(np.float32)
    act = agent.act(obs, deterministic=False)
    assert act.shape == (3, ACT) and act.dtype == np.float32 and np.all(np.abs(act) <= 1.0)
    agent.observe(obs, act, rng.normal(size=3), obs + 0.1, np.array([True, True, False]))
    agent.end_episode(np.array([0, 2]), infer=True)
    agent.condition(np.array([1]), transitions(rng, 1, 7))
    mean = agent.belief_mean()
    assert mean.shape == (3, agent.latent_dim) and np.all(mean[2] == 0.0)  # slot 2 saw nothing: the prior
    assert agent.act(obs, deterministic=True).shape == (3, ACT)


@pytest.mark.parametrize("env", ["point-robot", "point-robot-wind"])
def test_update_changes_every_trained_network_and_returns_finite_stats(env: str) -> None:
    agent = build(env)
    before = {n: [p.detach().clone() for p in ps] for n, ps in agent.param_groups().items()}
    stats = agent.update(batch_for(agent))
    assert set(stats) == {
        "loss/r",
        "loss/aux",
        "loss/dynamics",
        "loss/critic",
        "loss/actor",
        "loss/card",
        "loss/card_r",
        "loss/card_psi",
        "loss/kl",
        "loss/encoder",
        "loss/log_p_q",
        "loss/temperature",
        "alpha",
        "q_mean",
        "log_pi_mean",
        "kl",
        "posterior_std_mean",
        "card/psi_err_along_w",
        "card/psi_err_orth_w",
        "grad/encoder/log_p_q",
        "grad/encoder/kl",
        "grad/encoder/card_r",
        "grad/encoder/card_psi",
        "weight/alpha_per_task",
        "weight/alpha_per_task_env_units",
        "weight/lambda_env_units",
    }
    assert all(math.isfinite(v) for v in stats.values())
    for name, params in agent.param_groups().items():
        changed = any(not torch.equal(a, b) for a, b in zip(params, before[name]))
        assert changed, name  # ψ̄ moves by Polyak averaging
    assert stats["alpha"] == pytest.approx(math.exp(-3e-4), rel=1e-4)  # one Adam step on log α from 0


def test_state_dict_round_trip_reproduces_actions_and_the_next_update() -> None:
    agent = build()
    for seed in range(3):
        agent.update(batch_for(agent, seed))
    restored = build(seed=123)  # different initialisation, overwritten by the checkpoint
    restored.load_state_dict(agent.state_dict())
    obs = np.random.default_rng(5).normal(size=(4, OBS)).astype(np.float32)
    actions = []
    for a in (agent, restored):
        a.reset(4, torch.Generator().manual_seed(9))
        actions.append((a.act(obs, deterministic=False), a.act(obs, deterministic=True)))
    np.testing.assert_array_equal(actions[0][0], actions[1][0])
    np.testing.assert_array_equal(actions[0][1], actions[1][1])
    batch = batch_for(agent, 10)
    assert agent.update(batch) == restored.update(batch)


# ---- configuration ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("key", "value"), [("lam", 2), ("lam", -0.1), ("beta", -0.01), ("beta", 5.0), ("feature_dim", 0)]
)
def test_invalid_values_are_refused_with_value_error(key: str, value: float) -> None:
    with pytest.raises(ValueError, match=key):
        resolve("metacard", "point-robot", overrides={f"algo.{key}": value})


def test_no_lcard_variant_sets_beta_to_zero_and_default_keeps_the_papers() -> None:
    assert resolve("metacard", "point-robot", variant="no-lcard").algo.beta == 0.0
    assert resolve("metacard", "point-robot").algo.beta == 0.01


def test_task_family_defaults() -> None:
    reward = resolve("metacard", "point-robot").algo
    dynamics = resolve("metacard", "point-robot-wind").algo
    assert not reward.phi_uses_z and dynamics.phi_uses_z
    assert reward.encoder.use_next_obs and dynamics.encoder.use_next_obs  # c = (s, a, s', r), Eq. 2


def test_paper_budget_keeps_pearl_sizes() -> None:
    algo = resolve("metacard", "door-close", budget="paper").algo
    assert algo.net.hidden == (300, 300, 300) and algo.encoder.hidden == (200, 200, 200)
    assert (algo.data.meta_batch, algo.data.batch_size) == (16, 256)
