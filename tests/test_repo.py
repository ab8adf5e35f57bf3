"""Repository rules: layer imports point downward, and CI runs what the README promises."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = {
    "metacard": ("harness", "reports", "baselines", "mlflow", "gymnasium", "metaworld", "mujoco", "optuna"),
    "baselines": ("harness", "reports", "mlflow", "gymnasium", "metaworld", "mujoco", "optuna"),
    "reports": ("metacard", "baselines", "harness", "torch"),
}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_layers_import_downward_only(package: str) -> None:
    bad = {
        str(p.relative_to(ROOT)): sorted(_imports(p) & set(FORBIDDEN[package])) for p in (ROOT / package).rglob("*.py")
    }
    assert {k: v for k, v in bad.items() if v} == {}


def test_metacard_core_does_not_import_the_method() -> None:
    for p in (ROOT / "metacard" / "core").rglob("*.py"):
        tree = ast.parse(p.read_text())
        mods = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
        assert all(not m.startswith("metacard.") or m.startswith("metacard.core") for m in mods), p


def test_ci_installs_and_tests_exactly_as_the_readme_says() -> None:
    readme = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```bash\n(.*?)\n```", readme, re.S)
    install_and_run, test_command = blocks[0], blocks[1]
    ci = (ROOT / ".ci" / "run").read_text()
    assert test_command.strip() in ci.splitlines()
    install = install_and_run.split("&&")[1].strip()
    assert install.replace(" -q", "") in [line.replace(" -q", "") for line in ci.splitlines()]
