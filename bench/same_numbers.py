"""Proof that a refactor changes no number: reference runs and config hashes, recorded once and checked later.

    python bench/same_numbers.py record OUTDIR      # on the code before the change
    python bench/same_numbers.py check OUTDIR       # on the code after it: exit 1 on any difference

``record`` trains every cell (`CELLS` × `ENVS`, seed 0, smoke budget, one thread) with ``harness run`` into a
scratch SQLite store and exports each finished run with ``python -m reports export`` to
``OUTDIR/smoke/<env>/<method>[-<variant>]/seed0.json`` (docs/results-data.md). Cells whose file exists are
skipped, so an interrupted ``record`` continues where it stopped. It also (re)writes two tables:
``OUTDIR/config_hashes.json``, the config hash of every method × variant × env × budget that ``harness list``
names, resolved without training, and ``OUTDIR/update_digests.json``, a digest of four SAC-family updates per
case (`DIGEST_CASES`: statistics, actions and the whole agent state, bit for bit), which sees a difference too
small to move a smoke run's evaluations.

``check`` reruns every record (with ``--only TEXT ...``, those whose path contains a TEXT) with
``harness reproduce FILE --evals N`` (N = all of the record's evaluations) and accepts only ``identical`` (every
stored value equal to the bit; ``within tolerance`` is a difference here), then recomputes both tables. It
prints one IDENTICAL/DIFFERENT row per record and table, and exits 1 if any row differs.

Both commands test the code of the working directory they are started in (``harness`` and ``reports`` are run
as ``python -m`` there, with that directory first on PYTHONPATH), so references can be recorded from a git
worktree of an older commit:

    git worktree add /tmp/ref HEAD
    cd /tmp/ref && python /path/to/bench/same_numbers.py record /path/to/bench/references
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ENVS = ("point-robot", "door-close", "half-cheetah-dir")
CELLS = (
    ("pearl", "default"),
    ("rl2", "default"),
    ("varibad", "default"),
    ("metacard", "default"),
    ("metacard", "no-lcard"),  # β = 0: L_CARD left out of the encoder's graph
    ("metacard", "full"),  # φ(s', z) with the forward and inverse models, absent by default on these envs
    ("sfc", "default"),
    ("sfc", "critic-trains-encoder"),  # the Q loss routed into the encoder as well
    ("ccm", "default"),
    ("sac", "default"),
    ("oracle", "default"),
)
BUDGET = "smoke"
HASHES = "config_hashes.json"

FINDER = r"""
import hashlib, importlib, json, pkgutil, sys
import harness

KNOWN = {"resolve": ("harness.config.run_config", "harness.config"),
         "get_method": ("harness.config.registry", "harness.registry")}

def find(name):
    # the harness's run-config resolver and method registry, wherever its modules are
    for module in KNOWN[name]:
        try:
            return getattr(importlib.import_module(module), name)
        except (ImportError, AttributeError):
            pass
    for info in pkgutil.walk_packages(harness.__path__, "harness."):
        found = getattr(importlib.import_module(info.name), name, None)
        if callable(found):
            return found
    raise SystemExit(f"no harness module defines {name}")
"""

HASH_SCRIPT = (
    FINDER
    + r"""
resolve = find("resolve")
methods, envs, budgets = json.loads(sys.argv[1])
table = {}
for method, variants in methods.items():
    for variant in variants:
        for env in envs:
            for budget in budgets:
                try:
                    value = resolve(method, env, 0, budget, variant).config_hash
                except Exception as error:  # a combination the code refuses: its message is the value
                    value = f"error: {type(error).__name__}: {error}"
                table[f"{method}/{variant}/{env}/{budget}"] = value
print(json.dumps(table, indent=1, sort_keys=True))
"""
)

DIGEST_SCRIPT = (
    FINDER
    + r"""
import numpy as np
import torch
from metacard.core.types import TrainBatch, TransitionBatch

torch.set_num_threads(1)
torch.use_deterministic_algorithms(True)
resolve, get_method = find("resolve"), find("get_method")
OBS, ACT, UPDATES = 3, 2, 4

def part(t, n, g):
    term = (torch.rand(t, n, 1, generator=g) < 0.2).float()
    return TransitionBatch(torch.randn(t, n, OBS, generator=g), torch.rand(t, n, ACT, generator=g) * 2 - 1,
                           torch.randn(t, n, 1, generator=g), torch.randn(t, n, OBS, generator=g), term)

def feed(h, x):
    if isinstance(x, dict):
        for key, value in x.items():
            h.update(repr(key).encode())
            feed(h, value)
    elif isinstance(x, (list, tuple)):
        for value in x:
            feed(h, value)
    elif isinstance(x, torch.Tensor):
        h.update(f"{x.dtype}{list(x.shape)}".encode() + x.detach().cpu().contiguous().numpy().tobytes())
    elif isinstance(x, np.ndarray):
        h.update(f"{x.dtype}{list(x.shape)}".encode() + np.ascontiguousarray(x).tobytes())
    else:
        h.update(repr(x).encode())

table = {}
for index, (method, variant, overrides) in enumerate(json.loads(sys.argv[1])):
    for k in (1, 2):
        cfg = resolve(method, "point-robot", 0, "smoke", variant, overrides).algo
        agent = get_method(method).build_seeds(cfg, OBS, ACT, list(range(k)), torch.device("cpu"))
        g, h = torch.Generator().manual_seed(1000 + index), hashlib.sha256()
        for _ in range(UPDATES):
            ds, per = agent.data_spec, []
            for _ in range(k):
                extra = part(ds.meta_batch, ds.context_size, g) if ds.num_context_draws > 1 else None
                context, rl = part(ds.meta_batch, ds.context_size, g), part(ds.meta_batch, ds.batch_size, g)
                per.append(TrainBatch(torch.arange(ds.meta_batch), context, rl, extra))
            feed(h, agent.update(TrainBatch.stack(per)))
        agent.reset(2 * k, [torch.Generator().manual_seed(7 + s) for s in range(k)])
        feed(h, agent.act(np.random.default_rng(0).standard_normal((2 * k, OBS)).astype(np.float32), False))
        feed(h, agent.state_dict())
        table[f"{method}/{variant}/{json.dumps(overrides, sort_keys=True)}/K={k}"] = h.hexdigest()[:16]
print(json.dumps(table, indent=1))
"""
)
DIGESTS = "update_digests.json"
DIGEST_CASES = [
    # (method, variant, overrides): every SAC-family cell, and the options the smoke runs leave unexercised
    *((m, v, {}) for m, v in CELLS if m not in ("rl2", "varibad", "ccm")),
    ("metacard", "scale-free", {"algo.entropy_backup": True, "algo.kl_reduction": "mean"}),
    ("metacard", "default", {"algo.sac.learn_temperature": False, "algo.diagnostics_every": 1}),
    ("pearl", "default", {"algo.sac.learn_temperature": True}),
    ("sfc", "default", {"algo.sac.learn_temperature": True}),
    ("ccm", "default", {"algo.pretrain_steps": 2}),  # two pre-training updates, then two RL updates
    (
        "ccm",
        "default",
        {
            "algo.pretrain_steps": 1,
            "algo.contrastive_updates": "pretrain-only",
            "algo.encoder.information_bottleneck": True,
            "algo.sac.learn_temperature": True,
        },
    ),
]
"""What `update_digests` hashes: the statistics of four updates on random batches, the actions after them and
the whole agent state (one seed, and two merged), so a change too small to move a smoke run's evaluations
(a last-bit difference in a target network) still shows."""


def _env() -> dict[str, str]:
    """The environment of every child: the working directory's code first, no MLflow system metrics."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (os.getcwd(), env.get("PYTHONPATH", "")) if p)
    env["MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING"] = "false"
    return env


def _python(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, env=_env(), check=check)


def cell_name(method: str, variant: str) -> str:
    return method if variant == "default" else f"{method}-{variant}"


def record_file(outdir: Path, env: str, method: str, variant: str) -> Path:
    return outdir / BUDGET / env / cell_name(method, variant) / "seed0.json"


def listing() -> tuple[dict[str, list[str]], list[str], list[str]]:
    """(methods with their variants, envs, budgets) as ``harness list`` prints them."""
    methods: dict[str, list[str]] = {}
    envs: list[str] = []
    budgets: list[str] = []
    section = None
    for line in _python("-m", "harness.cli", "list").stdout.splitlines():
        if line.startswith("methods"):
            section = "methods"
        elif line.startswith("envs:"):
            section = "envs"
        elif line.startswith("budgets:"):
            budgets = line.split(":", 1)[1].split()
        elif section == "methods":
            name, *variants = line.split()
            methods[name] = variants
        elif section == "envs":
            envs += line.split(":", 1)[1].split()
    if not (methods and envs and budgets):
        raise SystemExit("same_numbers: could not read methods, envs and budgets from `harness list`")
    return methods, envs, budgets


def config_hashes() -> dict[str, str]:
    """``method/variant/env/budget`` -> config hash (or the error the code raises for it), nothing trained."""
    return json.loads(_python("-c", HASH_SCRIPT, json.dumps(listing())).stdout)


def update_digests() -> dict[str, str]:
    """``method/variant/overrides/K=k`` -> SHA-256 prefix of four updates and the agent state (`DIGEST_CASES`)."""
    return json.loads(_python("-c", DIGEST_SCRIPT, json.dumps(DIGEST_CASES)).stdout)


def record(outdir: Path) -> int:
    outdir.mkdir(parents=True, exist_ok=True)
    (outdir / HASHES).write_text(json.dumps(config_hashes(), indent=1, sort_keys=True) + "\n")
    (outdir / DIGESTS).write_text(json.dumps(update_digests(), indent=1) + "\n")
    print(f"same_numbers: wrote {outdir / HASHES} and {outdir / DIGESTS}", flush=True)
    scratch = Path(tempfile.mkdtemp(prefix="same-numbers-"))
    uri = f"sqlite:///{scratch / 'store.db'}"
    failed = []
    for env in ENVS:
        for method, variant in CELLS:
            target = record_file(outdir, env, method, variant)
            if target.exists():
                print(f"same_numbers: {target} exists, skipped", flush=True)
                continue
            start = time.perf_counter()
            run = _python(
                *("-m", "harness.cli", "run", "--method", method, "--variant", variant, "--env", env),
                *("--seed", "0", "--budget", BUDGET, "--threads", "1", "--tracking-uri", uri),
                *("--checkpoint-dir", str(scratch / "checkpoints"), "--no-progress"),
                check=False,
            )
            if run.returncode != 0:
                failed.append(f"{env} {cell_name(method, variant)}")
                print(f"same_numbers: FAILED {env} {cell_name(method, variant)}:\n{run.stderr[-2000:]}", flush=True)
                continue
            _python("-m", "reports", "export", "--tracking-uri", uri, "--budget", BUDGET, "--out", str(outdir))
            took = time.perf_counter() - start
            print(f"same_numbers: {target} ({took:.0f} s)", flush=True)
    if failed:
        print(f"same_numbers: {len(failed)} cell(s) failed: {', '.join(failed)}")
        return 1
    return 0


def reproduce(path: Path) -> tuple[bool, str]:
    """(identical, the verdict line) of ``harness reproduce`` over all of the record's evaluations."""
    evaluations = len(json.loads(path.read_text())["evaluations"]["env_steps"])
    run = _python("-m", "harness.cli", "reproduce", str(path), "--evals", str(evaluations), check=False)
    lines = run.stdout.strip().splitlines()
    verdict = lines[-1] if lines else (run.stderr.strip().splitlines() or ["no output"])[-1]
    return run.returncode == 0 and verdict.startswith("identical"), verdict


def check(outdir: Path, skip_runs: bool, only: list[str] | None = None) -> int:
    rows: list[tuple[str, bool, str]] = []
    paths = [] if skip_runs else sorted(outdir.glob(f"{BUDGET}/*/*/seed*.json"))
    for path in [p for p in paths if not only or any(o in str(p.relative_to(outdir)) for o in only)]:
        same, verdict = reproduce(path)
        rows.append((str(path.relative_to(outdir)), same, verdict))
        print(f"{'IDENTICAL' if same else 'DIFFERENT':<10} {rows[-1][0]:<58} {verdict[:80]}", flush=True)
    for name, compute in ((HASHES, config_hashes), (DIGESTS, update_digests)):
        reference, now = json.loads((outdir / name).read_text()), compute()
        changed = sorted(k for k in reference.keys() | now.keys() if reference.get(k) != now.get(k))
        rows.append((f"{name} ({len(reference)} cells)", not changed, f"{len(changed)} differ"))
        print(f"{'IDENTICAL' if not changed else 'DIFFERENT':<10} {rows[-1][0]:<58} {rows[-1][2]}", flush=True)
        for key in changed[:20]:
            print(f"    {key}: {reference.get(key)} -> {now.get(key)}")
    bad = [name for name, same, _ in rows if not same]
    if not skip_runs and len(rows) == 2:
        print(f"same_numbers: no records under {outdir / BUDGET}")
        return 1
    print(
        f"same_numbers: {len(rows) - len(bad)} of {len(rows)} identical"
        + (f"; different: {', '.join(bad)}" if bad else "")
    )
    return 1 if bad else 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("record", help="train and export the reference runs, write the hash table").add_argument(
        "outdir", type=Path
    )
    c = sub.add_parser("check", help="rerun every record and the hash table against this code")
    c.add_argument("outdir", type=Path)
    c.add_argument("--hashes-only", action="store_true", help="compare the two tables only, rerun no record")
    c.add_argument("--only", nargs="+", metavar="TEXT", help="rerun only the records whose path contains a TEXT")
    args = parser.parse_args(argv)
    outdir = args.outdir.resolve()
    if args.command == "record":
        return record(outdir)
    return check(outdir, args.hashes_only, args.only)


if __name__ == "__main__":
    sys.exit(main())
