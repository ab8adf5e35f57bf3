"""`harness run --results DIR`: the finished run's file written the minute it ends, byte for byte what
`reports export` writes; a rerun finds it unchanged; a file holding other values is refused in one line, left as
it was, and the run kept in its store."""

from __future__ import annotations

from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from harness.cli import main as harness_main
from reports.exchange import export_run, export_runs
from reports.results import ResultsError

RUN = ["run", "--method", "sac", "--env", "point-robot", "--budget", "smoke", "--no-progress"]


def test_run_results_writes_the_exported_file_then_finds_it_unchanged_and_refuses_other_values(
    tmp_path: Path, mlflow_uri: str, capsys: pytest.CaptureFixture[str]
) -> None:
    root = tmp_path / "results"
    argv = [*RUN, "--tracking-uri", mlflow_uri, "--checkpoint-dir", str(tmp_path / "ckpt"), "--results", str(root)]
    assert harness_main(argv) == 0
    path = root / "smoke" / "point-robot" / "sac" / "seed0.json"
    assert capsys.readouterr().out.splitlines()[-1] == f"results: written {path}"
    (exported,) = export_runs(mlflow_uri, tmp_path / "exported")
    assert path.read_text() == exported.path.read_text()

    assert harness_main(argv) == 0  # the finished run is reused, its file already holds these bytes
    assert capsys.readouterr().out.splitlines()[-1] == f"results: unchanged {path}"

    edited = path.read_text().replace('"seed": 0', '"seed": 0 ', 1)
    path.write_text(edited)
    assert harness_main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"harness: error: results: {path} already holds its config with")
    assert err[0].endswith(
        f"python -m reports export --tracking-uri {mlflow_uri} --out {root} --force replaces it"
        " (the run is kept in the store)"
    )
    assert path.read_text() == edited


def test_export_run_refuses_a_run_that_has_not_finished_or_is_no_benchmark_run(tmp_path: Path, mlflow_uri: str) -> None:
    client = MlflowClient(mlflow_uri)
    run = client.create_run(client.create_experiment("e"))
    with pytest.raises(ResultsError, match=f"^run {run.info.run_id} is RUNNING, not FINISHED: nothing was written$"):
        export_run(mlflow_uri, run.info.run_id, tmp_path / "results")
    client.set_terminated(run.info.run_id)  # FINISHED, but no benchmark run: no kind=run, no config_hash
    with pytest.raises(ResultsError, match=f"^run {run.info.run_id} is not a benchmark run \\(tag kind=run\\)"):
        export_run(mlflow_uri, run.info.run_id, tmp_path / "results")
    assert not (tmp_path / "results").exists()
