"""The plot functions refuse what they cannot draw truthfully and draw missing data as missing."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import numpy as np
import pytest

from parmslab.plot import plot_sheet, plot_surface_comparison, plot_voltage_maps


def test_surface_comparison_takes_missing_points_and_refuses_other_shapes():
    rng = np.random.default_rng(0)
    ref = rng.uniform(-5, 5, (20, 20))
    pred = ref + 0.1
    ref[3, 4] = np.nan                                      # a grid point without data
    axes = plot_surface_comparison(ref, pred)
    lo, hi = axes[0].images[0].get_clim()
    assert np.isfinite([lo, hi]).all() and lo <= np.nanmin(ref) and hi >= np.nanmax(pred)
    assert "RMSE 0.100 mm, 1 points without data" in axes[2].get_title()
    with pytest.raises(ValueError, match=r"of one shape, got \(20, 20\) and \(15, 15\)"):
        plot_surface_comparison(ref, pred[:15, :15])
    with pytest.raises(ValueError, match="no finite heights"):
        plot_surface_comparison(np.full((4, 4), np.nan), np.full((4, 4), np.nan))


def test_voltage_maps_refuse_broadcasting_and_sheet_plot_wants_a_solution():
    with pytest.raises(ValueError, match=r"voltage maps of one shape, got \(2, 3\) and \(1, 3\)"):
        plot_voltage_maps(np.zeros((2, 3)), np.ones((1, 3)))
    fig = plot_voltage_maps(np.zeros((2, 3)), np.array([[0.1, np.nan, 0.0], [0.0, 0.0, 0.2]]))
    assert "mean 6.0 %" in fig.axes[2].get_title()          # (0.1 + 0.2) / 5 finite pixels
    with pytest.raises(TypeError, match="sol must be a SheetSolution"):
        plot_sheet(np.zeros((10, 10, 3)))


def test_relay_timeline_refuses_times_out_of_order_and_masks_of_other_lines():
    from parmslab.plot.device import plot_relay_timeline
    ax = plot_relay_timeline([0.0, 0.5, 0.5, 1.0], [1, 1 << 6, 0, 3])    # two changes at one instant are fine
    assert ax.get_xlim() == pytest.approx((0.0, 1.0 + 1 / 3))
    with pytest.raises(ValueError, match="non-decreasing"):
        plot_relay_timeline([0.0, 1.0, 0.5], [1, 2, 4])
    with pytest.raises(ValueError, match="non-decreasing"):
        plot_relay_timeline([0.0, float("nan")], [1, 2])
    with pytest.raises(ValueError, match=r"masks of the 12 lines"):
        plot_relay_timeline([0.0, 1.0], [1, 1 << 12])
    with pytest.raises(ValueError, match=r"masks of the 12 lines"):
        plot_relay_timeline([0.0, 1.0], [1, -1])
    with pytest.raises(ValueError, match="t_end must be a time after the last relay change"):
        plot_relay_timeline([0.0, 1.0], [1, 2], t_end=0.5)
    assert plot_relay_timeline([2.0], [1]).get_xlim() == pytest.approx((2.0, 3.0))
