"""A run's final score over its last K evaluations (`reports.collect.final_over_last`, ``--final-window``):
the mean of the last K values by env step, every table and caption using it, and K < 1 refused."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from reports.cli import main as reports_main
from reports.collect import CURVE_COLUMNS, EVAL_METRICS, RUN_COLUMNS, final_over_last
from reports.errors import ReportInputError

FIXTURES = Path(__file__).parent / "fixtures" / "results"


def _frames() -> tuple[pd.DataFrame, pd.DataFrame]:
    """Two runs: "a" logged test success at steps 30, 10, 20 (out of order) and "b" once; neither a return."""
    runs = pd.DataFrame([{c: None for c in RUN_COLUMNS} | {"run_id": r} for r in ("a", "b")], columns=list(RUN_COLUMNS))
    for key in EVAL_METRICS:
        runs[key] = float("nan")
    runs["eval/test/success_rate"] = [0.9, 0.4]  # the last values, as the runs frame holds them
    points = [("a", 30, 0.9), ("a", 10, 0.1), ("a", 20, 0.5), ("b", 10, 0.4)]
    curves = pd.DataFrame(
        [{c: None for c in CURVE_COLUMNS} | {"run_id": r, "split": "test", "metric": "success_rate", "step": s,
                                             "value": v} for r, s, v in points],
        columns=list(CURVE_COLUMNS),
    )  # fmt: skip
    return runs, curves


def test_the_mean_of_the_last_k_values_by_step() -> None:
    runs, curves = _frames()
    two = final_over_last(runs, curves, 2)
    assert two["eval/test/success_rate"].tolist() == pytest.approx([0.7, 0.4])  # (0.5 + 0.9) / 2; b has one
    assert final_over_last(runs, curves, 5)["eval/test/success_rate"].tolist() == pytest.approx([0.5, 0.4])
    assert two["eval/test/return"].isna().all()  # never logged: still NaN
    assert runs["eval/test/success_rate"].tolist() == [0.9, 0.4]  # the input is not modified
    pd.testing.assert_frame_equal(final_over_last(runs, curves, 1), runs)


def test_a_window_below_one_is_refused() -> None:
    runs, curves = _frames()
    with pytest.raises(ReportInputError, match="at least 1 evaluation, not 0"):
        final_over_last(runs, curves, 0)


def _last_two(path: Path, key: str) -> float:
    return float(np.mean(json.loads(path.read_text(encoding="utf-8"))["evaluations"]["metrics"][key][-2:]))


def test_table1_cells_and_caption_use_the_window(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = ["table", "--results", str(FIXTURES), "--out", str(tmp_path), "--reps", "50", "--final-window", "2"]
    assert reports_main(args) == 0
    toy = (tmp_path / "table1.md").read_text(encoding="utf-8").split("## Other tasks")[1]
    seeds = [
        _last_two(FIXTURES / "smoke" / "point-robot" / "pearl" / f"seed{s}.json", "eval/test/return") for s in (0, 1)
    ]
    mean, se = np.mean(seeds), np.std(seeds, ddof=1) / np.sqrt(2)
    pearl = next(line for line in toy.splitlines() if line.startswith("| PEARL |"))
    assert pearl.split("|")[3].strip().strip("*") == f"{mean:.2f} ± {se:.2f}"  # Point-Robot Test
    assert "(each run's mean over its last 2 evaluations)" in toy
    gain = (tmp_path / "adaptation.md").read_text(encoding="utf-8")
    assert "(each run's mean over its last 2 evaluations)" in gain


def test_the_cli_refuses_a_zero_window_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = ["table", "--results", str(FIXTURES), "--out", str(tmp_path), "--final-window", "0"]
    assert reports_main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["reports: error: the final window must be at least 1 evaluation, not 0"]
