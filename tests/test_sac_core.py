"""The SAC pieces every SAC-family method shares (`metacard.core.sac`, `metacard.core.nets`), pinned on tiny
hand-made tensors, and how each method (PEARL, SFC, CCM, the `sac` and `oracle` rows, MetaCARD) wires them:
the Polyak update's direction and τ, which network each bootstrap reads, the soft backup's entropy term,
the reparameterised actor gradient, the tanh-squashed log-probability and the temperature loss.

At initialisation every target network is a copy of its online network, so a bootstrap read from the wrong
one gives the same numbers; the tests here move one of the two before they look.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from types import ModuleType
from typing import Any

import pytest
import torch
from torch import Tensor, nn

import baselines.sfc
import metacard.agent
import metacard.core.pearl
from metacard.core.nets import MLP, EnsembleMLP, TanhGaussianPolicy
from metacard.core.pearl import actor_losses, critic_losses
from metacard.core.routing import parameters, routed_step
from metacard.core.sac import Temperature, soft_update, temperature_loss
from metacard.core.types import TrainBatch, TransitionBatch
from tests.helpers import Spy, attr, smoke_agent

OBS, ACT = 2, 2
SAC_FAMILY = ("pearl", "sfc", "ccm", "sac", "oracle", "metacard")
DELTA = 0.25  # added to a network's output bias: moves every output by exactly this much


def build(method: str, act_dim: int = ACT, **algo: object) -> Any:
    """`smoke_agent` of ``method`` with the ``algo.*`` overrides ``algo`` (keys without the prefix); CCM without
    pre-training."""
    overrides = {f"algo.{k}": v for k, v in algo.items()}
    if method == "ccm":
        overrides.setdefault("algo.pretrain_steps", 0)
    return smoke_agent(method, overrides, act_dim)


def batch_for(agent: Any, seed: int = 0) -> TrainBatch:
    """One seed's batch [1, T, *]; every fourth transition ends in a terminal state."""
    spec, g = agent.data_spec, torch.Generator().manual_seed(seed)
    t = spec.meta_batch

    def part(n: int) -> TransitionBatch:
        terminated = torch.zeros(t, n, 1)
        terminated[:, 1::4] = 1.0
        return TransitionBatch(
            obs=torch.randn(t, n, OBS, generator=g),
            act=torch.rand(t, n, ACT, generator=g) * 2 - 1,
            rew=torch.randn(t, n, 1, generator=g),
            next_obs=torch.randn(t, n, OBS, generator=g),
            terminated=terminated,
        )

    extra = part(spec.context_size) if spec.num_context_draws > 1 else None
    return TrainBatch.stack([TrainBatch(torch.arange(t), part(spec.context_size), part(spec.batch_size), extra)])


def output_bias(module: nn.Module) -> nn.Parameter:
    """The bias of a network's output layer: adding δ to it adds δ to every output."""
    if isinstance(module, EnsembleMLP):
        return module.biases[-1]
    if isinstance(module, MLP):
        return module.last.bias
    return module.net.last.bias  # a context encoder


def shift(module: nn.Module, delta: float) -> None:
    with torch.no_grad():
        output_bias(module).add_(delta)


# ---- the Polyak update ------------------------------------------------------------------------------


def test_polyak_update_moves_the_target_a_fraction_tau_towards_the_online_network() -> None:
    target, online = nn.Linear(2, 1), nn.Linear(2, 1)
    with torch.no_grad():
        target.weight.copy_(torch.tensor([[0.0, 10.0]]))
        target.bias.fill_(4.0)
        online.weight.copy_(torch.tensor([[1.0, 0.0]]))
        online.bias.fill_(-4.0)
    soft_update(target, online, 0.1)
    # θ̄ ← (1 − τ) θ̄ + τ θ: 0.9·(0, 10) + 0.1·(1, 0) = (0.1, 9); 0.9·4 + 0.1·(−4) = 3.2
    torch.testing.assert_close(target.weight, torch.tensor([[0.1, 9.0]]))
    torch.testing.assert_close(target.bias, torch.tensor([3.2]))
    torch.testing.assert_close(online.weight, torch.tensor([[1.0, 0.0]]))  # the online network is left alone
    soft_update(target, online, 1.0)  # τ = 1 copies
    torch.testing.assert_close(target.bias, torch.tensor([-4.0]))


TAU, KEY_TAU = 0.3, 0.2  # away from each other and from ½, so that τ ↔ 1 − τ and the two rates differ
POLYAK = {
    # case: (method, extra config, [(target, online, rate)])
    "pearl": ("pearl", {}, [("target_vf", "vf", TAU)]),
    "sac": ("sac", {}, [("target_vf", "vf", TAU)]),
    "oracle": ("oracle", {}, [("target_vf", "vf", TAU)]),
    "sfc": ("sfc", {}, [("target_vf", "vf", TAU), ("target_psi", "psi", TAU)]),
    "ccm": (
        "ccm",
        {"key_encoder_tau": KEY_TAU},
        [("target_vf", "vf", TAU), ("explorer.target_vf", "explorer.vf", TAU), ("key_encoder", "encoder", KEY_TAU)],
    ),
    "ccm-pretrain": ("ccm", {"key_encoder_tau": KEY_TAU, "pretrain_steps": 1}, [("key_encoder", "encoder", KEY_TAU)]),
    "metacard": ("metacard", {}, [("critic.psi_target", "critic.psi_net", TAU)]),
}


@pytest.mark.parametrize("case", sorted(POLYAK))
def test_every_target_network_follows_its_online_network_by_polyak_averaging_in_update(case: str) -> None:
    method, extra, pairs = POLYAK[case]
    agent = build(method, **{"sac.tau": TAU, **extra})
    for _, online, _ in pairs:  # targets start as copies: move the online networks away first
        shift(attr(agent, online), 0.5)
    before = {target: [p.detach().clone() for p in attr(agent, target).parameters()] for target, _, _ in pairs}
    agent.update(batch_for(agent))
    for target, online, rate in pairs:
        new_online = [p.detach() for p in attr(agent, online).parameters()]
        for got, old, new in zip(attr(agent, target).parameters(), before[target], new_online, strict=True):
            torch.testing.assert_close(got, torch.lerp(old, new, rate), rtol=0, atol=1e-6, msg=target)


# ---- which network each bootstrap reads --------------------------------------------------------------


def _pearl_q(agent: Any, batch: TrainBatch) -> Tensor:
    return critic_losses(agent, batch)[0].q


def _sfc_psi(agent: Any, batch: TrainBatch) -> Tensor:
    critic, z = critic_losses(agent, batch)
    return agent.feature_losses(batch, z, critic.q, critic.kl).psi


def _ccm_explorer_q(agent: Any, batch: TrainBatch) -> Tensor:
    return agent.exploration_q_loss(batch, agent.intrinsic_reward(batch, agent.keys(batch)))


BOOTSTRAPS: dict[str, tuple[str, ModuleType, str, str, str, Callable[[Any, TrainBatch], Tensor]]] = {
    # case: (method, module and function that receive the bootstrap value as argument 2, target, online, loss)
    "pearl-v": ("pearl", metacard.core.pearl, "bellman_target", "target_vf", "vf", _pearl_q),
    "sac-v": ("sac", metacard.core.pearl, "bellman_target", "target_vf", "vf", _pearl_q),
    "oracle-v": ("oracle", metacard.core.pearl, "bellman_target", "target_vf", "vf", _pearl_q),
    "sfc-v": ("sfc", metacard.core.pearl, "bellman_target", "target_vf", "vf", _pearl_q),
    "sfc-psi": ("sfc", baselines.sfc, "sf_td_target", "target_psi", "psi", _sfc_psi),
    "ccm-v": ("ccm", metacard.core.pearl, "bellman_target", "target_vf", "vf", _pearl_q),
    "ccm-explorer-v": (
        "ccm",
        metacard.core.pearl,
        "bellman_target",
        "explorer.target_vf",
        "explorer.vf",
        _ccm_explorer_q,
    ),
    "metacard-eq10": (  # ψ̂ of Eq. 10, which Eq. 11's critic target and L_CARD read
        "metacard",
        metacard.agent,
        "csf_target",
        "critic.psi_target",
        "critic.psi_net",
        lambda agent, batch: agent.losses(batch).critic,
    ),
    "metacard-eq15": (  # the log p(Q) target of Eq. 15
        "metacard",
        metacard.agent,
        "reward_q_target",
        "critic.psi_target",
        "critic.psi_net",
        lambda agent, batch: agent.losses(batch).log_p_q,
    ),
}


@pytest.mark.parametrize("case", sorted(BOOTSTRAPS))
def test_the_bootstrap_reads_the_polyak_target_and_never_the_online_network(
    case: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    method, module, function, target, online, loss_of = BOOTSTRAPS[case]
    spy = Spy(monkeypatch, module, function)

    def run(moved: str | None) -> tuple[Tensor, Tensor]:
        agent = build(method)  # the same weights and generator states every time: the same z and a'
        if moved is not None:
            shift(attr(agent, moved), DELTA)
        spy.calls.clear()
        loss = loss_of(agent, batch_for(agent))
        ((args, _),) = spy.calls
        return args[2].detach(), loss.detach()

    bootstrap, loss = run(None)
    with_online_moved, _ = run(online)
    assert torch.equal(with_online_moved, bootstrap)  # the online network's output never enters
    with_target_moved, loss_target_moved = run(target)
    torch.testing.assert_close(with_target_moved, bootstrap + DELTA)  # ψ̄ / V̄ + δ, every entry
    assert not torch.allclose(loss_target_moved, loss)


def test_pearl_family_q_target_is_the_scaled_reward_plus_the_discounted_target_value() -> None:
    # y = c·r + (1 − d)·γ·V̄(s', z), PEARL's Q target, rebuilt from the networks with V̄ ≠ V
    agent = build("pearl", **{"sac.discount": 0.8, "sac.reward_scale": 3.0})
    shift(agent.target_vf, 0.5)
    batch = batch_for(agent)
    state = agent.generators[0].get_state()
    critic, _ = critic_losses(agent, batch)
    agent.generators[0].set_state(state)
    with torch.no_grad():
        _, z_task = agent.encode(batch.context)  # the same z, from the same draw
        rl = batch.rl.flat()
        z = z_task.repeat_interleave(batch.rl.size, dim=-2)  # task-major, as the transitions
        y = 3.0 * rl.rew + (1.0 - rl.terminated) * 0.8 * agent.target_vf(torch.cat([rl.next_obs, z], -1))
        q = agent.qf(torch.cat([rl.obs, rl.act, z], -1))  # [1, 2, T*B, 1]
        want = (q - y.unsqueeze(-3)).pow(2).mean((-2, -1)).sum(-1)
    torch.testing.assert_close(critic.q, want)


# ---- the soft backup's entropy term ------------------------------------------------------------------


def test_pearl_family_soft_value_target_policy_and_temperature_losses_by_hand() -> None:
    # SAC v1 (oyster): V(s) is regressed on min_j Q_j(s, ã) − α log π(ã|s), ã ~ π(s, z̄); α = 0.5, not 1
    agent = build("pearl", **{"sac.init_temperature": 0.5, "sac.learn_temperature": True})
    with torch.no_grad():  # rlkit's ±3e-3 output layers start V and Q near 0, where a sign hardly shows
        for net in (agent.qf, agent.vf):
            output_bias(net).mul_(300.0)
        agent.qf.weights[-1].mul_(300.0)
        agent.vf.last.weight.mul_(300.0)
    g = torch.Generator().manual_seed(5)
    obs, z_bar = torch.randn(1, 12, OBS, generator=g), torch.randn(1, 12, agent.latent_dim, generator=g)
    state = agent.generators[0].get_state()
    actor = actor_losses(agent, obs, z_bar, agent.cfg.sac, agent.generators)
    agent.generators[0].set_state(state)
    with torch.no_grad():
        x = torch.cat([obs, z_bar], -1)
        pi = agent.policy(x, generators=agent.generators)  # the same ã
        q = agent.qf(torch.cat([obs, pi.action, z_bar], -1)).min(dim=-3).values
        v = agent.vf(x)
        alpha, sac = 0.5, agent.cfg.sac
        reg = sac.policy_mean_reg * pi.mean.pow(2).mean() + sac.policy_std_reg * pi.log_std.pow(2).mean()
        want_v = (v - (q - alpha * pi.log_prob)).pow(2).mean()
        want_policy = (alpha * pi.log_prob - q).mean() + reg
        want_temperature = -(math.log(0.5) * (pi.log_prob - ACT).mean())  # target entropy −|A|
    assert float(q.abs().mean()) > 0.1 and float((alpha * pi.log_prob).abs().mean()) > 0.1
    torch.testing.assert_close(actor.v, want_v.reshape(1))
    torch.testing.assert_close(actor.policy, want_policy.reshape(1))
    torch.testing.assert_close(actor.temperature, want_temperature.reshape(1))


def test_metacard_soft_backup_subtracts_gamma_alpha_log_pi_of_the_next_action(monkeypatch: pytest.MonkeyPatch) -> None:
    # with entropy_backup, Eq. 11's target is y = ψ̂ᵀw(z̄) − (1 − d)·γ·α·log π(a'|s', z̄), a' ~ π(s', z̄)
    spy = Spy(monkeypatch, metacard.agent, "q_target")
    targets, next_pi = {}, {}
    for backup in (False, True):
        agent = build("metacard", entropy_backup=backup, **{"sac.init_temperature": 0.5, "sac.discount": 0.8})
        outputs: list[Any] = []
        agent.policy.register_forward_hook(lambda module, inputs, out, seen=outputs: seen.append(out))
        batch = batch_for(agent)
        agent.losses(batch)
        targets[backup], next_pi[backup] = spy.calls[-1][1], outputs[0]  # the first policy call is at s'
    torch.testing.assert_close(next_pi[True].log_prob, next_pi[False].log_prob)  # the same a' both times
    rl = batch.rl.flat()
    entropy_term = (1.0 - rl.terminated) * 0.8 * 0.5 * next_pi[True].log_prob
    assert float(entropy_term.abs().sum()) > 1.0
    torch.testing.assert_close(targets[True], targets[False] - entropy_term)


# ---- the tanh-Gaussian policy ------------------------------------------------------------------------

MEAN, STD = (0.3, -0.8), (0.5, 1.5)


def constant_policy(mean: tuple[float, ...] = MEAN, log_std: tuple[float, ...] | None = None) -> TanhGaussianPolicy:
    """A policy whose pre-tanh mean and log σ are the given constants for every input (output weights 0)."""
    torch.manual_seed(0)
    policy = TanhGaussianPolicy(in_dim=1, hidden=(3,), act_dim=len(mean))
    log_std = tuple(math.log(s) for s in STD) if log_std is None else log_std
    with torch.no_grad():
        policy.net.last.weight.zero_()
        policy.net.last.bias.copy_(torch.tensor(mean).view(1, 1, -1))
        policy.log_std_head.weight.zero_()
        policy.log_std_head.bias.copy_(torch.tensor(log_std).view(1, 1, -1))
    return policy


def _noise(n: int, seed: int) -> list[list[float]]:
    return torch.randn((n, len(MEAN)), generator=torch.Generator().manual_seed(seed)).tolist()


def test_tanh_gaussian_log_prob_subtracts_the_log_jacobian_of_tanh() -> None:
    # u = μ + σ·ε, a = tanh(u), log π(a) = Σ_j [log N(u_j; μ_j, σ_j) − log(1 − tanh(u_j)²)] (SAC, App. C)
    policy = constant_policy()
    pi = policy(torch.zeros(1, 4, 1), generators=[torch.Generator().manual_seed(7)])
    want_action, want_log_prob = [], []
    for eps in _noise(4, seed=7):  # the draw the policy made: seed 7's first 4 × 2 normals
        u = [m + s * e for m, s, e in zip(MEAN, STD, eps)]
        want_action.append([math.tanh(x) for x in u])
        want_log_prob.append(
            sum(
                -0.5 * e**2 - math.log(s) - 0.5 * math.log(2 * math.pi) - math.log(1.0 - math.tanh(x) ** 2)
                for e, s, x in zip(eps, STD, u)
            )
        )
    torch.testing.assert_close(pi.action[0], torch.tensor(want_action))
    torch.testing.assert_close(pi.log_prob[0, :, 0], torch.tensor(want_log_prob))
    # at the mean: log π = Σ_j [−log σ_j − ½ log 2π − log(1 − tanh(μ_j)²)]; the Jacobian term raises it
    mode = policy(torch.zeros(1, 1, 1), deterministic=True)
    jacobian = sum(math.log(1.0 - math.tanh(m) ** 2) for m in MEAN)
    gaussian = sum(-math.log(s) - 0.5 * math.log(2 * math.pi) for s in STD)
    assert jacobian < 0
    assert mode.log_prob.item() == pytest.approx(gaussian - jacobian, rel=1e-6)
    torch.testing.assert_close(mode.action[0, 0], torch.tanh(torch.tensor(MEAN)))


def test_the_action_is_reparameterised_so_gradients_reach_the_mean_and_log_std_layers() -> None:
    # a = tanh(μ + σ·ε): ∂a/∂μ = 1 − a², ∂a/∂log σ = (1 − a²)·σ·ε; and, since u − μ = σ·ε does not depend
    # on μ, ∂log π/∂μ = ∂[−log(1 − tanh(u)²)]/∂u = 2·tanh(u), ∂log π/∂log σ = −1 + 2·tanh(u)·σ·ε
    policy = constant_policy()
    pi = policy(torch.zeros(1, 4, 1), generators=[torch.Generator().manual_seed(7)])
    noise = torch.tensor(_noise(4, seed=7))  # [B, A]
    std = torch.tensor(STD)
    a = torch.tanh(torch.tensor(MEAN) + std * noise)
    mean_bias, log_std_bias = policy.net.last.bias, policy.log_std_head.bias
    d_mean, d_log_std = torch.autograd.grad(pi.action.sum(), [mean_bias, log_std_bias], retain_graph=True)
    torch.testing.assert_close(d_mean.flatten(), (1 - a**2).sum(0))
    torch.testing.assert_close(d_log_std.flatten(), ((1 - a**2) * std * noise).sum(0))
    d_mean, d_log_std = torch.autograd.grad(pi.log_prob.sum(), [mean_bias, log_std_bias])
    torch.testing.assert_close(d_mean.flatten(), (2 * a).sum(0))
    torch.testing.assert_close(d_log_std.flatten(), (-1 + 2 * a * std * noise).sum(0))


def test_log_std_is_clamped_to_pearls_range() -> None:
    high = constant_policy(log_std=(5.0, 1.0))(torch.zeros(1, 1, 1), deterministic=True)
    low = constant_policy(log_std=(-30.0, -1.0))(torch.zeros(1, 1, 1), deterministic=True)
    torch.testing.assert_close(high.log_std[0, 0], torch.tensor([2.0, 1.0]))  # rlkit: [−20, 2]
    torch.testing.assert_close(low.log_std[0, 0], torch.tensor([-20.0, -1.0]))


@pytest.mark.parametrize("method", SAC_FAMILY)
def test_the_actors_q_reaches_the_policy_through_the_action(method: str, monkeypatch: pytest.MonkeyPatch) -> None:
    # the actor minimises α log π(ã|s) − Q(s, ã) with ã = tanh(μ + σ·ε): ∂Q/∂ã must reach μ's and log σ's layers
    agent = build(method)
    batch = batch_for(agent)
    if method == "metacard":
        spy = Spy(monkeypatch, metacard.agent, "policy_loss")
        agent.losses(batch)
        policies = [agent.policy]
    else:
        spy = Spy(monkeypatch, metacard.core.pearl, "policy_loss")
        _, z = critic_losses(agent, batch)
        obs = batch.rl.flat().obs
        sac, generators = agent.cfg.sac, agent.generators
        actor_losses(agent, obs, z.detach(), sac, generators)
        policies = [agent.policy]
        if method == "ccm":  # the exploration agent's own actor, on z_prev
            z_prev = agent.intrinsic_reward(batch, agent.keys(batch)).z_prev
            actor_losses(agent.explorer, obs, z_prev, sac, generators)
            policies.append(agent.explorer.policy)
    assert len(spy.calls) == len(policies)
    for (args, _), policy in zip(spy.calls, policies, strict=True):
        q_new = args[1]  # [K, T*B, 1], before the −α log π term is added
        grads = torch.autograd.grad(q_new.sum(), [policy.net.last.bias, policy.log_std_head.bias])
        assert all(float(g.abs().sum()) > 0.0 for g in grads)


# ---- the temperature ------------------------------------------------------------------------------------


def test_temperature_loss_by_hand_pushes_alpha_down_when_the_entropy_is_above_its_target() -> None:
    # J(α) = −log α · E[log π + H̄]: log π = (−1, −3), H̄ = −2 -> E[log π + H̄] = −4, J = 4 log 2, ∂J/∂log α = 4
    log_alpha = torch.tensor([math.log(2.0)], requires_grad=True)
    log_prob = torch.tensor([[[-1.0], [-3.0]]], requires_grad=True)  # [K=1, B=2, 1]; entropy ≈ 2 > H̄
    loss = temperature_loss(log_alpha, log_prob, target_entropy=-2.0)
    torch.testing.assert_close(loss, torch.tensor([4.0 * math.log(2.0)]))
    loss.sum().backward()
    torch.testing.assert_close(log_alpha.grad, torch.tensor([4.0]))  # a descent step lowers α
    assert log_prob.grad is None  # the policy gets nothing from J(α)


def test_temperature_module_is_exp_log_alpha_and_only_a_learned_one_has_a_loss() -> None:
    log_prob = torch.tensor([[[-1.0], [-3.0]]])
    tuned = Temperature(0.5, learn=True, target_entropy=-2.0)
    torch.testing.assert_close(tuned.value, torch.tensor([0.5]))
    assert tuned.weight.shape == (1, 1, 1)
    torch.testing.assert_close(tuned.loss(log_prob), torch.tensor([4.0 * math.log(0.5)]))  # −log ½ · (−4)
    fixed = Temperature(0.5, learn=False, target_entropy=-2.0)
    assert fixed.loss(log_prob).tolist() == [0.0] and not fixed.log_alpha.requires_grad


@pytest.mark.parametrize("method", SAC_FAMILY)
def test_the_entropy_target_defaults_to_minus_the_action_dimension(method: str) -> None:
    agent = build(method, act_dim=3, **{"sac.learn_temperature": True})
    temperatures = [agent.networks()["temperature"]]
    if method == "ccm":
        temperatures.append(agent.explorer.temperature)
    assert [t.target_entropy for t in temperatures] == [-3.0] * len(temperatures)
    given = build(method, act_dim=3, **{"sac.learn_temperature": True, "sac.target_entropy": -0.5})
    assert given.networks()["temperature"].target_entropy == -0.5


# ---- the routed step ------------------------------------------------------------------------------------


def _two_layers() -> tuple[nn.Linear, nn.Linear, list[torch.optim.Optimizer]]:
    torch.manual_seed(0)
    first, second = nn.Linear(2, 2), nn.Linear(2, 1)
    return first, second, [torch.optim.SGD(m.parameters(), lr=1.0) for m in (first, second)]


def test_routed_step_backpropagates_each_loss_into_its_own_parameters_and_adds_shared_routes() -> None:
    # L_a = Σ second(first(x)) reaches both layers, but is routed into `second` only; L_b = Σ first(x)²
    # goes to `first`, and L_c = 2 Σ first(x) also to `first`: its gradient is ∇L_b + ∇L_c, never ∇L_a
    first, second, optimizers = _two_layers()
    x = torch.tensor([[1.0, -2.0], [0.5, 3.0]])
    h = first(x)
    losses = (second(h).sum().reshape(1), h.pow(2).sum().reshape(1), 2.0 * h.sum().reshape(1))
    want_second = torch.autograd.grad(losses[0].sum(), list(second.parameters()), retain_graph=True)
    want_first = torch.autograd.grad((losses[1] + losses[2]).sum(), list(first.parameters()), retain_graph=True)
    before = [p.detach().clone() for m in (first, second) for p in m.parameters()]
    routed_step(
        optimizers, [(losses[0], parameters(second)), (losses[1], parameters(first)), (losses[2], first.parameters())]
    )
    after = [p.detach() for m in (first, second) for p in m.parameters()]
    for old, new, grad in zip(before, after, [*want_first, *want_second], strict=True):
        torch.testing.assert_close(new, old - grad)  # SGD, lr 1: θ − ∇θ of its own routes alone


def test_routed_step_starts_from_zero_gradients_and_skips_frozen_or_constant_routes() -> None:
    first, second, optimizers = _two_layers()
    for p in (*first.parameters(), *second.parameters()):
        p.grad = torch.full_like(p, 100.0)  # left over from elsewhere: must not be applied
    second.requires_grad_(False)
    x = torch.tensor([[1.0, -2.0]])
    h = first(x)
    frozen_before = [p.detach().clone() for p in second.parameters()]
    want = torch.autograd.grad(h.sum(), list(first.parameters()), retain_graph=True)
    before = [p.detach().clone() for p in first.parameters()]
    constant = torch.zeros(1)  # no graph: α_SAC's loss when it is fixed
    routed_step(
        optimizers,
        [
            (h.sum().reshape(1), first.parameters()),
            (second(h).sum().reshape(1), second.parameters()),
            (constant, first.parameters()),
        ],
    )
    for old, new, grad in zip(before, first.parameters(), want, strict=True):
        torch.testing.assert_close(new.detach(), old - grad)
    assert all(torch.equal(a, b) for a, b in zip(frozen_before, second.parameters()))
