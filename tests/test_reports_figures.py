"""Every figure type rendered from a small synthetic frame and written as files: PDF and
300-dpi PNG, y-limits from the score's range, display names in titles and legends, a
caption (legend title) naming the band and the seed count, fixed per-method styles, and
the t-SNE task key."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import to_hex
from PIL import Image

from reports.plots import plot_ablation, plot_learning_curves
from reports.style import DPI, METHOD_STYLES, VARIANT_STYLES, save_figure
from reports.tsne import TsnePanel, plot_tsne, task_key

ROWS = (
    # env, suite, metric, value of every point (a flat curve: the degenerate case of a smoke run)
    ("door-close", "metaworld-ml1", "success_rate", 0.0),
    ("half-cheetah-dir", "mujoco", "return", -42.0),
    ("point-robot", "toy", "return", None),  # rising
)


def _frame() -> pd.DataFrame:
    parts = []
    for env, suite, metric, flat in ROWS:
        for method, variant in (("pearl", "default"), ("metacard", "default"), ("metacard", "no-lcard")):
            for seed in (0, 1):
                steps = np.arange(6) * 1_000 + 7 * seed
                values = np.full(6, flat) if flat is not None else np.linspace(-20, -5, 6) + seed
                parts.append(
                    pd.DataFrame({"method": method, "variant": variant, "env": env, "suite": suite, "seed": seed,
                                  "split": "test", "metric": metric, "step": steps, "value": values})
                )  # fmt: skip
    return pd.concat(parts, ignore_index=True)


def _panels(figure) -> dict[str, object]:
    return {axes.get_title(): axes for axes in figure.axes if axes.get_visible()}


def _legend(figure) -> tuple[str, list[str]]:
    (legend,) = figure.legends
    return legend.get_title().get_text(), [text.get_text() for text in legend.get_texts()]


def _written(files, tmp_path: Path, stem: str, figure) -> None:
    assert set(files) == {f"{stem}.pdf", f"{stem}.png"}
    assert (tmp_path / f"{stem}.pdf").read_bytes().startswith(b"%PDF")
    with Image.open(tmp_path / f"{stem}.png") as image:
        assert image.format == "PNG"
        assert image.info["dpi"] == pytest.approx((DPI, DPI), abs=0.01)
        assert image.size == tuple(round(inches * DPI) for inches in figure.get_size_inches())  # not cropped


def test_learning_curves_figure(tmp_path: Path) -> None:
    figure = plot_learning_curves(_frame(), title="Meta-test performance, Meta-World ML1")
    _written(save_figure(figure, tmp_path, "curves"), tmp_path, "curves", figure)
    panels = _panels(figure)
    assert list(panels) == ["Door-Close", "Half-Cheetah-Dir", "Point-Robot"]  # display names, paper order
    success, flat_return, rising = panels.values()
    assert success.get_ylim() == pytest.approx((-3.0, 103.0))  # 0-100 % whatever the data (all 0 here)
    assert success.get_ylabel() == "success rate (%)" and flat_return.get_ylabel() == "average return"
    assert flat_return.get_ylim() == pytest.approx((-43.0, -41.0))  # a flat return: ±1, not float noise
    low, high = rising.get_ylim()
    assert low < -20 and -5 < high < 5  # matplotlib's own limits around the data
    assert success.get_xlabel() == "environment steps"
    title, labels = _legend(figure)
    assert labels == ["PEARL", "MetaCARD"]
    assert title == "lines: mean over 2 seeds; bands: range of the seeds"
    assert figure.get_suptitle() == "Meta-test performance, Meta-World ML1"
    pearl, metacard = success.get_lines()
    assert to_hex(pearl.get_color()) == METHOD_STYLES["pearl"].colour.lower()
    assert to_hex(metacard.get_color()) == METHOD_STYLES["metacard"].colour.lower()
    # the two curves coincide (all 0): dashes, markers and marker sizes keep both visible; markers only where
    # an evaluation was (both methods evaluated at the same steps)
    assert pearl.get_linestyle() != metacard.get_linestyle() and pearl.get_marker() != metacard.get_marker()
    assert pearl.get_markersize() > metacard.get_markersize()
    assert pearl.get_markevery() == metacard.get_markevery()
    assert success.title.get_fontsize() == 9  # style.RC, not matplotlib's 12


def test_ablation_figure(tmp_path: Path) -> None:
    figure = plot_ablation(_frame(), envs=["door-close"])
    _written(save_figure(figure, tmp_path, "ablation"), tmp_path, "ablation", figure)
    (panel,) = _panels(figure).values()
    assert panel.get_ylim() == pytest.approx((-3.0, 103.0))
    _, labels = _legend(figure)
    assert labels == ["MetaCARD", r"MetaCARD (w/o $\mathcal{L}_{\mathrm{CARD}}$)"]  # never "no-lcard"
    assert figure.get_suptitle() == r"Ablation of $\mathcal{L}_{\mathrm{CARD}}$: MetaCARD with and without it"
    default, without = panel.get_lines()
    assert to_hex(default.get_color()) == METHOD_STYLES["metacard"].colour.lower()
    assert to_hex(without.get_color()) == VARIANT_STYLES["no-lcard"].colour.lower()
    assert figure.get_figwidth() >= 4.8  # one panel: wide enough for its title


def test_one_seed_figure_says_it_has_no_band() -> None:
    one_seed = _frame().query("seed == 0")
    title, _ = _legend(plot_learning_curves(one_seed, envs=["point-robot"]))
    assert title == "one seed per line (1 seed): no confidence band"


def test_tsne_figure_has_a_task_key(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    labels = np.repeat(np.arange(3), 4)
    panels = [
        TsnePanel(name, rng.normal(size=(12, 2)), labels, {"silhouette": 0.5, "probe_accuracy": 0.75})
        for name in ("PEARL (seed 0)", "MetaCARD (w/o L_CARD) (seed 0)")
    ]
    figure = plot_tsne(panels, "t-SNE of latent contexts, Faucet-Close (test tasks)")
    _written(save_figure(figure, tmp_path, "tsne"), tmp_path, "tsne", figure)
    _, keys = _legend(figure)
    assert keys == ["task 0", "task 1", "task 2"]
    assert task_key("test/3") == "test task 3"
    titles = [axes.get_title().splitlines()[0] for axes in figure.axes]
    assert titles == ["PEARL (seed 0)", r"MetaCARD (w/o $\mathcal{L}_{\mathrm{CARD}}$) (seed 0)"]
    key_colours = [to_hex(handle.get_color()) for handle in figure.legends[0].legend_handles]
    point_colours = [to_hex(collection.get_facecolor()[0]) for collection in figure.axes[0].collections]
    assert key_colours == point_colours  # the key's colours are the points' colours


def test_ablation_of_several_variants_gives_each_its_own_style() -> None:
    frame = _frame()
    extra = frame[(frame["variant"] == "no-lcard")]
    frame = pd.concat([frame, extra.assign(variant="strong-lcard"), extra.assign(variant="new-idea")])
    variants = ("default", "no-lcard", "strong-lcard", "new-idea")
    figure = plot_ablation(frame, envs=["door-close"], variants=variants)
    _, labels = _legend(figure)
    assert labels[2:] == [r"MetaCARD ($\mathcal{L}_{\mathrm{CARD}}$ at $\beta$ = 1)", "MetaCARD (new-idea)"]
    (panel,) = _panels(figure).values()
    styles = {(to_hex(line.get_color()), str(line.get_linestyle()), line.get_marker()) for line in panel.get_lines()}
    assert len(styles) == 4  # an unlisted variant never takes its method's style
    assert figure.get_suptitle() == "Ablation: MetaCARD and its variants"
    FigureCanvasAgg(figure)
    figure.draw_without_rendering()
    legend, page = figure.legends[0].get_window_extent(), figure.bbox
    assert page.x0 <= legend.x0 and legend.x1 <= page.x1  # long labels wrap into rows, never off the page
