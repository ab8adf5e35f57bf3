"""reports.plots: seeds interpolated onto a common step grid, mean and t-band, figures."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from reports.errors import ReportInputError
from reports.plots import curve_band, plot_ablation, plot_learning_curves


def _curve(method: str, variant: str, env: str, suite: str, seed: int, steps, values, metric="success_rate"):
    return pd.DataFrame(
        {"method": method, "variant": variant, "env": env, "suite": suite, "seed": seed, "split": "test",
         "metric": metric, "step": steps, "value": values}
    )  # fmt: skip


def test_curve_band_interpolates_seeds_onto_the_common_step_range() -> None:
    curve = pd.concat(
        [
            _curve("pearl", "default", "door-close", "metaworld-ml1", 0, [0, 100, 200], [0.0, 1.0, 2.0]),
            _curve("pearl", "default", "door-close", "metaworld-ml1", 1, [10, 110, 210], [0.0, 1.0, 2.0]),
        ]
    )
    band = curve_band(curve, num_points=20)
    np.testing.assert_allclose(band.steps, np.arange(10, 201, 10))  # from the latest start to the earliest end
    at_100 = int(np.flatnonzero(band.steps == 100)[0])
    # seed 0 is 1.0 at step 100, seed 1 interpolates to 0.9: mean 0.95; two seeds: the band is their range
    assert band.mean[at_100] == pytest.approx(0.95)
    assert (band.low[at_100], band.high[at_100]) == pytest.approx((0.9, 1.0))
    assert band.n_seeds == 2
    # a third seed (1.1 at step 100): mean 1.0, SE 0.1/√3, t(0.975, 2) = 4.3027
    third = _curve("pearl", "default", "door-close", "metaworld-ml1", 2, [0, 100, 200], [0.1, 1.1, 2.1])
    three = curve_band(pd.concat([curve, third]), num_points=20)
    at_100 = int(np.flatnonzero(three.steps == 100)[0])
    assert three.mean[at_100] == pytest.approx(1.0)
    assert three.high[at_100] - three.mean[at_100] == pytest.approx(4.3026527 * 0.1 / np.sqrt(3))


def test_curve_band_of_one_seed_has_no_width_and_disjoint_seeds_raise() -> None:
    one = curve_band(_curve("pearl", "default", "e", "toy", 0, [0, 50], [0.2, 0.4]), num_points=3, scale=100.0)
    np.testing.assert_allclose(one.mean, [20.0, 30.0, 40.0])
    np.testing.assert_array_equal(one.low, one.high)
    disjoint = pd.concat(
        [
            _curve("pearl", "default", "e", "toy", 0, [0, 50], [0, 1]),
            _curve("pearl", "default", "e", "toy", 1, [60, 90], [0, 1]),
        ]
    )
    with pytest.raises(ReportInputError, match="do not overlap"):
        curve_band(disjoint)


def _grid_curves() -> pd.DataFrame:
    parts = []
    for env, suite, metric in (("door-close", "metaworld-ml1", "success_rate"), ("ant-goal", "mujoco", "return")):
        for method, variant in (("pearl", "default"), ("metacard", "default"), ("metacard", "no-lcard")):
            for seed in range(2):
                values = np.linspace(0, 1, 5) + 0.1 * seed
                parts.append(_curve(method, variant, env, suite, seed, np.arange(5) * 100, values, metric))
    return pd.concat(parts, ignore_index=True)


def test_learning_curves_one_panel_per_env_one_line_per_method() -> None:
    figure = plot_learning_curves(_grid_curves())
    panels = [axes for axes in figure.axes if axes.get_visible()]
    assert [axes.get_title() for axes in panels] == ["Door-Close", "Ant-Goal"]  # paper order: ML1 first
    assert [line.get_label() for line in panels[0].get_lines()] == ["PEARL", "MetaCARD"]  # default variants only
    assert panels[0].get_ylabel() == "success rate (%)"
    assert panels[1].get_ylabel() == "average return"
    assert panels[0].get_lines()[0].get_ydata().max() == pytest.approx(105.0)  # percent


def test_ablation_pairs_metacard_variants() -> None:
    figure = plot_ablation(_grid_curves(), envs=["door-close"])
    (panel,) = [axes for axes in figure.axes if axes.get_visible()]
    without = r"MetaCARD (w/o $\mathcal{L}_{\mathrm{CARD}}$)"  # the table's label, L_CARD as mathtext
    assert [line.get_label() for line in panel.get_lines()] == ["MetaCARD", without]
    with pytest.raises(ReportInputError, match="no env has"):
        plot_ablation(_grid_curves(), variants=("default", "no-such-variant"))


def test_markers_sit_only_on_evaluated_steps() -> None:
    # two evaluations: two markers, at exactly those steps, however fine the interpolation grid
    curves = _curve("pearl", "default", "door-close", "metaworld-ml1", 0, [22_500, 30_000], [0.2, 0.6])
    band = curve_band(curves, num_points=100)
    assert len(band.steps) == 100 and band.steps[band.measured].tolist() == [22_500, 30_000]
    figure = plot_learning_curves(curves, ["door-close"], title="t")
    (line,) = [line for line in figure.axes[0].lines if line.get_marker() not in (None, "None", "")]
    marked = np.asarray(line.get_xdata())[line.get_markevery()]
    assert marked.tolist() == [22_500, 30_000]
    # seeds evaluated at different steps: every step some seed evaluated inside the common range is marked
    two = pd.concat(
        [
            _curve("pearl", "default", "e", "toy", 0, [0, 100, 200], [0, 1, 2]),
            _curve("pearl", "default", "e", "toy", 1, [50, 150, 250], [0, 1, 2]),
        ]
    )
    assert curve_band(two, num_points=7).steps[curve_band(two, num_points=7).measured].tolist() == [50, 100, 150, 200]


def test_band_caption_names_the_band_each_seed_count_gets() -> None:
    from reports.style import band_caption

    assert band_caption([1]) == "one seed per line (1 seed): no confidence band"
    assert band_caption([1, 2]) == "lines: mean over 1-2 seeds; bands: range of the seeds"
    assert band_caption([3]) == "lines: mean over 3 seeds; bands: 95 % Student-t CI of the mean"
    assert band_caption([2, 5]) == (
        "lines: mean over 2-5 seeds; bands: 95 % Student-t CI of the mean (3+ seeds), range of the seeds (fewer)"
    )
