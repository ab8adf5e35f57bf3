"""What ``MetaCARDAgent.losses()`` feeds the loss functions: every MetaCARD loss is rebuilt
here from the networks and a hand-made batch, without ``metacard.losses`` or ``losses()``, and must
equal what ``update()`` logs and the gradients it steps with.

The rebuild pins the inputs the formula tests cannot see: φ at s' in L_r, the scaled reward c·r,
the (1 − d) mask and γ in ψ̂ and in the log p(Q) target, a' ~ π(s', z̄), ã ~ π(s, z̄) in the actor's
Q, z in the predictions and z̄ in targets and actor, f(φ(s), a) and h(φ(s), φ(s')), λ and β.
``bench/metacard_mutations.py`` checks that each of the nine wrong inputs it lists fails here.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import Tensor

from harness.config.run_config import resolve
from metacard.agent import GRAD_TERMS, METHOD, MetaCARDAgent
from metacard.core.encoders import context_features
from metacard.core.types import Belief, TrainBatch, TransitionBatch

OBS, ACT = 2, 2


def build(env: str, variant: str = "default", **algo: object) -> MetaCARDAgent:
    # λ and β away from their defaults (and from 0, 1) so that a λ or β dropped or fixed shows
    # γ = 0.5 so that γ and the (1 − d) mask move the targets by much more than float error
    weights = {"algo.lam": 0.3, "algo.sac.discount": 0.5} | ({} if variant == "no-lcard" else {"algo.beta": 0.2})
    overrides = weights | {f"algo.{k}": v for k, v in algo.items()}
    cfg = resolve("metacard", env, budget="smoke", variant=variant, overrides=overrides)
    torch.manual_seed(0)
    agent = METHOD.build(cfg.algo, OBS, ACT, torch.Generator().manual_seed(0))
    assert isinstance(agent, MetaCARDAgent)
    with torch.no_grad():  # rlkit's ±3e-3 output layers make ψ, ψ̄, f and h start at ~0, where a swapped
        for ensemble in (agent.critic.psi_net, agent.critic.psi_target):  # or dropped input hardly shows
            ensemble.weights[-1].mul_(300.0)
        for name in ("forward_model", "inverse_model"):
            if hasattr(agent.critic, name):
                getattr(agent.critic, name).last.weight.mul_(300.0)
    return agent


def twin(agent: MetaCARDAgent) -> MetaCARDAgent:
    """Same parameters, optimiser and generator state: the same z and policy noise."""
    copy = METHOD.build(agent.cfg, OBS, ACT, torch.Generator().manual_seed(99))
    assert isinstance(copy, MetaCARDAgent)
    copy.load_state_dict(agent.state_dict())
    return copy


def hand_batch(agent: MetaCARDAgent) -> TrainBatch:
    """Transitions where every input matters: s' far from s, rewards of both signs and unlike φᵀw,
    a quarter of the RL rows terminal (so the (1 − d) mask and γ both show); one seed, [1, T, *]."""
    spec = agent.data_spec
    t, b, n = spec.meta_batch, spec.batch_size, spec.context_size

    def part(rows: int, offset: float) -> TransitionBatch:
        k = np.arange(t * rows, dtype=np.float64).reshape(t, rows, 1)
        obs = np.concatenate([np.sin(k + offset), np.cos(0.7 * k)], -1)
        act = np.concatenate([np.tanh(np.sin(1.3 * k)), np.tanh(np.cos(2.1 * k + offset))], -1) * 0.9
        return TransitionBatch.from_numpy(
            {
                "obs": obs,
                "act": act,
                "rew": 2.0 * np.sin(0.37 * k) - 0.5 * np.arange(t).reshape(t, 1, 1),  # task-dependent
                "next_obs": obs + 0.5 * act + 0.3,
                "terminated": (k % 4 == 1).astype(np.float64),
            }
        )

    return TrainBatch.stack([TrainBatch(torch.arange(t), part(n, 0.0), part(b, 1.0))])


def lone(net: torch.nn.Module, x: Tensor) -> Tensor:
    """A network with a seed axis applied to one seed's tensor without it: [*, in] -> [*, out]."""
    return net(x[None])[0]


def rebuild(agent: MetaCARDAgent, batch: TrainBatch) -> dict[str, Tensor]:
    """Every loss of one step from the networks alone, on the one seed's [T, B, *] tensors, consuming the
    agent's generator in the same order as a step does (z, then a' ~ π(s', z̄), then ã ~ π(s, z̄))."""
    cfg, critic, policy = agent.cfg, agent.critic, agent.policy
    c, gamma, lam, beta = cfg.sac.reward_scale, cfg.sac.discount, cfg.lam, cfg.beta
    rl = TransitionBatch(**{k: v[0] for k, v in vars(batch.rl).items()})  # seed 0: [T, B, *]
    t, b = rl.obs.shape[:2]

    belief = agent.encoder.infer(context_features(batch.context, use_next_obs=True))  # Eq. 2: c = (s, a, r, s')
    belief = Belief(belief.mean[0], belief.var[0])  # [T, Z]
    z_task = belief.mean + belief.var.sqrt() * torch.randn(belief.mean.shape, generator=agent.generators[0])
    z = z_task[:, None, :].expand(t, b, -1)  # [T, B, Z]
    z_bar = z.detach()
    w = lone(critic.w, z_task)[:, None, :].expand(t, b, -1)  # w(z) [T, B, D]
    w_bar = w.detach()
    r = c * rl.rew  # the scaled reward everywhere
    not_done = 1.0 - rl.terminated

    def flat(x: Tensor) -> Tensor:
        return x.reshape(t * b, x.shape[-1])

    def unflat(x: Tensor) -> Tensor:
        return x.reshape(*x.shape[:-2], t, b, x.shape[-1])

    def heads(net: torch.nn.Module, *inputs: Tensor) -> Tensor:  # the twin ψ ensemble takes [T*B, *] rows
        return unflat(lone(net, flat(torch.cat(inputs, -1))))  # [2, T, B, D]

    if cfg.phi_uses_z:  # Eqs. 5–8 with φ(x, z)
        phi_s = lone(critic.phi, torch.cat([rl.obs, z], -1))
        phi_next = lone(critic.phi, torch.cat([rl.next_obs, z], -1))  # φ(s', z)
        f_pred = lone(critic.forward_model, torch.cat([phi_s, rl.act], -1))  # f(φ(s, z), a)
        a_pred = lone(critic.inverse_model, torch.cat([phi_s, phi_next], -1))  # h(φ(s, z), φ(s', z))
        l_aux = ((f_pred - phi_next).abs().sum(-1) + (a_pred - rl.act).abs().sum(-1)).mean()
    else:  # the paper's φ(s, a, s') for reward-only families
        phi_next = lone(critic.phi, torch.cat([rl.obs, rl.act, rl.next_obs], -1))
        l_aux = torch.zeros(())
    l_r = (0.5 * (r - (phi_next * w).sum(-1, keepdim=True)) ** 2).mean()
    l_dyn = l_r + lam * l_aux

    alpha = agent.log_alpha.exp()
    with torch.no_grad():
        pi_next = policy(flat(torch.cat([rl.next_obs, z_bar], -1))[None], generators=agent.generators)  # a' ~ π(s', z̄)
        a_next = unflat(pi_next.action[0])
        psi_next = heads(critic.psi_target, rl.next_obs, a_next, z_bar)  # ψ̄ [2, T, B, D]
        q_next = (psi_next * w_bar).sum(-1)  # [2, T, B]
        low = (q_next[1] < q_next[0]).unsqueeze(-1)  # the head with the smaller ψ̄ᵀw(z̄) (first on ties)
        psi_low = torch.where(low, psi_next[1], psi_next[0])
        psi_hat = phi_next.detach() + not_done * gamma * psi_low  # Eq. 10
        y = (psi_hat * w_bar).sum(-1)  # Eq. 11 target [T, B]
        y_r = r.squeeze(-1) + not_done.squeeze(-1) * gamma * q_next.min(0).values  # log p(Q) target

    psi = heads(critic.psi_net, rl.obs, rl.act, z)  # ψ_j(s, a, z) [2, T, B, D]
    q_pred = (psi * w).sum(-1)  # with w(z), not w(z̄)
    l_critic = (0.5 * (q_pred - y) ** 2).mean((1, 2)).sum()
    l_q = (0.5 * (q_pred - y_r) ** 2).mean((1, 2)).sum()
    if cfg.card_form == "paper":
        card_r, card_psi = l_r, (psi - psi_hat).abs().sum(-1).mean((1, 2)).sum()
    else:
        card_r, card_psi = l_r / c**2, ((psi - psi_hat) * w_bar).sum(-1).abs().mean((1, 2)).sum() / c
    l_card = card_r + card_psi

    pi = policy(flat(torch.cat([rl.obs, z_bar], -1))[None], generators=agent.generators)  # ã ~ π(s, z̄)
    a_new = unflat(pi.action[0])
    q_new = (heads(critic.psi_net, rl.obs, a_new, z_bar) * w_bar).sum(-1).min(0).values
    log_pi = unflat(pi.log_prob[0]).squeeze(-1)
    reg = cfg.sac.policy_mean_reg * pi.mean.pow(2).mean() + cfg.sac.policy_std_reg * pi.log_std.pow(2).mean()
    l_actor = (alpha.detach() * log_pi - q_new).mean() + reg
    l_temp = -(agent.log_alpha * (log_pi.detach() - ACT)).mean()  # target entropy −|A|

    kl_task = 0.5 * (belief.var + belief.mean**2 - 1.0 - belief.var.log()).sum(-1)  # [T]
    kl = cfg.encoder.kl_weight * (kl_task.sum() if cfg.kl_reduction == "sum" else kl_task.mean())
    l_enc = l_q + kl + beta * l_card
    return {
        "loss/r": l_r,
        "loss/aux": l_aux,
        "loss/dynamics": l_dyn,
        "loss/critic": l_critic,
        "loss/actor": l_actor,
        "loss/temperature": l_temp,
        "loss/card": l_card,
        "loss/card_r": card_r,
        "loss/card_psi": card_psi,
        "loss/kl": kl,
        "loss/encoder": l_enc,
        "loss/log_p_q": l_q,
        "q_mean": q_pred.mean(),
        "log_pi_mean": log_pi.mean(),
        "kl": kl_task.mean(),
        "posterior_std_mean": belief.var.sqrt().mean(),
        "grad_terms": torch.stack([l_q, kl, beta * card_r, beta * card_psi]),
    }


CONFIGS = {
    "point-robot": ("point-robot", "default", {}),  # φ(s, a, s'), no f and h
    "point-robot-wind": ("point-robot-wind", "default", {}),  # φ(s', z), f, h
    "point-robot-full": ("point-robot", "full", {}),
    "wind-scale-free-mean-kl": ("point-robot-wind", "scale-free", {"kl_reduction": "mean"}),
}


@pytest.fixture(params=sorted(CONFIGS))
def agent(request: pytest.FixtureRequest) -> MetaCARDAgent:
    env, variant, algo = CONFIGS[request.param]
    return build(env, variant, **algo)


def test_update_logs_the_losses_rebuilt_from_the_networks(agent: MetaCARDAgent) -> None:
    batch = hand_batch(agent)
    want = rebuild(twin(agent), batch)
    got = agent.update(batch)
    for name, value in want.items():
        if name != "grad_terms":
            assert got[name] == pytest.approx(value.item(), rel=1e-5, abs=1e-6), name
    assert got["loss/aux"] != 0.0 if agent.cfg.phi_uses_z else got["loss/aux"] == 0.0
    assert got["loss/card_psi"] > 0.0 and got["loss/log_p_q"] != pytest.approx(got["loss/critic"])


def test_update_steps_each_network_with_the_gradient_of_its_rebuilt_loss(agent: MetaCARDAgent) -> None:
    batch = hand_batch(agent)
    reference = twin(agent)
    want = rebuild(reference, batch)
    agent.update(batch)  # .grad keeps what the step used
    groups = reference.param_groups()
    expected = {
        "phi": want["loss/dynamics"],
        "w": want["loss/dynamics"],
        "forward": want["loss/dynamics"],
        "inverse": want["loss/dynamics"],
        "psi": want["loss/critic"],
        "policy": want["loss/actor"],
        "temperature": want["loss/temperature"],
        "encoder": want["loss/encoder"],
    }
    for name, loss in expected.items():
        if name not in groups:
            continue
        grads = torch.autograd.grad(loss, groups[name], retain_graph=True, allow_unused=True)
        for got, g in zip(agent.param_groups()[name], grads):
            torch.testing.assert_close(got.grad, torch.zeros_like(got) if g is None else g, msg=name)


def test_logged_encoder_gradient_norms_are_those_of_each_term_of_eq15(agent: MetaCARDAgent) -> None:
    batch = hand_batch(agent)
    reference = twin(agent)
    terms = rebuild(reference, batch)["grad_terms"]
    got = agent.update(batch)  # update 0: diagnostics_every measures it
    params = list(reference.encoder.parameters())
    for i, name in enumerate(GRAD_TERMS):
        grads = torch.autograd.grad(terms[i], params, retain_graph=True, allow_unused=True)
        norm = torch.sqrt(sum((g**2).sum() for g in grads if g is not None)).item()
        assert got[f"grad/encoder/{name}"] == pytest.approx(norm, rel=1e-4), name
        assert norm > 0.0, name  # every term reaches the encoder at β > 0


def test_gradient_norms_are_held_between_measurements_and_off_with_zero() -> None:
    agent = build("point-robot-wind", diagnostics_every=3)
    batch = hand_batch(agent)
    norms = [agent.update(batch)["grad/encoder/log_p_q"] for _ in range(4)]
    assert norms[0] == norms[1] == norms[2] != norms[3]  # measured at updates 0 and 3
    off = build("point-robot-wind", diagnostics_every=0).update(batch)
    assert not any(k.startswith("grad/") for k in off)


def test_no_lcard_gives_the_encoder_no_card_gradient_and_logs_zero_for_it() -> None:
    agent = build("point-robot-wind", "no-lcard")
    got = agent.update(hand_batch(agent))
    assert got["grad/encoder/card_r"] == got["grad/encoder/card_psi"] == 0.0
    assert got["grad/encoder/log_p_q"] > 0.0 and got["loss/card"] > 0.0  # L_CARD is still reported


def test_psi_error_split_adds_up_to_the_full_l2_error() -> None:
    agent = build("point-robot-wind")
    got = agent.losses(hand_batch(agent)).stats
    along, rest = got["card/psi_err_along_w"].item(), got["card/psi_err_orth_w"].item()
    assert 0.0 < along and 0.0 < rest
    one = build("point-robot-wind", feature_dim=1).losses(hand_batch(agent)).stats
    assert one["card/psi_err_orth_w"].item() == pytest.approx(0.0, abs=1e-6)  # d = 1: all of ψ is along w


def test_effective_weights_follow_the_kl_reduction_and_lambda_inertness() -> None:
    summed = build("point-robot-wind").effective_weights()
    meaned = build("point-robot-wind", kl_reduction="mean").effective_weights()
    t, c = build("point-robot-wind").data_spec.meta_batch, 10.0  # smoke toy: T = 4, c = 10
    assert summed["weight/alpha_per_task"] == pytest.approx(0.1 * t)
    assert meaned["weight/alpha_per_task"] == pytest.approx(0.1)
    assert summed["weight/alpha_per_task_env_units"] == pytest.approx(0.1 * t / c**2)
    assert summed["weight/lambda_env_units"] == pytest.approx(0.3 / c**2)
    assert build("point-robot").effective_weights()["weight/lambda_env_units"] == 0.0  # φ(s, a, s'): λ is inert
    assert build("point-robot", "full").effective_weights()["weight/lambda_env_units"] > 0.0
