"""docs/results.md is what `nox -s results_page` renders from the committed results/ (never typed by hand)."""

from __future__ import annotations

from pathlib import Path

from reports.cli import main
from reports.page import render_page

ROOT = Path(__file__).parents[1]
FIXTURES = Path(__file__).parent / "fixtures" / "results"


def test_the_committed_page_is_what_the_committed_data_renders(monkeypatch) -> None:
    monkeypatch.chdir(ROOT)  # the page names files relative to the repository root
    page = (ROOT / "docs" / "results.md").read_text(encoding="utf-8")
    assert page == render_page(Path("results")), "docs/results.md is stale or edited by hand: run nox -s results_page"


def test_page_check_fails_on_one_edited_number(tmp_path: Path, monkeypatch, capsys) -> None:
    monkeypatch.chdir(FIXTURES.parent)
    page = tmp_path / "results.md"
    assert main(["page", "--results", "results", "--out", str(page)]) == 0
    assert main(["page", "--results", "results", "--out", str(page), "--check"]) == 0
    text = page.read_text(encoding="utf-8")
    assert "| PEARL | -20.03 ± 0.13 | -20.04 ± 0.15 |" in text  # Table 1, Point-Robot, from the fixture dataset
    page.write_text(text.replace("-20.04 ± 0.15", "-20.03 ± 0.15", 1), encoding="utf-8")
    assert main(["page", "--results", "results", "--out", str(page), "--check"]) == 1
    assert "differs from results/" in capsys.readouterr().out


def test_the_readmes_dataset_command_renders_the_published_table(tmp_path: Path, monkeypatch) -> None:
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    command = next(line for line in readme.splitlines() if line.startswith("python -m reports table --results"))
    argv = command.split("#")[0].split()[3:]
    monkeypatch.chdir(ROOT)
    assert main([*argv, "--out", str(tmp_path), "--reps", "100"]) == 0
    assert "SAC (memoryless)" in (tmp_path / "table1.md").read_text(encoding="utf-8")
