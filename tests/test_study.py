"""Studies against a real SQLite MLflow store on the toy suite: resume, isolation, reuse,
rendering, the report run, Dask, and the t-SNE latents.

One scenario (module fixture) serves most tests, to keep the spawned workers few: before the
study, one cell is interrupted after its first checkpoint and another has a corrupt checkpoint.
"""

from __future__ import annotations

import contextlib
import io
import pickle
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from filelock import FileLock
from mlflow.tracking import MlflowClient

from harness.cli import main
from harness.executors import CellResult, DaskExecutor, run_grid
from harness.grid import expand
from harness.run import RunOptions, run
from harness.study import StudyOptions, StudyResult, paper_table, tsne
from reports.collect import load_runs

OVERRIDES = {"schedule.num_iterations": 2, "schedule.num_train_steps_per_itr": 5}
METHODS, ENVS, SEEDS = ("pearl", "metacard"), ("point-robot",), (0, 1)
EXPERIMENT = "study-test"


@dataclass
class Scenario:
    uri: str
    opts: StudyOptions
    interrupted_run_id: str
    first: StudyResult
    second_rc: int
    second_stdout: str
    runs_after_first: set[str]
    runs_after_second: set[str]


class Interrupt(Exception):
    pass


def _stop_at_second_iteration(log) -> None:  # noqa: ANN001 - IterationLog
    if log.iteration == 2:  # its metrics are logged, its checkpoint is not (the first one is)
        raise Interrupt


def _all_runs(uri: str) -> set[str]:
    """The study experiment's runs and its report runs'."""
    client = MlflowClient(uri)
    found = [client.get_experiment_by_name(name) for name in (EXPERIMENT, f"{EXPERIMENT}-reports")]
    return {r.info.run_id for r in client.search_runs([e.experiment_id for e in found if e is not None])}


@pytest.fixture(scope="module")
def scenario(tmp_path_factory: pytest.TempPathFactory, _mlflow_template: Path, worker_id: str) -> Scenario:
    """Built once per test session, also under pytest-xdist (the first worker builds, the others load it)."""
    if worker_id == "master":
        return _build_scenario(tmp_path_factory.mktemp("study"), _mlflow_template)
    root = tmp_path_factory.getbasetemp().parent / "study-scenario"
    with FileLock(f"{root}.lock"):
        saved = root / "scenario.pkl"
        if saved.is_file():
            return pickle.loads(saved.read_bytes())
        root.mkdir()
        built = _build_scenario(root, _mlflow_template)
        saved.write_bytes(pickle.dumps(built))
        return built


def _build_scenario(root: Path, template: Path) -> Scenario:
    shutil.copy(template, root / "mlflow.db")
    uri = f"sqlite:///{root / 'mlflow.db'}"
    ckpt = root / "checkpoints"
    cells = expand(METHODS, ENVS, SEEDS, overrides=OVERRIDES)
    # pearl s0: interrupted during iteration 2, after the checkpoint of iteration 1
    with pytest.raises(Interrupt):
        run(cells[0].config, RunOptions(uri, EXPERIMENT, ckpt, progress=False, on_iteration=_stop_at_second_iteration))
    client = MlflowClient(uri)
    (interrupted,) = client.search_runs([client.get_experiment_by_name(EXPERIMENT).experiment_id])
    assert interrupted.info.status == "FAILED"
    # metacard s1: a corrupt checkpoint, so that cell fails when it starts
    bad = ckpt / EXPERIMENT / cells[3].config.config_hash / "checkpoint.pt"
    bad.parent.mkdir(parents=True)
    bad.write_bytes(b"not a checkpoint")

    opts = StudyOptions(
        methods=METHODS,
        envs=ENVS,
        seeds=SEEDS,
        workers=2,
        tracking_uri=uri,
        experiment=EXPERIMENT,
        checkpoint_dir=ckpt,
        out_dir=root / "out",
        overrides=OVERRIDES,
        bootstrap_reps=100,
        progress=False,
    )
    first = paper_table(opts)
    runs_after_first = _all_runs(uri)
    sets = [a for key, value in OVERRIDES.items() for a in ("--set", f"{key}={value}")]
    argv = ["study", "paper_table", "--methods", *METHODS, "--envs", *ENVS, "--seeds", *map(str, SEEDS)]
    argv += ["--workers", "2", "--tracking-uri", uri, "--experiment", EXPERIMENT, "--checkpoint-dir", str(ckpt)]
    argv += ["--out", str(root / "out"), *sets]
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        second_rc = main(argv)
    return Scenario(
        uri, opts, interrupted.info.run_id, first, second_rc, buf.getvalue(), runs_after_first, _all_runs(uri)
    )


def _by_name(results: list[CellResult]) -> dict[str, CellResult]:
    return {r.cell.name: r for r in results}


def test_interrupted_cell_resumes_in_its_mlflow_run_without_duplicate_steps(scenario: Scenario) -> None:
    res = _by_name(scenario.first.cells)["pearl point-robot s0"]
    assert (res.status, res.run_id) == ("resumed-finished", scenario.interrupted_run_id)
    client = MlflowClient(scenario.uri)
    assert client.get_run(res.run_id).info.status == "FINISHED"
    steps = [m.step for m in client.get_metric_history(res.run_id, "progress/iteration")]
    assert len(steps) == 2 and len(set(steps)) == 2
    assert [m.value for m in client.get_metric_history(res.run_id, "progress/iteration")] == [1.0, 2.0]


def test_failing_cell_is_recorded_and_the_others_finish(scenario: Scenario) -> None:
    res = _by_name(scenario.first.cells)
    assert res["metacard point-robot s1"].status == "failed"
    assert res["metacard point-robot s1"].error.startswith("CheckpointError: corrupt checkpoint")
    assert {n: r.status for n, r in res.items() if n != "metacard point-robot s1"} == {
        "pearl point-robot s0": "resumed-finished",
        "pearl point-robot s1": "finished",
        "metacard point-robot s0": "finished",
    }
    assert not scenario.first.ok
    assert "CheckpointError" in scenario.first.files["failed_cells.txt"].read_text()


def test_table1_has_a_row_per_method_with_mean_and_standard_error(scenario: Scenario) -> None:
    table = scenario.first.files["table1.md"].read_text()
    rows = {line.split(" | ")[0].lstrip("| "): line for line in table.splitlines() if line.startswith("| ")}
    assert {"PEARL", "MetaCARD"} <= set(rows)
    cell = r"\*{0,2}-?\d+\.\d\d (± \d+\.\d\d|\(n=1\))\*{0,2}"  # one finished seed: no ± (docs/reports.md)
    for method in ("PEARL", "MetaCARD"):
        assert re.fullmatch(rf"\| {method} \| {cell} \| {cell} \|", rows[method]), rows[method]
    assert {"table1.tex", "table1.html", "aggregate.md", "curves_toy.png"} <= set(scenario.first.files)


def test_report_run_holds_the_files_and_is_skipped_by_reports(scenario: Scenario) -> None:
    client = MlflowClient(scenario.uri)
    report = client.get_run(scenario.first.report_run_id)
    assert report.data.tags["kind"] == "report" and report.data.tags["study"] == "paper_table"
    assert client.get_experiment(report.info.experiment_id).name == f"{EXPERIMENT}-reports"
    assert report.data.tags["mlflow.source.name"] and report.data.tags["mlflow.user"]  # Source, Created by
    assert {"table1.md", "curves_toy.png", "failed_cells.txt"} <= {
        a.path for a in client.list_artifacts(report.info.run_id)
    }
    benchmark = load_runs(scenario.uri, [EXPERIMENT])
    assert len(benchmark) == 3 and scenario.first.report_run_id not in set(benchmark["run_id"])


def test_rerun_reuses_finished_cells_and_adds_no_mlflow_run(scenario: Scenario) -> None:
    out = scenario.second_stdout
    assert "finished 0, reused 3, failed 1" in out
    assert "metacard point-robot s1: CheckpointError" in out
    assert "| PEARL |" in out  # the table is rendered although a cell failed ...
    assert scenario.second_rc == 1  # ... and the exit code says a cell failed
    assert scenario.runs_after_second == scenario.runs_after_first


def test_dask_cluster_runs_a_grid_into_one_store(mlflow_uri: str, tmp_path: Path) -> None:
    from distributed import LocalCluster

    cells = expand(["pearl"], ["point-robot"], [0, 1], overrides={"schedule.num_iterations": 1})
    opts = RunOptions(mlflow_uri, "dask-test", tmp_path / "ck", progress=False)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        results = run_grid(cells, opts, DaskExecutor(cluster.scheduler_address))
    assert [r.status for r in results] == ["finished", "finished"]
    client = MlflowClient(mlflow_uri)
    runs = client.search_runs([client.get_experiment_by_name("dask-test").experiment_id])
    assert {r.info.run_id for r in runs} == {r.run_id for r in results}
    assert {(r.data.tags["seed"], r.info.status) for r in runs} == {("0", "FINISHED"), ("1", "FINISHED")}


def test_tsne_logs_latents_of_many_trials_and_scores_separation(scenario: Scenario) -> None:
    opts = StudyOptions(
        methods=("pearl",),
        envs=ENVS,
        seeds=(1,),
        workers=1,
        tracking_uri=scenario.uri,
        experiment=EXPERIMENT,
        checkpoint_dir=scenario.opts.checkpoint_dir,
        out_dir=scenario.opts.out_dir.parent / "tsne",
        overrides=OVERRIDES,
        tsne_trials=3,
        tsne_tasks=4,
        bootstrap_reps=100,
        progress=False,
    )
    result = tsne(opts)
    assert result.ok, (result.render_errors, [o.traceback or o.error for o in result.embed_failures])
    assert [c.status for c in result.cells] == ["reused"]
    client = MlflowClient(scenario.uri)
    path = client.download_artifacts(result.cells[0].run_id, "latents_tsne.npz", str(opts.out_dir))
    with np.load(path, allow_pickle=False) as data:
        assert data["z"].shape[0] == 3 * 4 and np.isfinite(data["z"]).all()
        assert sorted(data["task_index"].tolist()) == sorted([0, 1, 2, 3] * 3)
        assert set(data["split"].tolist()) == {"test"}
    (scores,) = result.separation.values()
    assert set(scores) == {"silhouette", "probe_accuracy"}
    assert "| PEARL (seed 1) | 12 | 4 |" in result.files["tsne_point-robot.md"].read_text()
