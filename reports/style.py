"""One look for every figure: fonts, sizes, resolution, colours and line styles.

- Colours are the Okabe-Ito palette (Okabe & Ito 2008), distinguishable under the common
  colour-vision deficiencies and in greyscale by their line styles. Each method has a fixed
  colour, dash pattern and marker (``METHOD_STYLES``), so a method looks the same in every
  figure, and two identical curves stay visible (different dashes and markers on top of each
  other) instead of one hiding the other.
- Text: DejaVu Sans (ships with matplotlib, so every machine renders the same glyphs) at
  7-9 pt, sized for a figure printed at its saved size; PDF fonts embedded as TrueType
  (``pdf.fonttype`` 42) so the text stays editable and searchable.
- Files: PDF (vector, for papers) and PNG at 300 dpi (for the MLflow UI and slides), written
  together by ``save_figure``; metadata without dates, so the same figure gives the same bytes.

Figures are built inside ``styled()`` (matplotlib reads rcParams when an artist is made), on
the Agg canvas, without pyplot state.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import matplotlib as mpl
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.ticker import EngFormatter

from reports.labels import DEFAULT_VARIANT, ScoreSpec

DPI = 300
"""Resolution of PNG files (and of the raster parts of PDFs)."""
FORMATS: tuple[str, ...] = ("pdf", "png")

OKABE_ITO: dict[str, str] = {
    "black": "#000000",
    "orange": "#E69F00",
    "sky blue": "#56B4E9",
    "bluish green": "#009E73",
    "yellow": "#F0E442",
    "blue": "#0072B2",
    "vermillion": "#D55E00",
    "reddish purple": "#CC79A7",
}

RC: dict[str, object] = {
    "font.family": "DejaVu Sans",
    "font.size": 8,
    "axes.titlesize": 9,
    "axes.labelsize": 8,
    "xtick.labelsize": 7,
    "ytick.labelsize": 7,
    "legend.fontsize": 8,
    "legend.title_fontsize": 7,
    "figure.titlesize": 10,
    "lines.linewidth": 1.4,
    "lines.markersize": 3.5,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "grid.linewidth": 0.5,
    "axes.unicode_minus": True,
    "axes.prop_cycle": mpl.cycler(color=[OKABE_ITO[name] for name in ("blue", "vermillion", "bluish green")]),
    "figure.dpi": 100,
    "savefig.dpi": DPI,
    "pdf.fonttype": 42,
    "ps.fonttype": 42,
    "svg.fonttype": "none",
}
"""matplotlib rcParams of every report figure."""


@dataclass(frozen=True)
class LineStyle:
    colour: str
    dashes: str | tuple[float, tuple[float, ...]]
    """A matplotlib ``linestyle``."""
    marker: str


METHOD_STYLES: dict[str, LineStyle] = {
    "rl2": LineStyle(OKABE_ITO["sky blue"], ":", "v"),
    "varibad": LineStyle(OKABE_ITO["bluish green"], "-.", "D"),
    "ccm": LineStyle(OKABE_ITO["reddish purple"], (0, (5, 1.5)), "^"),
    "pearl": LineStyle(OKABE_ITO["blue"], "--", "s"),
    "sfc": LineStyle(OKABE_ITO["orange"], (0, (3, 1, 1, 1, 1, 1)), "P"),
    "metacard": LineStyle(OKABE_ITO["vermillion"], "-", "o"),
}
"""Fixed per method, in every figure."""

VARIANT_STYLES: dict[str, LineStyle] = {
    "no-lcard": LineStyle(OKABE_ITO["black"], (0, (2, 1)), "x"),
    "strong-lcard": LineStyle(OKABE_ITO["bluish green"], "-.", "^"),
    "scale-free": LineStyle(OKABE_ITO["sky blue"], (0, (5, 1, 1, 1)), "v"),
    "full": LineStyle(OKABE_ITO["reddish purple"], ":", "D"),
}
"""Non-default variants (the ablation draws them next to the method's default); a variant not
listed gets a fallback style, never its method's own (it would hide the default's line)."""

_FALLBACK = tuple(
    LineStyle(OKABE_ITO[colour], dashes, marker)
    for colour, dashes, marker in (
        ("black", "-", "*"),
        ("yellow", "--", "h"),
        ("black", ":", "<"),
        ("sky blue", "-", ">"),
    )
)


def line_style(method: str, variant: str = DEFAULT_VARIANT) -> LineStyle:
    """The style of a (method, variant) line; methods not in ``METHOD_STYLES`` get one of
    the fallback styles chosen from a hash of their name (stable across figures and runs)."""
    if variant != DEFAULT_VARIANT and variant in VARIANT_STYLES:
        return VARIANT_STYLES[variant]
    if variant == DEFAULT_VARIANT and method in METHOD_STYLES:
        return METHOD_STYLES[method]
    return _FALLBACK[zlib.crc32(f"{method}/{variant}".encode()) % len(_FALLBACK)]


def figure_text(label: str) -> str:
    """A display label typeset for a figure: ``L_CARD`` and ``beta`` as mathtext."""
    return label.replace("L_CARD", r"$\mathcal{L}_{\mathrm{CARD}}$").replace("beta =", r"$\beta$ =")


@contextmanager
def styled() -> Iterator[None]:
    """rcParams of ``RC`` for the figures built (and saved) inside."""
    with mpl.rc_context(RC):
        yield


def format_steps(axes: Axes) -> None:
    """Environment steps on the x-axis, in engineering notation (``100k``, ``1M``)."""
    axes.xaxis.set_major_formatter(EngFormatter(sep=""))
    axes.set_xlabel("environment steps")


def set_score_limits(axes: Axes, spec: ScoreSpec, values: Sequence[float] = ()) -> None:
    """y-axis of a score: a bounded score spans its whole range (success 0-100 %, with a
    3 % margin so lines on the bounds stay visible), whatever the data; an unbounded one
    takes matplotlib's limits, widened to ±1 around a flat curve (matplotlib would zoom
    into float noise)."""
    axes.set_ylabel(spec.unit)
    if spec.bounds is not None:
        low, high = spec.bounds
        margin = 0.03 * (high - low)
        axes.set_ylim(low - margin, high + margin)
        axes.set_yticks([low + (high - low) * i / 4 for i in range(5)])
    elif len(values) and max(values) - min(values) < 1e-9 * max(1.0, abs(max(values))):
        axes.set_ylim(min(values) - 1.0, max(values) + 1.0)


T_BAND_MIN_SEEDS = 3
"""Fewest seeds whose curve band is the Student-t interval of the mean; below it, the seeds' min-max range
(at one degree of freedom t is 12.7 and the interval covers the whole axis)."""


def band_caption(n_seeds: Sequence[int], confidence: float = 0.95) -> str:
    """What a curve figure's lines and bands are, e.g. ``"mean over 3 seeds ± 95 % t-CI"``."""
    low, high = min(n_seeds), max(n_seeds)
    seeds = f"{low} seed{'s' if high > 1 else ''}" if low == high else f"{low}-{high} seeds"
    if high == 1:
        return f"one seed per line ({seeds}): no confidence band"
    t_band = f"{100 * confidence:g} % Student-t CI of the mean"
    if high < T_BAND_MIN_SEEDS:
        return f"lines: mean over {seeds}; bands: range of the seeds"
    if low < T_BAND_MIN_SEEDS:
        return f"lines: mean over {seeds}; bands: {t_band} ({T_BAND_MIN_SEEDS}+ seeds), range of the seeds (fewer)"
    return f"lines: mean over {seeds}; bands: {t_band}"


def save_figure(figure: Figure, out_dir: Path, stem: str, formats: Sequence[str] = FORMATS) -> Mapping[str, Path]:
    """Write ``figure`` as ``<stem>.pdf`` and ``<stem>.png`` (300 dpi) into ``out_dir``
    (``formats`` may add ``"svg"``). Returns file name -> path."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = {}
    with styled():
        for extension in formats:
            path = out_dir / f"{stem}.{extension}"
            metadata = {"pdf": {"CreationDate": None}, "svg": {"Date": None}}.get(extension, {"Software": None})
            figure.savefig(path, dpi=DPI, metadata=metadata)
            written[path.name] = path
    return written
