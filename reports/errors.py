"""The one error a report raises when tracked data cannot make what was asked."""

from __future__ import annotations


class ReportInputError(ValueError):
    """Bad input for a report: unreachable store, unknown experiment, no runs, missing or
    duplicate (method, variant, env, seed) cells, malformed artifacts.

    The CLI turns it into one line on stderr and exit code 2.
    """
