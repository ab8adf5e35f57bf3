"""`harness --help`, `--version` and `list` answer without importing torch, MLflow, Meta-World or MuJoCo; the
light catalog they read holds the same names as the registries."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from harness.catalog import BUDGETS, METHOD_VARIANTS
from harness.config import budgets
from harness.config.registry import get_method, method_names

ROOT = Path(__file__).parents[1]
HEAVY = ("torch", "mlflow", "metaworld", "mujoco", "gymnasium", "pandas")


def test_the_catalog_is_the_registry() -> None:
    assert tuple(METHOD_VARIANTS) == method_names()
    assert {m: tuple(get_method(m).variants) for m in method_names()} == METHOD_VARIANTS
    assert budgets.BUDGETS == BUDGETS


@pytest.mark.parametrize("argv", [["--help"], ["--version"], ["list"], ["run", "--help"], ["envs"]])
def test_cli_answers_without_heavy_imports(argv: list[str]) -> None:
    code = (
        "import sys\n"
        "from harness.cli import main\n"
        "try:\n"
        f"    main({argv!r})\n"
        "except SystemExit:\n"
        "    pass\n"
        f"print('LOADED', [m for m in {HEAVY!r} if m in sys.modules])\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert done.stdout.strip().splitlines()[-1] == "LOADED []"


def test_a_misspelt_name_gets_the_closest_valid_one() -> None:
    from harness.catalog import unknown

    assert unknown("method", "peral", METHOD_VARIANTS) == (
        "unknown method 'peral' (did you mean pearl?); valid: pearl, rl2, varibad, metacard, sfc, ccm, sac, oracle"
    )
    assert unknown("budget", "huge", BUDGETS) == "unknown budget 'huge'; valid: smoke, small, paper"
    assert unknown("variant", "no-lcrd", METHOD_VARIANTS["metacard"], " for metacard").startswith(
        "unknown variant 'no-lcrd' for metacard (did you mean no-lcard?)"
    )


def test_a_closed_pipe_ends_the_listing_quietly() -> None:
    # `harness list | head -1`, made deterministic: stdout is a pipe whose reader has already left
    code = (
        "import os, sys\n"
        "r, w = os.pipe(); os.close(r); sys.stdout = os.fdopen(w, 'w', buffering=1)\n"
        "from harness.cli import main\n"
        "sys.stderr.write(f'CODE {main([\"list\"])}\\n')\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=False)
    assert "Traceback" not in done.stderr and done.stderr.splitlines()[-1] == "CODE 0"
