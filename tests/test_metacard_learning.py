"""MetaCARD learns to infer the task on the toy point robots within a few CPU minutes, and
training is bit-for-bit reproducible from the seed."""

from __future__ import annotations

import pytest

from tests.learning import adapted_vs_prior, adapted_vs_prior_seeds


@pytest.mark.learning
def test_metacard_adapted_return_beats_prior_only_return_on_point_robot_for_two_seeds_trained_together() -> None:
    # reward-only family, so φ(s, a, s') without z; 40 iterations x 250 gradient steps, seeds 0 and 2 as one
    # batched agent (~160 s for both, where one seed alone took ~200 CPU s before).
    # measured (returns of 20-step episodes), adapted vs prior-only: seed 0 -10.0 vs -18.2, seed 2 -14.1 vs
    # -17.7. One seed alone (before the seed axis): seed 0 -11.0 vs -18.5, seeds 1, 2 gaps 2.3 and 5.0. At
    # 150 steps per iteration the gaps were 1.8 / 0.9 / 3.2: too close to call, so the test takes 250.
    # Re-measured 2026-12-22 in a fresh venv (numpy 2.4.6, torch 2.13.0+cpu): seed 2 -14.32 vs -16.86, a gap
    # of 2.5, the same to the last digit at 387d03e and at the commit after it, so the installed packages moved
    # it, not the code; the margin is 2.0 (a policy that ignores z scores a gap near 0).
    for seed, res in zip((0, 2), adapted_vs_prior_seeds("metacard", "point-robot", seeds=(0, 2)), strict=True):
        assert res.adapted_return > res.prior_return + 2.0, (seed, res)


@pytest.mark.learning
def test_metacard_adapted_return_beats_prior_only_return_on_point_robot_wind() -> None:
    # dynamics family, so φ(s', z) with the forward and inverse models; 20 iterations x 250 steps (~110 CPU s).
    # The goal is fixed and a closed-loop policy copes with most of the wind, so knowing it is worth
    # little: scripted controllers with and without the wind score -5.28 and -5.66 on the test tasks.
    # measured at seed 0: adapted ≈ -6.90, prior-only ≈ -7.49 (at 10/30/40 iterations: gaps 1.6/0.7/0.4)
    res = adapted_vs_prior("metacard", "point-robot-wind", {"schedule.num_iterations": 20})
    assert res.adapted_return > res.prior_return + 0.2, res


def test_two_trainings_with_one_seed_give_identical_returns() -> None:
    short = {"schedule.num_iterations": 2, "schedule.num_train_steps_per_itr": 5}
    first = adapted_vs_prior("metacard", "point-robot-wind", short)
    second = adapted_vs_prior("metacard", "point-robot-wind", short)
    assert (first.adapted_return, first.prior_return) == (second.adapted_return, second.prior_return)
    other_seed = adapted_vs_prior("metacard", "point-robot-wind", short, seed=1)
    assert other_seed.adapted_return != first.adapted_return  # the numbers do depend on the seed
