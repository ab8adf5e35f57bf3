"""Compute budgets: ``smoke`` (seconds; CI and demos), ``small`` (tens of CPU minutes, real
learning on easy tasks) and ``paper`` (the reference configs' sizes and sample counts; GPU or cluster).

The one home of every budget's tables, for both method families: suite options, meta-test
protocols, schedules, and the per-(method, suite, env) hyperparameters of the paper budget.
Network widths below the paper budget come from each method's ``MethodSpec.budget_overrides``
(the paper budget keeps the method's defaults). Only ``paper`` is meant to reproduce published
numbers; the other budgets shrink sample counts and widths, never the method (docs/budgets.md).

Paper-budget values are rows (`PaperValue`) keyed by the run config's dotted names, each with
the file it came from; docs/methods/<method>.md prints the same rows (`paper_table`), and
tests/test_paper_budget.py checks that the docs, these rows and the resolved configs agree.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from harness.catalog import BUDGETS, unknown
from harness.config.protocol import ProtocolConfig
from harness.config.schedule import OffPolicySchedule, OnPolicySchedule
from harness.suites import ML1_TASKS, TOY_ENVS, SuiteOptions, task_changes
from metacard.core.config import with_overrides

Budget = Literal["smoke", "small", "paper"]
SuiteKind = Literal["metaworld-ml1", "mujoco", "toy"]
Family = Literal["off-policy", "on-policy"]
SMALL_GRAD_STEPS = 100_000
"""Gradient steps (and, at UTD 1, env steps) of a small ML1 or MuJoCo run."""


def check_budget(budget: str) -> None:
    if budget not in BUDGETS:
        raise ValueError(unknown("budget", budget, BUDGETS))


# ---- the paper budget's rows -----------------------------------------------------------------


@dataclass(frozen=True)
class PaperValue:
    """One paper-budget value: the run-config key, our value, the reference's and its source."""

    key: str
    """Dotted key of `harness.config.run_config.RunConfig` (``algo.ppo.clip``, ``schedule.num_epochs``, ...)."""
    value: Any
    """What the paper budget resolves to."""
    source: str
    """The reference file (repo@commit:path) the value comes from, or why it is ours."""
    reference: Any = None
    """The reference's value where ours differs (a documented deviation); None: the same as ``value``."""


OYSTER = "oyster@44e20fd:configs"
METACURE = "MetaCURE-Public@f00949e:configs"
CCM = "self-supervised-rl@ece9562:RL_with_Environment_Representation/ccm"
VARIBAD = "varibad@57e1795:config/mujoco"
GARAGE = "garage@2d594803:src/garage/examples/tf/rl2_ppo_metaworld_ml1_push.py"

ENV_GROUPS: dict[str, tuple[str, ...]] = {
    "ml1": ML1_TASKS,
    "half-cheetah-dir": ("half-cheetah-dir",),
    "ant-goal": ("ant-goal",),
    # the mass/damping cheetahs have no reference config: they take walker's, the reference
    # configs' only dynamics-changing MuJoCo family (ours, docs/environments.md)
    "walker": ("walker-rand-params", "half-cheetah-mass", "half-cheetah-dir-mass", "half-cheetah-dir-damp"),
    "toy": TOY_ENVS,
}
"""Envs that share one paper-budget table."""


def env_group(env: str) -> str:
    for group, envs in ENV_GROUPS.items():
        if env in envs:
            return group
    raise ValueError(f"unknown env {env!r}")


def _suite_and_protocol_rows(group: str) -> list[PaperValue]:
    """Rows every method shares: the suite's reward and the meta-test repeats (one protocol per env)."""
    if group == "ml1":
        return [
            PaperValue("suite.ml1_reward", "sparse", f"{METACURE}/metaworld-reach-pearl.json metaworld_sparse=1"),
            # MetaCURE ran the July-2020 Meta-World's v1 reward functions; on v3 envs they pay ≤ 0 on the scripted
            # experts' success steps of 7 of the 10 ML1 tasks, so the gate keeps v2's, > 0 on all 10
            PaperValue(
                "suite.ml1_reward_version",
                "v2",
                "ours: MetaCURE-Public@f00949e:launch_experiment_pearl.py ran v1, ≤ 0 on v3 success steps"
                " (docs/environments.md)",
                reference="v1",
            ),
            PaperValue("protocol.num_trials", 1, f"{METACURE}/metaworld-reach-pearl.json num_evals"),
        ]
    trials = {"half-cheetah-dir": ("cheetah-dir.json", 4), "ant-goal": ("ant-goal.json", 1)}
    trials.update(walker=("walker-rand-params.json", 2), toy=("point-robot.json (default.py num_evals)", 2))
    name, n = trials[group]
    return [PaperValue("protocol.num_trials", n, f"{OYSTER}/{name} num_evals")]


def _pearl_rows(group: str) -> list[PaperValue]:
    """PEARL's per-env JSONs (oyster) and, on ML1, MetaCURE's PEARL config; SFC and MetaCARD take them too."""
    s = "schedule."
    if group == "ml1":
        j, d = f"{METACURE}/metaworld-reach-pearl.json", f"{METACURE}/default.py"
        return [
            PaperValue(s + "num_iterations", 5000, d),
            PaperValue(s + "num_initial_steps", 600, j),
            PaperValue(s + "num_tasks_sample", 5, d),
            PaperValue(s + "num_steps_prior", 600, j),
            PaperValue(s + "num_steps_posterior", 600, j),
            PaperValue(s + "num_extra_rl_steps_posterior", 600, j),
            PaperValue(s + "num_train_steps_per_itr", 4000, j),
            PaperValue("algo.data.meta_batch", 16, d),
            PaperValue("algo.data.context_size", 512, j + " embedding_batch_size"),
            PaperValue("algo.sac.reward_scale", 5.0, d),
            PaperValue("algo.encoder.kl_weight", 0.1, j + " kl_lambda"),
        ]
    if group == "toy":
        j = f"{OYSTER}/point-robot.json"
        return [
            PaperValue(s + "num_initial_steps", 200, j),
            PaperValue(s + "num_steps_prior", 200, j),
            PaperValue(s + "num_extra_rl_steps_posterior", 200, j),
            PaperValue(s + "num_train_steps_per_itr", 1000, j),
            PaperValue("algo.sac.reward_scale", 100.0, j),
            PaperValue("algo.data.context_size", 64, f"{OYSTER}/default.py embedding_batch_size"),
        ]
    j = (
        f"{OYSTER}/"
        + {"half-cheetah-dir": "cheetah-dir", "ant-goal": "ant-goal", "walker": "walker-rand-params"}[group]
    )
    j += ".json"
    prior, extra, grad, meta_batch, context = {
        "half-cheetah-dir": (1000, 1000, 2000, 4, 256),
        "ant-goal": (400, 600, 4000, 10, 256),
        "walker": (400, 600, 4000, 10, 100),
    }[group]
    rows = [
        PaperValue(s + "num_iterations", 500, f"{OYSTER}/default.py"),
        PaperValue(s + "num_initial_steps", 2000, j),
        PaperValue(s + "num_steps_prior", prior, j),
        PaperValue(s + "num_extra_rl_steps_posterior", extra, j),
        PaperValue(s + "num_train_steps_per_itr", grad, j if grad == 4000 else f"{OYSTER}/default.py"),
        PaperValue("algo.data.meta_batch", meta_batch, j),
        PaperValue("algo.data.context_size", context, j + " embedding_batch_size"),
    ]
    if group == "ant-goal":
        rows.append(PaperValue("algo.encoder.kl_weight", 1.0, j + " kl_lambda"))
    if group == "walker":
        rows.append(PaperValue("algo.encoder.use_next_obs", True, j + " use_next_obs_in_context"))
    return rows


def _ccm_rows(group: str) -> list[PaperValue]:
    """CCM's released configs (ccm/configs/*.json over ccm/configs/default.py)."""
    if group == "toy":  # CCM's point robot is a sparse 40-step variant; the dense toy takes PEARL's
        return _pearl_rows(group)
    s, d = "schedule.", f"{CCM}/configs/default.py"
    j = (
        f"{CCM}/configs/"
        + {
            "ml1": "ml1.json",
            "half-cheetah-dir": "cheetah-dir.json",
            "ant-goal": "ant-goal.json",
            "walker": "walker_rand_params.json",
        }[group]
    )
    rows = [
        PaperValue(s + "num_tasks_sample", 10, d),
        PaperValue(s + "replay_capacity", 100_000, f"{CCM}/rlkit/core/rl_algorithm.py replay_buffer_size"),
        PaperValue("algo.sac.reward_scale", 10.0, d),
        PaperValue("algo.encoder.information_bottleneck", False, d),
        PaperValue("algo.pretrain_steps", 80_000, f"{CCM}/rlkit/core/rl_algorithm.py num_pretrain_steps_per_itr"),
        # the released _take_step zeroes the encoder's InfoNCE gradient before any optimiser step
        PaperValue("algo.contrastive_updates", "pretrain-only", f"{CCM}/rlkit/torch/sac/sac.py _take_step"),
    ]
    if group == "half-cheetah-dir":  # the JSON's step counts are debug-sized (2 gradient steps): default.py's
        return rows + [
            PaperValue(s + "num_iterations", 500, d),
            PaperValue(s + "num_initial_steps", 2000, d),
            PaperValue(s + "num_steps_prior", 400, d),
            PaperValue(s + "num_extra_rl_steps_posterior", 400, d),
            PaperValue(s + "num_train_steps_per_itr", 2000, d),
            PaperValue("algo.data.meta_batch", 8, j),
            PaperValue("algo.data.context_size", 100, j + " embedding_batch_size"),
        ]
    iterations, meta_batch, prior, extra, context = {
        "ml1": (500, 16, 400, 600, 100),
        "ant-goal": (1000, 20, 800, 1200, 256),
        "walker": (500, 10, 400, 600, 100),
    }[group]
    rows += [
        PaperValue(s + "num_iterations", iterations, j if iterations == 1000 else d),
        PaperValue(s + "num_initial_steps", 2000, j),
        PaperValue(s + "num_steps_prior", prior, j),
        PaperValue(s + "num_steps_posterior", 0, j),
        PaperValue(s + "num_extra_rl_steps_posterior", extra, j),
        PaperValue(s + "num_train_steps_per_itr", 4000, j),
        PaperValue("algo.data.meta_batch", meta_batch, j),
        PaperValue("algo.data.context_size", context, j + " embedding_batch_size"),
    ]
    if group == "ml1":  # ml1.json scores 2 repeats; Table 1 uses one protocol for every method (MetaCURE's)
        rows.append(PaperValue("protocol.num_trials", 1, f"{CCM}/configs/ml1.json num_evals", reference=2))
    return rows


MUJOCO_FRAMES = 100_000_000
"""Env steps of a paper-budget on-policy MuJoCo run (variBAD's and its RL²'s ``num_frames``)."""
TOY_FRAMES = 2_000_000
"""Env steps of a paper-budget on-policy toy run (ours)."""


def ml1_paper_env_steps() -> int:
    """Env steps of MetaCURE's PEARL schedule on ML1: 50 train goals × 600 + 5000 iterations × 5 × 1800.

    MetaCARD trains "all models with equal time steps", so the on-policy methods get the same count.
    """
    return 50 * 600 + 5000 * 5 * (600 + 600 + 600)


def _onpolicy_common(method: str, group: str, episodes: int, horizon: int) -> list[PaperValue]:
    s, f = "schedule.", f"{VARIBAD}/args_*_{method}.py"
    if group == "ml1":
        num_tasks, tasks_src = 10, GARAGE + " meta_batch_size"  # variBAD has no Meta-World config
        frames, frames_src = ml1_paper_env_steps(), "MetaCURE PEARL's env steps (ml1_paper_env_steps)"
        ref_episodes, episodes_src = 10, GARAGE + " episode_per_task"
    elif group == "toy":
        num_tasks, tasks_src, frames, frames_src = 16, "ours", TOY_FRAMES, "ours"
        ref_episodes, episodes_src = episodes, "the protocol's episodes (ours)"
    else:
        num_tasks, tasks_src, frames, frames_src = 16, f + " num_processes", MUJOCO_FRAMES, f + " num_frames"
        ref_episodes, episodes_src = 2, f + " max_rollouts_per_task"
    return [
        PaperValue(s + "num_tasks", num_tasks, tasks_src),
        # trials follow the protocol (exploration + scored episodes), so the policy trains on what is scored
        PaperValue(
            s + "episodes_per_trial", episodes, episodes_src, None if ref_episodes == episodes else ref_episodes
        ),
        # the reference's frames at our frames per iteration (its own iterations are shorter rollouts)
        PaperValue(
            s + "num_iterations",
            math.ceil(frames / (num_tasks * episodes * horizon)),
            frames_src + " / frames per iteration",
            reference=f"{frames:,} frames",
        ),
        PaperValue(s + "eval_every", 25, f + " eval_interval" if group not in ("ml1", "toy") else "ours"),
    ]


def _rl2_rows(group: str, episodes: int, horizon: int) -> list[PaperValue]:
    """variBAD-repository RL² configs (MuJoCo), garage's RL²-PPO Meta-World example (ML1)."""
    rows = _onpolicy_common("rl2", group, episodes, horizon)
    s, p = "schedule.", "algo.ppo."
    if group == "ml1":
        g = GARAGE
        return rows + [
            PaperValue(s + "num_epochs", 10, g + " max_optimization_epochs"),
            # garage's minibatch is 32 trials, more than the 10 of an iteration: one minibatch
            PaperValue(s + "num_minibatches", 1, g + " batch_size=32"),
            PaperValue(p + "discount", 0.99, g),
            PaperValue(p + "gae_lambda", 0.95, g),
            PaperValue(p + "clip", 0.2, g + " lr_clip_range"),
            PaperValue(p + "lr", 1e-3, "garage@2d594803:src/garage/tf/optimizers/first_order_optimizer.py"),
            PaperValue(p + "entropy_coef", 0.02, g + " policy_ent_coeff"),
            PaperValue(p + "normalize_advantages", False, g + " center_adv=False"),
            PaperValue(p + "normalize_rewards", False, g + " (no reward normaliser)"),
            PaperValue("algo.normalize_obs", False, g + " (no observation normaliser)"),
            PaperValue("algo.hidden_size", 64, g + " GaussianGRUPolicy hidden_dim"),
        ]
    if group == "toy":
        return rows + [PaperValue(s + "num_epochs", 2, "ours"), PaperValue(s + "num_minibatches", 4, "ours")]
    f = f"{VARIBAD}/args_" + {"half-cheetah-dir": "cheetah_dir", "ant-goal": "ant_goal", "walker": "walker"}[group]
    f += "_rl2.py"
    epochs, minibatches, clip, lr = {
        "half-cheetah-dir": (2, 4, 0.1, 7e-4),
        "ant-goal": (2, 1, 0.05, 3e-4),
        "walker": (2, 1, 0.05, 7e-4),
    }[group]
    rows += [
        PaperValue(s + "num_epochs", epochs, f + " ppo_num_epochs"),
        PaperValue(s + "num_minibatches", minibatches, f + " ppo_num_minibatch"),
        PaperValue(p + "clip", clip, f + " ppo_clip_param"),
        PaperValue(p + "lr", lr, f + " lr_policy"),
        # the reference's GRU reads raw states (norm_state_for_policy only scales the policy's own state input)
        PaperValue("algo.normalize_obs", False, f + " norm_state_for_policy"),
    ]
    if group == "ant-goal":
        rows.append(PaperValue(p + "lr_anneal_updates", _iterations(rows), f + " policy_anneal_lr"))
    return rows


def _varibad_rows(env: str, group: str, episodes: int, horizon: int) -> list[PaperValue]:
    """variBAD's per-env configs (config/mujoco/args_*_varibad.py); ML1 and the toy take cheetah-dir's."""
    rows = _onpolicy_common("varibad", group, episodes, horizon)
    s, p, a = "schedule.", "algo.ppo.", "algo."
    name = {"ant-goal": "ant_goal", "walker": "walker"}.get(group, "cheetah_dir")
    f = f"{VARIBAD}/args_{name}_varibad.py"
    kl = PaperValue(a + "kl_reduction", "sum", "varibad@57e1795:vae.py compute_loss (kl_loss.sum(dim=0))")
    if group == "toy":
        return rows + [PaperValue(s + "num_epochs", 2, "ours"), PaperValue(s + "num_minibatches", 4, "ours"), kl]
    if group in ("ml1", "half-cheetah-dir"):
        note = "" if group == "half-cheetah-dir" else " (no ML1 config)"
        return rows + [
            PaperValue(s + "num_epochs", 16, f + " ppo_num_epochs" + note),
            PaperValue(s + "num_minibatches", 4, f + " ppo_num_minibatch" + note),
            PaperValue(p + "clip", 0.1, f + " ppo_clip_param"),
            PaperValue(p + "lr", 7e-4, f + " lr_policy"),
            PaperValue(a + "latent_dim", 5, f),
            kl,
        ]
    if group == "ant-goal":
        rows += [
            PaperValue(s + "num_epochs", 2, f + " ppo_num_epochs"),
            PaperValue(s + "num_minibatches", 1, f + " ppo_num_minibatch"),
            PaperValue(p + "clip", 0.05, f + " ppo_clip_param"),
            PaperValue(p + "lr", 1e-3, f + " lr_policy"),
            PaperValue(a + "latent_dim", 10, f),
            PaperValue(a + "num_vae_updates", 5, f),
            PaperValue(a + "tbptt_steps", None, f + " tbptt_stepsize"),
            PaperValue(a + "subsample_elbos", None, f + " vae_subsample_elbos"),
            PaperValue(a + "subsample_decodes", None, f + " vae_subsample_decodes"),
            PaperValue(a + "normalize_latent", False, f + " norm_latent_for_policy"),
            kl,
        ]
        return rows + [PaperValue(p + "lr_anneal_updates", _iterations(rows), f + " policy_anneal_lr")]
    rows += [
        PaperValue(s + "num_epochs", 2, f + " ppo_num_epochs"),
        PaperValue(s + "num_minibatches", 2, f + " ppo_num_minibatch"),
        PaperValue(p + "clip", 0.05, f + " ppo_clip_param"),
        PaperValue(a + "latent_dim", 10, f),
        PaperValue(a + "kl_weight", 1.0, f),
        PaperValue(a + "action_embed", 32, f + " action_embedding_size"),
        PaperValue(a + "reward_embed", 32, f + " reward_embedding_size"),
        PaperValue(a + "state_decoder_hidden", (256, 128), f + " state_decoder_layers"),
        PaperValue(a + "decode_state", True, f),
        kl,
    ]
    if task_changes(env) == "dynamics":  # walker decodes states only; where rewards change too, keep r
        rows.append(PaperValue(a + "decode_reward", False, f))
    return rows


def _iterations(rows: list[PaperValue]) -> int:
    return next(r.value for r in rows if r.key == "schedule.num_iterations")


def paper_values(method: str, family: str, kind: SuiteKind, env: str, horizon: int) -> tuple[PaperValue, ...]:
    """Every paper-budget value of ``method`` on ``env``, with its source (the docs' citation table)."""
    group = env_group(env)
    rows = _suite_and_protocol_rows(group)
    if family == "on-policy":
        episodes = _protocol_base(kind).episodes_per_trial
        rows += _rl2_rows(group, episodes, horizon) if method == "rl2" else _varibad_rows(env, group, episodes, horizon)
    else:
        rows += _ccm_rows(group) if method == "ccm" else _pearl_rows(group)
    merged: dict[str, PaperValue] = {}
    for row in rows:  # a method's own row replaces the shared one
        merged[row.key] = row
    return tuple(merged.values())


def _section(rows: tuple[PaperValue, ...], prefix: str) -> dict[str, Any]:
    return {r.key[len(prefix) :]: r.value for r in rows if r.key.startswith(prefix)}


def paper_table(method: str, family: str, env: str, horizon: int) -> str:
    """The markdown citation table of ``method`` on ``env``'s group, as docs/methods/<method>.md prints it."""
    from harness.suites import suite_kind

    rows = paper_values(method, family, suite_kind(env), env, horizon)
    envs = ", ".join(ENV_GROUPS[env_group(env)])
    lines = [f"Paper budget on {envs}:", "", "| key | paper-budget value | source | ours |", "|---|---|---|---|"]
    for r in rows:
        ref = r.value if r.reference is None else r.reference
        lines.append(f"| `{r.key}` | {_fmt(ref)} | {r.source} | {_fmt(r.value)} |")
    return "\n".join(lines)


def _fmt(value: Any) -> str:
    return "None" if value is None else str(value)


# ---- suite options and protocols ---------------------------------------------------------------


def suite_options_for(budget: str, rows: tuple[PaperValue, ...] = ()) -> SuiteOptions:
    """ML1's reward below the paper budget: the dense v2 reward, the one that learns at small sizes
    (docs/budgets.md); the paper budget takes MetaCURE's success gate on the v2 reward (``rows``)."""
    return with_overrides(SuiteOptions(), _section(rows, "suite.")) if budget == "paper" else SuiteOptions()


def _protocol_base(kind: SuiteKind) -> ProtocolConfig:
    """ML1: MetaCURE's PEARL protocol (3 exploration episodes, belief updated after each, 4th scored).
    MuJoCo and toy: oyster's (2 prior episodes, then the posterior episode is scored)."""
    if kind == "metaworld-ml1":
        return ProtocolConfig(num_exploration_episodes=3, num_prior_episodes=0, max_train_tasks=10)
    return ProtocolConfig(num_exploration_episodes=2, num_prior_episodes=2, max_train_tasks=10)


def protocol_for(kind: SuiteKind, budget: str, rows: tuple[PaperValue, ...] = ()) -> ProtocolConfig:
    """The meta-test protocol of a budget; at the paper budget ``rows`` add the references' repeats."""
    base = _protocol_base(kind)
    if budget == "smoke":
        return dataclasses.replace(base, max_train_tasks=2, max_test_tasks=2)
    if budget == "paper":
        return with_overrides(base, _section(rows, "protocol."))
    return base


# ---- schedules -----------------------------------------------------------------------------------


def schedule_for(
    method: str, family: str, kind: SuiteKind, env: str, budget: str, horizon: int
) -> OffPolicySchedule | OnPolicySchedule:
    """The training schedule of ``method`` (of ``family``) on ``env`` at a budget."""
    if budget == "paper":
        rows = _section(paper_values(method, family, kind, env, horizon), "schedule.")
        base = OnPolicySchedule() if family == "on-policy" else OffPolicySchedule()
        # minibatches first down, tasks second: no intermediate schedule breaks minibatches <= tasks
        order = sorted(rows, key=lambda k: k != "num_minibatches")
        return with_overrides(base, {k: rows[k] for k in order})
    if family == "on-policy":
        return _onpolicy_schedule(kind, budget, horizon)
    return _offpolicy_schedule(kind, budget, horizon)


def _offpolicy_schedule(kind: SuiteKind, budget: str, horizon: int) -> OffPolicySchedule:
    if budget == "smoke":
        return OffPolicySchedule(
            num_iterations=2,
            num_initial_steps=horizon,
            num_tasks_sample=2,
            num_steps_prior=horizon,
            num_extra_rl_steps_posterior=horizon,
            num_train_steps_per_itr=10,
            replay_capacity=10_000,
        )
    if kind == "toy":
        return OffPolicySchedule(
            num_iterations=60,
            num_initial_steps=200,
            num_tasks_sample=5,
            num_steps_prior=100,
            num_extra_rl_steps_posterior=100,
            num_train_steps_per_itr=200,
            eval_every=5,
            replay_capacity=100_000,
        )
    # One gradient step per collected env step (SAC's update-to-data ratio 1; the old small had
    # 0.15) and about 100k of each, which fits in ~45 min of one core at the small sizes
    # (docs/budgets.md has the measurements).
    per_iteration = 5 * 2 * horizon
    return OffPolicySchedule(
        num_iterations=SMALL_GRAD_STEPS // per_iteration,
        num_initial_steps=2 * horizon,
        num_tasks_sample=5,
        num_steps_prior=horizon,
        num_extra_rl_steps_posterior=horizon,
        num_train_steps_per_itr=per_iteration,
        eval_every=5,
        replay_capacity=200_000,
    )


def _onpolicy_schedule(kind: SuiteKind, budget: str, horizon: int) -> OnPolicySchedule:
    """Trials always match the budget's meta-test protocol."""
    episodes = _protocol_base(kind).episodes_per_trial
    if budget == "smoke":
        return OnPolicySchedule(
            num_iterations=2,
            num_tasks=2,
            episodes_per_trial=episodes,
            num_epochs=1,
            num_minibatches=1,
            eval_every=1,
            checkpoint_every=1,
        )
    if kind == "toy":
        return OnPolicySchedule(
            num_iterations=400,
            num_tasks=16,
            episodes_per_trial=episodes,
            num_epochs=4,
            num_minibatches=4,
            eval_every=20,
            checkpoint_every=20,
        )
    return OnPolicySchedule(
        num_iterations=250,
        num_tasks=10 if kind == "metaworld-ml1" else 16,
        episodes_per_trial=episodes,
        num_epochs=4,
        num_minibatches=2,
        eval_every=10,
        checkpoint_every=10,
    )


# ---- algorithm overrides ---------------------------------------------------------------------------


def algo_overrides_for(
    method: str, family: str, kind: SuiteKind, env: str, budget: str, horizon: int
) -> dict[str, Any]:
    """Overrides of the method's config (keys relative to ``algo``) for a budget, after its size overrides."""
    if budget == "paper":
        return _section(paper_values(method, family, kind, env, horizon), "algo.")
    if family == "off-policy":
        sizes = TOY_SMALL_SIZES if (kind, budget) == ("toy", "small") else {}
        return {**sac_family_small_overrides(kind), **sizes}
    return {}


TOY_SMALL_SIZES: Mapping[str, Any] = {
    "net.hidden": (64, 64),
    "encoder.hidden": (64, 64),
    "data.batch_size": 64,
    "net.lr": 1e-3,
}
"""SAC-family sizes of the toys at ``small``: 2 × 64 networks, 8 tasks × 64 transitions, lr 1e-3.

The toys are 2-D point robots and a bandit; at the shared small sizes (2 × 256, 8 × 128) a 60-iteration
run cost 2.5–3 h for three seeds on this CPU, which left the toy ablations unaffordable. These sizes are
the learning tests' (PEARL and MetaCARD adapt on both point robots with them, docs/methods/metacard.md)
and make a step 4.5–4.7× cheaper (docs/budgets.md, "Toys")."""


def sac_family_small_overrides(kind: SuiteKind) -> dict[str, Any]:
    """Reward scale, temperature and RL batch per suite at the non-paper budgets (docs/budgets.md).

    Toy: oyster's 100 for the point robot makes |Q| ~ 1e3–1e4, which takes far more gradient
    steps than a small budget has; 10 learns faster. ML1: with oyster's fixed α_SAC = 1 the dense
    v2 rewards of a starting policy (~0.05 per step on door-close) are swamped by the entropy
    bonus and PEARL's policy stays at the uniform maximum-entropy distribution (measured:
    log π ≡ −2.77 = −4 log 2 for 60k steps); a tuned α that starts at 1 with lr 3e-4 still kept
    it near-uniform for 13k of 30k steps. The small budget therefore tunes α_SAC (SAC v2) from
    0.1 with lr 1e-3, on unscaled v2 rewards (|Q| ≤ 10 / (1 − γ) = 1e3), for every SAC-family
    method; the paper budget keeps each method's own default. ML1 and MuJoCo take 8 tasks × 32
    transitions (256, SAC's usual batch) per step, 2.8× faster than 8 × 128 at equal sizes.
    """
    if kind == "toy":
        return {"sac.reward_scale": 10.0}
    if kind == "metaworld-ml1":
        return {
            "data.batch_size": 32,
            "sac.reward_scale": 1.0,
            "sac.learn_temperature": True,
            "sac.init_temperature": 0.1,
            "sac.temperature_lr": 1e-3,
        }
    return {"data.batch_size": 32}
