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


WORK_REFERENCES = re.compile(
    r"\b[Ss]essions?[ -]?[0-9]"  # a numbered work session, or a range of them
    r"|\b[Tt]his session\b"
    r"|\b[Ii]ssues? ?#?[0-9]"  # an issue by number, with or without the hash
    r"|\(#[0-9]+\)"
    r"|(?<![\w/&#])#[0-9]{1,4}\b"  # a bare number reference; owner/repo#N links and colours pass
    r"|\b[Pp]lanners?\b"
    r"|\b[Cc]losing notes?\b"
)
"""How the work was organised, which a reader cannot check: the commit, config hash, date or command is."""


def _prose_and_code() -> list[Path]:
    docs = {*ROOT.glob("docs/*.md"), *ROOT.glob("docs/**/*.md"), ROOT / "README.md"}
    code = {
        p for d in ("harness", "metacard", "baselines", "reports", "bench", "tests") for p in (ROOT / d).rglob("*.py")
    }
    tooling = {ROOT / "noxfile.py", ROOT / "pyproject.toml", ROOT / ".ci" / "run", *ROOT.glob("constraints/*.txt")}
    return sorted(p for p in docs | code | tooling if p.is_file())


def test_docs_and_code_name_no_work_sessions_issue_numbers_or_planning_roles() -> None:
    found = [
        f"{p.relative_to(ROOT)}:{i}: {line.strip()}"
        for p in _prose_and_code()
        for i, line in enumerate(p.read_text().splitlines(), 1)
        if WORK_REFERENCES.search(line)
    ]
    assert found == [], "\n".join(found)
