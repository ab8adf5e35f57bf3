"""Names, orders and score definitions shared by tables and figures.

Everything is keyed by the run tags the harness writes (``method``, ``variant``, ``env``,
``suite``). Unknown methods and envs are appended after the known ones, so a method or
task added later shows up without code changes.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Literal

PAPER_METHOD_ORDER: tuple[str, ...] = ("rl2", "varibad", "ccm", "pearl", "sfc", "metacard")
"""Row order of the paper's Table 1."""

METHOD_LABELS: dict[str, str] = {
    "rl2": "RL²",
    "varibad": "variBAD",
    "ccm": "CCM",
    "pearl": "PEARL",
    "sfc": "SFC",
    "metacard": "MetaCARD",
    "sac": "SAC (memoryless)",
    "oracle": "Oracle (task observed)",
}
"""Display names; a method tag not listed here is shown as is."""

REFERENCE_METHODS: tuple[str, ...] = ("sac", "oracle")
"""Reference rows on the methods' SAC core (docs/methods/sac.md): ``sac`` infers nothing, ``oracle`` observes the
true task. Listed after the meta-RL methods, never bolded, and their difference is the table's inference gap."""

VARIANT_LABELS: dict[str, str] = {
    "no-lcard": "w/o L_CARD",
    "strong-lcard": "L_CARD at beta = 1",
    "scale-free": "scale-free L_CARD",
}
"""Display names of MetaCARD's variants (``metacard/agent.py``; ``no-lcard``: beta = 0, Fig. 7);
others (``full``) as their tag. ASCII, so LaTeX tables need no extra packages."""

ML1_ENVS: tuple[str, ...] = (
    "door-unlock",
    "faucet-close",
    "door-close",
    "button-press",
    "plate-slide",
    "door-lock",
    "handle-press",
    "plate-slide-back",
)
"""The 8 ML1 tasks in the paper's column order (Table 1, Fig. 2). A copy of `harness.suites.ML1_ENVS`, which
reports may not import; tests/test_reports_imports.py keeps the two (and the MuJoCo lists) equal."""

MUJOCO_ENVS: tuple[str, ...] = (
    "half-cheetah-dir",
    "ant-goal",
    "half-cheetah-mass",
    "walker-rand-params",
    "half-cheetah-dir-mass",
    "half-cheetah-dir-damp",
)
"""The MuJoCo tasks in the paper's figure order (Figs. 3-5)."""

ML1_CONTROL_ENVS: tuple[str, ...] = ("reach", "push")
"""ML1 positive controls (a copy of `harness.suites.ML1_CONTROL_ENVS`): the goal is hidden from a memoryless
policy, so only task inference solves them. Not part of the paper's Table 1: their own block of it."""

GOAL_REVEALED_ENVS: frozenset[str] = frozenset(
    {"door-unlock", "faucet-close", "door-close", "button-press", "door-lock", "handle-press"}
)
"""ML1 tasks whose goal is a fixed offset of an object the observation shows (``harness envs --inference``, a copy
of `harness.suites.inference`'s measured set): a memoryless policy can solve them, so their cells measure control."""
REVEALED_MARK = "†"

TABLE_BLOCKS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("Meta-World ML1", ML1_ENVS),
    ("Meta-World ML1 controls", ML1_CONTROL_ENVS),
    ("MuJoCo", MUJOCO_ENVS),
)
"""Table 1's blocks, in order; envs of none of them (the toys) form a last block, "Other tasks"."""

PAPER_ENV_ORDER: tuple[str, ...] = ML1_ENVS + ML1_CONTROL_ENVS + MUJOCO_ENVS

DEFAULT_VARIANT = "default"

SPLITS: tuple[str, ...] = ("train", "test")

KINDS: tuple[str, ...] = ("run", "trial", "report")
"""Values of a run's ``kind`` tag: a single or study run, a tuning trial's run, a study's
report run. Reports read ``run`` unless asked otherwise."""

Interval = Literal["t", "bootstrap"]
INTERVALS: tuple[Interval, ...] = ("t", "bootstrap")
"""How ``ablation.md`` draws the interval of a difference variant − default (``reports.ablation``):
Student/Welch t, or the percentile bootstrap."""
DEFAULT_INTERVAL: Interval = "t"
"""Student/Welch t: calibrated at 2–5 seeds (bench/interval_coverage.py)."""

SUITE_SHORT_NAMES: dict[str, str] = {"metaworld-ml1": "ml1", "mujoco": "mujoco", "toy": "toy"}
"""Short suite names used in file names (``curves_ml1.png``); other suites keep their tag."""

SUITE_LABELS: dict[str, str] = {"metaworld-ml1": "Meta-World ML1", "mujoco": "MuJoCo", "toy": "toy tasks"}
"""Display names of suites in titles and captions; other suites keep their tag."""


@dataclass(frozen=True)
class ScoreSpec:
    """How an env is scored in tables and figures."""

    metric: str
    """Metric name inside ``eval/{split}/{metric}``."""
    scale: float
    """Factor applied before display (100 turns a success fraction into percent)."""
    unit: str
    """Axis and caption label."""
    bounds: tuple[float, float] | None = None
    """Range of possible displayed values, if bounded (confidence bands are clipped to it,
    figures' y-axes span it)."""


SUCCESS_PERCENT = ScoreSpec(metric="success_rate", scale=100.0, unit="success rate (%)", bounds=(0.0, 100.0))
AVERAGE_RETURN = ScoreSpec(metric="return", scale=1.0, unit="average return")

SUCCESS_SUITES: frozenset[str] = frozenset({"metaworld-ml1"})
"""Suites scored by success rate: Meta-World ML1 only, whose tasks define success. MuJoCo
and the toys (point-robot, its wind variant, the bandit) are scored by average return, the
metric their tuning objective and docs use (``harness/tuning``: ``OBJECTIVE_METRIC``; a test
pins the two tables together, since ``reports`` cannot import the harness)."""


def score_spec(suite: str) -> ScoreSpec:
    """The score of an env of ``suite``: success rate in percent for ML1, average return otherwise."""
    return SUCCESS_PERCENT if suite in SUCCESS_SUITES else AVERAGE_RETURN


def suite_short_name(suite: str) -> str:
    return SUITE_SHORT_NAMES.get(suite, suite)


def suite_label(suite: str) -> str:
    """Display name of a suite tag: ``"metaworld-ml1"`` -> ``"Meta-World ML1"``."""
    return SUITE_LABELS.get(suite, suite)


def ordered(items: Iterable[str], order: Sequence[str]) -> list[str]:
    """Distinct ``items``: those in ``order`` first, in that order, then the rest sorted."""
    present = set(items)
    known = [item for item in order if item in present]
    return known + sorted(present - set(order))


def ordered_rows(
    pairs: Iterable[tuple[str, str]], method_order: Sequence[str] = PAPER_METHOD_ORDER
) -> list[tuple[str, str]]:
    """Distinct (method, variant) pairs: methods by ``ordered``, the default variant first
    within a method, then its other variants sorted."""
    pairs = set(pairs)
    rank = {method: i for i, method in enumerate(ordered((m for m, _ in pairs), method_order))}
    return sorted(pairs, key=lambda mv: (rank[mv[0]], mv[1] != DEFAULT_VARIANT, mv[1]))


def method_label(method: str, variant: str = DEFAULT_VARIANT) -> str:
    """Row label, e.g. ``"MetaCARD"`` or ``"MetaCARD (w/o L_CARD)"``."""
    name = METHOD_LABELS.get(method, method)
    return name if variant == DEFAULT_VARIANT else f"{name} ({VARIANT_LABELS.get(variant, variant)})"


def env_label(env: str) -> str:
    """Column label in the paper's spelling: ``"door-close"`` -> ``"Door-Close"``."""
    return "-".join(part.capitalize() for part in env.split("-"))
