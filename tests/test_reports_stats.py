"""reports.stats: hand-checkable means, standard errors, IQM, bootstrap CIs and P(X > Y)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy.stats import mannwhitneyu

from reports.errors import ReportInputError
from reports.stats import (
    BATCHED,
    _stratified_resamples,
    iqm,
    mean_and_se,
    probability_of_improvement,
    probability_of_improvement_ci,
    score_matrix,
    stratified_bootstrap_ci,
    t_interval,
)


def test_mean_and_se_by_hand() -> None:
    mean, se = mean_and_se([0.9, 1.0, 0.8])
    assert mean == pytest.approx(0.9)
    assert se == pytest.approx(0.1 / np.sqrt(3))  # std(ddof=1) = 0.1
    assert mean_and_se([2.0, 4.0]) == pytest.approx((3.0, 1.0))  # std = sqrt(2), n = 2


def test_mean_and_se_of_one_value_has_zero_se_and_empty_raises() -> None:
    assert mean_and_se([0.7]) == (0.7, 0.0)
    with pytest.raises(ValueError, match="empty"):
        mean_and_se([])


def test_t_interval_by_hand() -> None:
    mean, low, high = t_interval(np.array([[0.0, 5.0], [2.0, 5.0]]))  # [n=2, P=2]
    half_width = 12.7062047 * 1.0  # t(0.975, df=1) * sd sqrt(2) / sqrt(2)
    np.testing.assert_allclose(mean, [1.0, 5.0])
    np.testing.assert_allclose(low, [1.0 - half_width, 5.0], rtol=1e-6)
    np.testing.assert_allclose(high, [1.0 + half_width, 5.0], rtol=1e-6)


def test_iqm_drops_a_quarter_at_each_end_over_all_entries() -> None:
    # 8 values: drop 2 lowest (0, 1) and 2 highest (6, 100); mean of 2, 3, 4, 5 = 3.5.
    assert iqm([0, 1, 2, 3, 4, 5, 6, 100]) == pytest.approx(3.5)
    assert iqm(np.array([[0, 100], [1, 6], [2, 5], [3, 4]])) == pytest.approx(3.5)  # [runs, tasks] pooled


def test_bootstrap_ci_is_reproducible_per_seed_and_contains_the_estimate() -> None:
    scores = np.random.default_rng(7).uniform(size=(5, 4))  # [runs, tasks]
    first = stratified_bootstrap_ci(scores, iqm, reps=500, seed=3)
    assert first == stratified_bootstrap_ci(scores, iqm, reps=500, seed=3)
    assert first != stratified_bootstrap_ci(scores, iqm, reps=500, seed=4)
    low, high = first
    assert low <= iqm(scores) <= high
    assert low < high


def test_stratified_bootstrap_never_mixes_tasks() -> None:
    # Every run scores 0 on task 0 and 10 on task 1: resampling within tasks always gives
    # the same matrix (a pooled bootstrap over all entries would not).
    scores = np.array([[0.0, 10.0]] * 4)
    assert stratified_bootstrap_ci(scores, np.mean, reps=300, seed=0) == (5.0, 5.0)


def test_stratified_bootstrap_draws_runs_independently_per_task() -> None:
    # Every run (row) has mean 0.5, so resampling whole runs gives a zero-width interval;
    # drawing each task's runs independently can pick run 0 for task 0 and run 1 for task 1.
    scores = np.array([[0.0, 1.0], [1.0, 0.0]])
    low, high = stratified_bootstrap_ci(scores, np.mean, reps=1000, seed=0)
    assert low < 0.5 < high


def test_probability_of_improvement_strict_dominance_and_identity() -> None:
    x = np.array([[2.0, 5.0], [3.0, 6.0]])
    y = np.array([[0.0, 1.0], [1.0, 4.0], [1.5, 4.5]])
    assert probability_of_improvement(x, y) == 1.0
    assert probability_of_improvement(y, x) == 0.0
    assert probability_of_improvement(x, x) == 0.5
    assert probability_of_improvement_ci(x, y, reps=200, seed=0) == (1.0, 1.0)


def test_probability_of_improvement_mixed_case_by_hand() -> None:
    x = np.array([[1.0, 0.0], [3.0, 0.0], [5.0, 4.0]])  # [Rx=3, T=2]
    y = np.array([[2.0, 1.0], [3.0, 1.0]])  # [Ry=2, T=2]
    # Task 0: wins 3v2, 5v2, 5v3; tie 3v3 -> (3 + 0.5) / 6. Task 1: wins 4v1 twice -> 2 / 6.
    expected = (3.5 / 6 + 2 / 6) / 2
    assert probability_of_improvement(x, y) == pytest.approx(expected)
    per_task_u = [mannwhitneyu(x[:, t], y[:, t]).statistic / 6 for t in range(2)]
    assert probability_of_improvement(x, y) == pytest.approx(np.mean(per_task_u))
    low, high = probability_of_improvement_ci(x, y, reps=500, seed=1)
    assert low <= expected <= high
    assert (low, high) == probability_of_improvement_ci(x, y, reps=500, seed=1)


def test_probability_of_improvement_needs_the_same_tasks() -> None:
    with pytest.raises(ValueError, match="task counts"):
        probability_of_improvement(np.ones((2, 3)), np.ones((2, 2)))


def _frame(rows: list[tuple[str, str, str, int, float]]) -> pd.DataFrame:
    return pd.DataFrame(rows, columns=["method", "variant", "env", "seed", "eval/test/success_rate"])


def test_score_matrix_rows_are_seeds_columns_are_tasks() -> None:
    frame = _frame(
        [
            ("pearl", "default", "b", 1, 0.4),
            ("pearl", "default", "a", 0, 0.1),
            ("pearl", "default", "b", 0, 0.3),
            ("pearl", "default", "a", 1, 0.2),
            ("pearl", "no-x", "a", 0, 0.9),
            ("sfc", "default", "a", 0, 0.8),
        ]
    )
    matrix = score_matrix(frame, "pearl", ["a", "b"], "eval/test/success_rate")
    np.testing.assert_array_equal(matrix, [[0.1, 0.3], [0.2, 0.4]])


def test_score_matrix_raises_on_duplicate_and_missing_cells() -> None:
    duplicated = _frame([("pearl", "default", "a", 0, 0.1), ("pearl", "default", "a", 0, 0.2)])
    with pytest.raises(ValueError, match=r"duplicate runs for pearl/default/a/seed 0 \(2 runs\)"):
        score_matrix(duplicated, "pearl", ["a"], "eval/test/success_rate")
    missing = _frame(
        [("pearl", "default", "a", 0, 0.1), ("pearl", "default", "a", 1, 0.2), ("pearl", "default", "b", 0, 0.3)]
    )
    with pytest.raises(ReportInputError, match="no finished run .* for b/seed 1"):
        score_matrix(missing, "pearl", ["a", "b"], "eval/test/success_rate")
    with pytest.raises(ReportInputError, match="no finished run .* for c/seed 0"):
        score_matrix(missing[missing["seed"] == 0], "pearl", ["a", "c"], "eval/test/success_rate")
    with pytest.raises(ReportInputError, match="no runs"):
        score_matrix(missing, "ccm", ["a"], "eval/test/success_rate")


@pytest.mark.parametrize("shape", [(1, 1), (2, 2), (2, 3), (3, 5), (5, 2)])
def test_batched_iqm_equals_iqm_of_each_resample_bit_for_bit(shape: tuple[int, int]) -> None:
    # Ties and odd entry counts: the batched IQM must drop and average exactly what iqm() does per sample.
    scores = np.round(np.random.default_rng(sum(shape)).uniform(0, 1, size=shape), 1)
    resamples = _stratified_resamples(scores, 400, np.random.default_rng(2))
    assert BATCHED[iqm](resamples).tolist() == [iqm(sample) for sample in resamples]
    looped = stratified_bootstrap_ci(scores, lambda sample: iqm(sample), reps=400, seed=2)  # not in BATCHED
    assert stratified_bootstrap_ci(scores, iqm, reps=400, seed=2) == looped


def test_probability_of_improvement_ci_is_the_percentile_interval_of_each_resampled_pair() -> None:
    x = np.array([[1.0, 0.0], [3.0, 0.0], [5.0, 4.0]])
    y = np.array([[2.0, 1.0], [3.0, 1.0]])
    rng = np.random.default_rng(4)
    xs, ys = _stratified_resamples(x, 300, rng), _stratified_resamples(y, 300, rng)  # x's draws first
    each = [probability_of_improvement(a, b) for a, b in zip(xs, ys, strict=True)]
    assert probability_of_improvement_ci(x, y, reps=300, seed=4) == tuple(np.percentile(each, [2.5, 97.5]))
