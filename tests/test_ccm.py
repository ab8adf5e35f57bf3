"""CCM: the contrastive score and losses by hand, the intrinsic reward, gradient routing, phases and acting."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from baselines.ccm import (
    BilinearScore,
    CCMConfig,
    bilinear_logits,
    info_nce,
    information_gain,
    own_task_cross_entropy,
)
from harness.config.registry import get_method
from harness.config.run_config import resolve
from metacard.core.device import autocast
from metacard.core.encoders import context_features
from metacard.core.pearl import actor_losses, critic_losses
from tests.device_checks import (
    assert_bf16_update_close_to_fp32,
    assert_networks_placed_on_the_device,
    assert_update_names_every_device,
    assert_update_reads_nothing_back,
    default_device_meta,
)
from tests.helpers import attr, ccm_agent, random_transitions, reached, train_batch

OWN = ("encoder", "key_encoder", "score", "policy", "qf", "vf", "target_vf")
EXPLORER = ("policy", "qf", "vf", "target_vf")
MODULES = (*OWN, *(f"explorer.{n}" for n in EXPLORER))


def _modules(agent) -> dict[str, torch.nn.Module]:
    return {n: attr(agent, n) for n in MODULES}


def _snapshot(agent) -> dict[str, list[torch.Tensor]]:
    return {n: [p.detach().clone() for p in m.parameters()] for n, m in _modules(agent).items()}


def _changed(agent, before: dict[str, list[torch.Tensor]]) -> set[str]:
    mods = _modules(agent)
    return {n for n, old in before.items() if any(not torch.equal(a, b) for a, b in zip(old, mods[n].parameters()))}


# ---- the contrastive score by hand ----------------------------------------------------------------


def test_bilinear_logits_by_hand() -> None:
    z_a = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]])  # one seed
    z_k = torch.tensor([[[1.0, 2.0], [3.0, 4.0]]])
    w = torch.tensor([[[1.0, 0.0], [0.0, 2.0]]])
    # z_a W z_kᵀ = [[1, 3], [4, 8], [5, 11]], minus each row's max
    torch.testing.assert_close(bilinear_logits(z_a, z_k, w), torch.tensor([[[-2.0, 0.0], [-4.0, 0.0], [-6.0, 0.0]]]))


def test_bilinear_score_module_uses_its_weight_initialised_in_the_unit_interval() -> None:
    score = BilinearScore(3)
    assert score.weight.shape == (1, 3, 3) and 0.0 <= score.weight.min() and score.weight.max() <= 1.0  # one seed
    z_a, z_k = torch.randn(1, 4, 3), torch.randn(1, 4, 3)
    raw = z_a @ score.weight @ z_k.mT
    torch.testing.assert_close(score(z_a, z_k), raw - raw.max(-1, keepdim=True).values)


def test_info_nce_with_a_known_logit_matrix() -> None:
    logits = torch.tensor([[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 1.0]])
    by_hand = (-math.log(math.e**2 / (math.e**2 + 2)) - math.log(math.e / (math.e + 2)) + math.log(3)) / 3
    assert info_nce(logits[None]).item() == pytest.approx(by_hand)  # one seed
    assert info_nce(logits[None]).item() == pytest.approx(F.cross_entropy(logits, torch.arange(3)).item())


def test_own_task_cross_entropy_picks_each_rows_own_task() -> None:
    logits = torch.zeros(1, 2, 3, 2)  # [K=1, T=2, B=3, T=2]
    logits[0, 1, 2] = torch.tensor([0.0, math.log(3.0)])  # task 1's own key 3x as likely: CE = log(4/3)
    ce = own_task_cross_entropy(logits)
    assert ce.shape == (1, 2, 3)
    torch.testing.assert_close(ce[0, 1, 2], torch.tensor(math.log(4 / 3)))
    torch.testing.assert_close(ce[0, 0], torch.full((3,), math.log(2.0)))


def test_information_gain_is_the_drop_in_cross_entropy_by_hand() -> None:
    score = BilinearScore(2)
    with torch.no_grad():
        score.weight.copy_(torch.eye(2)[None])
    keys = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]])  # one seed
    z_prev = torch.zeros(1, 2, 1, 2)  # no information: CE = log 2 for both tasks
    z_new = torch.tensor([[[[1.0, 0.0]], [[1.0, 0.0]]]])  # points at task 0's key
    r = information_gain(score, z_prev, z_new, keys)
    # task 0: its own key now scores 1 against 0, CE = log(1 + e⁻¹); task 1 was pointed the wrong way, CE = log(1 + e)
    want = [[math.log(2.0) - math.log(1 + math.exp(-1))], [math.log(2.0) - math.log(1 + math.e)]]
    torch.testing.assert_close(r, torch.tensor([want]))


def test_agent_contrastive_loss_is_ten_times_info_nce_against_the_key_encoder() -> None:
    agent = ccm_agent()
    batch = train_batch(agent)
    z = agent.encode(batch.context)[1]  # [1, T, Z]
    keys = agent.key_encoder.infer(context_features(batch.context_extra, True)).mean
    expected = 10.0 * F.cross_entropy(z[0] @ agent.score.weight[0] @ keys[0].T, torch.arange(z.shape[1]))
    assert agent.contrastive_losses(z, agent.keys(batch)).nce.item() == pytest.approx(expected.item(), rel=1e-5)


# ---- the intrinsic reward's latents ----------------------------------------------------------------


@pytest.mark.parametrize("bottleneck", [False, True])
def test_prefix_latents_equal_the_encoder_posterior_of_the_prefix_with_and_without_the_new_row(
    bottleneck: bool,
) -> None:
    agent = ccm_agent({"algo.encoder.information_bottleneck": bottleneck})
    ctx, new = torch.randn(1, 2, 5, 7), torch.randn(1, 2, 3, 7)  # one seed; point robot rows (s, a, r, s')
    k = torch.tensor([[[0, 2, 5], [1, 4, 3]]])
    z_prev, z_new = agent.prefix_latents(ctx, new, k)
    with torch.no_grad():
        for t in range(2):
            for b in range(3):
                n = int(k[0, t, b])
                prefix = ctx[:, t : t + 1, :n]
                want_prev = agent.encoder.infer(prefix).mean[0, 0] if n else torch.zeros(agent.latent_dim)
                want_new = agent.encoder.infer(torch.cat([ctx[0, t, :n], new[0, t, b : b + 1]])[None, None]).mean[0, 0]
                torch.testing.assert_close(z_prev[0, t, b], want_prev, rtol=1e-4, atol=1e-5)
                torch.testing.assert_close(z_new[0, t, b], want_new, rtol=1e-4, atol=1e-5)


# ---- gradient routing ------------------------------------------------------------------------------


def test_contrastive_loss_reaches_the_encoder_and_w_but_not_the_key_encoder() -> None:
    agent = ccm_agent()
    batch = train_batch(agent)
    z = agent.encode(batch.context)[1]
    assert reached(agent, agent.contrastive_losses(z, agent.keys(batch)).nce, MODULES) == {"encoder", "score"}


def test_q_loss_reaches_encoder_and_q_and_the_kl_only_the_encoder() -> None:
    agent = ccm_agent({"algo.encoder.information_bottleneck": True})
    critic, _ = critic_losses(agent, train_batch(agent))
    assert reached(agent, critic.q, MODULES) == {"encoder", "qf"}
    assert critic.kl.item() > 0 and reached(agent, critic.kl, MODULES) == {"encoder"}


def test_exploration_losses_reach_only_the_exploration_networks() -> None:
    agent = ccm_agent()
    batch = train_batch(agent)
    ir = agent.intrinsic_reward(batch, agent.keys(batch))
    assert not ir.z_prev.requires_grad and not ir.r_int.requires_grad
    assert reached(agent, agent.exploration_q_loss(batch, ir), MODULES) == {"explorer.qf"}
    actor = actor_losses(agent.explorer, batch.rl.flat().obs, ir.z_prev, agent.cfg.sac, agent.generators)
    assert reached(agent, actor.v, MODULES) == {"explorer.vf"}
    assert reached(agent, actor.policy, MODULES) == {"explorer.policy", "explorer.qf"}  # update() steps only the policy


def test_update_steps_every_network_and_gives_momentum_encoder_and_targets_no_gradient() -> None:
    agent = ccm_agent()
    before = _snapshot(agent)
    stats = agent.update(train_batch(agent))
    assert all(np.isfinite(float(v)) for v in stats.values()) and stats["phase/pretrain"] == 0.0
    assert _changed(agent, before) == set(_modules(agent))  # targets and the key encoder by Polyak averaging
    for name in ("key_encoder", "target_vf", "explorer.target_vf"):
        assert all(p.grad is None for p in _modules(agent)[name].parameters()), name
    # the explorer reads CCM's z and has no encoder (nor an encoder optimiser) of its own
    assert "encoder" not in agent.explorer.networks() and "encoder" not in agent.explorer.optimizers


def test_pretraining_updates_train_only_the_encoder_and_w() -> None:
    agent = ccm_agent({"algo.pretrain_steps": 2})
    for i in range(2):
        before = _snapshot(agent)
        stats = agent.update(train_batch(agent, seed=i))
        assert stats["phase/pretrain"] == 1.0 and "loss/q" not in stats
        assert _changed(agent, before) == {"encoder", "key_encoder", "score"}
    before = _snapshot(agent)
    assert agent.update(train_batch(agent, seed=5))["phase/pretrain"] == 0.0
    assert _changed(agent, before) == set(_modules(agent))


def test_pretraining_contrastive_step_lowers_the_contrastive_loss_on_a_fixed_batch() -> None:
    # the rlkit ±3e-3 last layer starts every z near 0 (logits ≈ 0, loss 10·log T), hence the larger lr
    agent = ccm_agent({"algo.pretrain_steps": 100, "algo.net.lr": 3e-3})
    batch = train_batch(agent)
    first = float(agent.update(batch)["loss/contrastive"])
    assert first == pytest.approx(10 * math.log(agent.data_spec.meta_batch), rel=1e-3)
    for _ in range(98):
        agent.update(batch)
    assert float(agent.update(batch)["loss/contrastive"]) < 0.75 * first


# ---- acting ----------------------------------------------------------------------------------------


def _policy_action(policy, obs: np.ndarray, z: torch.Tensor) -> np.ndarray:
    """One seed's policy on obs [E, O] and z [E, Z]."""
    with torch.no_grad():
        return policy(torch.cat([torch.as_tensor(obs), z], -1)[None], deterministic=True).action[0].numpy()


def test_exploration_policy_acts_for_the_first_explore_episodes_then_the_exploitation_policy() -> None:
    agent = ccm_agent({"algo.explore_episodes": 2})
    obs = np.random.default_rng(0).normal(size=(3, 2)).astype(np.float32)
    agent.reset(3, torch.Generator().manual_seed(1))
    np.testing.assert_allclose(
        agent.act(obs, True), _policy_action(agent.explorer.policy, obs, torch.zeros(3, agent.latent_dim))
    )
    agent.observe(obs, agent.act(obs, True), np.ones(3, np.float32), obs + 0.1, np.ones(3, bool))
    z_prev = agent.exploration_z()[0]  # the one seed's [E, Z]
    assert z_prev.abs().sum() > 0  # the running posterior moved with the transition
    np.testing.assert_allclose(agent.act(obs, True), _policy_action(agent.explorer.policy, obs, z_prev))
    agent.end_episode(np.array([0, 1, 2]), infer=False)
    agent.end_episode(np.array([0, 1]), infer=True)  # slots 0, 1 finished two episodes, slot 2 one
    act = agent.act(obs, True)
    np.testing.assert_allclose(act[:2], _policy_action(agent.policy, obs[:2], agent.z[0, :2]), rtol=1e-5)
    z_2 = agent.exploration_z()[0, 2:]
    np.testing.assert_allclose(act[2], _policy_action(agent.explorer.policy, obs[2:], z_2)[0], rtol=1e-5)


def test_each_seed_of_a_batched_agent_explores_and_draws_acting_noise_as_alone() -> None:
    # seed 0's slots finish their exploration episode after step 0, seed 1's keep exploring; at step 2
    # only seed 0 acts (a lone seed 1 is not called then): a seed draws exploration noise only where it
    # explores and acts, so each seed's actions and acting stream are those of its lone run
    cfg = resolve("ccm", "point-robot", budget="smoke", overrides={"algo.explore_episodes": 1})
    spec, e = get_method("ccm"), 2
    obs = np.random.default_rng(0).normal(size=(2 * e, 2)).astype(np.float32)
    acting_at = [{0, 1}, {0, 1}, {0}]  # the seeds with active slots at each step

    def run(seeds: list[int]) -> tuple[list[np.ndarray], list[torch.Tensor]]:
        agent = spec.build_seeds(cfg.algo, 2, 2, seeds, torch.device("cpu"))
        agent.reset(len(seeds) * e, [torch.Generator().manual_seed(10 + s) for s in seeds])
        rows = np.concatenate([np.arange(s * e, (s + 1) * e) for s in seeds])
        acts = []
        for step, acting in enumerate(acting_at):
            active = np.repeat([s in acting for s in seeds], e)
            if not active.any():
                break  # a lone rollout stops when its slots are done
            acts.append(agent.act(obs[rows], False, active))
            agent.observe(obs[rows], acts[-1], np.ones(len(rows), np.float32), obs[rows] + 0.1, active)
            if step == 0 and 0 in seeds:
                agent.end_episode(np.arange(e), infer=True)  # seed 0's slots (the first e) stop exploring
        assert agent.exploring().tolist() == [s != 0 for s in seeds for _ in range(e)]
        return acts, [g.get_state() for g in agent._act_rngs]

    together, together_rngs = run([0, 1])
    for k in (0, 1):
        alone, alone_rngs = run([k])
        for step, a in enumerate(alone):
            np.testing.assert_allclose(together[step][k * e : (k + 1) * e], a, atol=1e-5)
        assert torch.equal(together_rngs[k], alone_rngs[0])


def test_harness_posterior_conditioning_switches_a_slot_to_the_exploitation_policy() -> None:
    agent = ccm_agent({"algo.explore_episodes": 5})
    agent.reset(2, torch.Generator().manual_seed(1))
    agent.condition(np.array([1]), random_transitions(1, 4, 2, 2))
    assert agent.exploring().tolist() == [True, False]


@pytest.mark.parametrize("bottleneck", [False, True])
def test_running_exploration_latent_is_the_posterior_mean_of_the_online_context(bottleneck: bool) -> None:
    agent = ccm_agent({"algo.encoder.information_bottleneck": bottleneck})
    agent.reset(2, torch.Generator().manual_seed(1))
    rng = np.random.default_rng(0)
    for _ in range(4):
        obs, act, nxt = (rng.normal(size=(2, 2)).astype(np.float32) for _ in range(3))
        agent.observe(obs, act, rng.normal(size=2).astype(np.float32), nxt, np.array([True, False]))
    with torch.no_grad():
        want = agent.encoder.infer(torch.as_tensor(np.stack(agent._context[0]))[None, None]).mean[0, 0]
    torch.testing.assert_close(agent.exploration_z()[0, 0], want, rtol=1e-4, atol=1e-6)
    assert agent.exploration_z()[0, 1].abs().sum() == 0  # slot 1 saw nothing: the prior mean


# ---- config and checkpoints ------------------------------------------------------------------------


def test_defaults_follow_the_official_code_and_ask_for_two_context_draws() -> None:
    cfg = CCMConfig()
    assert (cfg.encoder.latent_dim, cfg.encoder.hidden, cfg.net.hidden) == (7, (400, 400, 400), (300, 300))
    assert not cfg.encoder.information_bottleneck and cfg.encoder.use_next_obs and cfg.sac.reward_scale == 10.0
    assert cfg.contrastive_weight == 10.0 and cfg.pretrain_steps == 80_000
    assert ccm_agent().data_spec.num_context_draws == 2
    assert resolve("ccm", "half-cheetah-dir", budget="paper").algo.encoder.hidden == (400, 400, 400)


@pytest.mark.parametrize(
    "bad",
    [
        {"contrastive_weight": -1.0},
        {"key_encoder_tau": 0.0},
        {"key_encoder_tau": 1.5},
        {"pretrain_steps": -1},
        {"explore_episodes": -1},
        {"intrinsic_weight": -0.5},
    ],
)
def test_invalid_config_values_are_refused(bad: dict) -> None:
    with pytest.raises(ValueError):
        CCMConfig(**bad)


def test_state_dict_round_trip_keeps_the_phase_the_explorer_and_the_key_encoder() -> None:
    agent = ccm_agent({"algo.pretrain_steps": 1})
    agent.update(train_batch(agent))
    agent.update(train_batch(agent, seed=3))
    clone = ccm_agent({"algo.pretrain_steps": 1})
    clone.load_state_dict(copy.deepcopy(agent.state_dict()))  # optimiser states are live references
    assert clone.num_updates == 2
    for n, m in _modules(agent).items():
        for a, b in zip(m.parameters(), _modules(clone)[n].parameters(), strict=True):
            assert torch.equal(a, b), n
    assert "encoder" not in clone.explorer.networks()
    stats = [{k: float(v) for k, v in a.update(train_batch(a, seed=9)).items()} for a in (agent, clone)]
    assert stats[0] == stats[1]


def test_sac_v2_temperature_is_tuned_separately_for_both_agents_when_the_budget_asks_for_it() -> None:
    agent = ccm_agent({"algo.sac.learn_temperature": True})
    temps = (agent.temperature, agent.explorer.temperature)
    assert temps[0] is not temps[1]
    before = [t.log_alpha.detach().clone() for t in temps]
    stats = agent.update(train_batch(agent))
    assert all(not torch.equal(b, t.log_alpha.detach()) for b, t in zip(before, temps))
    assert {"alpha", "explore/alpha"} <= stats.keys()


# ---- the device contract (docs/device.md) ----------------------------------------------------------


@pytest.mark.parametrize("bottleneck", [False, True])
def test_pretraining_and_rl_updates_read_nothing_back_to_the_host(bottleneck: bool) -> None:
    agent = ccm_agent({"algo.pretrain_steps": 1, "algo.encoder.information_bottleneck": bottleneck})
    assert assert_update_reads_nothing_back(agent, train_batch(agent))["phase/pretrain"] == 1.0
    stats = assert_update_reads_nothing_back(agent, train_batch(agent, seed=3))
    assert stats["phase/pretrain"] == 0.0 and {"loss/contrastive", "explore/loss/q"} <= stats.keys()


def test_pretraining_and_rl_updates_create_every_tensor_on_the_agents_device() -> None:
    agent = ccm_agent({"algo.pretrain_steps": 1})
    assert_update_names_every_device(agent, train_batch(agent))  # pre-training
    assert_update_names_every_device(agent, train_batch(agent, seed=3))  # RL, with the intrinsic reward


def test_acting_creates_every_tensor_on_the_agents_device() -> None:
    agent = ccm_agent({"algo.explore_episodes": 1})
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(2, 2)).astype(np.float32)
    with default_device_meta():
        agent.reset(2, torch.Generator().manual_seed(1))
        for _ in range(2):
            act = agent.act(obs, False)
            agent.observe(obs, act, np.ones(2, np.float32), obs + 0.1, np.array([True, False]))
        agent.end_episode(np.array([0]), infer=True)
        act = agent.act(obs, False)  # slot 0 exploits, slot 1 still explores
    assert isinstance(act, np.ndarray) and act.shape == (2, 2) and np.isfinite(act).all()
    assert agent.exploration_z().device == agent.device


def test_the_contrastive_score_and_the_explorer_are_moved_to_the_agents_device(monkeypatch: pytest.MonkeyPatch) -> None:
    assert_networks_placed_on_the_device(ccm_agent, monkeypatch)


@pytest.mark.parametrize("pretrain_steps", [0, 1])
def test_bf16_update_is_finite_close_to_fp32_and_keeps_fp32_weights(pretrain_steps: int) -> None:
    def build():
        return ccm_agent({"algo.pretrain_steps": pretrain_steps})

    assert_bf16_update_close_to_fp32(build, train_batch(build()))


def test_the_intrinsic_reward_is_computed_in_fp32_under_bf16_autocast() -> None:
    # bf16 rounds CE(z_prev) − CE(z_new), a difference of two nearly equal numbers, to 0
    agent = ccm_agent()
    batch = train_batch(agent)
    keys = agent.keys(batch)
    state = agent.generators[0].get_state()
    fp32 = agent.intrinsic_reward(batch, keys)
    agent.generators[0].set_state(state)  # the same prefix lengths
    with autocast(torch.device("cpu"), "bf16"):
        bf16 = agent.intrinsic_reward(batch, keys)
    assert fp32.r_int.abs().max() > 0
    for a, b in ((bf16.r_int, fp32.r_int), (bf16.z_prev, fp32.z_prev), (bf16.z_new, fp32.z_new)):
        assert a.dtype == torch.float32 and torch.equal(a, b)
