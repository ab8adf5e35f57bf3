"""The paper budget follows each reference's own configs: per-method citation tables
(docs and code agree with the resolved config), per-method schedules, `--dry-run`, the walker's dt,
Meta-World's reward version, variBAD's KL reduction, PPO learning-rate annealing, CCM's InfoNCE phase.
"""

from __future__ import annotations

from pathlib import Path

import metaworld
import numpy as np
import pytest
import torch

from harness.cli import main
from harness.config.budgets import ENV_GROUPS, env_group, paper_table, paper_values
from harness.config.registry import get_method
from harness.config.run_config import resolve
from harness.suites import SuiteOptions, make_suite, suite_kind
from harness.suites.mujoco import FAMILIES
from metacard.core.config import flatten
from tests.helpers import ccm_agent, train_batch

ROOT = Path(__file__).resolve().parents[1]
DOCUMENTED = ("pearl", "sfc", "ccm", "rl2", "varibad")
"""Methods whose docs/methods/<name>.md carries the paper-budget tables."""
TABLE_ENVS = ("door-close", "half-cheetah-dir", "ant-goal", "walker-rand-params")
"""One env per documented group (ML1 and the three MuJoCo tables)."""


def _fmt(value: object) -> str:
    return "None" if value is None else str(value)


def _doc_rows(method: str, env: str) -> dict[str, str]:
    """``key -> ours`` parsed from the table of ``env``'s group in docs/methods/<method>.md."""
    text = (ROOT / "docs" / "methods" / f"{method}.md").read_text()
    head = f"Paper budget on {', '.join(ENV_GROUPS[env_group(env)])}:"
    assert head in text, f"docs/methods/{method}.md has no table headed {head!r}"
    rows: dict[str, str] = {}
    for line in text.split(head, 1)[1].split("\n\n", 2)[1].splitlines()[2:]:
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        rows[cells[0].strip("`")] = cells[-1]
    return rows


@pytest.mark.parametrize("method", DOCUMENTED)
@pytest.mark.parametrize("env", ("door-close", "walker-rand-params"))
def test_paper_budget_config_equals_the_docs_citation_table(method: str, env: str) -> None:
    cfg = flatten(resolve(method, env, budget="paper"))
    documented = _doc_rows(method, env)
    assert documented, (method, env)
    assert {k: _fmt(cfg[k]) for k in documented} == documented
    family = get_method(method).family
    rows = paper_values(method, family, suite_kind(env), env, 150 if env == "door-close" else 200)
    assert set(documented) == {r.key for r in rows}  # no code row is missing from the docs, nor the reverse


@pytest.mark.parametrize("method", DOCUMENTED)
def test_every_documented_table_is_the_rendered_one(method: str) -> None:
    text = (ROOT / "docs" / "methods" / f"{method}.md").read_text()
    family = get_method(method).family
    for env in TABLE_ENVS:
        assert paper_table(method, family, env, 150 if env == "door-close" else 200) in text, (method, env)


def test_metacard_takes_pearls_paper_values_everywhere() -> None:
    for env in ("door-close", "ant-goal", "point-robot"):
        pearl = flatten(resolve("pearl", env, budget="paper"))
        metacard = flatten(resolve("metacard", env, budget="paper"))
        for r in paper_values("pearl", "off-policy", suite_kind(env), env, resolve("pearl", env).horizon):
            assert metacard[r.key] == pearl[r.key] == r.value, (env, r.key)


def test_on_policy_schedules_are_per_method() -> None:
    def passes(method: str, env: str) -> tuple[int, int]:
        s = resolve(method, env, budget="paper").schedule
        return s.num_epochs, s.num_minibatches

    assert passes("rl2", "half-cheetah-dir") == (2, 4) and passes("varibad", "half-cheetah-dir") == (16, 4)
    assert passes("rl2", "walker-rand-params") == (2, 1) and passes("varibad", "walker-rand-params") == (2, 2)
    assert passes("rl2", "ant-goal") == passes("varibad", "ant-goal") == (2, 1)
    assert passes("rl2", "door-close") == (10, 1)
    ant = resolve("varibad", "ant-goal", budget="paper")
    assert ant.algo.ppo.lr_anneal_updates == ant.schedule.num_iterations == 10_417
    algo = ant.algo
    assert (algo.latent_dim, algo.num_vae_updates, algo.tbptt_steps, algo.ppo.clip) == (10, 5, None, 0.05)
    walker = resolve("varibad", "walker-rand-params", budget="paper").algo
    assert (walker.decode_reward, walker.decode_state, walker.kl_weight) == (False, True, 1.0)
    dir_mass = resolve("varibad", "half-cheetah-dir-mass", budget="paper").algo
    assert dir_mass.decode_reward and dir_mass.decode_state  # rewards change too: keep the reward decoder


def test_ml1_paper_budget_is_metacures_setup() -> None:
    cfg = resolve("pearl", "door-close", budget="paper")
    # MetaCURE's success gate, on the v2 reward (its v1 pays <= 0 on v3 success steps: docs/environments.md)
    assert (cfg.suite.ml1_reward, cfg.suite.ml1_reward_version, cfg.horizon) == ("sparse", "v2", 150)
    assert cfg.algo.sac.reward_scale == 5.0 and cfg.algo.data.context_size == 512
    s = cfg.schedule
    assert (s.num_initial_steps, s.num_steps_prior, s.num_steps_posterior, s.num_extra_rl_steps_posterior) == (
        600,
        600,
        600,
        600,
    )
    assert s.total_env_steps(50, 150) == 45_030_000 and s.total_grad_steps() == 20_000_000
    rl2 = resolve("rl2", "door-close", budget="paper")
    assert rl2.schedule.total_env_steps(50, 150) >= 45_030_000  # "all models trained with equal time steps"
    small = resolve("pearl", "door-close", budget="small")
    assert (small.suite.ml1_reward, small.suite.ml1_reward_version) == ("dense", "v2")


@pytest.mark.parametrize("method", ["pearl", "metacard", "sfc", "ccm", "sac", "oracle"])
def test_the_toys_take_their_own_small_sizes_and_only_at_small(method: str) -> None:
    def sizes(env: str, budget: str) -> tuple[object, ...]:
        a = resolve(method, env, budget=budget).algo
        return a.net.hidden, a.encoder.hidden, a.data.meta_batch, a.data.batch_size, a.net.lr

    toy = ((64, 64), (64, 64), 8, 64, 1e-3)  # harness.config.budgets.TOY_SMALL_SIZES
    assert sizes("point-robot", "small") == sizes("point-robot-wind", "small") == toy
    assert sizes("door-close", "small") == ((256, 256), (128, 128), 8, 32, 3e-4)
    assert sizes("point-robot", "smoke") == ((32, 32), (32, 32), 4, 32, 3e-4)
    assert resolve(method, "point-robot", budget="small").algo.sac.reward_scale == 10.0


def test_paper_protocol_repeats_follow_the_references() -> None:
    trials = {e: resolve("rl2", e, budget="paper").protocol.num_trials for e in TABLE_ENVS}
    assert trials == {"door-close": 1, "half-cheetah-dir": 4, "ant-goal": 1, "walker-rand-params": 2}
    assert resolve("ccm", "half-cheetah-dir", budget="paper").protocol.num_trials == 4
    assert resolve("pearl", "half-cheetah-dir", budget="small").protocol.num_trials == 1


@pytest.mark.parametrize(("method", "passes"), [("rl2", "2 epochs x 4 minibatches"), ("varibad", "16 epochs x 4")])
def test_dry_run_prints_the_config_and_the_totals_and_trains_nothing(
    method: str, passes: str, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    args = ["run", "--method", method, "--env", "half-cheetah-dir", "--budget", "paper", "--dry-run"]
    assert main([*args, "--checkpoint-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert passes in out and "total env steps: 100,003,200" in out and '"num_tasks": 16' in out
    assert not list(tmp_path.iterdir())  # nothing trained, nothing checkpointed
    assert main([*args, "--set", "schedule.num_epochs=0"]) == 2
    assert "num_epochs must be >= 1" in capsys.readouterr().err


def test_each_mujoco_family_runs_at_its_references_dt() -> None:
    expected = {"CheetahEnv": 0.05, "AntGoalEnv": 0.05, "WalkerEnv": 0.016}  # walker: rand_param_envs 0.004 × 4
    for name, family in FAMILIES.items():
        env = family.env_cls()
        assert env.dt == pytest.approx(expected[family.env_cls.__name__]), name
        env.close()


def test_ml1_reward_version_reaches_the_env_and_sparse_gates_it() -> None:
    actions = np.random.default_rng(0).uniform(-1, 1, (20, 4))

    def rewards(options: SuiteOptions) -> list[float]:
        suite = make_suite("door-close", 0, options)
        env = suite.make_env()
        env.set_task(suite.train_tasks[0])
        env.reset(0)
        return [env.step(a).reward for a in actions]

    v1, v2 = rewards(SuiteOptions(ml1_reward_version="v1")), rewards(SuiteOptions())
    ml1 = metaworld.ML1("door-close-v3", seed=0)
    raw = ml1.train_classes["door-close-v3"](reward_function_version="v1")
    raw.set_task(ml1.train_tasks[0])
    raw.seed(0)
    raw.reset()
    assert v1 == pytest.approx([float(raw.step(a)[1]) for a in actions])
    assert v1 != pytest.approx(v2) and max(v1) < 0 < min(v2)  # v1 door-close is a negative distance
    assert rewards(SuiteOptions(ml1_reward="sparse", ml1_reward_version="v1")) == [0.0] * 20  # no success yet


def test_varibad_kl_sum_is_the_trial_count_times_the_mean() -> None:
    cfg = resolve("varibad", "point-robot", budget="smoke", overrides={"algo.subsample_elbos": None})
    agent = get_method("varibad").build(cfg.algo, 2, 2, torch.Generator().manual_seed(0))
    trials = _trials(n=3)
    mean = agent.vae_losses(trials).kl
    agent.cfg = resolve("varibad", "point-robot", budget="smoke", overrides={"algo.kl_reduction": "sum"}).algo
    agent.cfg = type(agent.cfg)(**{**agent.cfg.__dict__, "subsample_elbos": None})
    assert agent.vae_losses(trials).kl.item() == pytest.approx(3 * mean.item(), rel=1e-5)


def _trials(n: int):
    from metacard.core.protocols import TrialBatch

    g = torch.Generator().manual_seed(1)
    length = 6
    r = lambda *s: torch.randn(1, *s, generator=g)  # noqa: E731  (one seed)
    end = torch.zeros(1, n, length)
    end[:, :, 2] = end[:, :, -1] = 1.0
    return TrialBatch(
        obs=r(n, length, 2),
        act=r(n, length, 2),
        raw_act=r(n, length, 2),
        rew=r(n, length),
        next_obs=r(n, length, 2),
        terminated=torch.zeros(1, n, length),
        episode_end=end,
        mask=torch.ones(1, n, length),
    )


@pytest.mark.parametrize("method", ("rl2", "varibad"))
def test_ppo_learning_rate_anneals_linearly_per_update(method: str) -> None:
    cfg = resolve(method, "point-robot", budget="smoke", overrides={"algo.ppo.lr_anneal_updates": 4})
    agent = get_method(method).build(cfg.algo, 2, 2, torch.Generator().manual_seed(0))
    lrs = [agent.learn(_trials(n=2), 1, 1)["lr"] for _ in range(5)]
    assert lrs == pytest.approx([cfg.algo.ppo.lr * f for f in (1.0, 0.75, 0.5, 0.25, 0.0)])
    optimizer = agent.optimizer if method == "rl2" else agent.policy_optimizer
    assert optimizer.param_groups[0]["lr"] == 0.0
    assert agent.state_dict()["num_ppo_updates"] == 5


@pytest.mark.parametrize(("mode", "w_moves"), [("always", True), ("pretrain-only", False)])
def test_ccm_infonce_trains_w_after_pretraining_only_when_always(mode: str, w_moves: bool) -> None:
    agent = ccm_agent({"algo.pretrain_steps": 1, "algo.contrastive_updates": mode})
    agent.update(train_batch(agent, seed=0))  # pre-training: InfoNCE steps W in both modes
    w, enc = agent.score.weight.detach().clone(), [p.detach().clone() for p in agent.encoder.parameters()]
    stats = agent.update(train_batch(agent, seed=1))
    assert stats["phase/pretrain"] == 0.0 and np.isfinite(float(stats["loss/contrastive"]))
    assert (not torch.equal(w, agent.score.weight)) == w_moves
    assert any(not torch.equal(a, b) for a, b in zip(enc, agent.encoder.parameters()))  # the Q loss still trains it
