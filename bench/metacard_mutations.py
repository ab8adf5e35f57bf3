"""Mutation check of MetaCARD's loss inputs: each mutation is a wrong input to a loss that
once passed every MetaCARD test; the script applies it to a scratch copy of the repository, runs the
MetaCARD test files there, and reports which tests fail. Every mutant must be killed.

    python bench/metacard_mutations.py                 # all nine, tests/test_metacard_*.py without learning tests
    python bench/metacard_mutations.py --only gamma-one --tests tests/test_metacard_loss_inputs.py

Exits 1 if a mutant survives, if a mutation no longer matches the code (the code moved on: update
the table), or if the unmutated copy fails. Needs no network; one pytest process per mutant.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
AGENT = "metacard/agent.py"


@dataclass(frozen=True)
class Mutation:
    name: str
    what: str
    old: str
    """Exact text in `path`; it must occur exactly once."""
    new: str
    path: str = AGENT


MUTATIONS = (
    Mutation(
        "phi-at-s",
        "φ evaluated at s instead of s' in L_r (Eq. 5)",
        "l_r = reward_loss(phi_next, w,",
        "l_r = reward_loss(phi_obs if critic.phi_uses_z else phi_next, w,",
    ),
    Mutation(
        "no-reward-scale",
        "the reward scale c dropped from L_r",
        "reward_loss(phi_next, w, sac.reward_scale * rl.rew)",
        "reward_loss(phi_next, w, rl.rew)",
    ),
    Mutation(
        "no-done-mask",
        "the (1 − d) mask dropped from ψ̂ (Eq. 10)",
        "csf_target(phi_next.detach(), rl.terminated,",
        "csf_target(phi_next.detach(), torch.zeros_like(rl.terminated),",
    ),
    Mutation(
        "gamma-one",
        "γ = 1 in the log p(Q) target",
        "reward_q_target(sac.reward_scale * rl.rew, rl.terminated, psi_next, w_bar, sac.discount)",
        "reward_q_target(sac.reward_scale * rl.rew, rl.terminated, psi_next, w_bar, 1.0)",
    ),
    Mutation(
        "inverse-swapped",
        "the inverse model's inputs swapped (Eq. 7)",
        "critic.predict_action(phi_obs, phi_next)",
        "critic.predict_action(phi_next, phi_obs)",
    ),
    Mutation(
        "forward-at-next",
        "the forward model fed φ(s') (Eq. 6)",
        "critic.predict_next_features(phi_obs, rl.act)",
        "critic.predict_next_features(phi_next, rl.act)",
    ),
    Mutation(
        "lambda-ignored",
        "λ ignored in L_dynamics (Eq. 9)",
        "dynamics_loss(l_r, l_aux, cfg.lam)",
        "dynamics_loss(l_r, l_aux, 1.0)",
    ),
    Mutation(
        "actor-buffer-action",
        "the actor's Q evaluated on the buffer action instead of ã (Eq. 13)",
        "critic.psi(rl.obs, pi.action, z_bar)",
        "critic.psi(rl.obs, rl.act, z_bar)",
    ),
    Mutation(
        "card-psi-hat-zero",
        "ψ̂ zeroed inside L_CARD (Eq. 14)",
        "card_r, card_psi = l_r, psi_error(psi, psi_hat)",
        "card_r, card_psi = l_r, psi_error(psi, torch.zeros_like(psi_hat))",
    ),
)


def scratch_copy(dest: Path) -> None:
    """The repository's tracked and untracked-but-not-ignored files (no .git, no .venv)."""
    files = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT, capture_output=True, check=True
    ).stdout.split(b"\0")
    for raw in filter(None, files):
        rel = Path(raw.decode())
        src = ROOT / rel
        if src.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)


def run_tests(copy: Path, tests: list[str]) -> tuple[bool, list[str]]:
    """(passed, failing test ids) of the test files in the copy, imported from the copy."""
    cmd = [sys.executable, "-m", "pytest", *tests, "-q", "-m", "not learning and not slow", "-p", "no:cacheprovider"]
    cmd += ["-n", "0", "-o", "addopts=-p no:cacheprovider", "-rf"]
    out = subprocess.run(cmd, cwd=copy, capture_output=True, text=True)
    failed = [line.split()[1] for line in out.stdout.splitlines() if line.startswith("FAILED ")]
    return out.returncode == 0, failed


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="+", default=None, choices=[m.name for m in MUTATIONS])
    parser.add_argument("--tests", nargs="+", default=None, help="test files (default tests/test_metacard_*.py)")
    args = parser.parse_args()
    chosen = [m for m in MUTATIONS if args.only is None or m.name in args.only]
    with tempfile.TemporaryDirectory(prefix="metacard-mutants-") as tmp:
        copy = Path(tmp)
        scratch_copy(copy)
        tests = args.tests or sorted(str(p.relative_to(copy)) for p in (copy / "tests").glob("test_metacard_*.py"))
        probe = subprocess.run(
            [sys.executable, "-c", "import metacard; print(metacard.__file__)"],
            cwd=copy,
            capture_output=True,
            text=True,
        )
        if not probe.stdout.strip().startswith(str(copy)):
            print(f"error: the copy imports metacard from {probe.stdout.strip()}, not from {copy}", file=sys.stderr)
            return 1
        ok, failed = run_tests(copy, tests)
        if not ok:
            print(f"error: the unmutated copy fails {', '.join(failed) or 'to run'}", file=sys.stderr)
            return 1
        print(f"unmutated: {', '.join(tests)} pass")
        survivors = 0
        for m in chosen:
            target = copy / m.path
            original = target.read_text()
            if original.count(m.old) != 1:
                print(f"error: mutation {m.name}: {m.old!r} occurs {original.count(m.old)}x in {m.path}")
                return 1
            target.write_text(original.replace(m.old, m.new))
            try:
                ok, failed = run_tests(copy, tests)
            finally:
                target.write_text(original)
            survivors += ok
            verdict = "SURVIVED" if ok else f"killed by {len(failed)}: " + ", ".join(f.split("::")[-1] for f in failed)
            print(f"{m.name:<20} {m.what:<70} {verdict}", flush=True)
    return 1 if survivors else 0


if __name__ == "__main__":
    sys.exit(main())
