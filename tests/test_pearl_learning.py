"""PEARL learns to infer the task on the toy point robot within a CPU budget of a few minutes."""

from __future__ import annotations

import pytest

from tests.learning import adapted_vs_prior


@pytest.mark.learning
def test_pearl_adapted_return_beats_prior_only_return_on_point_robot() -> None:
    res = adapted_vs_prior("pearl", "point-robot", {"algo.sac.reward_scale": 10.0})
    # measured at seed 0: adapted ≈ -10.8, prior-only ≈ -16.4 (returns of 20-step episodes)
    assert res.adapted_return > res.prior_return + 3.0, res
