"""`harness study tsne` through the CLI: a line per embedded run while the latent step
runs, the separation score next to the untrained encoder's and the raw context features', and
the figure's caption."""

from __future__ import annotations

import re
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
    argv = ["study", "tsne", "--methods", "pearl", "--envs", "point-robot", "--seeds", "0", "1", "--workers", "1"]
    argv += ["--tracking-uri", mlflow_uri, "--checkpoint-dir", str(tmp_path / "ck"), "--out", str(out)]
    argv += ["--set", "schedule.num_iterations=2", "--set", "schedule.num_train_steps_per_itr=5"]
    assert main([*argv, "--tsne-trials", "3", "--progress"]) == 0
    captured = capsys.readouterr()
    lines = [line for line in captured.err.splitlines() if line.startswith("t-SNE latents")]
    assert lines[0] == "t-SNE latents: 2 run(s), 3 trials × 10 test tasks each"
    run_line = re.compile(
        r"t-SNE latents \[(\d)/2\] pearl point-robot s(\d): embedded \(([\d.]+) s; ([\d.]+) s elapsed\)"
    )
    done = [run_line.fullmatch(x) for x in lines[1:]]
    assert len(done) == 2 and all(done), lines  # one line per run embedded, none before or after
    assert [m[1] for m in done] == ["1", "2"] and sorted(m[2] for m in done) == ["0", "1"]
    assert float(done[1][4]) >= float(done[0][4]) >= float(done[0][3])  # elapsed since the step began
    assert "t-SNE latents" not in captured.out  # progress is not the product's output

    client = MlflowClient(mlflow_uri)
    experiment_id = client.get_experiment_by_name("paper-table-ml1").experiment_id
    (run,) = client.search_runs([experiment_id], "tags.kind = 'run' and tags.seed = '0'")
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
    captions = (out / "captions.md").read_text(encoding="utf-8").splitlines()
    assert captions[0] == "# Figure captions" and any(c.startswith("- `curves_") for c in captions)
    (caption,) = (c for c in captions if c.startswith("- `tsne_point-robot`: t-SNE of latent contexts on Point-Robot"))
    assert (
        "30 points over 10 tasks per panel" in caption and "beside the same score of the untrained encoder" in caption
    )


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
    raw_only = Latents(separated, tasks, np.full(18, "test"), {"context_features": separated})
    text, scores = reference_table([("A", latents), ("B", raw_only)])
    rows = {line.split(" | ")[0]: line for line in text.splitlines() if line.startswith(("| A |", "| B |"))}
    learned, untrained, raw = rows["| A"].removeprefix("| A | ").removesuffix(" |").split(" | ")
    assert float(learned.split(" / ")[0]) > 0.8 and float(untrained.split(" / ")[0]) < 0.2 and raw == "–"
    assert rows["| B"].removeprefix("| B | ").split(" | ")[1] == "–"  # B has no untrained encoder's latents
    assert scores["A"]["z_untrained/silhouette"] < 0.2 and "context_features/silhouette" not in scores["A"]
    # a reference no row holds (a results record keeps no context features) gets no column and no words
    text, _ = reference_table([("A", latents)])
    assert text.splitlines()[0] == "| Method | learned z | untrained encoder |"
    assert "raw context" not in text and text.endswith("the difference from that reference.")
    # learned scores the caller has already are printed as given, not recomputed; the references still are
    text, again = reference_table([("A", latents)], learned={"A": {"silhouette": 0.5, "probe_accuracy": 0.25}})
    assert text.splitlines()[2].startswith("| A | 0.50 / 0.25 | ") and again == {"A": scores["A"]}


def test_the_tsne_study_defaults_to_a_task_whose_goal_is_hidden_and_to_two_trials_at_smoke() -> None:
    from harness.studies.study import StudyOptions, make_plan
    from harness.suites.inference import GOAL_REVEALED_ENVS

    assert make_plan("tsne", StudyOptions()).envs == ("plate-slide",) and "plate-slide" not in GOAL_REVEALED_ENVS
    assert make_plan("tsne", StudyOptions(envs=("faucet-close",))).envs == ("faucet-close",)  # the paper's task
    assert "faucet-close" in GOAL_REVEALED_ENVS  # why it is not the default
    assert StudyOptions().trials_per_task() == 2 and StudyOptions(budget="small").trials_per_task() == 20
    assert StudyOptions(budget="smoke", tsne_trials=5).trials_per_task() == 5
