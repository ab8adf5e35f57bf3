"""Mutation testing of the whole project: plausible single-point bugs that the default test suite must catch.

Every `Mutation` is an exact text replacement (``old`` -> ``new``) in one file that must occur exactly once.
The runner copies the repository (its tracked and untracked-but-not-ignored files: no .git, no .venv, no run
outputs under results/) to a scratch directory, applies one mutation at a time there, runs

    python -m pytest -x -q -p no:cacheprovider -m "not learning and not slow" <likely files> <all other files>

in the copy (importing the copy's packages), and restores the file. ``likely`` lists the test files most
likely to kill the mutation: they run first, so a killed mutation stops at its first failure in seconds.
Finally every killing test is run once more on the unmutated copy: a test that fails there proves nothing,
and its mutations are reported INVALID.

    python bench/mutations.py --list                            # name, file:line, what it breaks, likely tests
    python bench/mutations.py --fast                            # every mutation, its likely test files only
    python bench/mutations.py --only polyak-tau-swapped tanh-correction-added
    python bench/mutations.py                                   # every mutation against the whole default suite

Prints a table (mutation, file:line, killed by, seconds) and the total time. Exits 1 if a mutation survives,
no longer matches the code exactly once (the code moved on: update the entry), or is killed only by a test
that also fails without it.

Adding a mutation: append a `Mutation` to `MUTATIONS` (or to a group it belongs to) with a unique kebab-case
``name``, the ``path`` of the file, an ``old`` text that occurs exactly once in it (widen it with a
neighbouring line if needed: multi-line texts are fine), the ``new`` text, one line of ``what`` saying which
equation or rule the mutant breaks, and the test files in ``likely`` that should kill it (keep it to one or
two files, so that ``--fast`` stays quick). Run ``python bench/mutations.py --fast --only NAME`` until it is
killed (write the missing test if it survives), then once without ``--fast``. A mutation that only a
learning test can catch sets ``needs_learning=True`` and gives the reason in ``reason``; it is listed but
not run. `bench/metacard_mutations.py` runs the MetaCARD loss-input group against MetaCARD's test files.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PYTEST = ("-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", "-m", "not learning and not slow", "-rfE")

SAC_CORE = "tests/test_sac_core.py"
ONPOLICY_CORE = "tests/test_onpolicy_core.py"
DATA_PATHS = "tests/test_replay_and_protocol.py"
LOSS_INPUTS = "tests/test_metacard_loss_inputs.py"


@dataclass(frozen=True)
class Mutation:
    name: str
    path: str
    """File to mutate, relative to the repository root."""
    old: str
    """Exact text in ``path``; it must occur exactly once."""
    new: str
    what: str
    """The equation or rule the mutant breaks, in one line."""
    likely: tuple[str, ...] = ()
    """Test files most likely to kill it, run first (and alone with ``--fast``)."""
    needs_learning: bool = False
    """Only a learning-signal test can catch it: listed with ``reason`` and not run."""
    reason: str = ""

    def __post_init__(self) -> None:
        if self.needs_learning and not self.reason:
            raise ValueError(f"mutation {self.name}: needs_learning without a reason")


def M(name: str, path: str, old: str, new: str, what: str, *likely: str, **kw: object) -> Mutation:  # noqa: N802
    return Mutation(name, path, old, new, what, tuple(likely), **kw)  # type: ignore[arg-type]


SAC = "metacard/core/sac.py"
NETS = "metacard/core/nets.py"
ROUTING = "metacard/core/routing.py"
AGENT = "metacard/agent.py"
PEARL = "metacard/core/pearl.py"
SFC = "baselines/sfc.py"
CCM = "baselines/ccm.py"
PPO = "baselines/ppo.py"
RL2 = "baselines/rl2.py"
VARIBAD = "baselines/varibad.py"

METACARD_LOSS_INPUTS = (
    # wrong inputs to MetaCARD's losses that once passed every MetaCARD test (tests/test_metacard_loss_inputs.py)
    M(
        "phi-at-s",
        AGENT,
        "l_r = reward_loss(phi_next, w,",
        "l_r = reward_loss(phi_obs if critic.phi_uses_z else phi_next, w,",
        "φ evaluated at s instead of s' in L_r (Eq. 5)",
        LOSS_INPUTS,
    ),
    M(
        "no-reward-scale",
        AGENT,
        "reward_loss(phi_next, w, sac.reward_scale * rl.rew)",
        "reward_loss(phi_next, w, rl.rew)",
        "the reward scale c dropped from L_r",
        LOSS_INPUTS,
    ),
    M(
        "no-done-mask",
        AGENT,
        "csf_target(phi_next.detach(), rl.terminated,",
        "csf_target(phi_next.detach(), torch.zeros_like(rl.terminated),",
        "the (1 − d) mask dropped from ψ̂ (Eq. 10)",
        LOSS_INPUTS,
    ),
    M(
        "gamma-one",
        AGENT,
        "reward_q_target(sac.reward_scale * rl.rew, rl.terminated, psi_next, w_bar, sac.discount)",
        "reward_q_target(sac.reward_scale * rl.rew, rl.terminated, psi_next, w_bar, 1.0)",
        "γ = 1 in the log p(Q) target",
        LOSS_INPUTS,
    ),
    M(
        "inverse-swapped",
        AGENT,
        "critic.predict_action(phi_obs, phi_next)",
        "critic.predict_action(phi_next, phi_obs)",
        "the inverse model's inputs swapped (Eq. 7)",
        LOSS_INPUTS,
    ),
    M(
        "forward-at-next",
        AGENT,
        "critic.predict_next_features(phi_obs, rl.act)",
        "critic.predict_next_features(phi_next, rl.act)",
        "the forward model fed φ(s') (Eq. 6)",
        LOSS_INPUTS,
    ),
    M(
        "lambda-ignored",
        AGENT,
        "dynamics_loss(l_r, l_aux, cfg.lam)",
        "dynamics_loss(l_r, l_aux, 1.0)",
        "λ ignored in L_dynamics (Eq. 9)",
        LOSS_INPUTS,
    ),
    M(
        "actor-buffer-action",
        AGENT,
        "critic.psi(rl.obs, pi.action, z_bar)",
        "critic.psi(rl.obs, rl.act, z_bar)",
        "the actor's Q evaluated on the buffer action instead of ã (Eq. 13)",
        LOSS_INPUTS,
    ),
    M(
        "card-psi-hat-zero",
        AGENT,
        "card_loss(l_r, psi, psi_hat, cfg.card_form",
        "card_loss(l_r, psi, torch.zeros_like(psi_hat), cfg.card_form",
        "ψ̂ zeroed inside L_CARD (Eq. 14)",
        LOSS_INPUTS,
    ),
)

SAC_FAMILY = (
    M(
        "polyak-tau-swapped",
        SAC,
        "t.lerp_(s, tau)",
        "t.lerp_(s, 1.0 - tau)",
        "Polyak update with τ and 1 − τ swapped: θ̄ ← τ θ̄ + (1 − τ) θ",
        SAC_CORE,
    ),
    M(
        "temperature-loss-sign",
        SAC,
        "return -(log_alpha * (log_prob.detach() + target_entropy).mean((-2, -1)))",
        "return log_alpha * (log_prob.detach() + target_entropy).mean((-2, -1))",
        "J(α) = +log α · E[log π + H̄]: α rises when the entropy is above its target",
        SAC_CORE,
    ),
    M(
        "temperature-target-sign",
        SAC,
        "(log_prob.detach() + target_entropy)",
        "(log_prob.detach() - target_entropy)",
        "J(α) = −log α · E[log π − H̄]: the entropy target's sign flipped",
        SAC_CORE,
    ),
    M(
        "policy-loss-entropy-sign",
        SAC,
        "(temperature * pi.log_prob - q_new)",
        "(-temperature * pi.log_prob - q_new)",
        "the actor loss rewards low entropy: E[−α log π − Q]",
        SAC_CORE,
        "tests/test_metacard_losses.py",
    ),
    M(
        "bellman-no-done-mask",
        SAC,
        "(1.0 - terminated) * discount * next_value",
        "discount * next_value",
        "the soft Q target bootstraps through true terminal states",
        "tests/test_pearl.py",
    ),
    M(
        "action-not-reparameterised",
        NETS,
        "return mean + std * eps, mean, log_std, std",
        "return (mean + std * eps).detach(), mean, log_std, std",
        "ã sampled without the reparameterisation trick: no ∂Q/∂ã reaches the actor",
        SAC_CORE,
    ),
    M(
        "tanh-correction-added",
        NETS,
        "log_prob = (normal_log_prob - squash).sum(-1, keepdim=True)",
        "log_prob = (normal_log_prob + squash).sum(-1, keepdim=True)",
        "log π adds log(1 − tanh(u)²) instead of subtracting it",
        SAC_CORE,
    ),
    M(
        "tanh-correction-at-mean",
        NETS,
        "squash = 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))",
        "squash = 2.0 * (math.log(2.0) - mean - F.softplus(-2.0 * mean))",
        "the tanh Jacobian taken at the mean instead of the sample u",
        SAC_CORE,
    ),
    M(
        "gaussian-log-std-sign",
        NETS,
        "pow(2) - log_std - 0.5 * math.log(2 * math.pi)",
        "pow(2) + log_std - 0.5 * math.log(2 * math.pi)",
        "log N(u; μ, σ) with +log σ",
        SAC_CORE,
    ),
    M(
        "log-std-unclamped",
        NETS,
        "log_std = self.log_std_head(h).clamp(LOG_STD_MIN, LOG_STD_MAX)",
        "log_std = self.log_std_head(h)",
        "log σ not clamped to rlkit's [−20, 2]",
        SAC_CORE,
    ),
    M(
        "routed-step-keeps-old-gradients",
        ROUTING,
        "optimizer.zero_grad(set_to_none=True)",
        "pass",
        "a routed step adds the previous step's gradients to its own",
        SAC_CORE,
    ),
    M(
        "routed-step-reaches-every-parameter",
        ROUTING,
        "loss.sum().backward(inputs=trained, retain_graph=True)",
        "loss.sum().backward(retain_graph=True)",
        "each loss of a routed step trains every network it touches, not only its own",
        SAC_CORE,
    ),
    M(
        "metacard-online-psi-bootstrap",
        AGENT,
        "psi_next = critic.target_psi(rl.next_obs, pi_next.action, z_bar)",
        "psi_next = critic.psi(rl.next_obs, pi_next.action, z_bar)",
        "Eqs. 10 and 15 bootstrap from the online ψ instead of the Polyak target ψ̄",
        SAC_CORE,
    ),
    M(
        "metacard-entropy-sign",
        AGENT,
        "soft = (1.0 - rl.terminated) * sac.discount",
        "soft = -(1.0 - rl.terminated) * sac.discount",
        "the soft backup adds γ(1 − d)α log π(a'|s') to Eq. 11's target instead of subtracting it",
        SAC_CORE,
    ),
    M(
        "metacard-polyak-reversed",
        AGENT,
        "soft_update(self.critic.psi_target, self.critic.psi_net, self.cfg.sac.tau)",
        "soft_update(self.critic.psi_net, self.critic.psi_target, self.cfg.sac.tau)",
        "ψ is averaged towards ψ̄ instead of ψ̄ towards ψ (footnote 1)",
        SAC_CORE,
    ),
    M(
        "pearl-online-v-bootstrap",
        PEARL,
        "twin_q_loss(agent.qf, agent.target_vf, rl,",
        "twin_q_loss(agent.qf, agent.vf, rl,",
        "PEARL's Q target bootstraps from the online V instead of V̄ (also SFC, CCM, sac, oracle)",
        SAC_CORE,
    ),
    M(
        "pearl-polyak-reversed",
        PEARL,
        "soft_update(nets.target_vf, nets.vf, sac.tau)",
        "soft_update(nets.vf, nets.target_vf, sac.tau)",
        "V is averaged towards V̄ instead of V̄ towards V",
        SAC_CORE,
    ),
    M(
        "pearl-value-target-entropy-sign",
        PEARL,
        "(q_new - temperature * pi.log_prob).detach()",
        "(q_new + temperature * pi.log_prob).detach()",
        "SAC v1's value target min Q + α log π instead of min Q − α log π",
        SAC_CORE,
    ),
    M(
        "pearl-actor-action-detached",
        PEARL,
        "nets.qf(torch.cat([obs, pi.action, z_bar], -1))",
        "nets.qf(torch.cat([obs, pi.action.detach(), z_bar], -1))",
        "the actor's Q at a detached ã: the policy gets no ∂Q/∂ã",
        SAC_CORE,
    ),
    M(
        "target-entropy-positive",
        SAC,
        "target_entropy = -float(act_dim) if",
        "target_entropy = float(act_dim) if",
        "the SAC family's default entropy target +|A| instead of −|A| (every method, MetaCARD included)",
        SAC_CORE,
    ),
    M(
        "sfc-online-psi-bootstrap",
        SFC,
        "psi_next = self.target_psi(torch.cat([rl.next_obs, a_next, z_bar], -1))",
        "psi_next = self.psi(torch.cat([rl.next_obs, a_next, z_bar], -1))",
        "SFC's ψ TD target bootstraps from the online ψ instead of ψ̄",
        SAC_CORE,
    ),
    M(
        "sfc-polyak-reversed",
        SFC,
        "soft_update(self.target_psi, self.psi, self.cfg.sac.tau)",
        "soft_update(self.psi, self.target_psi, self.cfg.sac.tau)",
        "SFC's ψ is averaged towards ψ̄ instead of ψ̄ towards ψ",
        SAC_CORE,
    ),
    M(
        "ccm-explorer-online-v-bootstrap",
        CCM,
        "twin_q_loss(ex.qf, ex.target_vf, rl,",
        "twin_q_loss(ex.qf, ex.vf, rl,",
        "CCM's exploration Q target bootstraps from the online V_exp",
        SAC_CORE,
    ),
    M(
        "ccm-key-encoder-reversed",
        CCM,
        "soft_update(self.key_encoder, self.encoder, self.cfg.key_encoder_tau)\n        obs = batch.rl.flat().obs",
        "soft_update(self.encoder, self.key_encoder, self.cfg.key_encoder_tau)\n        obs = batch.rl.flat().obs",
        "CCM's encoder is averaged towards the momentum encoder in RL updates",
        SAC_CORE,
    ),
)

ON_POLICY = (
    M(
        "gae-terminal-bootstraps",
        PPO,
        "next_values = torch.where(term, torch.zeros_like(next_values), next_values)",
        "next_values = next_values",
        "GAE bootstraps V(s') after a true terminal state",
        ONPOLICY_CORE,
    ),
    M(
        "gae-time-out-as-terminal",
        PPO,
        "next_values = torch.where(trunc, bootstrap, next_values)",
        "next_values = torch.where(trunc, torch.zeros_like(bootstrap), next_values)",
        "GAE treats a time-out as a terminal state (no bootstrap from the true s')",
        ONPOLICY_CORE,
    ),
    M(
        "gae-trace-crosses-time-outs",
        PPO,
        "carry = discount * gae_lambda * (~(term | trunc)).to(rewards.dtype)",
        "carry = discount * gae_lambda * (~term).to(rewards.dtype)",
        "the λ-trace runs on across a time-out into the next episode",
        ONPOLICY_CORE,
    ),
    M(
        "surrogate-max",
        PPO,
        "surrogate = torch.min(ratio * advantages,",
        "surrogate = torch.max(ratio * advantages,",
        "PPO's pessimistic min replaced by a max",
        ONPOLICY_CORE,
    ),
    M(
        "clip-range-fixed",
        PPO,
        "ratio.clamp(1.0 - cfg.clip, 1.0 + cfg.clip)",
        "ratio.clamp(0.8, 1.2)",
        "the ratio clipped to a hard-coded [0.8, 1.2] instead of [1 − ε, 1 + ε]",
        ONPOLICY_CORE,
    ),
    M(
        "value-clip-min",
        PPO,
        'value_err = torch.max(value_err, err(clipped, returns, reduction="none"))',
        'value_err = torch.min(value_err, err(clipped, returns, reduction="none"))',
        "value clipping takes the smaller of the clipped and unclipped errors",
        ONPOLICY_CORE,
    ),
    M(
        "entropy-bonus-sign",
        PPO,
        "cfg.value_coef * self.value - cfg.entropy_coef * self.entropy",
        "cfg.value_coef * self.value + cfg.entropy_coef * self.entropy",
        "the entropy bonus penalises entropy",
        ONPOLICY_CORE,
    ),
    M(
        "advantages-normalised-across-seeds",
        PPO,
        "mean = _per_trial_dims(masked_mean(x, mask))",
        "mean = (x * mask).sum() / mask.sum()",
        "advantages centred on the mean over all seeds together",
        ONPOLICY_CORE,
    ),
    M(
        "new-episode-flag-unshifted",
        PPO,
        "new_episode = F.pad(trials.episode_end[..., :-1], (1, 0)).unsqueeze(-1)",
        "new_episode = trials.episode_end.unsqueeze(-1)",
        "d_t set at an episode's last step instead of the next episode's first",
        ONPOLICY_CORE,
    ),
    M(
        "rl2-state-reset-each-episode",
        RL2,
        "        mark_episode_start(self.new_episode, slots)\n",
        "        mark_episode_start(self.new_episode, slots)\n"
        "        self.h.view(-1, self.h.shape[-1])[slot_index(self.device, slots)] = 0.0\n",
        "RL²'s GRU state zeroed at every episode instead of at every trial",
        ONPOLICY_CORE,
    ),
    M(
        "varibad-policy-sees-next-belief",
        VARIBAD,
        "mu, logvar = mu[:, :, :-1], logvar[:, :, :-1]",
        "mu, logvar = mu[:, :, 1:], logvar[:, :, 1:]",
        "PPO's step t rebuilt with q_{t+1}, a belief that already saw step t",
        ONPOLICY_CORE,
    ),
    M(
        "varibad-state-term-reward-coef",
        VARIBAD,
        "cfg.state_loss_coef * self.state",
        "cfg.reward_loss_coef * self.state",
        "the state-decoder term weighted by the reward term's coefficient",
        ONPOLICY_CORE,
    ),
)

DATA_AND_PROTOCOL = (
    M(
        "replay-modulo-capacity",
        "metacard/core/buffers.py",
        "draw % self._sizes_on_device[ids][:, None]",
        "draw % self.capacity",
        "replay draws rows past a task's size (unwritten zeros)",
        "tests/test_core.py",
    ),
    M(
        "prior-episode-inferred",
        "metacard/core/acting.py",
        "belief = self._online_belief(int(slot)) if infer else self.encoder.prior(1, num_seeds=1)",
        "belief = self._online_belief(int(slot))",
        "z re-inferred from the context where the schedule asks for a prior draw",
        DATA_PATHS,
    ),
    M(
        "context-includes-inactive-steps",
        "metacard/core/acting.py",
        "for slot in np.flatnonzero(active):\n            self._context[slot].append",
        "for slot in range(len(rows)):\n            self._context[slot].append",
        "a slot's online context also takes the steps it did not make",
        DATA_PATHS,
    ),
    M(
        "replay-context-from-another-task",
        "harness/training/offpolicy.py",
        "context = s.enc_buffer.sample(task_ids, spec.context_size, g)",
        "context = s.enc_buffer.sample(task_ids.roll(1), spec.context_size, g)",
        "the training context of task t drawn from another task's encoder buffer",
        DATA_PATHS,
    ),
    M(
        "rl-batch-from-encoder-buffer",
        "harness/training/offpolicy.py",
        "rl = s.rl_buffer.sample(task_ids, spec.batch_size, g)",
        "rl = s.enc_buffer.sample(task_ids, spec.batch_size, g)",
        "the RL batch drawn from the encoder buffer (recent data only)",
        DATA_PATHS,
    ),
    M(
        "encoder-buffer-not-cleared",
        "harness/training/offpolicy.py",
        "s.enc_buffer.clear(int(t))",
        "pass",
        "a sampled task's encoder buffer keeps its stale context",
        DATA_PATHS,
    ),
    M(
        "extra-rl-phase-to-encoder",
        "harness/training/offpolicy.py",
        "sch.num_extra_rl_steps_posterior, posterior=True, to_encoder=False",
        "sch.num_extra_rl_steps_posterior, posterior=True, to_encoder=True",
        "the extra-RL phase's data enters the encoder buffer",
        DATA_PATHS,
    ),
    M(
        "collection-context-from-another-task",
        "harness/training/offpolicy.py",
        "s.enc_buffer.sample(task_ids[k][mine],",
        "s.enc_buffer.sample(task_ids[k][::-1][mine],",
        "a posterior phase conditions a slot on another slot's task",
        DATA_PATHS,
    ),
    M(
        "time-out-stored-as-terminal",
        "harness/training/collect.py",
        "nxt, rew, term = out.next_obs[:e], out.rew[:e], out.terminated[:e]",
        "nxt, rew, term = out.next_obs[:e], out.rew[:e], out.terminated[:e] | out.truncated[:e]",
        "the terminal mask set on time-outs: no bootstrap at the horizon",
        DATA_PATHS,
    ),
    M(
        "observe-next-state-as-state",
        "harness/training/collect.py",
        "agent.observe(obs, act, rew, nxt, active)",
        "agent.observe(nxt, act, rew, nxt, active)",
        "the agent's online context records (s', a, r, s')",
        DATA_PATHS,
    ),
    M(
        "horizon-is-terminal",
        "harness/training/vec_env.py",
        "out.terminated[slot] = r.terminated",
        "out.terminated[slot] = r.terminated or self.t[slot] >= self.horizon",
        "the harness's horizon reported as a terminal state",
        DATA_PATHS,
    ),
    M(
        "exploration-episodes-scored",
        "harness/training/protocol.py",
        "scored = slice(protocol.num_exploration_episodes, None)",
        "scored = slice(0, None)",
        "the exploration episodes counted in the meta-test score",
        "tests/test_protocol.py",
    ),
    M(
        "latent-after-scored-episode",
        "harness/training/protocol.py",
        "adapted = slots[done == protocol.num_exploration_episodes]",
        "adapted = slots[done >= protocol.num_exploration_episodes]",
        "the reported posterior also updated with the scored episodes' data",
        DATA_PATHS,
    ),
    M(
        "meta-test-stochastic",
        "harness/training/protocol.py",
        "deterministic=protocol.deterministic,",
        "deterministic=False,",
        "meta-test acts with sampled actions whatever the protocol says",
        DATA_PATHS,
    ),
)

MUTATIONS: tuple[Mutation, ...] = (*SAC_FAMILY, *METACARD_LOSS_INPUTS, *ON_POLICY, *DATA_AND_PROTOCOL)


def line_of(m: Mutation, root: Path = ROOT) -> int:
    """1-based line of ``m.old``'s first character in its file (0 if it is not there)."""
    text = (root / m.path).read_text()
    return text[: text.index(m.old)].count("\n") + 1 if m.old in text else 0


def scratch_copy(dest: Path) -> None:
    """The repository's tracked and untracked-but-not-ignored files (no .git, no .venv, no run outputs)."""
    listed = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT, capture_output=True, check=True
    ).stdout.split(b"\0")
    tracked = set(
        subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout.split(b"\0")
    )
    for raw in filter(None, listed):
        rel = Path(raw.decode())
        if rel.parts[0] == "results" and raw not in tracked:
            continue  # run outputs, not part of the code under test
        src = ROOT / rel
        if src.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)


@dataclass(frozen=True)
class Outcome:
    killed_by: str | None
    """The first failing test id (or "timeout", or "exit N" without a failing test); None if it survived."""
    seconds: float


def run_pytest(copy: Path, tests: list[str], timeout: float, stop_first: bool = True) -> tuple[int, list[str], str]:
    """(exit code, failing test ids in order, output) of pytest on ``tests`` in the copy."""
    args = list(PYTEST) if stop_first else [a for a in PYTEST if a != "-x"]
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}  # a mutant of the same size and second needs no stale .pyc
    out = subprocess.run(
        [sys.executable, *args, *tests], cwd=copy, capture_output=True, text=True, timeout=timeout, env=env
    )
    failed = []
    for line in out.stdout.splitlines():
        if line.startswith(("FAILED ", "ERROR ")):
            failed.append(line.split()[1])
    return out.returncode, failed, out.stdout + out.stderr


def test_files(copy: Path, m: Mutation, fast: bool, explicit: list[str] | None) -> list[str]:
    """``explicit`` files, or ``m.likely`` first and (without ``fast``) every other default-suite file after."""
    if explicit:
        return explicit
    if fast:
        return list(m.likely)
    rest = sorted(str(p.relative_to(copy)) for p in (copy / "tests").glob("test_*.py"))
    return [*m.likely, *(f for f in rest if f not in m.likely)]


def run_mutant(copy: Path, m: Mutation, tests: list[str], timeout: float) -> Outcome:
    target = copy / m.path
    original = target.read_text()
    target.write_text(original.replace(m.old, m.new))
    start = time.perf_counter()
    try:
        code, failed, _ = run_pytest(copy, tests, timeout)
    except subprocess.TimeoutExpired:
        return Outcome("timeout", time.perf_counter() - start)
    finally:
        target.write_text(original)
    seconds = time.perf_counter() - start
    if code == 0:
        return Outcome(None, seconds)
    return Outcome(failed[0] if failed else f"exit {code}", seconds)


def _no_test(killed_by: str) -> bool:
    return killed_by == "timeout" or killed_by.startswith("exit ")


def print_table(rows: list[tuple[str, str, str, str]]) -> None:
    header = ("mutation", "file:line", "killed by", "seconds")
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(4)]
    for r in [header, tuple("-" * w for w in widths), *rows]:
        print("  ".join(c.ljust(w) if i < 3 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths))), flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        epilog='"Killed by the default suite" holds only for a run without --fast: --fast runs the likely test files'
        " alone, a quick local check.",
    )
    parser.add_argument("--only", nargs="+", metavar="NAME", help="run these mutations only")
    parser.add_argument("--list", action="store_true", help="list the mutations and exit")
    parser.add_argument(
        "--fast",
        action="store_true",
        help="run each mutation's likely test files only (quick; a survivor here may still be killed by the"
        " rest of the suite, and a kill here is not yet the claim 'killed by the default suite')",
    )
    parser.add_argument("--tests", nargs="+", metavar="FILE", help="run these test files for every mutation instead")
    parser.add_argument("--timeout", type=float, default=None, help="seconds per mutant (default 300 fast, 1800)")
    args = parser.parse_args(argv)

    names = [m.name for m in MUTATIONS]
    if len(set(names)) != len(names):
        print("error: duplicate mutation names", file=sys.stderr)
        return 1
    unknown = sorted(set(args.only or ()) - set(names))
    if unknown:
        print(f"error: unknown mutation(s) {', '.join(unknown)}; see --list", file=sys.stderr)
        return 2
    chosen = [m for m in MUTATIONS if args.only is None or m.name in args.only]
    if args.list:
        for m in chosen:
            flag = f"  [needs learning: {m.reason}]" if m.needs_learning else ""
            print(f"{m.name:<40} {m.path}:{line_of(m)}  {m.what}{flag}\n{'':<40} likely: {', '.join(m.likely)}")
        return 0
    stale = [m for m in chosen if (ROOT / m.path).read_text().count(m.old) != 1]
    for m in stale:
        count = (ROOT / m.path).read_text().count(m.old)
        print(f"error: mutation {m.name}: its text occurs {count}x in {m.path} (update the entry)", file=sys.stderr)
    if stale:
        return 1
    timeout = args.timeout or (300.0 if args.fast or args.tests else 1800.0)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="metacard-mutants-") as tmp:
        copy = Path(tmp)
        scratch_copy(copy)
        probe = subprocess.run(
            [sys.executable, "-c", "import metacard, baselines, harness; print(metacard.__file__)"],
            cwd=copy,
            capture_output=True,
            text=True,
        )
        if not probe.stdout.strip().startswith(str(copy)):
            print(f"error: the copy imports metacard from {probe.stdout.strip()!r}, not from {copy}", file=sys.stderr)
            return 1
        mode = (
            "explicit test files"
            if args.tests
            else ("likely test files only (--fast)" if args.fast else "default suite")
        )
        print(f"{len(chosen)} mutations, {mode}, in {copy}", flush=True)
        outcomes: dict[str, Outcome] = {}
        for m in chosen:
            if m.needs_learning:
                continue
            outcomes[m.name] = run_mutant(copy, m, test_files(copy, m, args.fast, args.tests), timeout)
            o = outcomes[m.name]
            print(f"  {m.name}: {o.killed_by or 'SURVIVED'} ({o.seconds:.1f} s)", flush=True)
        # every killing test must pass without the mutation, or the kill proves nothing
        killers = sorted({o.killed_by for o in outcomes.values() if o.killed_by and not _no_test(o.killed_by)})
        failing_unmutated: set[str] = set()
        if killers:
            code, failed, output = run_pytest(copy, killers, timeout * 2, stop_first=False)
            failing_unmutated = set(failed)
            if code != 0 and not failed:
                print(
                    f"error: the unmutated copy's killing tests did not run (exit {code}):\n{output}", file=sys.stderr
                )
                return 1
    rows, bad = [], 0
    for m in chosen:
        where = f"{m.path}:{line_of(m)}"
        if m.needs_learning:
            rows.append((m.name, where, f"needs a learning test: {m.reason}", "-"))
            continue
        o = outcomes[m.name]
        if o.killed_by is None:
            verdict, bad = "SURVIVED" + (" (likely files only)" if args.fast else ""), bad + 1
        elif o.killed_by == "timeout":
            verdict = "timeout (a hang counts as killed)"
        elif o.killed_by.startswith("exit "):
            verdict, bad = f"INVALID: pytest {o.killed_by} without a failing test", bad + 1
        elif o.killed_by in failing_unmutated:
            verdict, bad = f"INVALID: {o.killed_by} fails without the mutation too", bad + 1
        else:
            verdict = o.killed_by
        rows.append((m.name, where, verdict, f"{o.seconds:.1f}"))
    print()
    print_table(rows)
    total = time.perf_counter() - start
    print(
        f"\n{len(outcomes) - bad} of {len(outcomes)} run mutations killed; total {total:.0f} s ({total / 60:.1f} min)"
    )
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
