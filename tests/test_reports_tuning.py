"""Tuning reports no parameter importances that are noise: fewer than 10 complete trials, an
objective constant over trials, or a spread over trials within the seed-to-seed noise."""

from __future__ import annotations

import numpy as np
from optuna.distributions import FloatDistribution
from optuna.trial import create_trial

from harness.studies.tuning.reporting import MIN_TRIALS_FOR_IMPORTANCE, importance_refusal


def _trials(objectives, wobble=None, seed_offset: float = 0.0):
    """Complete trials of one task and two seeds: seed 0 ends at ``v + w``, seed 1 at
    ``v - w + seed_offset`` (``w`` from ``wobble``, one per trial; the offset shared by all trials)."""
    trials = []
    for i, value in enumerate(objectives):
        w = 0.0 if wobble is None else wobble[i]
        finals = {"point-robot/s0": value + w, "point-robot/s1": value - w + seed_offset}
        trials.append(
            create_trial(value=float(np.mean(list(finals.values()))), params={"beta": 0.01 * (i + 1)},
                         distributions={"beta": FloatDistribution(1e-4, 1.0, log=True)}, user_attrs={"finals": finals})
        )  # fmt: skip
    return trials


def test_fewer_than_ten_trials_are_refused() -> None:
    assert importance_refusal(_trials(np.linspace(0, 1, 3))) == "3 complete trial(s); fANOVA needs at least 10"
    assert importance_refusal(_trials(np.linspace(0, 1, MIN_TRIALS_FOR_IMPORTANCE))) is None


def test_an_objective_constant_over_trials_is_refused_without_a_noise_estimate() -> None:
    one_seed = _trials([0.0] * 12)
    for trial in one_seed:
        trial.user_attrs["finals"] = {"point-robot/s0": 0.0}
    assert importance_refusal(one_seed) == "the objective is 0 in every trial"


def test_a_spread_within_seed_noise_is_refused_and_one_above_it_is_not() -> None:
    # Two seeds: noise SE = std(seed 1 - seed 0 over trials) / 2 = std(w); spread = 0.01 * std(0, 1/9, ..., 1) = 0.00336
    wobble = [0.5, -0.5] * 5  # std (ddof 1) sqrt(10 * 0.25 / 9) = 0.527
    assert importance_refusal(_trials(np.linspace(0, 0.01, 10), wobble)) == (
        "the objective's spread over trials (std 0.00336) is within its seed noise (SE 0.527)"
    )
    assert importance_refusal(_trials(np.linspace(0, 10, 10), wobble)) is None
    # a seed that is better by 0.4 in every trial says nothing about the parameters: it cancels
    assert importance_refusal(_trials(np.linspace(0, 0.01, 10), seed_offset=0.4)) is None
