"""t-SNE of latent contexts coloured by task (Fig. 6), with numbers beside the picture.

``latents.npz`` (written by the harness) holds ``z`` [K, Z] posterior means after
adaptation, ``task_index`` [K] int and ``split`` [K] str ("train"/"test"). Separation is
scored on the latent space itself, not on the 2-D embedding (t-SNE distorts distances):
the silhouette of task clusters, and the cross-validated accuracy of a linear probe
predicting task identity.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from numpy.typing import ArrayLike
from sklearn.linear_model import LogisticRegression
from sklearn.manifold import TSNE
from sklearn.metrics import silhouette_score
from sklearn.model_selection import StratifiedKFold, cross_val_score
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler

from reports.errors import ReportInputError
from reports.style import figure_text, styled


@dataclass(frozen=True)
class Latents:
    """Posterior means of one run."""

    z: np.ndarray  # [K, Z]
    task_index: np.ndarray  # [K] int
    split: np.ndarray  # [K] str
    references: dict[str, np.ndarray] = field(default_factory=dict)
    """Optional arrays [K, *] of the same rows to score beside ``z`` (keys of `REFERENCES`)."""

    @classmethod
    def from_npz(cls, path: Path) -> Latents:
        """Read and check a ``latents.npz`` file (no pickled objects)."""
        try:
            with np.load(path, allow_pickle=False) as data:
                z, task_index, split = data["z"], data["task_index"], data["split"]
                refs = {key: np.asarray(data[key], float) for key in REFERENCES if key in data.files}
                latents = cls(np.asarray(z, float), np.asarray(task_index, int), split.astype(str), refs)
        except (KeyError, ValueError, OSError) as error:
            raise ReportInputError(f"{path}: not a latents.npz with z, task_index, split ({error})") from error
        k = latents.z.shape[0]
        if latents.z.ndim != 2 or latents.task_index.shape != (k,) or latents.split.shape != (k,):
            raise ReportInputError(
                f"{path}: shapes z {latents.z.shape}, task_index {latents.task_index.shape}, "
                f"split {latents.split.shape} do not match [K, Z], [K], [K]"
            )
        for key, ref in latents.references.items():
            if ref.ndim != 2 or ref.shape[0] != k:
                raise ReportInputError(f"{path}: {key} has shape {ref.shape}, not [K = {k}, *]")
        return latents

    def select(self, split: str | None) -> Latents:
        """The latents of one split ("train"/"test"), or all of them for None."""
        if split is None:
            return self
        keep = self.split == split
        refs = {key: ref[keep] for key, ref in self.references.items()}
        return Latents(self.z[keep], self.task_index[keep], self.split[keep], refs)


REFERENCES = {"z_untrained": "untrained encoder", "context_features": "raw context features"}
"""What the learned z's separation is read against, as `harness.latents.embed_run` computes them:
the iteration-0 agent's posterior means through the same protocol, and the mean transition
(obs, act, rew, next obs) of the context each z was inferred from."""


REFERENCE_WORDS = {
    "z_untrained": "the latents of the untrained (iteration-0) encoder run through the same protocol",
    "context_features": "the raw context features (mean obs, action, reward, next obs of the context each latent"
    " was inferred from)",
}
"""How the caption of `reference_table` describes each of `REFERENCES`."""


def held_references(rows: Sequence[tuple[str, Latents]]) -> list[str]:
    """The keys of `REFERENCES` that at least one of the (title, latents) rows holds, in `REFERENCES` order."""
    return [key for key in REFERENCES if any(key in latents.references for _, latents in rows)]


def reference_table(
    rows: Sequence[tuple[str, Latents]], seed: int = 0, learned: Mapping[str, dict[str, float]] | None = None
) -> tuple[str, dict[str, dict[str, float]]]:
    """Markdown table: per (title, latents) the silhouette / probe accuracy of the learned z beside the
    same scores of each of its `REFERENCES` that some row holds ("–" where a run has none; a reference no row
    holds, e.g. the context features a results record does not keep, gets no column); and the reference
    scores by title, keyed ``<reference>/<score>``. Labels are the task indices. ``learned``: the learned z's
    `separation_scores` by title where the caller has them already (computed here for the others)."""
    present = held_references(rows)
    header = ["Method", "learned z", *(REFERENCES[key] for key in present)]
    lines = ["| " + " | ".join(header) + " |", "|---|" + "---:|" * (len(header) - 1)]
    scores: dict[str, dict[str, float]] = {}
    for title, latents in rows:
        own = (learned or {}).get(title) or separation_scores(latents.z, latents.task_index, seed)
        cells, scores[title] = [f"{own['silhouette']:.2f} / {own['probe_accuracy']:.2f}"], {}
        for key in present:
            if key not in latents.references:
                cells.append("–")
                continue
            ref = separation_scores(latents.references[key], latents.task_index, seed)
            scores[title] |= {f"{key}/{name}": value for name, value in ref.items()}
            cells.append(f"{ref['silhouette']:.2f} / {ref['probe_accuracy']:.2f}")
        lines.append(f"| {title} | " + " | ".join(cells) + " |")
    those = "that reference" if len(present) == 1 else "those references"
    lines += [
        "",
        "Silhouette / probe accuracy of task identity in the learned latents and, on the same rows, in "
        + " and in ".join(REFERENCE_WORDS[key] for key in present)
        + f". What the learned context adds is the difference from {those}.",
    ]
    return "\n".join(lines), scores


def embed(latents: ArrayLike, seed: int = 0) -> np.ndarray:
    """2-D t-SNE embedding [K, 2] of latents [K, Z] (K >= 2), perplexity min(30, (K-1)/3),
    PCA initialisation, ``random_state=seed``: the same input and seed give the same map."""
    points = np.asarray(latents, dtype=float)
    if points.ndim != 2 or points.shape[0] < 2:
        raise ReportInputError(f"t-SNE needs latents [K >= 2, Z], got shape {points.shape}")
    perplexity = min(30.0, (points.shape[0] - 1) / 3)
    return TSNE(n_components=2, perplexity=perplexity, init="pca", random_state=seed).fit_transform(points)


def separation_scores(latents: ArrayLike, labels: ArrayLike, seed: int = 0) -> dict[str, float]:
    """How well latents [K, Z] separate the tasks given by labels [K].

    - ``silhouette``: mean silhouette coefficient (Euclidean) in the latent space, in [-1, 1].
    - ``probe_accuracy``: accuracy of a standardised logistic-regression probe predicting the
      label, stratified k-fold cross-validated (k = min(5, smallest class size), folds
      shuffled with ``seed``); chance is about 1 / number of tasks.

    Needs at least 2 tasks and 2 latents per task.
    """
    points = np.asarray(latents, dtype=float)
    targets = np.asarray(labels)
    _, counts = np.unique(targets, return_counts=True)
    if counts.size < 2 or counts.min() < 2:
        raise ReportInputError(f"separation scores need >= 2 tasks with >= 2 latents each, got counts {counts}")
    folds = StratifiedKFold(n_splits=min(5, int(counts.min())), shuffle=True, random_state=seed)
    probe = make_pipeline(StandardScaler(), LogisticRegression(max_iter=1000))
    return {
        "silhouette": float(silhouette_score(points, targets)),
        "probe_accuracy": float(cross_val_score(probe, points, targets, cv=folds).mean()),
    }


@dataclass(frozen=True)
class TsnePanel:
    """One method's picture."""

    title: str
    points: np.ndarray  # [K, 2] from ``embed``
    labels: np.ndarray  # [K] task identity
    scores: dict[str, float]  # from ``separation_scores``
    untrained: dict[str, float] | None = None
    """The same scores of the untrained encoder's latents on the same rows (``z_untrained``), where known."""


def score_text(scores: dict[str, float], untrained: dict[str, float] | None = None) -> str:
    """A panel's scores under its title: ``silhouette 0.92 (untrained 0.99)`` and the probe accuracy alike, one
    line each, where the untrained encoder's are known (a high score alone shows little on ML1); else
    ``silhouette 0.92, probe acc. 1.00``."""
    if untrained is None:
        return f"silhouette {scores['silhouette']:.2f}, probe acc. {scores['probe_accuracy']:.2f}"
    return (
        f"silhouette {scores['silhouette']:.2f} (untrained {untrained['silhouette']:.2f})\n"
        f"probe acc. {scores['probe_accuracy']:.2f} (untrained {untrained['probe_accuracy']:.2f})"
    )


def task_key(label: object) -> str:
    """Legend text of a task label: ``3`` -> ``"task 3"``, ``"test/3"`` -> ``"test task 3"``."""
    text = str(label)
    split, _, index = text.rpartition("/")
    return f"{split} task {index}" if split else f"task {text}"


def plot_tsne(panels: Sequence[TsnePanel], title: str = "t-SNE of latent contexts") -> Figure:
    """One panel per method, one colour per task (the same task, the same colour in every
    panel, with a key below the panels), the separation scores under each panel's title, beside the
    untrained encoder's where the panel has them (`score_text`).
    Up to 10 tasks use tab10, more tab20 (colours repeat beyond 20; markers then differ)."""
    if not panels:
        raise ReportInputError("no t-SNE panels to draw")
    tasks = np.unique(np.concatenate([panel.labels for panel in panels]))
    palette = colormaps["tab10" if tasks.size <= 10 else "tab20"]
    markers = ("o", "s", "^", "D")
    styles = {task: (palette(i % palette.N), markers[(i // palette.N) % len(markers)]) for i, task in enumerate(tasks)}
    with styled():
        figure = Figure(figsize=(max(4.8, 2.6 * len(panels)), 3.4), layout="constrained")
        for axes, panel in zip(figure.subplots(1, len(panels), squeeze=False)[0], panels, strict=True):
            for task in np.unique(panel.labels):
                mask = panel.labels == task
                colour, marker = styles[task]
                axes.scatter(*panel.points[mask].T, s=10, color=colour, marker=marker, label=task_key(task))
            axes.set_title(f"{figure_text(panel.title)}\n{score_text(panel.scores, panel.untrained)}", fontsize=8)
            axes.set_xticks([])
            axes.set_yticks([])
            axes.grid(False)
        keys = [
            Line2D([], [], linestyle="", marker=marker, color=colour, label=task_key(task))
            for task, (colour, marker) in styles.items()
        ]
        figure.legend(handles=keys, loc="outside lower center", ncols=min(len(keys), 5), frameon=False)
        figure.suptitle(figure_text(title))
    return figure
