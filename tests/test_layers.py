"""The folder tree is the architecture (docs/architecture.md): who may import whom inside the project, pinned
on the source. The rules between top-level packages and third-party libraries are tests/test_repo.py's.

Every import counts, module-level or inside a function (a lazy import is still a dependency); only
``if TYPE_CHECKING:`` blocks are skipped, since they never run."""

from __future__ import annotations

import ast
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
PACKAGES = ("harness", "reports", "metacard", "baselines")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


@cache
def modules() -> dict[str, Path]:
    return {_module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _imported(name: str, tree: ast.AST) -> set[str]:
    """The project modules ``name`` imports (``from a import b`` counts ``a.b`` where that is a module)."""
    known = modules()
    found: set[str] = set()
    package = name if known[name].name == "__init__.py" else name.rpartition(".")[0]

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(
                    package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else [])
                )
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return {m for m in found if m in known and m != name}


@cache
def graph() -> dict[str, frozenset[str]]:
    return {name: frozenset(_imported(name, ast.parse(path.read_text()))) for name, path in modules().items()}


def _importers_of(prefix: str) -> dict[str, set[str]]:
    return {m: {d for d in deps if d == prefix or d.startswith(prefix + ".")} for m, deps in graph().items()}


def _inside(module: str, *prefixes: str) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def test_the_scan_sees_real_imports() -> None:
    # A check that finds nothing proves nothing: known edges, one of them a function-level import.
    assert "harness.store.checkpoint" in graph()["harness.run"]
    assert "reports.pipeline" in graph()["harness.studies.report"]  # imported inside a function
    assert "harness.suites.metaworld_ml1" in graph()["harness.suites"]  # lazily, by name


def test_no_import_cycle() -> None:
    g = graph()
    state: dict[str, int] = {}
    stack: list[str] = []

    def walk(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for d in sorted(g[m]):
            if state.get(d) == 1:
                cycle = stack[stack.index(d) :] + [d]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if d not in state:
                walk(d)
        stack.pop()
        state[m] = 2

    for m in sorted(g):
        if m not in state:
            walk(m)


def test_only_the_cli_reaches_into_studies() -> None:
    outside = {
        m: deps
        for m, deps in _importers_of("harness.studies").items()
        if deps and not _inside(m, "harness.studies", "harness.cli")
    }
    assert outside == {}


def test_harness_calls_reports_in_one_place() -> None:
    callers = {m for m, deps in _importers_of("reports").items() if deps and _inside(m, "harness")}
    assert callers == {"harness.studies.report"}


@pytest.mark.parametrize(
    ("layer", "forbidden"),
    [
        # the store is infrastructure: no run, no config, no training
        ("harness.store", ("harness.config", "harness.training", "harness.suites", "harness.run", "harness.studies")),
        # training knows the config and the suites, not where results go
        ("harness.training", ("harness.store", "harness.run", "harness.reproduce", "harness.studies")),
        ("harness.suites", ("harness.config", "harness.training", "harness.store", "harness.run")),
        # the config is values: it names suites and methods, never the loops that read it
        ("harness.config", ("harness.training", "harness.store", "harness.run", "harness.studies")),
    ],
)
def test_layer_imports(layer: str, forbidden: tuple[str, ...]) -> None:
    bad = {
        m: sorted(d for d in deps if _inside(d, *forbidden))
        for m, deps in graph().items()
        if _inside(m, layer) and any(_inside(d, *forbidden) for d in deps)
    }
    assert bad == {}


def test_the_loops_know_neither_the_budgets_nor_the_trainer_that_picks_them() -> None:
    g = graph()
    loops = ("harness.training.offpolicy", "harness.training.onpolicy")
    assert all("harness.config.budgets" not in g[m] and "harness.training.trainer" not in g[m] for m in loops)
