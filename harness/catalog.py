"""The names the CLI offers before anything heavy is imported: budgets, methods and their variants.

``harness --help``, ``--version`` and ``list`` read only this module and `harness.suites`' name lists, so they
answer without importing torch, MLflow, Meta-World or MuJoCo. The variants are a copy of each method's
``MethodSpec.variants`` (its module imports torch); ``tests/test_cli_startup.py`` holds the two equal.
"""

from __future__ import annotations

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
"""Method -> its variants, in the registry's order (`harness.registry.METHOD_MODULES`)."""
