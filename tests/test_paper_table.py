"""The paper's Table 1 as reported (reports/paper.py): every entry as the paper's text prints it, and the page's
last section lays it out as our Table 1's ML1 block."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from reports.labels import ML1_ENVS, PAPER_METHOD_ORDER, env_label
from reports.page import paper_section
from reports.paper import PAPER_TABLE1, build_paper_table1

PAPER_TEXT = Path(__file__).parents[1].parent / "shared" / "seeds" / "000_1d3090884bfc863e.txt"
ROW_NAMES = {"RL ²": "rl2", "variBAD": "varibad", "CCM": "ccm", "PEARL": "pearl", "SFC": "sfc", "MetaCARD": "metacard"}


def _parse_paper_table1(text: str) -> dict[tuple[str, str], tuple[float, ...]]:
    """The two halves of the paper's Table 1: a line of four task names, a Train/Test line, six method rows of
    eight "mean±se" cells, tab-separated; up to the "Table 1:" caption."""
    lines = text.splitlines()
    first = next(i for i, line in enumerate(lines) if line.startswith("\tDoor-Unlock\t"))
    entries: dict[tuple[str, str], tuple[float, ...]] = {}
    envs: list[str] = []
    for line in lines[first:]:
        if line.startswith("Table 1:"):
            break
        cells = line.split("\t")
        if line.startswith("\t") and "Train" not in line:
            envs = [cell.lower() for cell in cells if cell]
        elif cells[0] in ROW_NAMES:
            values = [tuple(float(x) for x in re.split(r"\s*±\s*", cell)) for cell in cells[1:]]
            for k, env in enumerate(envs):
                entries[(ROW_NAMES[cells[0]], env)] = values[2 * k] + values[2 * k + 1]
    return entries


def test_every_entry_is_the_papers_own() -> None:
    if not PAPER_TEXT.exists():
        pytest.skip(f"the paper's text is not beside the checkout ({PAPER_TEXT})")
    assert _parse_paper_table1(PAPER_TEXT.read_text(encoding="utf-8")) == PAPER_TABLE1
    assert set(PAPER_TABLE1) == {(m, e) for m in PAPER_METHOD_ORDER for e in ML1_ENVS}  # 6 methods x 8 tasks


def test_the_page_ends_with_the_papers_table_in_our_layout() -> None:
    table = build_paper_table1()
    assert [row.label for row in table.rows] == ["RL²", "variBAD", "CCM", "PEARL", "SFC", "MetaCARD"]
    assert table.groups == tuple(env_label(env) for env in ML1_ENVS)
    door_lock_test = table.column("Door-Lock", "Test")
    assert [cell.text for cell in door_lock_test][3:] == ["53.10 ± 48.56", "55.33 ± 9.26", "97.67 ± 3.70"]
    assert [cell.best for cell in door_lock_test] == [False] * 5 + [True]
    # faucet-close train: MetaCARD 100.00, PEARL 99.67, variBAD 99.47 -- only the best is bold at 2 decimals
    assert [cell.best for cell in table.column("Faucet-Close", "Train")] == [False] * 5 + [True]
    section = paper_section()
    assert section.startswith("## The paper's Table 1 (as reported)\n\n| Method | Door-Unlock Train |")
    assert "| SFC | 16.93 ± 7.17 | 17.00 ± 11.64 | 1.40 ± 1.51 |" in section
