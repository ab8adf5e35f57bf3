"""The results dataset: export, import and export again give the same bytes; tables from the dataset alone and
mixed with a store; bad files refused in one line with nothing imported; harness reproduce on a committed
smoke reference."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mlflow import MlflowClient

from harness.cli import main as harness_main
from harness.config.run_config import resolve
from harness.run import RunOptions, run
from metacard.core.config import json_hash, to_json
from reports.cli import main as reports_main
from reports.exchange import export_runs, import_records
from reports.pipeline import render_all
from reports.results import ResultsError, config_hash, dumps, load_records, read_record, record_path, tsne_field
from reports.sources import Combined, ResultsSource, StoreSource

FIXTURES = Path(__file__).parent / "fixtures" / "results"
SAC_POINT_ROBOT = FIXTURES / "smoke" / "point-robot" / "sac" / "seed0.json"
ROOT = Path(__file__).parents[1]


def _cell(table_md: str, row: str, column: int) -> str:
    """The ``column``-th value cell (0-based) of the Markdown row labelled ``row``."""
    for line in table_md.splitlines():
        cells = [c.strip() for c in line.strip("|").split("|")]
        if cells[0] == row:
            return cells[1 + column]
    raise AssertionError(f"no row {row!r}")


def test_config_hash_is_the_harness_hash() -> None:
    cfg = resolve("metacard", "door-close", 3, "small", "no-lcard", {"algo.beta": 0.5})
    assert config_hash(json.loads(to_json(cfg))) == json_hash(to_json(cfg)) == cfg.config_hash


def test_record_path_layout() -> None:
    record = {"budget": "small", "env": "reach", "method": "metacard", "variant": "no-lcard", "seed": 2}
    assert record_path(record) == Path("small/reach/metacard-no-lcard/seed2.json")
    assert record_path({**record, "variant": "default"}) == Path("small/reach/metacard/seed2.json")


def test_export_import_export_is_byte_identical_and_keeps_every_step(tmp_path: Path, mlflow_uri: str) -> None:
    cfg = resolve("sac", "point-robot", 0, "smoke")
    original = run(cfg, RunOptions(mlflow_uri, checkpoint_dir=tmp_path / "ckpt", progress=False)).run_id
    first = export_runs(mlflow_uri, tmp_path / "a")
    assert [e.status for e in first] == ["written"]
    fresh = f"sqlite:///{tmp_path / 'fresh.db'}"
    files = load_records([tmp_path / "a"])
    (imported,) = import_records(files, fresh, "results")
    export_runs(fresh, tmp_path / "b")
    (a,), (b,) = sorted((tmp_path / "a").rglob("*.json")), sorted((tmp_path / "b").rglob("*.json"))
    assert a.read_bytes() == b.read_bytes()
    assert a.relative_to(tmp_path / "a") == Path("smoke/point-robot/sac/seed0.json")
    src, dst = MlflowClient(mlflow_uri), MlflowClient(fresh)
    record = read_record(a)
    assert record["config_hash"] == cfg.config_hash and record["source"]["run_id"] == original
    for key in record["evaluations"]["metrics"]:
        want = [(m.step, m.value) for m in sorted(src.get_metric_history(original, key), key=lambda m: m.step)]
        got = [(m.step, m.value) for m in sorted(dst.get_metric_history(imported, key), key=lambda m: m.step)]
        assert got == want, key  # eval keys are logged at evaluation steps only: the whole history survives
    tags = dst.get_run(imported).data.tags
    assert tags["source"] == "results" and tags["kind"] == "run" and tags["method"] == "sac"
    # importing the same files again adds nothing
    assert import_records(files, fresh, "results") == []


def test_export_refuses_a_file_with_other_values_unless_forced(tmp_path: Path, mlflow_uri: str) -> None:
    files = load_records([SAC_POINT_ROBOT])
    import_records(files, mlflow_uri, "results")
    out = tmp_path / "results"
    assert export_runs(mlflow_uri, out)[0].status == "written"
    path = out / "smoke" / "point-robot" / "sac" / "seed0.json"
    edited = path.read_text(encoding="utf-8").replace('"cpu_s": ', '"cpu_s": 1', 1)
    path.write_text(edited, encoding="utf-8")
    with pytest.raises(ResultsError, match="already holds its config with other values"):
        export_runs(mlflow_uri, out)
    assert path.read_text(encoding="utf-8") == edited  # nothing was written
    assert export_runs(mlflow_uri, out, force=True)[0].status == "replaced"
    assert path.read_bytes() == SAC_POINT_ROBOT.read_bytes()
    assert export_runs(mlflow_uri, out)[0].status == "unchanged"


def test_table_from_the_dataset_alone_pins_cells(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert reports_main(["table", "--results", str(FIXTURES), "--out", str(tmp_path), "--reps", "200"]) == 0
    table = (tmp_path / "table1.md").read_text(encoding="utf-8")
    ml1, toy = table.split("## Other tasks")
    assert ml1.startswith("## Meta-World ML1") and "| Method | Door-Close† Train | Door-Close† Test |" in ml1
    assert _cell(ml1, "SAC (memoryless)", 0) == "0.00 (n=1)"
    assert _cell(toy, "PEARL", 1) == "-20.04 ± 0.15"  # Point-Robot Test, seeds 0 and 1
    assert _cell(toy, "MetaCARD", 1) == "**-19.92 ± 0.03**"
    assert _cell(toy, "Inference gap (oracle − sac)", 1) == "0.02 [-0.10, 0.14]"
    gain = (tmp_path / "adaptation.md").read_text(encoding="utf-8")
    assert _cell(gain.split("## Other tasks")[1], "PEARL", 1) == "0.03 ± 0.04"
    assert {"curves_toy.png", "curves_ml1.png", "ablation.png"} <= {p.name for p in tmp_path.iterdir()}


def test_store_and_dataset_together_give_the_union(tmp_path: Path, mlflow_uri: str) -> None:
    # the store holds one of the dataset's runs (same config hash) and one run the dataset lacks
    import_records(load_records([SAC_POINT_ROBOT]), mlflow_uri, "mine")
    cfg = resolve("rl2", "point-robot", 0, "smoke")
    run(cfg, RunOptions(mlflow_uri, experiment="mine", checkpoint_dir=tmp_path / "ckpt", progress=False))
    notes: list[str] = []
    source = Combined([StoreSource(mlflow_uri), ResultsSource((FIXTURES,))])
    written = render_all(source, tmp_path / "out", budget="smoke", reps=50, notify=notes.append)
    table = written["table1.md"].read_text(encoding="utf-8")
    assert "RL²" in table and "PEARL" in table  # the store's new method beside the published rows
    assert len(notes) == 1 and "2 runs of sac/default/point-robot/seed 0" in notes[0]
    assert "using the latest FINISHED" in notes[0]


def _write(path: Path, text: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda t: t.replace('"schema_version": 1', '"schema_version": 99'), "unknown schema_version 99"),
        (lambda t: t[: len(t) // 2], "not valid JSON (truncated?)"),
        (lambda t: t.replace('"discount":0.99', '"discount":0.9'), "its config hashes to"),
    ],
    ids=["schema", "truncated", "hash"],
)
def test_bad_files_are_one_line_exit_2_and_nothing_is_imported(
    tmp_path: Path, mlflow_uri: str, edit, message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    good = _write(tmp_path / "data" / "a" / "seed0.json", SAC_POINT_ROBOT.read_text(encoding="utf-8"))
    _write(tmp_path / "data" / "b" / "seed0.json", edit(good.read_text(encoding="utf-8")))
    code = reports_main(["import", str(tmp_path / "data"), "--tracking-uri", mlflow_uri])
    err = capsys.readouterr().err
    assert code == 2 and message in err and err.count("\n") == 1 and "b/seed0.json" in err
    client = MlflowClient(mlflow_uri)
    assert client.get_experiment_by_name("results") is None  # the good file was not imported either


def test_dumps_is_deterministic_and_one_metric_per_line() -> None:
    record = read_record(SAC_POINT_ROBOT)
    text = dumps(record)
    assert text == SAC_POINT_ROBOT.read_text(encoding="utf-8")
    lines = text.splitlines()
    assert any(line.startswith('      "eval/test/return": [') for line in lines)
    assert json.loads(text) == record


def test_reproduce_a_committed_smoke_reference_is_identical(capsys: pytest.CaptureFixture[str]) -> None:
    assert harness_main(["reproduce", str(SAC_POINT_ROBOT), "--evals", "2"]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[-1].startswith("identical")


def test_reproduce_names_the_edited_metric_and_exits_1(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    record = read_record(SAC_POINT_ROBOT)
    record["evaluations"]["metrics"]["eval/test/return"][1] += 0.5
    edited = _write(tmp_path / "seed0.json", dumps(record))
    assert harness_main(["reproduce", str(edited), "--evals", "2"]) == 1
    last = capsys.readouterr().out.splitlines()[-1]
    assert last.startswith("different") and "eval/test/return at evaluation 2" in last
    assert "eval/train/return" not in last


def test_reproduce_sets_apart_a_diagnostic_this_code_no_longer_logs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Meta-World diagnostics a task hard-codes stopped being logged; the learning numbers are still compared.
    record = read_record(SAC_POINT_ROBOT)
    n = len(record["evaluations"]["env_steps"])
    record["evaluations"]["metrics"]["eval/test/max_grasp_success"] = [1.0] * n
    edited = _write(tmp_path / "seed0.json", dumps(record))
    assert harness_main(["reproduce", str(edited), "--evals", "2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[-2] == "not logged by this code (compared nowhere): eval/test/max_grasp_success"
    assert lines[-1].startswith("identical")


def test_a_table_metric_missing_from_the_rerun_is_different() -> None:
    from harness.reproduce import DIFFERENT, NOT_LOGGED, Comparison

    assert Comparison(1, 150, "eval/test/success_rate", 0.5, None).verdict == DIFFERENT
    assert Comparison(1, 150, "eval/test/return", 3.0, None).verdict == DIFFERENT
    assert Comparison(1, 150, "eval/test/max_near_object", 0.3, None).verdict == NOT_LOGGED
    assert Comparison(1, 150, "eval/test/max_near_object", None, 0.3).verdict == DIFFERENT


def test_reproduce_refuses_bad_input_in_one_line(tmp_path: Path) -> None:
    record = read_record(SAC_POINT_ROBOT)
    record["config_hash"] = "0" * 16
    bad = _write(tmp_path / "seed0.json", json.dumps(record))
    for args in (["reproduce", str(bad)], ["reproduce", str(SAC_POINT_ROBOT), "--evals", "9"]):
        done = subprocess.run(
            [sys.executable, "-m", "harness.cli", *args], capture_output=True, text=True, cwd=ROOT, check=False
        )
        assert done.returncode == 2 and done.stderr.count("\n") == 1 and "Traceback" not in done.stderr


PEARL_POINT_ROBOT = FIXTURES / "smoke" / "point-robot" / "pearl" / "seed0.json"


def test_a_tsne_embedding_travels_through_the_dataset_and_draws_fig6(tmp_path: Path, mlflow_uri: str) -> None:
    (run_id,) = import_records(load_records([PEARL_POINT_ROBOT]), mlflow_uri, "mine")
    rng = np.random.default_rng(0)
    task_index = np.repeat(np.arange(3), 2)  # 3 test tasks × 2 trials, task-major
    z = task_index[:, None] + 0.01 * rng.standard_normal((6, 5))  # well separated by task
    npz = tmp_path / "latents_tsne.npz"
    np.savez(npz, z=z, task_index=task_index, split=np.full(6, "test"), context_features=rng.random((6, 9)),
             z_untrained=rng.standard_normal((6, 5)))  # fmt: skip
    client = MlflowClient(mlflow_uri)
    client.log_artifact(run_id, str(npz))
    client.set_tag(run_id, "tsne.trials", "2")
    client.set_tag(run_id, "tsne.tasks", "3")
    export_runs(mlflow_uri, tmp_path / "a")
    (path,) = sorted((tmp_path / "a").rglob("*.json"))
    field = read_record(path)["latents_tsne"]
    assert (field["trials"], field["tasks"], field["task_index"]) == (2, 3, task_index.tolist())
    assert field["z"][3][1] == round(float(z[3, 1]), 6) and len(field["z_untrained"]) == 6
    assert "context_features" not in field  # most of a file's bytes; the dataset keeps the latents only
    # import and export again: the same bytes, embedding included
    fresh = f"sqlite:///{tmp_path / 'fresh.db'}"
    import_records(load_records([tmp_path / "a"]), fresh, "results")
    export_runs(fresh, tmp_path / "b")
    assert path.read_bytes() == next((tmp_path / "b").rglob("*.json")).read_bytes()
    # Fig. 6 from the dataset reads the embedding (6 latents over 3 tasks), not the last evaluation's latents
    out = tmp_path / "fig"
    assert reports_main(["tsne", "--results", str(tmp_path / "a"), "--env", "point-robot", "--out", str(out)]) == 0
    table = (out / "tsne_point-robot.md").read_text(encoding="utf-8")
    row = next(line for line in table.splitlines() if line.startswith("| PEARL (seed 0) |"))
    assert row.split("|")[2:4] == [" 6 ", " 3 "] and float(row.split("|")[4]) > 0.9  # silhouette of the clusters


def test_records_without_an_embedding_keep_their_bytes() -> None:
    record = read_record(PEARL_POINT_ROBOT)
    assert "latents_tsne" not in record and dumps(record) == PEARL_POINT_ROBOT.read_text(encoding="utf-8")


def test_fig6_from_runs_without_an_embedding_names_why_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["tsne", "--results", str(FIXTURES), "--env", "point-robot", "--out", str(tmp_path)]
    assert reports_main(args) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("reports: error: nothing to draw for point-robot: PEARL: run ")
    assert "latents.npz has too few latents per task to score" in line  # one per task: the last evaluation's
    assert "SAC (memoryless): no latent context (its z has no dimensions)" in line


def test_an_embedding_logged_without_its_tags_counts_trials_and_tasks_itself() -> None:
    npz = {"z": np.zeros((8, 2)), "task_index": np.repeat(np.arange(4), 2), "split": np.full(8, "test")}
    field = tsne_field(npz, {})
    assert (field["trials"], field["tasks"]) == (2, 4)
    assert tsne_field(npz, {"tsne.trials": "5", "tsne.tasks": "10"})["trials"] == 5  # the tags win
