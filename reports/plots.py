"""Learning curves (Figs. 2-5) and the L_CARD ablation (Fig. 7) from ``load_curves`` frames.

Each line is the mean over seeds with a 95 % Student-t confidence band (mean ± t·SE over
seeds; with 3 seeds a bootstrap would be too narrow), clipped to the score's range (0-100 %
for success rates). With two seeds the band is their range instead (`T_BAND_MIN_SEEDS`): at
one degree of freedom t is 12.7 and the interval covers the whole axis, hiding every line.
Seeds are evaluated at slightly different env steps, so each seed is linearly interpolated
onto a common grid spanning the steps all seeds reached (never extrapolated). The legend's
title says what lines and bands are and over how many seeds; the y-axis spans the score's
range (``style.set_score_limits``); colours, dashes and markers are fixed per method
(``style.line_style``). Figures are ``matplotlib.figure.Figure`` objects on the Agg canvas
(no pyplot state); write them with ``style.save_figure``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure

from reports.errors import ReportInputError
from reports.labels import (
    DEFAULT_VARIANT,
    PAPER_ENV_ORDER,
    PAPER_METHOD_ORDER,
    env_label,
    method_label,
    ordered,
    score_spec,
)
from reports.stats import t_interval
from reports.style import (
    T_BAND_MIN_SEEDS,
    LineStyle,
    band_caption,
    figure_text,
    format_steps,
    line_style,
    set_score_limits,
    styled,
)

CONFIDENCE = 0.95


@dataclass(frozen=True)
class CurveBand:
    """Mean curve and confidence band over seeds on a common step grid."""

    steps: np.ndarray  # [P] env steps
    mean: np.ndarray  # [P]
    low: np.ndarray  # [P]
    high: np.ndarray  # [P]
    n_seeds: int
    measured: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    """Indices into ``steps`` of the grid points some seed evaluated at: the only points that get markers."""


def curve_band(
    curve: pd.DataFrame, num_points: int = 100, alpha: float = 1 - CONFIDENCE, scale: float = 1.0
) -> CurveBand:
    """Band of one curve: ``curve`` holds the ``load_curves`` rows of one (method, variant,
    env, split, metric), one or more seeds. The grid is ``num_points`` steps from the
    latest first step to the earliest last step over seeds; values are multiplied by
    ``scale``. Two seeds give their range, one seed a band of zero width."""
    per_seed = [group.sort_values("step") for _, group in curve.groupby("seed")]
    if not per_seed:
        raise ReportInputError("curve_band of an empty curve")
    start = max(group["step"].iloc[0] for group in per_seed)
    stop = min(group["step"].iloc[-1] for group in per_seed)
    if stop < start:
        raise ReportInputError("the seeds' evaluation steps do not overlap")
    evaluated = np.unique(np.concatenate([group["step"].to_numpy(dtype=float) for group in per_seed]))
    evaluated = evaluated[(evaluated >= start) & (evaluated <= stop)]
    line = np.linspace(start, stop, num_points) if stop > start else np.array([float(start)])
    grid = np.union1d(line, evaluated)  # [P]: the interpolation grid and every evaluated step
    values = np.stack([np.interp(grid, group["step"], group["value"]) for group in per_seed]) * scale  # [S, P]
    if len(per_seed) < T_BAND_MIN_SEEDS:
        mean, low, high = values.mean(axis=0), values.min(axis=0), values.max(axis=0)
    else:
        mean, low, high = t_interval(values, alpha)
    return CurveBand(grid, mean, low, high, len(per_seed), np.searchsorted(grid, evaluated))


def _grid(n_panels: int, panel_size: tuple[float, float] = (2.4, 1.9)) -> tuple[Figure, list[Axes]]:
    """A figure with ``n_panels`` axes in rows of at most 4, as square as that allows; at
    least 4.8 in wide, so a title and a legend fit above and below a single panel."""
    n_rows = math.ceil(n_panels / 4)
    n_cols = math.ceil(n_panels / n_rows)
    width = max(4.8, panel_size[0] * n_cols)
    figure = Figure(figsize=(width, panel_size[1] * n_rows + 1.0), layout="constrained")
    axes = figure.subplots(n_rows, n_cols, squeeze=False).ravel().tolist()
    for unused in axes[n_panels:]:
        unused.set_visible(False)
    return figure, axes[:n_panels]


def _draw(
    axes: Axes, band: CurveBand, label: str, style: LineStyle, bounds: tuple[float, float] | None, rank: float
) -> None:
    """One line and band. Markers sit only on evaluated steps (``band.measured``); the line interpolates between
    them. The band is outlined in the line's dash style, so overlapping bands stay apart. ``rank`` in [0, 1)
    shrinks later lines' markers a little, so identical curves still show each method's marker."""
    low, high = (band.low, band.high) if bounds is None else (np.clip(band.low, *bounds), np.clip(band.high, *bounds))
    axes.plot(
        band.steps, band.mean, color=style.colour, linestyle=style.dashes, marker=style.marker,
        markevery=[int(i) for i in band.measured], markersize=5.0 - 2.0 * rank, label=figure_text(label),
    )  # fmt: skip
    axes.fill_between(
        band.steps, low, high, facecolor=to_rgba(style.colour, 0.12), edgecolor=to_rgba(style.colour, 0.6),
        linewidth=0.5, linestyle=style.dashes,
    )  # fmt: skip


def _panels(
    curves: pd.DataFrame,
    envs: Sequence[str],
    split: str,
    lines: Sequence[tuple[str, str, str]],
    num_points: int,
    title: str,
) -> Figure:
    """One panel per env; ``lines`` are (method, variant, label) drawn where present."""
    with styled():
        figure, axes_list = _grid(len(envs))
        seed_counts = []
        for axes, env in zip(axes_list, envs, strict=True):
            env_curves = curves[(curves["env"] == env) & (curves["split"] == split)]
            spec = score_spec(env_curves["suite"].iloc[0])
            env_curves = env_curves[env_curves["metric"] == spec.metric]
            drawn: list[float] = []
            for rank, (method, variant, label) in enumerate(lines):
                line = env_curves[(env_curves["method"] == method) & (env_curves["variant"] == variant)]
                if not line.empty:
                    band = curve_band(line, num_points, scale=spec.scale)
                    _draw(axes, band, label, line_style(method, variant), spec.bounds, rank / len(lines))
                    seed_counts.append(band.n_seeds)
                    drawn += [*band.low, *band.high]
            axes.set_title(env_label(env))
            format_steps(axes)
            set_score_limits(axes, spec, drawn)
        handles, labels = {}, []
        for axes in axes_list:
            for handle, label in zip(*axes.get_legend_handles_labels(), strict=True):
                if label not in handles:
                    handles[label] = handle
                    labels.append(label)
        # columns that fit the figure's width: about 0.065 in per character at 8 pt, plus the line sample
        column_in = 0.065 * max(len(label) for _, _, label in lines) + 0.6
        ncols = max(1, min(len(labels), 4, int(figure.get_figwidth() // column_in)))
        rows = math.ceil(len(labels) / ncols)
        figure.set_figheight(figure.get_figheight() + 0.17 * (rows - 1))  # the panels keep their height
        figure.legend(
            [handles[label] for label in labels], labels, loc="outside lower center", ncols=ncols,
            title=band_caption(seed_counts or [1], CONFIDENCE), frameon=False,
        )  # fmt: skip
        figure.suptitle(figure_text(title))
    return figure


def _envs_with(curves: pd.DataFrame, envs: Sequence[str] | None, split: str) -> list[str]:
    present = curves.loc[curves["split"] == split, "env"]
    chosen = ordered(present, PAPER_ENV_ORDER)
    chosen = chosen if envs is None else [env for env in envs if env in set(chosen)]
    if not chosen:
        raise ReportInputError(f"no {split} curves to plot")
    return chosen


def plot_learning_curves(
    curves: pd.DataFrame,
    envs: Sequence[str] | None = None,
    split: str = "test",
    variant: str = DEFAULT_VARIANT,
    method_order: Sequence[str] = PAPER_METHOD_ORDER,
    num_points: int = 100,
    title: str | None = None,
) -> Figure:
    """Fig. 2 style grid: one panel per env (paper order, or ``envs``), one line per method
    (its ``variant`` runs), the env's score (success % or return) on ``split`` tasks vs env
    steps. Lines follow ``method_order``; each method's colour and dashes are fixed
    (``style.METHOD_STYLES``), the same in every figure."""
    envs = _envs_with(curves, envs, split)
    methods = ordered(curves["method"], method_order)
    lines = [(method, variant, method_label(method)) for method in methods]
    return _panels(curves, envs, split, lines, num_points, title or f"Meta-{split} performance")


def plot_ablation(
    curves: pd.DataFrame,
    envs: Sequence[str] | None = None,
    method: str = "metacard",
    variants: Sequence[str] = (DEFAULT_VARIANT, "no-lcard"),
    split: str = "test",
    num_points: int = 100,
) -> Figure:
    """Fig. 7 style: ``method`` under each of ``variants`` (default: with and without
    L_CARD), one panel per env where every variant has curves."""
    runs = curves[(curves["method"] == method) & (curves["split"] == split)]
    complete = [
        env
        for env in ordered(runs["env"], PAPER_ENV_ORDER)
        if set(variants) <= set(runs.loc[runs["env"] == env, "variant"])
    ]
    if not complete:
        raise ReportInputError(f"no env has {method} curves for all of {list(variants)}")
    envs = complete if envs is None else [env for env in envs if env in complete]
    if not envs:
        raise ReportInputError(f"none of the requested envs has {method} curves for all of {list(variants)}")
    lines = [(method, variant, method_label(method, variant)) for variant in variants]
    if tuple(variants) == (DEFAULT_VARIANT, "no-lcard"):
        title = f"Ablation of L_CARD: {method_label(method)} with and without it"
    else:  # the legend names the variants; a title listing them would not fit one panel
        title = f"Ablation: {method_label(method)} and its variants"
    return _panels(runs, envs, split, lines, num_points, title)
