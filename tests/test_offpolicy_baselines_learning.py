"""SFC and CCM learn to infer the task on the toy point robot within a few CPU minutes (tests/learning.py).

Both run 30 of TOY_LEARNING's 40 iterations (each update costs ~1.3x (SFC) and ~2x (CCM) a PEARL update).
"""

from __future__ import annotations

import pytest

from tests.learning import adapted_vs_prior

ITERATIONS = {"schedule.num_iterations": 30}


@pytest.mark.learning
def test_sfc_adapted_return_beats_prior_only_return_on_point_robot() -> None:
    res = adapted_vs_prior("sfc", "point-robot", {**ITERATIONS, "algo.sac.reward_scale": 10.0})
    # measured at seed 0: adapted ≈ -12.6, prior-only ≈ -15.3 (returns of 20-step episodes)
    assert res.adapted_return > res.prior_return + 1.5, res


@pytest.mark.learning
def test_ccm_adapted_return_beats_prior_only_return_on_point_robot() -> None:
    res = adapted_vs_prior("ccm", "point-robot", ITERATIONS)
    # measured at seed 0: adapted ≈ -11.6, prior-only ≈ -14.9 (returns of 20-step episodes)
    assert res.adapted_return > res.prior_return + 1.5, res
