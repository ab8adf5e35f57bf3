"""docs/results.md is what `nox -s results_page` renders from the committed results/ (never typed by hand)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from reports.cli import main
from reports.hints import scored_test_episodes
from reports.page import hint_table, render_page, scoring_note
from reports.sources import ResultsSource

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


def test_the_hint_table_reads_each_runs_hints_from_its_record(tmp_path: Path) -> None:
    # PEARL plate-slide-back at small, seed 0 (b3b518f04966a418): success 0 at all 14 evaluations, puck unmoved
    record = json.loads((ROOT / "results/small/plate-slide-back/pearl/seed0.json").read_text(encoding="utf-8"))
    folder = tmp_path / "results" / "small" / "plate-slide-back" / "pearl"
    folder.mkdir(parents=True)
    (folder / "seed0.json").write_text(json.dumps(record), encoding="utf-8")
    source = ResultsSource((tmp_path / "results",))
    assert hint_table(source.records(), source.runs()).splitlines()[2] == (
        "| Plate-Slide-Back | PEARL | 0 | test success 0 at all 14 evaluations; the gripper reached the object"
        " (max_near_object up to 1.00) but the object stayed near its start distance from the target: never closer"
        " than the first evaluation's 0.157 m |"
    )
    record["evaluations"]["metrics"]["eval/test/success_rate"][5] = 0.1  # one success: no hint left
    (folder / "seed0.json").write_text(json.dumps(record), encoding="utf-8")
    source = ResultsSource((tmp_path / "results",))
    assert hint_table(source.records(), source.runs()) == "No run gets a hint.\n"


def test_the_coverage_table_lists_every_task_and_method_with_the_seeds_each_cell_has() -> None:
    import pandas as pd

    from reports.page import coverage_table

    runs = pd.DataFrame(
        [
            ("reach", "pearl", "default", 1),
            ("reach", "pearl", "default", 0),
            ("ant-goal", "metacard", "no-lcard", 0),
            ("point-robot", "sac", "default", 2),
        ],
        columns=["env", "method", "variant", "seed"],
    )
    lines = coverage_table(runs).splitlines()
    header = "| block | task | RL² | variBAD | CCM | PEARL | SFC | MetaCARD | MetaCARD (w/o L_CARD) |"
    assert lines[0] == header + " SAC (memoryless) | Oracle (task observed) |"
    assert "| Meta-World ML1 controls | Reach | — | — | — | 0, 1 | — | — | — | — | — |" in lines
    assert "| MuJoCo | Ant-Goal | — | — | — | — | — | — | 0 | — | — |" in lines
    assert "| Other tasks | Point-Robot | — | — | — | — | — | — | — | 2 | — |" in lines
    assert len(lines) == 2 + 16 + 1 + 2  # header, the 16 tasks of the blocks, the toy, the caption
    # (8 ML1 + 2 controls + 6 MuJoCo + 1 toy) × 8 methods; the no-lcard variant is not one of them
    assert lines[-1].endswith("2 of the 136 cells of these tasks × the 8 methods (default variants) have a run.")


def test_the_latent_section_scores_each_embedded_runs_test_latents(tmp_path: Path) -> None:
    from reports.page import latent_sections
    from reports.tsne import separation_scores

    folder = tmp_path / "results" / "small" / "reach"
    for method in ("metacard", "sac"):  # MetaCARD reach seed 0 was embedded (harness embed); sac has no latent
        (folder / method).mkdir(parents=True)
        text = (ROOT / f"results/small/reach/{method}/seed0.json").read_text(encoding="utf-8")
        (folder / method / "seed0.json").write_text(text, encoding="utf-8")
    source = ResultsSource((tmp_path / "results",))
    heading, scores = latent_sections(source, source.runs())
    tsne = json.loads((folder / "metacard" / "seed0.json").read_text(encoding="utf-8"))["latents_tsne"]
    test = [i for i, split in enumerate(tsne["split"]) if split == "test"]
    labels = np.asarray(tsne["task_index"])[test]
    learned = separation_scores(np.asarray(tsne["z"], dtype=float)[test], labels, 0)
    untrained = separation_scores(np.asarray(tsne["z_untrained"], dtype=float)[test], labels, 0)
    assert heading == "#### Reach"
    row = next(line for line in scores.splitlines() if line.startswith("| MetaCARD (seed 0) | "))
    assert row == (
        f"| MetaCARD (seed 0) | {len(test)} | {np.unique(labels).size} | {learned['silhouette']:.3f} |"
        f" {learned['probe_accuracy']:.3f} | {1 / np.unique(labels).size:.3f} |"
    )
    assert f"| {untrained['silhouette']:.2f} / {untrained['probe_accuracy']:.2f} |" in scores
    assert "SAC" not in scores  # a run without an embedding is not a row
    record = json.loads((folder / "metacard" / "seed0.json").read_text(encoding="utf-8"))
    del record["latents_tsne"]
    (folder / "metacard" / "seed0.json").write_text(json.dumps(record), encoding="utf-8")
    source = ResultsSource((tmp_path / "results",))
    assert latent_sections(source, source.runs()) == []


def test_scoring_note_counts_the_scored_test_episodes_from_each_records_config() -> None:
    record = json.loads((ROOT / "results/small/reach/pearl/seed0.json").read_text(encoding="utf-8"))
    assert scored_test_episodes(record["config"], "metaworld-ml1") == 10  # 10 test tasks x 1 trial x 1 episode
    capped = json.loads(json.dumps(record))
    capped["config"]["protocol"] |= {"max_test_tasks": 4, "num_trials": 3, "num_scored_episodes": 2}
    assert scored_test_episodes(capped["config"], "metaworld-ml1") == 4 * 3 * 2
    del capped["config"]["suite"]["ml1_num_test_tasks"]
    assert scored_test_episodes(capped["config"], "metaworld-ml1") is None
    assert scored_test_episodes(record["config"], "toy") is None  # a toy suite's test tasks are not ML1's count
    runs = pd.DataFrame({"run_id": ["a", "b", "c"], "suite": ["metaworld-ml1", "metaworld-ml1", "mujoco"]})
    note = scoring_note({"a": record, "b": record, "c": {}}, runs)
    assert "share of 10 scored meta-test episodes" in note
    assert "by 10 points" in note and "up to 15.8 points (at 50 %)" in note  # 50 / sqrt(10)
    four = json.loads(json.dumps(record))
    four["config"]["protocol"]["max_test_tasks"] = 4
    assert "episodes at that evaluation: 4 (1 run), 10 (1 run);" in scoring_note({"a": record, "b": four}, runs[:2])
    assert scoring_note({"c": {}}, runs[2:]) is None  # no success-rate run
