"""reports works from tracked data alone: it imports no method or harness code."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

ALLOWED = {"numpy", "pandas", "scipy", "sklearn", "matplotlib", "mlflow", "reports"}
PACKAGE = Path(__file__).parents[1] / "reports"


def _imported_roots(path: Path) -> set[str]:
    roots = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            roots |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            roots.add(node.module.split(".")[0])
    return roots


def test_reports_imports_only_the_scientific_stack_and_mlflow() -> None:
    modules = sorted(PACKAGE.rglob("*.py"))
    assert modules, "reports package not found"
    foreign = {
        f"{path.name}: {root}"
        for path in modules
        for root in _imported_roots(path) - ALLOWED - set(sys.stdlib_module_names)
    }
    assert not foreign


def test_the_paper_task_lists_of_reports_are_the_harness_suites() -> None:
    # reports cannot import harness.suites, so it keeps its own copy of the paper's task order: one
    # list edited without the other would put a task in the wrong table or drop it to "unknown"
    from harness.suites import ML1_CONTROL_ENVS, ML1_ENVS, MUJOCO_ENVS
    from harness.suites.inference import GOAL_REVEALED_ENVS
    from reports import labels

    assert labels.ML1_ENVS == ML1_ENVS
    assert labels.ML1_CONTROL_ENVS == ML1_CONTROL_ENVS
    assert labels.MUJOCO_ENVS == MUJOCO_ENVS
    assert labels.GOAL_REVEALED_ENVS == frozenset(GOAL_REVEALED_ENVS)  # measured by harness envs --inference
