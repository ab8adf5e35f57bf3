"""Checkpoint compatibility: every method's agent keeps the `state_dict` layout its checkpoints were written with.

Checkpoints hold weights only, keyed by module and optimiser names (docs/architecture.md, "Checkpoints run no
code"), so a renamed network, a reordered optimiser group or a moved parameter would make every saved run
unloadable or, worse, load Adam moments onto the wrong parameters. Each agent is built at the smoke budget for
point-robot's sizes (one seed, and two merged seeds), the SAC-family agents after two updates (so Adam's
per-parameter state exists); every leaf of its state is described by path, type and shape and compared with
``tests/fixtures/agent_state_keys.json``.

Regenerate the fixture only for an intended layout change:
``python tests/test_agent_state_keys.py --write``.
"""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path
from typing import Any

import pytest
import torch

from harness.config.registry import METHOD_MODULES
from metacard.core.config import with_overrides
from metacard.core.method import MethodSpec
from metacard.core.types import DataSpec, TrainBatch, TransitionBatch

FIXTURE = Path(__file__).parent / "fixtures" / "agent_state_keys.json"
OBS_DIM, ACT_DIM = 2, 2  # point-robot
ORACLE_OBS_DIM = 4  # point-robot with its goal appended (suite.observe_task)
UPDATES = 2
OVERRIDES = {"ccm": {"pretrain_steps": 1}}
"""CCM's first smoke updates pre-train the encoder only: one pre-training update, then an RL update."""


def _transitions(t: int, n: int, obs_dim: int, g: torch.Generator) -> TransitionBatch:
    return TransitionBatch(
        obs=torch.randn(t, n, obs_dim, generator=g),
        act=torch.rand(t, n, ACT_DIM, generator=g) * 2 - 1,
        rew=torch.randn(t, n, 1, generator=g),
        next_obs=torch.randn(t, n, obs_dim, generator=g),
        terminated=torch.zeros(t, n, 1),
    )


def _batch(spec: DataSpec, obs_dim: int, num_seeds: int, g: torch.Generator) -> TrainBatch:
    """Random transitions of the spec's shapes, the same for every seed [K, T, *]."""
    t = spec.meta_batch
    context = _transitions(t, spec.context_size, obs_dim, g)
    rl = _transitions(t, spec.batch_size, obs_dim, g)
    extra = _transitions(t, spec.context_size, obs_dim, g) if spec.num_context_draws > 1 else None
    return TrainBatch.stack([TrainBatch(torch.zeros(t, dtype=torch.long), context, rl, extra)] * num_seeds)


def describe(state: Any, prefix: str = "") -> dict[str, str]:
    """Every leaf of a (nested) state by its path: tensors as dtype and shape, other values by type."""
    if isinstance(state, dict):
        out: dict[str, str] = {}
        for key, value in state.items():
            out.update(describe(value, f"{prefix}{key}/"))
        return out
    if isinstance(state, list | tuple):
        if all(isinstance(v, int) for v in state) and state:  # an optimiser group's parameter indices
            return {prefix.rstrip("/"): f"{type(state).__name__} of {len(state)} int"}
        out = {}
        for i, value in enumerate(state):
            out.update(describe(value, f"{prefix}{i}/"))
        return out or {prefix.rstrip("/"): f"empty {type(state).__name__}"}
    if isinstance(state, torch.Tensor):
        return {prefix.rstrip("/"): f"{str(state.dtype).removeprefix('torch.')}{list(state.shape)}"}
    return {prefix.rstrip("/"): type(state).__name__}


def layout(method: str, num_seeds: int) -> dict[str, str]:
    spec: MethodSpec = importlib.import_module(METHOD_MODULES[method]).METHOD
    cfg = with_overrides(spec.for_task_family(spec.config_cls(), "reward"), dict(spec.budget_overrides["smoke"]))
    cfg = with_overrides(cfg, OVERRIDES.get(method, {}))
    obs_dim = ORACLE_OBS_DIM if method == "oracle" else OBS_DIM
    agent = spec.build_seeds(cfg, obs_dim, ACT_DIM, list(range(num_seeds)), torch.device("cpu"))
    if spec.family == "off-policy":
        g = torch.Generator().manual_seed(0)
        for _ in range(UPDATES):
            agent.update(_batch(agent.data_spec, obs_dim, num_seeds, g))
    return describe(agent.state_dict())


def all_layouts() -> dict[str, dict[str, str]]:
    return {f"{m}/K={k}": layout(m, k) for m in METHOD_MODULES for k in (1, 2)}


@pytest.mark.parametrize("num_seeds", [1, 2])
@pytest.mark.parametrize("method", list(METHOD_MODULES))
def test_agent_state_dict_layout_is_unchanged(method: str, num_seeds: int) -> None:
    expected = json.loads(FIXTURE.read_text())[f"{method}/K={num_seeds}"]
    actual = layout(method, num_seeds)
    missing = sorted(set(expected) - set(actual))
    added = sorted(set(actual) - set(expected))
    changed = sorted(k for k in set(expected) & set(actual) if expected[k] != actual[k])
    assert not (missing or added or changed), f"missing {missing[:8]}, added {added[:8]}, changed {changed[:8]}"
    assert list(actual) == list(expected), "same keys in another order"


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        raise SystemExit(__doc__)
    torch.set_num_threads(1)
    FIXTURE.write_text(json.dumps(all_layouts(), indent=1) + "\n")
    print(f"wrote {FIXTURE}")
