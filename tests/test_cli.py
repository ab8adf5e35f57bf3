"""Bad input gets one clear line on stderr and exit code 2, never a traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from harness.cli import main
from tests.helpers import one_line_error

BASE = ["run", "--method", "pearl", "--env", "point-robot", "--no-progress"]


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["run", "--method", "pearll", "--env", "point-robot"], "unknown method 'pearll' (did you mean pearl?)"),
        (["run", "--method", "pearl", "--env", "door-opn"], "unknown env 'door-opn' (did you mean door-lock?)"),
        ([*BASE, "--budget", "huge"], "unknown budget 'huge'; valid: smoke, small, paper"),
        ([*BASE, "--variant", "no-such"], "unknown variant 'no-such' for pearl"),
        ([*BASE, "--set", "algo.encoder.kl_weight=-1"], "encoder.kl_weight must be >= 0"),
        ([*BASE, "--set", "algo.net.lr=fast"], "algo.net.lr must be a float"),
        ([*BASE, "--set", "schedule.num_iterations=0"], "schedule.num_iterations must be >= 1"),
        ([*BASE, "--set", "algo.nope=1"], "unknown config key 'algo.nope'"),
        ([*BASE, "--set", "novalue"], "--set expects key=value"),
        ([*BASE, "--threads", "0"], "threads must be in [1, 256]"),
    ],
)
def test_bad_names_and_values_are_refused(capsys, argv: list[str], needle: str) -> None:
    assert needle in one_line_error(capsys, argv)


def test_unreachable_tracking_server(capsys, tmp_path: Path) -> None:
    err = one_line_error(capsys, [*BASE, "--tracking-uri", "http://127.0.0.1:9", "--checkpoint-dir", str(tmp_path)])
    assert "cannot reach MLflow tracking server at http://127.0.0.1:9" in err


def test_corrupt_checkpoint_is_refused_unless_its_run_finished(capsys, mlflow_uri: str, tmp_path: Path) -> None:
    from harness.config.run_config import resolve

    argv = [*BASE, "--tracking-uri", mlflow_uri, "--checkpoint-dir", str(tmp_path / "ck")]
    assert main([*argv, "--set", "schedule.num_iterations=1"]) == 0
    (ckpt,) = (tmp_path / "ck" / "metacard-bench").rglob("checkpoint.pt")
    ckpt.write_bytes(b"not a checkpoint")
    capsys.readouterr()
    assert main([*argv, "--set", "schedule.num_iterations=1"]) == 0  # the FINISHED run is what counts
    assert "already finished" in capsys.readouterr().out
    # no finished run: the corrupt checkpoint is refused and left as it is
    unfinished = resolve("pearl", "point-robot", overrides={"schedule.num_iterations": 3}).config_hash
    bad = tmp_path / "ck" / "metacard-bench" / unfinished / "checkpoint.pt"
    bad.parent.mkdir()
    bad.write_bytes(b"not a checkpoint")
    err = one_line_error(capsys, [*argv, "--set", "schedule.num_iterations=3"])
    assert err.startswith("harness: error: corrupt checkpoint") and "--fresh" in err
    assert bad.read_bytes() == b"not a checkpoint"
    client = MlflowClient(mlflow_uri)
    runs = client.search_runs([client.get_experiment_by_name("metacard-bench").experiment_id])
    assert [r.info.status for r in runs] == ["FINISHED"]


def test_console_script_exit_code(tmp_path: Path) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "harness.cli", "run", "--method", "x", "--env", "point-robot"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
    )
    assert out.returncode == 2 and out.stderr.startswith("harness: error: unknown method 'x'")
