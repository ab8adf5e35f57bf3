"""Methods are built from the core, not from each other (docs/architecture.md, `metacard/core`): no method module
imports another, and the SAC-family agents inherit the acting contract `SetEncoderAgent` and nothing else."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

from metacard.core.acting import SetEncoderAgent

ROOT = Path(__file__).resolve().parents[1]
SHARED = {"baselines.ppo", "baselines.recurrent"}
"""The on-policy cores RL² and variBAD share: infrastructure, not methods."""
SAC_FAMILY = {
    "metacard.agent": "MetaCARDAgent",
    "metacard.core.pearl": "PEARLAgent",
    "baselines.sfc": "SFCAgent",
    "baselines.ccm": "CCMAgent",
}


def _project_imports(path: Path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
    return {m for m in found if m.split(".")[0] in ("baselines", "metacard")}


def test_no_method_module_imports_another_method_module() -> None:
    methods = {f"baselines.{p.stem}": p for p in (ROOT / "baselines").glob("*.py") if p.stem != "__init__"}
    methods = {m: p for m, p in methods.items() if m not in SHARED}
    methods |= {m: ROOT / "metacard" / f"{m.split('.')[1]}.py" for m in ("metacard.agent",)}
    bad = {m: sorted(_project_imports(p) & (methods.keys() - {m})) for m, p in methods.items()}
    assert {m: v for m, v in bad.items() if v} == {}
    # and MetaCARD's own modules stay MetaCARD's
    outside = {
        m: sorted(d for d in _project_imports(p) if d.startswith("metacard.") and not d.startswith("metacard.core"))
        for m, p in methods.items()
        if m.startswith("baselines.")
    }
    assert {m: v for m, v in outside.items() if v} == {}


@pytest.mark.parametrize("module", sorted(SAC_FAMILY))
def test_sac_family_agents_inherit_the_acting_contract_alone(module: str) -> None:
    agent = getattr(importlib.import_module(module), SAC_FAMILY[module])
    assert agent.__mro__[1:] == (SetEncoderAgent, object)
