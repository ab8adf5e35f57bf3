r"""Table 1 and the aggregate table rebuilt from a real SQLite MLflow store.

The fixture store holds, per (method, variant, env, seed), one FINISHED run of budget
"small" whose evaluation metrics end (at the greatest step) on the values in ``FINALS``;
plus runs a report must ignore or refuse: unfinished ones, a "smoke" duplicate (another
configuration in the same cell), a run without benchmark tags. Expected numbers are worked
out in ``tests/fixtures/reports``; the rendered Table 1 in every format is pinned there
(golden files: caption without a "Table 1:" prefix, ``\label``, booktabs, math minus,
UTF-8 charset, the single-seed cells).
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from mlflow import MlflowClient
from mlflow.entities import Metric
from scipy import stats

from reports.ablation import ablation_envs, build_ablation
from reports.cli import main
from reports.collect import load_curves, load_runs
from reports.errors import ReportInputError
from reports.pipeline import render_all
from reports.render import HTML_STYLE, MISSING, html_document, to_html, to_latex, to_markdown
from reports.stats import difference_of_means_ci, score_matrix, welch_interval
from reports.tables import build_aggregate, build_table1

GOLDEN_DIR = Path(__file__).parent / "fixtures" / "reports"
GOLDEN = GOLDEN_DIR / "table1.md"
EXPERIMENT = "paper-table"
SUITES = {"door-close": "metaworld-ml1", "button-press": "metaworld-ml1", "half-cheetah-dir": "mujoco"}
FINALS: dict[tuple[str, str, str], tuple[list[float], list[float]]] = {
    # (method, variant, env): (final train score per seed, final test score per seed)
    ("metacard", "default", "door-close"): ([0.9, 1.0, 0.8], [1.0, 1.0, 1.0]),
    ("metacard", "default", "button-press"): ([0.5, 0.7, 0.6], [0.4, 0.6, 0.5]),
    ("metacard", "default", "half-cheetah-dir"): ([-100.0, -80.0, -90.0], [-120.0, -100.0, -110.0]),
    ("metacard", "no-lcard", "door-close"): ([0.6, 0.7, 0.8], [0.5, 0.5, 0.8]),
    ("metacard", "no-lcard", "button-press"): ([0.2, 0.2, 0.2], [0.1, 0.2, 0.3]),
    ("pearl", "default", "door-close"): ([1.0, 1.0, 0.7], [0.9, 0.9, 0.9]),
    ("pearl", "default", "button-press"): ([0.8, 0.9, 1.0], [0.7, 0.8, 0.9]),
    ("pearl", "default", "half-cheetah-dir"): ([-50.0, -60.0, -70.0], [-150.0, -140.0, -130.0]),
    ("sfc", "default", "door-close"): ([0.0, 0.1, 0.2], [0.0, 0.0, 0.3]),
    ("sfc", "default", "half-cheetah-dir"): ([-200.0, -190.0, -210.0], [-100.0, -90.0, -80.0]),
    ("rl2", "default", "door-close"): ([0.3, 0.3, 0.3], [0.2, 0.2, 0.2]),
    ("zeta", "default", "door-close"): ([0.5], [0.4]),
}
STEPS = (0, 5_000, 10_000)


def _metrics(env: str, seed: int, train: float, test: float) -> list[Metric]:
    """Curves rising to the final values, logged last step first (so the final value is not
    the last one logged); seeds evaluate at slightly different steps."""
    metric = "return" if SUITES[env] == "mujoco" else "success_rate"
    metrics = []
    for i, step in enumerate(reversed(STEPS)):
        fraction = 1.0 - i / 2  # 1, 0.5, 0 for steps 10k, 5k, 0
        for split, final in (("train", train), ("test", test)):
            value = final * fraction if metric == "success_rate" else final - 100.0 * (1 - fraction)
            metrics.append(Metric(f"eval/{split}/{metric}", value, 1_000 + i, step + 10 * seed * (step > 0)))
    return metrics


def _tags(method: str, variant: str, env: str, seed: int, budget: str = "small") -> dict[str, str]:
    return {
        "method": method, "variant": variant, "env": env, "suite": SUITES[env], "seed": str(seed),
        "budget": budget, "config_hash": f"{method}-{variant}-{env}-{budget}", "git_sha": "abc123",
    }  # fmt: skip


def _log_run(client: MlflowClient, experiment_id: str, tags: dict[str, str], metrics: list[Metric], status: str | None):
    run_id = client.create_run(experiment_id, tags=tags).info.run_id
    client.log_batch(run_id, metrics=metrics)
    if status is not None:
        client.set_terminated(run_id, status=status)
    return run_id


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory, _mlflow_template: Path) -> str:
    """The fixture store, filled once per module in a copy of the session's migrated store
    (``tests/conftest.py``; migrating a fresh one costs seconds)."""
    root = tmp_path_factory.mktemp("store")
    shutil.copy(_mlflow_template, root / "mlflow.db")
    uri = f"sqlite:///{root / 'mlflow.db'}"
    client = MlflowClient(tracking_uri=uri)
    experiment_id = client.create_experiment(EXPERIMENT, artifact_location=str(root / "artifacts"))
    for (method, variant, env), (train, test) in FINALS.items():
        for seed, (train_final, test_final) in enumerate(zip(train, test, strict=True)):
            metrics = _metrics(env, seed, train_final, test_final)
            _log_run(client, experiment_id, _tags(method, variant, env, seed), metrics, "FINISHED")
    # Runs a report must leave out by default: running, failed, and a smoke-budget duplicate.
    _log_run(client, experiment_id, _tags("pearl", "default", "door-close", 3), _metrics("door-close", 3, 0, 0), None)
    _log_run(
        client, experiment_id, _tags("pearl", "default", "door-close", 4), _metrics("door-close", 4, 0, 0), "FAILED"
    )
    smoke = _tags("metacard", "default", "door-close", 0, budget="smoke")
    _log_run(client, experiment_id, smoke, _metrics("door-close", 0, 0.0, 0.0), "FINISHED")
    # A stale value at the final step, logged earlier: the latest timestamp wins.
    stale = [Metric("eval/test/success_rate", 0.123, 1, 10_000)]
    tags = _tags("rl2", "default", "button-press", 0)
    _log_run(client, experiment_id, tags, stale + _metrics("button-press", 0, 0.3, 0.2), "FINISHED")
    _log_run(client, experiment_id, {"purpose": "report"}, [], "FINISHED")  # not a benchmark run
    client.create_experiment("other", artifact_location=str(root / "other"))
    return uri


@pytest.fixture(scope="module")
def runs(store: str):
    frame = load_runs(store, [EXPERIMENT])
    return frame[frame["budget"] == "small"]


def test_load_runs_reads_finished_benchmark_runs_with_values_at_the_last_step(store: str) -> None:
    frame = load_runs(store)
    assert len(frame) == sum(len(train) for train, _ in FINALS.values()) + 2  # + smoke + rl2 button-press
    assert set(frame["status"]) == {"FINISHED"}
    assert frame["seed"].dtype == np.int64
    rl2 = frame[(frame["method"] == "rl2") & (frame["env"] == "button-press")].iloc[0]
    assert rl2["eval/test/success_rate"] == pytest.approx(0.2)
    cell = frame[
        (frame["method"] == "metacard") & (frame["variant"] == "default") & (frame["env"] == "door-close")
        & (frame["budget"] == "small")
    ]  # fmt: skip
    np.testing.assert_allclose(cell.sort_values("seed")["eval/train/success_rate"], [0.9, 1.0, 0.8])
    assert cell["eval/train/return"].isna().all()


def test_load_runs_includes_unfinished_only_on_request(store: str) -> None:
    statuses = load_runs(store, [EXPERIMENT], include_unfinished=True)["status"]
    assert sorted(statuses[statuses != "FINISHED"]) == ["FAILED", "RUNNING"]


def test_load_runs_rejects_unknown_experiment_and_missing_store(store: str, tmp_path: Path) -> None:
    with pytest.raises(ReportInputError, match="no experiment named 'nope' in the store; it has: .*paper-table"):
        load_runs(store, ["nope"])
    with pytest.raises(ReportInputError, match="no MLflow store at"):
        load_runs(f"sqlite:///{tmp_path / 'absent.db'}")
    assert not (tmp_path / "absent.db").exists()


def test_load_curves_long_form_one_value_per_step(store: str, runs) -> None:
    curves = load_curves(store, runs=runs)
    seed1 = curves[
        (curves["method"] == "pearl") & (curves["env"] == "button-press") & (curves["seed"] == 1)
        & (curves["split"] == "test")
    ]  # fmt: skip
    assert seed1["metric"].unique().tolist() == ["success_rate"]
    assert seed1["step"].tolist() == [0, 5_010, 10_010]
    np.testing.assert_allclose(seed1["value"], [0.0, 0.4, 0.8])
    rl2 = load_curves(store, [EXPERIMENT])
    rl2 = rl2[(rl2["method"] == "rl2") & (rl2["env"] == "button-press") & (rl2["split"] == "test")]
    assert rl2.loc[rl2["step"] == 10_000, "value"].tolist() == [pytest.approx(0.2)]


@pytest.mark.parametrize(
    ("render", "name"), [(to_markdown, "table1.md"), (to_latex, "table1.tex"), (to_html, "table1.html")]
)
def test_table1_matches_golden_in_every_format(runs, render, name: str) -> None:
    text = render(build_table1(runs))
    if name.endswith(".html"):  # the golden page holds the cells; the style sheet is pinned below
        text = text.replace(f"<style>{HTML_STYLE}</style>", "", 1)
    assert text == (GOLDEN_DIR / name).read_text(encoding="utf-8")


def test_html_table_embeds_a_booktabs_style_sheet_and_keeps_its_cells(runs) -> None:
    page = to_html(build_table1(runs))
    head, body = page.split("</head>")
    assert head.count("<style>") == 1 and f"<style>{HTML_STYLE}</style>" in head
    assert not re.search(r"<link|<script|@import|url\(|https?:", page)  # nothing fetched from elsewhere
    rules = dict(rule.rstrip("}").split("{") for rule in HTML_STYLE.split("}") if rule)
    assert rules["td"] == "text-align:right" and rules["tbody th"] == "text-align:left;font-weight:normal"
    assert "border-top:2px solid" in rules["thead tr:first-child th"]  # top rule
    assert "border-bottom:2px solid" in rules["tbody tr:last-child th,tbody tr:last-child td"]  # bottom rule
    assert rules["caption"].startswith("caption-side:top") and rules["td b"] == "font-weight:bold"
    golden = (GOLDEN_DIR / "table1.html").read_text(encoding="utf-8")
    assert body == golden.split("</head>")[1]  # every cell, bold mark and note as before
    assert body.count("<td><b>") == 7 and "<td><b>90.00 ± 10.00</b></td>" in body


def test_table1_typesetting_caption_label_minus_charset_single_seed(runs) -> None:
    table = build_table1(runs)
    latex, page = to_latex(table), to_html(table)
    assert not table.caption.startswith("Table") and table.caption.startswith("Final meta-test success rate")
    assert "\\caption{Final meta-test" in latex and "\\label{tab:table1}" in latex
    assert latex.index("\\caption") < latex.index("\\begin{tabular}")
    assert all(rule in latex for rule in ("\\toprule", "\\midrule", "\\bottomrule", "\\cmidrule(lr){2-3}"))
    assert "$-$140.00 $\\pm$ 5.77" in latex and " -140" not in latex  # a math minus, never a hyphen
    assert latex.isascii()
    assert '<meta charset="utf-8">' in page and "\u2212140.00 ± 5.77" in page
    zeta = next(row for row in table.rows if row.label == "zeta")
    assert zeta.cells[0].text == "50.00 (n=1)"  # one seed: no "± 0.00"
    assert "(n=1: one seed, no standard error)" in table.caption
    rl2 = next(row for row in table.rows if row.label == "RL²")
    assert rl2.cells[0].text == "30.00 ± 0.00"  # three seeds that agree: SE 0 is a measurement


def test_best_mean_per_column_is_marked_in_every_format(runs) -> None:
    table = build_table1(runs)
    door_close_train = table.column("Door-Close", "Train")
    labels = [row.label for row in table.rows]
    assert [labels[i] for i, cell in enumerate(door_close_train) if cell.best] == ["PEARL", "MetaCARD"]  # a tie
    assert [cell.text for cell in table.column("Half-Cheetah-Dir", "Test") if cell.best] == ["-90.00 ± 5.77"]
    assert r"\textbf{100.00 $\pm$ 0.00}" in to_latex(table)
    assert "<td><b>90.00 ± 10.00</b></td>" in to_html(table)


def test_missing_cell_is_a_dash_never_zero(runs) -> None:
    table = build_table1(runs)
    sfc = next(row for row in table.rows if row.label == "SFC")
    cells = dict(zip([(g.rstrip("†"), s) for g in table.groups for s in table.subcolumns], sfc.cells, strict=True))
    assert cells[("Button-Press", "Train")].text == MISSING
    assert cells[("Button-Press", "Test")].value is None
    assert "0.00 ± 0.00" not in {cell.text for cell in sfc.cells}
    assert f"<td>{MISSING}</td>" in to_html(table)
    assert "---" in to_latex(table)


def test_unfinished_runs_count_only_when_included(store: str) -> None:
    def pearl_door_close_train(include_unfinished: bool) -> str:
        frame = load_runs(store, [EXPERIMENT], include_unfinished=include_unfinished)
        table = build_table1(frame[frame["budget"] == "small"])
        row = next(row for row in table.rows if row.label == "PEARL")
        return table.column("Door-Close", "Train")[table.rows.index(row)].text

    assert pearl_door_close_train(False) == "90.00 ± 10.00"
    assert pearl_door_close_train(True) == "54.00 ± 22.72"  # + two runs ending at 0


def test_two_budgets_in_one_cell_are_refused(store: str) -> None:
    frame = load_runs(store, [EXPERIMENT])
    with pytest.raises(ReportInputError, match=r"duplicate runs for metacard/default/door-close/seed 0 .*--budget"):
        build_table1(frame)
    with pytest.raises(ValueError, match="duplicate"):
        score_matrix(frame, "metacard", ["door-close"], "eval/test/success_rate")


def test_row_order_is_configurable_and_unknown_methods_are_appended(runs) -> None:
    labels = [row.label for row in build_table1(runs).rows]
    assert labels == ["RL²", "PEARL", "SFC", "MetaCARD", "MetaCARD (w/o L_CARD)", "zeta"]
    reordered = build_table1(runs, method_order=["metacard", "sfc"])
    assert [row.label for row in reordered.rows] == ["MetaCARD", "MetaCARD (w/o L_CARD)", "SFC", "PEARL", "RL²", "zeta"]


def test_aggregate_iqm_and_probability_of_improvement(runs) -> None:
    ml1 = runs[runs["suite"] == "metaworld-ml1"]
    table = build_aggregate(ml1, reps=300)
    rows = {row.label: row for row in table.rows}
    iqm_train = table.groups.index("IQM success rate (%)") * 2
    # MetaCARD train, seeds x envs: 90, 100, 80 | 50, 70, 60 -> drop 50 and 100 -> mean 75.
    assert rows["MetaCARD"].cells[iqm_train].text.startswith("75.00 [")
    poi_test = table.groups.index("P(MetaCARD > row)") * 2 + 1
    # Test: door-close 100s beat 90s (1.0); button-press 40/60/50 vs 70/80/90 (0.0) -> 0.5.
    assert rows["PEARL"].cells[poi_test].text.startswith("0.50 [")
    assert rows["MetaCARD"].cells[poi_test].text == MISSING
    assert rows["SFC"].cells[iqm_train].text == MISSING
    assert any(note.startswith("SFC: ") and "button-press/seed 0" in note for note in table.notes)
    with pytest.raises(ReportInputError, match="not comparable"):  # several return envs, no MetaCARD to rank by
        two_envs = runs[runs["suite"] == "mujoco"].assign(env=lambda f: np.where(f["seed"] == 0, "ant-goal", f["env"]))
        build_aggregate(two_envs[two_envs["method"] != "metacard"])


def _returns_frame(finals: dict[str, dict[str, list[float]]]) -> pd.DataFrame:
    """A ``load_runs``-shaped frame of MuJoCo runs: finals[method][env] = the seeds' final returns."""
    rows = [
        {"run_id": f"{method}-{env}-{seed}", "method": method, "variant": "default", "env": env, "suite": "mujoco",
         "seed": seed, "budget": "small", "eval/train/return": value, "eval/test/return": value,
         "eval/train/success_rate": np.nan, "eval/test/success_rate": np.nan}
        for method, by_env in finals.items() for env, values in by_env.items() for seed, value in enumerate(values)
    ]  # fmt: skip
    return pd.DataFrame(rows)


def test_an_aggregate_of_several_return_envs_pools_only_the_scale_free_probability_of_improvement() -> None:
    # half-cheetah-dir: MetaCARD 500, 300 vs PEARL 400, 100 -> wins 500>400, 500>100, 300>100 of 4 pairs = 0.75;
    # ant-goal (returns near -500): -520, -560 vs -540, -580 -> wins -520>-540, -520>-580, -560>-580 = 0.75
    finals = {
        "metacard": {"half-cheetah-dir": [500.0, 300.0], "ant-goal": [-520.0, -560.0]},
        "pearl": {"half-cheetah-dir": [400.0, 100.0], "ant-goal": [-540.0, -580.0]},
    }
    table = build_aggregate(_returns_frame(finals), reps=200)
    assert table.groups == ("P(MetaCARD > row)",)  # no IQM of raw returns across tasks
    pearl = {row.label: row for row in table.rows}["PEARL"]
    assert pearl.cells[1].text.startswith("0.75 [") and "tasks of any return scale pool" in table.caption
    one_seed = {m: {env: v[:1] for env, v in by_env.items()} for m, by_env in finals.items()}  # 500>400, -520>-540
    assert {r.label: r for r in build_aggregate(_returns_frame(one_seed)).rows}["PEARL"].cells[1].text == "1.00 (n=1)"
    single = build_aggregate(_returns_frame(finals), envs=["ant-goal"], reps=200)  # one env: the IQM is back
    assert single.groups == ("IQM average return", "P(MetaCARD > row)")


def test_ablation_table_gives_the_default_and_each_variants_difference_with_its_interval(runs) -> None:
    assert ablation_envs(runs, "metacard") == ["door-close", "button-press"]  # cheetah: no variant ran
    assert ablation_envs(runs, "pearl") == []
    table = build_ablation(runs, "metacard", reps=500)
    assert table.groups == ("Door-Close", "Button-Press") and table.subcolumns == ("Train", "Test")
    default, no_lcard = table.rows
    assert (default.label, no_lcard.label) == ("MetaCARD", "MetaCARD (w/o L_CARD)")
    # Door-close train 90/100/80 (SE 10/sqrt 3), test 100 x 3; button-press test 40/60/50.
    assert [c.text for c in default.cells] == ["90.00 ± 5.77", "100.00 ± 0.00", "60.00 ± 5.77", "50.00 ± 5.77"]
    # no-lcard: door-close train 60/70/80 (-20), test 50/50/80 (-40); button-press 20 x 3 (-40), 10/20/30 (-30).
    assert [c.value for c in no_lcard.cells] == pytest.approx([-20.0, -40.0, -40.0, -30.0])
    # Seeds 0 1 2 in both arms, paired: differences -50, -50, -20, sd sqrt(300), SE 10; t(0.975, 2) = 4.3027.
    assert no_lcard.cells[1].text == "-40.00 [-83.03, +3.03]"
    assert "Student-t interval of the per-seed differences" in table.caption
    assert table.notes == ("Seeds per arm: MetaCARD: 3; MetaCARD (w/o L_CARD): 3, paired on 3.",)
    bootstrap = build_ablation(runs, "metacard", reps=500, interval="bootstrap").rows[1].cells[1].text
    low, high = (float(v) for v in bootstrap.split("[")[1].rstrip("]").split(", "))
    assert -50.0 <= low <= -40.0 <= high <= -20.0  # within the three differences: narrower than t at 3 seeds
    with pytest.raises(ValueError, match="interval must be one of t, bootstrap"):
        build_ablation(runs, "metacard", interval="bca")


def test_ablation_gain_is_the_scored_minus_the_first_episode_return() -> None:
    rows = [  # (variant, seed, scored return, first-episode return), test split; train left unlogged
        ("default", 0, -10.0, -15.0), ("default", 1, -12.0, -15.0), ("full", 0, -8.0, -16.0), ("full", 1, -8.0, -14.0),
        ("no-lcard", 5, -9.0, -15.0), ("no-lcard", 6, -9.0, -15.0),  # other seeds than the default's: not paired
        ("full", 9, -30.0, -10.0),  # a seed the default did not run: left out of the paired difference
    ]  # fmt: skip
    frame = pd.DataFrame(
        [
            {"method": "metacard", "variant": v, "env": "point-robot", "suite": "toy", "seed": seed,
             "eval/test/return": ret, "eval/test/return_episode_1": first,
             "eval/train/return": np.nan, "eval/train/return_episode_1": np.nan}
            for v, seed, ret, first in rows
        ]
    )  # fmt: skip
    gain = build_ablation(frame, score="gain", reps=500)
    final = build_ablation(frame, reps=500)
    assert [row.label for row in gain.rows] == ["MetaCARD", "MetaCARD (full)", "MetaCARD (w/o L_CARD)"]
    assert [c.text for c in gain.rows[0].cells] == [MISSING, "4.00 ± 1.00"]  # gains 5 and 3
    # full: gains 8 and 6 on the same seeds, so the paired differences are 3 and 3: an exact interval
    assert gain.rows[1].cells[1].text == "+3.00 [+3.00, +3.00]"
    # no-lcard: gains 6 and 6 on other seeds, independent arms; Welch: SE² = var(5, 3)/2 + 0 = 1, df = 1,
    # t(0.975, 1) = 12.706
    assert gain.rows[2].cells[1].text == "+2.00 [-10.71, +14.71]"
    boot = build_ablation(frame, score="gain", reps=500, interval="bootstrap").rows[2].cells[1].text
    low, high = (float(v) for v in boot.split("[")[1].rstrip("]").split(", "))
    assert 1.0 <= low < 2.0 < high <= 3.0  # 6 minus a resampled default mean in [3, 5]
    arms = "MetaCARD: 2; MetaCARD (full): 3, paired on 2; MetaCARD (w/o L_CARD): 2, independent"
    assert gain.notes == (f"Seeds per arm: {arms}.",)
    assert "adaptation gain" in gain.caption and gain.label.endswith("-gain")
    assert [c.text for c in final.rows[0].cells] == [MISSING, "-11.00 ± 1.00"]
    assert final.rows[1].cells[1].value == pytest.approx(3.0)  # -8 against -11 on seeds 0 and 1


def test_an_arm_of_one_seed_shows_its_difference_without_an_interval() -> None:
    frame = pd.DataFrame(
        [
            {"method": "metacard", "variant": v, "env": "button-press", "suite": "metaworld-ml1", "seed": 0,
             "eval/test/success_rate": test, "eval/train/success_rate": 0.5}
            for v, test in (("default", 0.9), ("no-lcard", 0.6))
        ]
    )  # fmt: skip
    for interval in ("t", "bootstrap"):  # a bootstrap of one value per arm would print [-30.00, -30.00]
        table = build_ablation(frame, interval=interval)
        assert [c.text for c in table.rows[1].cells] == ["+0.00 (n=1)", "-30.00 (n=1)"]
        assert table.rows[1].cells[1].value == pytest.approx(-30.0)
        assert "(n=1): an arm of one seed, no interval" in table.caption
        assert table.notes == ("Seeds per arm: MetaCARD: 1; MetaCARD (w/o L_CARD): 1, paired on 1.",)
    other_seed = build_ablation(frame.assign(seed=[0, 1]))  # the arms ran different seeds
    assert other_seed.rows[1].cells[1].text == "-30.00 (n=1)"
    assert other_seed.notes == ("Seeds per arm: MetaCARD: 1; MetaCARD (w/o L_CARD): 1, independent.",)


def test_welch_interval_matches_scipys_welch_test() -> None:
    x, y = [0.0, 1.0, 5.0], [2.0, 2.5, 9.0, 4.0]
    expected = stats.ttest_ind(y, x, equal_var=False).confidence_interval(0.9)  # of mean(y) - mean(x)
    assert welch_interval(x, y, alpha=0.1) == pytest.approx((expected.low, expected.high))
    assert welch_interval([1.0, 1.0], [3.0, 3.0, 3.0]) == (2.0, 2.0)
    with pytest.raises(ValueError, match="two or more values per arm"):
        welch_interval([1.0], [2.0, 3.0])


def test_difference_of_means_interval_is_exact_for_constant_arms_and_moves_with_a_shift() -> None:
    assert difference_of_means_ci([1.0, 1.0], [3.0, 3.0, 3.0]) == (2.0, 2.0)
    x, y = [0.0, 1.0, 5.0], [2.0, 2.5, 9.0, 4.0]
    low, high = difference_of_means_ci(x, y, reps=400, seed=3)
    shifted = difference_of_means_ci(x, [v + 10.0 for v in y], reps=400, seed=3)
    assert shifted == pytest.approx((low + 10.0, high + 10.0))
    assert low < np.mean(y) - np.mean(x) < high
    with pytest.raises(ValueError, match="both arms non-empty"):
        difference_of_means_ci([], [1.0])


def test_render_all_writes_tables_and_figures(store: str, tmp_path: Path) -> None:
    written = render_all(store, tmp_path / "out", [EXPERIMENT], budget="small", reps=200)
    figures = {f"{stem}.{ext}" for stem in ("curves_ml1", "curves_mujoco", "ablation") for ext in ("pdf", "png")}
    tables = {"table1.md", "table1.tex", "table1.html", "table1.csv", "adaptation.md", "aggregate.md", "ablation.md"}
    tables |= {"captions.md"}
    assert set(written) == tables | figures
    runs = load_runs(store, [EXPERIMENT])
    runs = runs[runs["budget"] == "small"]
    blocks = [("Meta-World ML1", ["door-close", "button-press"]), ("MuJoCo", ["half-cheetah-dir"])]
    expected = "\n".join(f"## {title}\n\n{to_markdown(build_table1(runs, envs))}" for title, envs in blocks)
    assert written["table1.md"].read_text(encoding="utf-8") == expected.replace("tab:table1", "tab:table1")
    for name in figures:
        assert written[name].read_bytes().startswith(b"%PDF" if name.endswith(".pdf") else b"\x89PNG")
    aggregate = written["aggregate.md"].read_text(encoding="utf-8")
    assert "## Meta-World ML1" in aggregate and "## Half-Cheetah-Dir" in aggregate  # returns: one env at a time
    ablation = written["ablation.md"].read_text(encoding="utf-8")
    assert "variant − default" in ablation and "-40.00 [" in ablation.replace("−", "-")
    assert "## Final score" in ablation and "## Adaptation gain" not in ablation  # no first-episode returns logged
    captions = written["captions.md"].read_text(encoding="utf-8")
    assert "- `curves_ml1`: " in captions and "mean over 3 seeds; bands: 95 % Student-t CI" in captions


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        (["--experiment", "nope"], "no experiment named 'nope'"),
        (["--experiment", "other"], "no FINISHED runs of kind run in experiments ['other']"),
        (["--budget", "paper"], "no FINISHED runs of kind run in the store with budget paper"),
        ([], "duplicate runs"),
    ],
)
def test_cli_bad_input_is_one_line_and_exit_code_2(store: str, tmp_path: Path, capsys, arguments, message) -> None:
    code = main(["table", "--tracking-uri", store, "--out", str(tmp_path), *arguments])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("reports: error: ") and message in err
    assert err.count("\n") == 1


def test_cli_table_prints_written_files(store: str, tmp_path: Path, capsys) -> None:
    arguments = ["--experiment", EXPERIMENT, "--budget", "small", "--envs", "door-close", "--methods", "pearl", "sfc"]
    assert main(["table", "--tracking-uri", store, "--out", str(tmp_path), "--reps", "100", *arguments]) == 0
    printed = capsys.readouterr().out.split()
    assert sorted(Path(p).name for p in printed) == [
        "adaptation.md",
        "aggregate.md",
        "captions.md",
        "curves_ml1.pdf",
        "curves_ml1.png",
        "table1.csv",
        "table1.html",
        "table1.md",
        "table1.tex",
    ]
    assert "PEARL" in (tmp_path / "table1.md").read_text(encoding="utf-8")


def test_python_m_reports_runs_the_cli(tmp_path: Path) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "reports", "table"], capture_output=True, text=True, cwd=Path(__file__).parents[1],
        check=False,
    )  # fmt: skip
    assert done.returncode == 2
    assert "table needs --tracking-uri, --results or both" in done.stderr
    assert "Traceback" not in done.stderr


def _one_env_frame(finals: dict[str, list[float]]) -> pd.DataFrame:
    """A ``load_runs``-shaped frame of door-close runs, train and test scores equal."""
    rows = [
        {"run_id": f"{method}{seed}", "method": method, "variant": "default", "env": "door-close",
         "suite": "metaworld-ml1", "seed": seed, "budget": "small", "eval/train/success_rate": value,
         "eval/test/success_rate": value, "eval/train/return": np.nan, "eval/test/return": np.nan}
        for method, values in finals.items() for seed, value in enumerate(values)
    ]  # fmt: skip
    return pd.DataFrame(rows)


def _bold(finals: dict[str, list[float]]) -> list[str]:
    table = build_table1(_one_env_frame(finals))
    return [row.label for row, cell in zip(table.rows, table.column("Door-Close", "Test"), strict=True) if cell.best]


def test_ties_are_differences_below_display_precision_and_all_ties_bold_nothing() -> None:
    # 50.004 % vs 50.000 %: 0.004 below the best, under the displayed 0.01: a tie, both bold
    assert _bold({"pearl": [0.50004, 0.50004], "metacard": [0.5, 0.5], "sfc": [0.2, 0.2]}) == ["PEARL", "MetaCARD"]
    # 0.01 below the best is visible at 2 decimals (50.01 vs 50.00): only the best
    assert _bold({"pearl": [0.5001, 0.5001], "metacard": [0.5, 0.5]}) == ["PEARL"]
    # every method at 0.00: nothing stands out, nothing bold (and a single row is never bold)
    assert _bold({"pearl": [0.0, 0.0], "metacard": [0.0, 0.0]}) == []
    assert _bold({"pearl": [0.3, 0.4]}) == []
    caption = build_table1(_one_env_frame({"pearl": [0.1, 0.2]})).caption
    assert "less than 0.01 below it (a tie at the displayed precision); no bold where all tie" in caption


def test_the_reference_rows_are_never_bolded_in_table1_or_the_aggregate() -> None:
    # memoryless SAC and the oracle above every meta-RL method: PEARL is still the column's best
    finals = {"pearl": [0.5, 0.5], "metacard": [0.3, 0.3], "sac": [0.9, 0.9], "oracle": [1.0, 1.0]}
    assert _bold(finals) == ["PEARL"]
    aggregate = build_aggregate(_one_env_frame(finals), reps=50)
    iqm_test = aggregate.groups.index("IQM success rate (%)") * 2 + 1
    assert [row.label for row in aggregate.rows if row.cells[iqm_test].best] == ["PEARL"]
    for caption in (build_table1(_one_env_frame(finals)).caption, aggregate.caption):
        assert "(the reference rows, SAC and the oracle, are not ranked)" in caption


def test_each_suite_is_scored_by_the_metric_it_is_tuned_by() -> None:
    from harness.studies.tuning.space import OBJECTIVE_METRIC
    from harness.suites import suite_kind
    from reports.labels import score_spec

    for env in ("door-close", "half-cheetah-dir", "point-robot", "two-armed-bandit"):
        kind = suite_kind(env)
        assert f"eval/test/{score_spec(kind).metric}" == OBJECTIVE_METRIC[kind], env
    assert score_spec("toy").metric == "return"  # point-robot: Table 1 once showed its success rate


def test_cli_interval_chooses_the_ablation_intervals(store: str, tmp_path: Path) -> None:
    arguments = ["--experiment", EXPERIMENT, "--budget", "small", "--envs", "door-close", "--methods", "metacard"]
    for interval, drawn in (("t", "95% Student-t interval"), ("bootstrap", "95% percentile bootstrap interval (100")):
        out = tmp_path / interval
        options = ["--out", str(out), "--reps", "100", "--interval", interval]
        assert main(["table", "--tracking-uri", store, *options, *arguments]) == 0
        assert drawn in (out / "ablation.md").read_text(encoding="utf-8")
    with pytest.raises(SystemExit):
        main(["table", "--tracking-uri", store, "--interval", "bca"])


def test_several_blocks_make_one_html_document_with_one_style_sheet(runs) -> None:
    table = build_table1(runs)
    one, page = to_html(table), html_document([table, table])
    assert page.count("<html") == 1 and page.count("<style>") == 1 and page.count("<table ") == 2
    body = one[one.index("<table ") : one.index("</table>")]
    assert page.count(body) == 2  # each block's cells as a table alone renders them


def test_aggregate_uses_the_seeds_a_row_finished_on_every_env_and_names_the_rest(runs) -> None:
    ml1 = runs[runs["suite"] == "metaworld-ml1"]
    # PEARL without its button-press seed 2: seeds 0 and 1 on both envs, seed 2 on door-close only
    partial = ml1[~((ml1["method"] == "pearl") & (ml1["env"] == "button-press") & (ml1["seed"] == 2))]
    table = build_aggregate(partial, reps=300)
    rows = {row.label: row for row in table.rows}
    iqm_train = table.groups.index("IQM success rate (%)") * 2
    # PEARL train over seeds 0, 1: door-close 100, 100 | button-press 80, 90 -> drop 80 and one 100 -> 95
    assert rows["PEARL"].cells[iqm_train].text.startswith("95.00 [")
    assert "PEARL: over seeds 0, 1 only, run on every env; left out: door-close/seed 2" in table.notes
    assert rows["SFC"].cells[iqm_train].text == MISSING  # door-close only: no seed on every env


def test_inference_gap_interval_is_clipped_to_the_widest_difference_of_success_rates() -> None:
    from reports.tables import _difference_cell

    sac, oracle = np.array([0.0, 40.0]), np.array([50.0, 90.0])  # percent; two seeds an arm: 2 df
    low, high = welch_interval(sac, oracle)
    assert high > 100.0  # 50 + t(0.975, 2) · √800 ≈ 171.7: wider than any difference of success rates
    assert _difference_cell(sac, oracle, 2, bound=100.0).text == f"50.00 [{low:.2f}, 100.00]"
    assert _difference_cell(sac, oracle, 2).text == f"50.00 [{low:.2f}, {high:.2f}]"  # returns: unbounded


def test_an_aggregate_over_one_seed_shows_no_zero_width_interval() -> None:
    # one seed each: every stratified resample is the matrix itself, so [x, x] would claim certainty
    one = build_aggregate(_one_env_frame({"pearl": [0.4], "metacard": [0.7], "sac": [0.9]}), reps=50)
    iqm_test = one.groups.index("IQM success rate (%)") * 2 + 1
    poi_test = one.groups.index("P(MetaCARD > row)") * 2 + 1
    rows = {row.label: row for row in one.rows}
    assert rows["PEARL"].cells[iqm_test].text == "40.00 (n=1)" and rows["MetaCARD"].cells[iqm_test].best
    assert rows["PEARL"].cells[poi_test].text == "1.00 (n=1)" and rows["SAC (memoryless)"].cells[poi_test].text == (
        "0.00 (n=1)"
    )
    assert "none where the score matrices hold one seed" in one.caption
    # two seeds: intervals again (PEARL 0.4 and 0.6: resamples give 40, 50 or 60)
    two = build_aggregate(_one_env_frame({"pearl": [0.4, 0.6], "metacard": [0.7, 0.7]}), reps=200)
    assert {row.label: row for row in two.rows}["PEARL"].cells[iqm_test].text == "50.00 [40.00, 60.00]"
