"""reports.tsne: one 2-D point per latent, separation scores that tell clusters from noise,
and Fig. 6 drawn from ``latents.npz`` artifacts in a real MLflow store."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from matplotlib.figure import Figure
from mlflow import MlflowClient

from reports import pipeline
from reports.errors import ReportInputError
from reports.pipeline import render_tsne
from reports.tsne import Latents, TsnePanel, embed, plot_tsne, separation_scores

N_TASKS, PER_TASK, Z_DIM = 4, 12, 6


def _clusters(seed: int, spread: float) -> tuple[np.ndarray, np.ndarray]:
    """Latents [N_TASKS * PER_TASK, Z_DIM] around one far-apart centre per task, and labels."""
    rng = np.random.default_rng(seed)
    labels = np.repeat(np.arange(N_TASKS), PER_TASK)  # [K]
    centres = 10.0 * np.eye(N_TASKS, Z_DIM)  # [N_TASKS, Z]
    return centres[labels] + spread * rng.standard_normal((labels.size, Z_DIM)), labels


def test_embed_gives_one_point_per_latent_reproducibly() -> None:
    latents, _ = _clusters(0, 0.5)
    points = embed(latents, seed=0)
    assert points.shape == (latents.shape[0], 2)
    np.testing.assert_array_equal(points, embed(latents, seed=0))
    with pytest.raises(ReportInputError, match="K >= 2"):
        embed(latents[:1])


def test_separation_scores_near_one_for_separated_clusters() -> None:
    latents, labels = _clusters(1, 0.3)
    scores = separation_scores(latents, labels)
    assert scores["silhouette"] > 0.9
    assert scores["probe_accuracy"] == pytest.approx(1.0)


def test_separation_scores_low_for_random_labels() -> None:
    rng = np.random.default_rng(2)
    latents = rng.standard_normal((N_TASKS * PER_TASK, Z_DIM))
    labels = rng.permutation(np.repeat(np.arange(N_TASKS), PER_TASK))
    scores = separation_scores(latents, labels)
    assert scores["silhouette"] < 0.1
    assert scores["probe_accuracy"] < 0.5  # chance is 0.25


def test_separation_scores_need_two_tasks_with_two_latents() -> None:
    with pytest.raises(ReportInputError, match=">= 2 tasks"):
        separation_scores(np.zeros((3, 2)), [0, 0, 1])


def test_plot_tsne_one_panel_per_method_with_scores_in_the_title() -> None:
    latents, labels = _clusters(3, 0.3)
    scores = {"silhouette": 0.5, "probe_accuracy": 0.75}
    panels = [TsnePanel(name, embed(latents), labels, scores) for name in ("PEARL", "MetaCARD")]
    figure = plot_tsne(panels)
    assert [axes.get_title().splitlines() for axes in figure.axes] == [
        [name, "silhouette 0.50, probe acc. 0.75"] for name in ("PEARL", "MetaCARD")
    ]
    colours = [tuple(collection.get_facecolor()[0]) for collection in figure.axes[0].collections]
    assert len(colours) == N_TASKS and len(set(colours)) == N_TASKS  # one colour per task


def test_plot_tsne_title_puts_the_untrained_encoders_scores_beside_the_learned_ones() -> None:
    latents, labels = _clusters(3, 0.3)
    learned, untrained = {"silhouette": 0.5, "probe_accuracy": 0.75}, {"silhouette": 0.924, "probe_accuracy": 1.0}
    panels = [
        TsnePanel("PEARL", embed(latents), labels, learned, untrained),
        TsnePanel("SFC", embed(latents), labels, learned),
    ]
    figure = plot_tsne(panels)
    assert [axes.get_title().splitlines() for axes in figure.axes] == [
        ["PEARL", "silhouette 0.50 (untrained 0.92)", "probe acc. 0.75 (untrained 1.00)"],
        ["SFC", "silhouette 0.50, probe acc. 0.75"],  # no reference in its latents: its scores alone
    ]


def test_render_tsne_runs_titles_and_caption_carry_the_untrained_reference(
    mlflow_uri: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    z, task_index = _clusters(5, 0.3)  # learned: tight clusters
    z_untrained = np.random.default_rng(6).standard_normal(z.shape)  # untrained: no task structure
    np.savez(tmp_path / "latents_tsne.npz", z=z, task_index=task_index, split=np.full(z.shape[0], "test"),
             z_untrained=z_untrained, context_features=z_untrained)  # fmt: skip
    client = MlflowClient(tracking_uri=mlflow_uri)
    experiment_id = client.create_experiment("tsne", artifact_location=str(tmp_path / "artifacts"))
    run_id = client.create_run(experiment_id).info.run_id
    client.log_artifact(run_id, str(tmp_path / "latents_tsne.npz"))
    out = tmp_path / "out"
    out.mkdir()
    (out / "captions.md").write_text("# Figure captions\n\n- `curves_ml1`: curves.\n- `tsne_plate-slide`: old.\n")
    drawn: list[Figure] = []

    def plot_and_keep(panels: list[TsnePanel], title: str) -> Figure:
        drawn.append(plot_tsne(panels, title))
        return drawn[-1]

    monkeypatch.setattr(pipeline, "plot_tsne", plot_and_keep)
    files, scores = pipeline.render_tsne_runs(
        mlflow_uri, out, "plate-slide", [("PEARL (seed 0)", run_id)], "latents_tsne.npz"
    )
    learned, untrained = separation_scores(z, task_index), separation_scores(z_untrained, task_index)
    assert learned["silhouette"] > 0.9 > 0.2 > untrained["silhouette"]  # the two differ where it matters
    assert scores == {"PEARL (seed 0)": learned}
    (axes,) = drawn[0].axes
    assert axes.get_title().splitlines()[1:] == [
        f"silhouette {learned['silhouette']:.2f} (untrained {untrained['silhouette']:.2f})",
        f"probe acc. {learned['probe_accuracy']:.2f} (untrained {untrained['probe_accuracy']:.2f})",
    ]
    captions = files["captions.md"].read_text(encoding="utf-8").splitlines()
    assert captions[:3] == ["# Figure captions", "", "- `curves_ml1`: curves."]  # render_all's entries kept
    assert len(captions) == 4 and captions[3].startswith(
        "- `tsne_plate-slide`: t-SNE of latent contexts on Plate-Slide"
    )
    assert "48 points over 4 tasks per panel" in captions[3]  # 4 tasks x 12 trials
    assert "beside the same score of the untrained encoder (iteration 0) on the same rows" in captions[3]


def _save_latents(path: Path, spread: float) -> Path:
    z, task_index = _clusters(4, spread)
    split = np.where(np.arange(z.shape[0]) % 2 == 0, "test", "train")  # every task in both splits
    np.savez(path, z=z, task_index=task_index, split=split)
    return path


def test_render_tsne_reads_latents_artifacts(mlflow_uri: str, tmp_path: Path) -> None:
    uri = mlflow_uri  # a fresh store from tests/conftest.py
    client = MlflowClient(tracking_uri=uri)
    experiment_id = client.create_experiment("tsne", artifact_location=str(tmp_path / "artifacts"))
    for method, spread in (("metacard", 0.3), ("pearl", 8.0), ("sfc", None)):
        tags = {"method": method, "variant": "default", "env": "faucet-close", "suite": "metaworld-ml1",
                "seed": "0", "budget": "small"}  # fmt: skip
        run_id = client.create_run(experiment_id, tags=tags).info.run_id
        if spread is not None:
            client.log_artifact(run_id, str(_save_latents(tmp_path / "latents.npz", spread)))
        client.set_terminated(run_id, "FINISHED")
    written = render_tsne(uri, tmp_path / "out", "faucet-close", ["tsne"])
    assert written["tsne_faucet-close.png"].read_bytes().startswith(b"\x89PNG")
    lines = written["tsne_faucet-close.md"].read_text(encoding="utf-8").splitlines()
    pearl, metacard = (next(line for line in lines if line.startswith(f"| {name} ")) for name in ("PEARL", "MetaCARD"))
    assert metacard.split(" | ")[1:3] == ["24", "4"]  # test latents, tasks
    assert metacard.split(" | ")[5] == "0.250 |"  # probe chance: 6 latents of each of 4 tasks
    assert float(metacard.split(" | ")[3]) > float(pearl.split(" | ")[3])  # tighter clusters separate better
    skipped = "no latents_tsne.npz or latents.npz"
    assert any(line.startswith("- skipped SFC: run ") and skipped in line for line in lines)
    with pytest.raises(ReportInputError, match=f"nothing to draw for faucet-close: SFC: run .* has {skipped}"):
        render_tsne(uri, tmp_path / "out", "faucet-close", ["tsne"], methods=["sfc"])


def test_latents_file_must_hold_the_three_arrays(tmp_path: Path) -> None:
    np.savez(tmp_path / "bad.npz", z=np.zeros((3, 2)))
    with pytest.raises(ReportInputError, match="not a latents.npz"):
        Latents.from_npz(tmp_path / "bad.npz")
    np.savez(tmp_path / "short.npz", z=np.zeros((3, 2)), task_index=np.zeros(2, int), split=np.array(["test"] * 3))
    with pytest.raises(ReportInputError, match="do not match"):
        Latents.from_npz(tmp_path / "short.npz")
