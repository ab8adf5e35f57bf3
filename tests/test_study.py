"""Studies against a real SQLite MLflow store on the toy suite: resume, isolation, reuse,
rendering, the report run, Dask, and the t-SNE latents.

One scenario (module fixture) serves most tests, to keep the spawned workers few: before the
study, one cell is interrupted after its first checkpoint and another has a corrupt checkpoint.
"""

from __future__ import annotations

import contextlib
import io
import json
import pickle
import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from filelock import FileLock
from mlflow.tracking import MlflowClient

from harness.cli import main
from harness.run import LOCK_NAME, RunOptions, run, run_folder
from harness.store.locks import FileLock as FileLockOfRun
from harness.studies.executors import CellResult, DaskExecutor, Outcome, group_name, guarded, run_grid, seed_groups
from harness.studies.grid import expand
from harness.studies.study import StudyOptions, StudyResult, paper_table, tsne
from reports.collect import load_runs
from reports.exchange import export_run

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
    results: Path
    """The second render's ``--results`` dataset; it held a file of another config at pearl s1's path before."""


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
    argv += ["--out", str(root / "out"), *sets, "--results", str(root / "results")]
    held = root / "results" / "smoke" / "point-robot" / "pearl" / "seed1.json"
    held.parent.mkdir(parents=True)
    held.write_text('{"config_hash": "0123456789abcdef"}\n', encoding="utf-8")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        second_rc = main(argv)
    return Scenario(
        uri,
        opts,
        interrupted.info.run_id,
        first,
        second_rc,
        buf.getvalue(),
        runs_after_first,
        _all_runs(uri),
        root / "results",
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


def test_results_holds_each_finished_cell_as_reports_export_writes_it_and_keeps_a_file_of_other_values(
    scenario: Scenario, tmp_path: Path
) -> None:
    seed0 = [c.run_id for c in scenario.first.cells if c.cell.config.seed == 0 and c.run_id is not None]
    exported = {}
    for run_id in seed0:  # one run at a time: the tsne test adds latents to pearl s1 meanwhile
        path = export_run(scenario.uri, run_id, tmp_path).path
        exported[path.relative_to(tmp_path)] = path.read_text()
    written = {p.relative_to(scenario.results): p.read_text() for p in scenario.results.rglob("*.json")}
    held = Path("smoke", "point-robot", "pearl", "seed1.json")
    assert written.pop(held) == '{"config_hash": "0123456789abcdef"}\n'  # left as it was
    # the failed cell (metacard s1) has no file; the two reused cells have the bytes `reports export` writes
    assert set(written) == {Path("smoke", "point-robot", m, "seed0.json") for m in METHODS}
    assert all(written[p] == exported[p] for p in written)
    out = scenario.second_stdout
    assert f"results in {scenario.results}: 2 written, 0 unchanged" in out
    assert (
        f"results error: pearl point-robot s1: {scenario.results / held} already holds config 0123456789abcdef"
        " with other values than run" in out
    )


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


def test_tsne_logs_latents_of_many_trials_and_scores_separation(scenario: Scenario, tmp_path: Path) -> None:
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
        results_dir=tmp_path / "results",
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
    # its results file is written once, after the embedding, with the latents it logged
    (published,) = result.published
    assert published == (tmp_path / "results" / "smoke" / "point-robot" / "pearl" / "seed1.json", "written")
    field = json.loads(published[0].read_text())["latents_tsne"]
    assert (field["trials"], field["tasks"]) == (3, 4)


# ---- seeds as a batch dimension (docs/seeds.md): run_grid(batch_seeds=True), --batch-seeds ----------

ONE_ITERATION = {"schedule.num_iterations": 1, "schedule.num_train_steps_per_itr": 5}


class InProcess:
    """An executor that runs every job in this process and records each call: its job names and whether
    its jobs wait for busy locks."""

    description = "this process"

    def __init__(self, after_call: Callable[[], None] | None = None) -> None:
        self.calls: list[tuple[list[str], bool]] = []
        self.after_call = after_call

    def map(self, fn, items, names, on_done=None) -> list[Outcome]:  # noqa: ANN001 - the Executor protocol
        self.calls.append((list(names), any(opts.wait_for_lock for _, opts in items)))
        outcomes = []
        for k, (item, name) in enumerate(zip(items, names, strict=True)):
            outcomes.append(guarded(fn, item, name))
            if on_done is not None:
                on_done(k, outcomes[-1])
        if self.after_call is not None:
            self.after_call()
        return outcomes


def _final_metrics(client: MlflowClient, run_id: str) -> dict[str, float]:
    metrics = client.get_run(run_id).data.metrics
    return {k: v for k, v in metrics.items() if not k.startswith(("time/", "system/"))}


def _experiment_runs(client: MlflowClient, experiment: str) -> list:
    return client.search_runs([client.get_experiment_by_name(experiment).experiment_id])


def test_batched_seeds_log_the_numbers_of_the_unbatched_grid_and_a_rerun_reuses_them(
    mlflow_uri: str, tmp_path: Path
) -> None:
    cells = expand(["pearl"], ENVS, [0, 1], overrides=ONE_ITERATION)
    client = MlflowClient(mlflow_uri)
    results = {}
    for batch in (True, False):
        executor = InProcess()
        opts = RunOptions(mlflow_uri, f"batch-{batch}", tmp_path / "ck", progress=False)
        results[batch] = run_grid(cells, opts, executor, batch_seeds=batch)
        assert [r.status for r in results[batch]] == ["finished", "finished"], [r.error for r in results[batch]]
        jobs = [["pearl point-robot s0,1"]] if batch else [["pearl point-robot s0", "pearl point-robot s1"]]
        assert [names for names, _ in executor.calls] == jobs
        runs = _experiment_runs(client, f"batch-{batch}")
        assert sorted((r.data.tags["seed"], r.info.status) for r in runs) == [("0", "FINISHED"), ("1", "FINISHED")]
        assert {r.info.run_id for r in runs} == {r.run_id for r in results[batch]}
    for together, alone in zip(results[True], results[False], strict=True):
        assert together.cell == alone.cell
        got, want = _final_metrics(client, together.run_id), _final_metrics(client, alone.run_id)
        assert got.keys() == want.keys() and "eval/test/return" in got
        assert got == pytest.approx(want, rel=1e-4, abs=1e-5)

    rerun = InProcess()
    opts = RunOptions(mlflow_uri, "batch-True", tmp_path / "ck", progress=False)
    again = run_grid(cells, opts, rerun, batch_seeds=True)
    assert [(r.status, r.run_id) for r in again] == [("reused", r.run_id) for r in results[True]]
    assert rerun.calls == [([], False)]  # nothing dispatched ...
    assert len(_experiment_runs(client, "batch-True")) == 2  # ... and no run added


def test_a_batched_group_trains_only_the_seeds_not_finished(mlflow_uri: str, tmp_path: Path) -> None:
    cells = expand(["pearl"], ENVS, [0, 1, 2], overrides=ONE_ITERATION)
    opts = RunOptions(mlflow_uri, "partial", tmp_path / "ck", progress=False)
    first = run(cells[1].config, opts)
    executor = InProcess()
    results = run_grid(cells, opts, executor, batch_seeds=True)
    assert [r.status for r in results] == ["finished", "reused", "finished"]
    assert results[1].run_id == first.run_id
    assert executor.calls == [(["pearl point-robot s0,2"], False)]
    assert len(_experiment_runs(MlflowClient(mlflow_uri), "partial")) == 3


def test_seed_groups_batch_the_seeds_of_one_config_only() -> None:
    cells = [
        *expand(["metacard"], ENVS, [1, 0], variants=["default", "no-lcard"]),
        *expand(["rl2"], ENVS, [0, 1]),
        *expand(["pearl"], ["point-robot-wind"], [0]),
    ]
    names = [[cells[i].name for i in group] for group in seed_groups(cells, range(len(cells)), True)]
    assert names == [
        ["metacard point-robot s0", "metacard point-robot s1"],  # seed order: the order its locks are taken in
        ["metacard[no-lcard] point-robot s0", "metacard[no-lcard] point-robot s1"],
        ["rl2 point-robot s0", "rl2 point-robot s1"],  # on-policy methods have the seed axis too
        ["pearl point-robot-wind s0"],
    ]
    assert seed_groups(cells, [0, 2], False) == [[0], [2]]
    assert group_name([cells[1], cells[3]]) == "metacard[no-lcard] point-robot s1,0"


def test_a_failing_group_fails_each_of_its_cells(mlflow_uri: str, tmp_path: Path) -> None:
    cells = expand(["pearl"], ENVS, [0, 1], overrides=ONE_ITERATION)
    opts = RunOptions(mlflow_uri, "corrupt", tmp_path / "ck", progress=False)
    bad = run_folder(cells[1].config, opts) / "checkpoint.pt"
    bad.parent.mkdir(parents=True)
    bad.write_bytes(b"not a checkpoint")
    results = run_grid(cells, opts, InProcess(), batch_seeds=True)
    assert [r.status for r in results] == ["failed", "failed"]
    assert all(r.error.startswith("CheckpointError: corrupt checkpoint") and r.traceback for r in results)
    assert [r.cell for r in results] == cells


def test_a_busy_group_is_run_again_at_the_end_waiting_for_its_locks(mlflow_uri: str, tmp_path: Path) -> None:
    cells = expand(["pearl"], ENVS, [0, 1], overrides=ONE_ITERATION)
    opts = RunOptions(mlflow_uri, "busy", (tmp_path / "ck").resolve(), progress=False)
    held = FileLockOfRun(run_folder(cells[1].config, opts) / LOCK_NAME).acquire()  # seed 1 "runs elsewhere"
    executor = InProcess(after_call=held.release)  # ... and ends after the first round
    results = run_grid(cells, opts, executor, batch_seeds=True)
    assert [r.status for r in results] == ["finished", "finished"], [r.error for r in results]
    assert executor.calls == [(["pearl point-robot s0,1"], False), (["pearl point-robot s0,1"], True)]


def test_batch_seeds_defaults_to_on_for_a_cuda_device(monkeypatch: pytest.MonkeyPatch) -> None:
    import torch

    import metacard.core.device

    assert StudyOptions(device="cpu").seeds_batched() is False
    assert StudyOptions(device="cpu", batch_seeds=True).seeds_batched() is True
    monkeypatch.setattr(metacard.core.device, "resolve_device", lambda name: torch.device("cuda", 0))
    assert StudyOptions(device="auto").seeds_batched() is True
    assert StudyOptions(device="auto", batch_seeds=False).seeds_batched() is False


def test_cli_batch_seeds_reaches_the_study(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], mlflow_uri: str
) -> None:
    import harness.studies.study

    seen = []

    def spy(study: str, opts: StudyOptions) -> None:
        seen.append(opts.batch_seeds)
        raise ValueError("stop here")

    monkeypatch.setattr(harness.studies.study, "run_study", spy)
    for flag in ([], ["--batch-seeds"], ["--no-batch-seeds"]):
        assert main(["study", "paper_table", "--tracking-uri", mlflow_uri, *flag]) == 2
    assert seen == [None, True, False]
    assert "stop here" in capsys.readouterr().err
