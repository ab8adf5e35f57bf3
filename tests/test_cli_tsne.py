"""`harness study tsne` through the CLI: a line per embedded run while the latent step
runs, and the separation score next to the untrained encoder's and the raw context features'."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mlflow.tracking import MlflowClient

from harness.cli import main
from harness.training.protocol import context_features
from reports.tsne import Latents, reference_table


def test_tsne_study_reports_its_progress_and_the_reference_scores(
    capsys: pytest.CaptureFixture[str], mlflow_uri: str, tmp_path: Path
) -> None:
    out = tmp_path / "out"
    argv = ["study", "tsne", "--methods", "pearl", "--envs", "point-robot", "--seeds", "0", "--workers", "1"]
    argv += ["--tracking-uri", mlflow_uri, "--checkpoint-dir", str(tmp_path / "ck"), "--out", str(out)]
    argv += ["--set", "schedule.num_iterations=2", "--set", "schedule.num_train_steps_per_itr=5"]
    assert main([*argv, "--tsne-trials", "3", "--progress"]) == 0
    err = capsys.readouterr().err
    assert "t-SNE latents [1/1] pearl point-robot s0: embedded (" in err

    client = MlflowClient(mlflow_uri)
    (run,) = client.search_runs([client.get_experiment_by_name("paper-table-ml1").experiment_id], "tags.kind = 'run'")
    path = client.download_artifacts(run.info.run_id, "latents_tsne.npz", str(tmp_path))
    with np.load(path, allow_pickle=False) as d:
        k, z_dim = d["z"].shape
        assert k == 3 * 10 and d["z_untrained"].shape == (k, z_dim)
        assert d["context_features"].shape == (k, 2 * 2 + 2 + 1)  # point robot: obs 2, action 2, reward 1
        assert not np.allclose(d["z_untrained"], d["z"])  # the checkpoint's agent, not the iteration-0 one
    table = (out / "tsne_point-robot.md").read_text(encoding="utf-8")
    assert "| Method | learned z | untrained encoder | raw context features |" in table
    row = next(line for line in table.splitlines() if line.startswith("| PEARL (seed 0) | ") and " / " in line)
    assert len(row.split(" / ")) == 4  # three silhouette / probe pairs, none missing ("–")


def test_context_features_average_the_exploration_episodes_and_reference_table_scores_them() -> None:
    from harness.training.collect import Episode

    transitions = {
        "obs": np.array([[0.0], [2.0], [10.0]]),
        "act": np.array([[1.0], [3.0], [10.0]]),
        "rew": np.array([[4.0], [6.0], [10.0]]),
        "next_obs": np.array([[2.0], [4.0], [10.0]]),
    }
    episodes = [Episode(0.0, False, 2), Episode(0.0, False, 1)]
    assert context_features(transitions, episodes, 1).tolist() == [1.0, 2.0, 5.0, 3.0]  # first episode only
    assert context_features(transitions, episodes, 0).tolist() == pytest.approx([4.0, 14 / 3, 20 / 3, 16 / 3])

    rng = np.random.default_rng(0)
    tasks = np.repeat(np.arange(3), 6)
    separated = tasks[:, None] * 10.0 + rng.normal(size=(18, 2))
    noise = rng.normal(size=(18, 2))
    latents = Latents(separated, tasks, np.full(18, "test"), {"z_untrained": noise})
    text, scores = reference_table([("A", latents)])
    row = next(line for line in text.splitlines() if line.startswith("| A |"))
    learned, untrained, raw = row.removeprefix("| A | ").removesuffix(" |").split(" | ")
    assert float(learned.split(" / ")[0]) > 0.8 and float(untrained.split(" / ")[0]) < 0.2 and raw == "–"
    assert scores["A"]["z_untrained/silhouette"] < 0.2 and "context_features/silhouette" not in scores["A"]
