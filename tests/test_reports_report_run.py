"""The study's report run: tagged ``kind=report``, in the sibling experiment ``<experiment>-reports``
(out of the study's charts grouped by method), never read as a benchmark run, and a re-render keeps
its first render's tags, status and duration while adding a render record."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

from mlflow import MlflowClient

from harness.store.tracking import user_name
from harness.studies.study import StudyOptions, log_report, make_plan
from reports.collect import load_runs


def test_rerendering_keeps_the_report_runs_tags_and_duration_and_adds_a_render_record(
    mlflow_uri: str, tmp_path: Path
) -> None:
    client = MlflowClient(mlflow_uri)
    opts = StudyOptions(tracking_uri=mlflow_uri, methods=("pearl",), envs=("point-robot",), seeds=(0, 1))
    plan = make_plan("paper_table", opts)
    client.create_experiment(plan.experiment, artifact_location=(tmp_path / "artifacts").as_uri())
    table = tmp_path / "table1.md"
    table.write_text("| first render |", encoding="utf-8")
    finished = [SimpleNamespace(status="finished")] * 2
    first = log_report(mlflow_uri, plan, opts, finished, {"table1.md": table}, 12.0)
    before = client.get_run(first)
    assert before.data.tags["kind"] == "report" and before.info.status == "FINISHED"
    report_experiment = client.get_experiment(before.info.experiment_id)
    assert report_experiment.name == f"{plan.experiment}-reports"  # MLflow groups every run of an experiment
    assert client.search_runs([client.get_experiment_by_name(plan.experiment).experiment_id]) == []
    assert before.data.tags["mlflow.source.name"] and before.data.tags["mlflow.user"] == user_name()

    table.write_text("| second render |", encoding="utf-8")
    reused = [SimpleNamespace(status="reused")] * 2  # rerunning a finished study reuses every cell
    assert log_report(mlflow_uri, plan, opts, reused, {"table1.md": table}, 1.0) == first
    after = client.get_run(first)
    tags = after.data.tags
    assert (tags["study.cells_finished"], tags["study.cells_reused"], tags["study.wall_s"]) == ("2", "0", "12.0")
    assert (tags["render.count"], tags["render.last_cells_reused"], tags["render.last_wall_s"]) == ("2", "2", "1.0")
    assert tags["mlflow.note.content"] == "| second render |"  # the files are the new ones
    assert (after.info.status, after.info.start_time, after.info.end_time) == (
        "FINISHED", before.info.start_time, before.info.end_time,
    )  # fmt: skip
    records = sorted(artifact.path for artifact in client.list_artifacts(first, "renders"))
    assert records == ["renders/render-1.json", "renders/render-2.json"]
    second = json.loads(Path(client.download_artifacts(first, records[1], str(tmp_path))).read_text())
    assert second["render"] == 2 and second["cells"]["reused"] == 2 and second["files"] == ["table1.md"]
    assert load_runs(mlflow_uri, kinds=None).empty  # no benchmark tags: never a table row, whatever the kind
