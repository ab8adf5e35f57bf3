"""Mutation check of MetaCARD's loss inputs: each mutation is a wrong input to a loss that once passed every
MetaCARD test. A thin wrapper of `bench/mutations.py` (the project-wide runner, which holds these nine as
``METACARD_LOSS_INPUTS``): it applies each to a scratch copy of the repository, runs the MetaCARD test files
there without learning tests, and reports which test kills it. Every mutant must be killed.

    python bench/metacard_mutations.py                 # all nine, tests/test_metacard_*.py without learning tests
    python bench/metacard_mutations.py --only gamma-one --tests tests/test_metacard_loss_inputs.py

Exits 1 if a mutant survives, if a mutation no longer matches the code (the code moved on: update the table
in `bench/mutations.py`), or if a killing test fails on the unmutated copy too. Needs no network; one pytest
process per mutant.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import mutations  # noqa: E402  (bench/ is not a package)

MUTATIONS = mutations.METACARD_LOSS_INPUTS
Mutation = mutations.Mutation


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="+", default=None, choices=[m.name for m in MUTATIONS])
    parser.add_argument("--tests", nargs="+", default=None, help="test files (default tests/test_metacard_*.py)")
    args = parser.parse_args(argv)
    tests = args.tests or sorted(
        str(p.relative_to(mutations.ROOT)) for p in mutations.ROOT.glob("tests/test_metacard_*.py")
    )
    return mutations.main(["--only", *(args.only or [m.name for m in MUTATIONS]), "--tests", *tests])


if __name__ == "__main__":
    sys.exit(main())
