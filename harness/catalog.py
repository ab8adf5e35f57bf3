"""The names the CLI offers before anything heavy is imported: budgets, methods and their variants.

``harness --help``, ``--version`` and ``list`` read only this module and `harness.suites`' name lists, so they
answer without importing torch, MLflow, Meta-World or MuJoCo. The variants are a copy of each method's
``MethodSpec.variants`` (its module imports torch); ``tests/test_cli_startup.py`` holds the two equal.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable

BUDGETS: tuple[str, ...] = ("smoke", "small", "paper")

METHOD_VARIANTS: dict[str, tuple[str, ...]] = {
    "pearl": ("default",),
    "rl2": ("default",),
    "varibad": ("default",),
    "metacard": ("default", "no-lcard", "full", "scale-free", "strong-lcard"),
    "sfc": ("default", "critic-trains-encoder"),
    "ccm": ("default",),
    "sac": ("default",),
    "oracle": ("default",),
}
"""Method -> its variants, in the registry's order (`harness.config.registry.METHOD_MODULES`)."""


def unknown(kind: str, name: str, valid: Iterable[str], where: str = "") -> str:
    """``unknown env 'door-clsoe' (did you mean door-close?); valid: ...``: the one line every bad name gets;
    ``where`` follows the name (`` for pearl``)."""
    valid = list(valid)
    close = difflib.get_close_matches(name, valid, n=1, cutoff=0.6)
    hint = f" (did you mean {close[0]}?)" if close else ""
    return f"unknown {kind} {name!r}{where}{hint}; valid: {', '.join(valid)}"
