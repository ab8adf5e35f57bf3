"""K seeds of one cell trained in one process: each seed's MLflow run, checkpoint and
numbers are those of that seed run alone; kills resume all seeds; FINISHED seeds are not retrained."""

from __future__ import annotations

import math
from pathlib import Path

import mlflow
import pytest

from harness.cli import main
from harness.config.run_config import resolve
from harness.run import RunOptions, run, run_seeds
from harness.store import checkpoint

ENV = "point-robot"
SETS = {"schedule.num_iterations": 3, "schedule.eval_every": 1, "schedule.checkpoint_every": 1}


def _cfgs(seeds, method: str = "pearl"):
    return [resolve(method, ENV, seed, "smoke", overrides=SETS) for seed in seeds]


def _opts(uri: str, tmp_path: Path, experiment: str, **kw) -> RunOptions:
    return RunOptions(uri, experiment, tmp_path / "ck", progress=False, **kw)


def _histories(uri: str, run_id: str) -> dict[str, list[tuple[int, float]]]:
    client = mlflow.MlflowClient(uri)
    keys = [k for k in client.get_run(run_id).data.metrics if not k.startswith(("time/", "system/"))]
    return {k: [(m.step, m.value) for m in client.get_metric_history(run_id, k)] for k in keys}


def _assert_same_numbers(uri: str, got_id: str, want_id: str) -> None:
    got, want = _histories(uri, got_id), _histories(uri, want_id)
    assert got.keys() == want.keys()
    for k in want:
        assert [s for s, _ in got[k]] == [s for s, _ in want[k]], k  # same steps, none twice
        for (_, a), (_, b) in zip(got[k], want[k], strict=True):
            assert math.isclose(a, b, rel_tol=1e-4, abs_tol=1e-5), (k, a, b)


@pytest.mark.parametrize("method", ["pearl", "metacard", "rl2", "varibad"])
def test_seeds_trained_together_log_the_numbers_of_each_seed_run_alone(
    method: str, mlflow_uri: str, tmp_path: Path
) -> None:
    together = run_seeds(_cfgs([0, 1, 2], method), _opts(mlflow_uri, tmp_path, "together"))
    assert [o.status for o in together] == ["finished"] * 3
    client = mlflow.MlflowClient(mlflow_uri)
    for seed, out in zip([0, 1, 2], together, strict=True):
        (cfg,) = _cfgs([seed], method)
        alone = run(cfg, _opts(mlflow_uri, tmp_path, f"alone-{seed}"))
        _assert_same_numbers(mlflow_uri, out.run_id, alone.run_id)
        tags = client.get_run(out.run_id).data.tags
        assert tags["seed"] == str(seed) and tags["config_hash"] == cfg.config_hash


def test_a_killed_batch_resumes_every_seed_without_a_duplicated_step(mlflow_uri: str, tmp_path: Path) -> None:
    cfgs = _cfgs([0, 1, 2])
    straight = run_seeds(cfgs, _opts(mlflow_uri, tmp_path / "a", "straight"))
    calls = []

    def kill_in_iteration_two(log) -> None:  # noqa: ANN001 - IterationLog
        calls.append(log.iteration)
        if log.iteration == 2 and len(calls) == 5:  # seed 1's log of iteration 2: checkpoints hold iteration 1
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_seeds(cfgs, _opts(mlflow_uri, tmp_path / "b", "killed", on_iteration=kill_in_iteration_two))
    client = mlflow.MlflowClient(mlflow_uri)
    exp = client.get_experiment_by_name("killed").experiment_id
    assert {r.info.status for r in client.search_runs([exp])} == {"KILLED"}
    resumed = run_seeds(cfgs, _opts(mlflow_uri, tmp_path / "b", "killed"))
    assert [o.status for o in resumed] == ["resumed-finished"] * 3
    for a, b in zip(resumed, straight, strict=True):
        _assert_same_numbers(mlflow_uri, a.run_id, b.run_id)
    assert len(client.search_runs([exp])) == 3


def test_a_batch_with_a_finished_seed_trains_only_the_others(mlflow_uri: str, tmp_path: Path) -> None:
    opts = _opts(mlflow_uri, tmp_path, "partial")
    (one,) = _cfgs([1])
    first = run(one, opts)
    outs = run_seeds(_cfgs([0, 1, 2]), opts)
    assert [o.status for o in outs] == ["finished", "reused", "finished"]
    assert outs[1].run_id == first.run_id
    client = mlflow.MlflowClient(mlflow_uri)
    exp = client.get_experiment_by_name("partial").experiment_id
    assert len(client.search_runs([exp])) == 3


def test_seeds_resuming_from_different_iterations_train_in_groups(mlflow_uri: str, tmp_path: Path) -> None:
    """Seed 0 stopped after iteration 1, seed 1 never started: both finish with their lone-run numbers."""
    opts = _opts(mlflow_uri, tmp_path, "groups")
    (zero,) = _cfgs([0])

    def stop(log) -> None:  # noqa: ANN001 - IterationLog
        if log.iteration == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run(zero, RunOptions(mlflow_uri, "groups", tmp_path / "ck", progress=False, on_iteration=stop))
    meta, _ = checkpoint.load(tmp_path / "ck" / "groups" / zero.config_hash / checkpoint.FILE_NAME)
    assert meta.iteration == 1
    outs = run_seeds(_cfgs([0, 1]), opts)
    assert [o.status for o in outs] == ["resumed-finished", "finished"]
    for seed, out in zip([0, 1], outs, strict=True):
        alone = run(_cfgs([seed])[0], _opts(mlflow_uri, tmp_path / "alone", f"alone-{seed}"))
        _assert_same_numbers(mlflow_uri, out.run_id, alone.run_id)


def test_cli_seeds_makes_one_run_per_seed_prints_each_seeds_hint_and_refuses_a_repeated_seed(
    mlflow_uri: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    base = ["run", "--env", ENV, "--budget", "smoke", "--tracking-uri", mlflow_uri, "--no-progress"]
    base += ["--checkpoint-dir", str(tmp_path / "ck"), "--set", "schedule.num_iterations=1"]
    assert main([*base, "--method", "sac", "--seeds", "3", "4"]) == 0
    out = capsys.readouterr().out
    assert "seed 3: finished: MLflow run" in out and "seed 4: finished: MLflow run" in out
    # one iteration leaves the policy near-uniform: each seed's verdict is printed under its own name,
    # marked as expected at smoke (harness.training.diagnostics.verdict, docs/metrics.md)
    hints = [line for line in out.splitlines() if "hint:" in line]
    assert [line.split(":")[0] for line in hints] == ["seed 3", "seed 4"]
    assert all("policy still near-uniform" in h and "expected at the smoke budget" in h for h in hints)
    assert main([*base, "--method", "sac", "--seeds", "3", "3"]) == 2
    assert "each seed once" in capsys.readouterr().err
