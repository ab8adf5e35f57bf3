"""`harness embed`: Fig. 6's latents added to a published record from its run's store, nothing else changed, and
every input it cannot use refused in one line with the file left as it was."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from harness.cli import main as harness_main
from harness.config.run_config import resolve
from harness.run import RunOptions, run
from reports.exchange import export_runs


def _last_error(capsys: pytest.CaptureFixture[str]) -> str:
    return capsys.readouterr().err.strip().splitlines()[-1]  # after MLflow's artifact progress bars


def _published(method: str, tmp_path: Path, uri: str) -> Path:
    """A finished smoke run of ``method`` on point-robot in ``uri``, exported into ``tmp_path/results``."""
    cfg = resolve(method, "point-robot", 0, "smoke")
    run(cfg, RunOptions(uri, checkpoint_dir=tmp_path / "ckpt", progress=False))
    (exported,) = export_runs(uri, tmp_path / "results")
    return exported.path


def test_embed_adds_latents_tsne_and_changes_no_other_line(
    tmp_path: Path, mlflow_uri: str, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _published("pearl", tmp_path, mlflow_uri)
    before = path.read_text(encoding="utf-8")
    assert "latents_tsne" not in json.loads(before)
    assert harness_main(["embed", str(path), "--tracking-uri", mlflow_uri, "--trials", "2", "--tasks", "3"]) == 0
    run_id = json.loads(before)["source"]["run_id"]
    assert capsys.readouterr().out.strip() == f"{path}: latents_tsne of 2 trials × 3 test tasks from run {run_id}"
    after = path.read_text(encoding="utf-8")
    added = [line for line in after.splitlines() if line.startswith('  "latents_tsne": ')]
    assert len(added) == 1 and [line for line in after.splitlines() if line not in added] == before.splitlines()
    field = json.loads(after)["latents_tsne"]
    # trial-major: the tasks run in parallel slots, one trial after the other
    assert (field["trials"], field["tasks"], field["task_index"]) == (2, 3, [0, 1, 2, 0, 1, 2])
    width = len(json.loads(after)["latents"]["z"][0])
    assert [len(z) for z in field["z"]] == [width] * 6 and len(field["z_untrained"]) == 6


def test_embed_refuses_what_it_cannot_use_and_leaves_the_file(
    tmp_path: Path, mlflow_uri: str, capsys: pytest.CaptureFixture[str]
) -> None:
    sac = _published("sac", tmp_path / "sac", mlflow_uri)
    assert harness_main(["embed", str(sac), "--tracking-uri", mlflow_uri]) == 2
    assert _last_error(capsys) == (f"harness: error: {sac}: sac logs no latent context (latents.npz): nothing to embed")
    pearl = _published("pearl", tmp_path / "pearl", f"sqlite:///{tmp_path / 'pearl.db'}")
    text = pearl.read_text(encoding="utf-8")
    run_id = json.loads(text)["source"]["run_id"]
    missing = f"sqlite:///{tmp_path / 'none.db'}"
    assert harness_main(["embed", str(pearl), "--tracking-uri", missing, "--trials", "2", "--tasks", "2"]) == 2
    assert _last_error(capsys) == (
        f"harness: error: no store at {missing}: give the store run {run_id} of {pearl} ran in"
    )
    assert not (tmp_path / "none.db").exists()
    assert harness_main(["embed", str(pearl), "--tracking-uri", mlflow_uri, "--trials", "2", "--tasks", "2"]) == 2
    assert _last_error(capsys) == (
        f"harness: error: run {run_id} of {pearl} is not in {mlflow_uri}: give the store it ran in"
    )
    # a record whose numbers are not the store's run: the embedding is logged, the file is not rewritten
    edited = text.replace('"wall_s": ', '"wall_s": 1', 1)  # 12.3 s -> 112.3 s
    pearl.write_text(edited, encoding="utf-8")
    uri = f"sqlite:///{tmp_path / 'pearl.db'}"
    assert harness_main(["embed", str(pearl), "--tracking-uri", uri, "--trials", "2", "--tasks", "2"]) == 2
    assert f"differs from {pearl} in wall_s: the file was left as it was" in capsys.readouterr().err
    assert pearl.read_text(encoding="utf-8") == edited
