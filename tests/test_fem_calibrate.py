"""Calibration of beta with FEM strips, and the FEM strip of the simulated bench."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from parmslab.actuator import StripSweep, load_strip_sweep
from parmslab.fem import calibrate_beta, solve_strip
from parmslab.fem.calibrate import FEMStrip, StripTable, fem_strip_table
from parmslab.laminate import Laminate

DATA = Path(__file__).resolve().parent.parent / "data" / "strip"
TRUTH = json.loads((DATA / "ground_truth.json").read_text())


def test_recovers_beta_from_independent_fem_strip_solves():
    beta_true = 0.010
    V = np.array([0.2, 0.5, 0.8])
    tips = [solve_strip(20.0, 5.0, voltage=v, beta=beta_true, h=0.5) for v in V]
    td = np.array([t.tip_displacement for t in tips])
    sweep = StripSweep(voltage=V, tip_displacement=td, trajectory_length=td * np.nan, length=20.0, width=5.0)
    r = calibrate_beta(sweep, quantity="tip_displacement", h=0.5, mesh_check=False)
    assert r.beta == pytest.approx(beta_true, rel=0.005)
    assert r.r2 > 0.99999
    assert np.isnan(r.mesh_error) and r.stderr == r.stderr_fit


def test_fem_calibration_recovers_bench_ground_truth():
    """The issue's path: calibrate_beta (FEM, default mesh) on the shipped sweep."""
    sweep = load_strip_sweep()
    truth = TRUTH["params"]["beta"]
    r = calibrate_beta(sweep)
    assert abs(r.beta - truth) < 2 * r.stderr             # within its stated uncertainty
    assert r.stderr < 0.01 * truth                          # and that uncertainty is small
    assert r.r2 >= 0.9977                                   # the paper's R2
    # RMSE at the noise level of the tracked trajectory length (0.4 % of reading)
    noise = TRUTH["noise"]["trajectory_rel"] * np.sqrt(np.mean(sweep.trajectory_length**2))
    assert 0.5 * noise < r.rmse < 1.5 * noise
    # the mesh error estimate is of the size measured against the bench's finer mesh (0.39 %)
    assert 0.1 * 0.0039 * truth < r.mesh_error < 3 * 0.0039 * truth
    # the circular-arc model (cylindrical curvature everywhere) is biased low and fits worse
    bias = r.analytic.params / truth - 1
    assert -0.13 < bias < -0.10
    assert r.analytic.r2 < 0.995 < r.r2
    strip = r.strip()
    assert isinstance(strip, FEMStrip) and strip.table.h == r.h


def test_bench_table_is_the_fem_strip():
    """The shipped FEM table (the bench's strip physics) against an independent FEM solve."""
    tab = StripTable.from_csv(DATA / "fem_strip_response.csv")
    assert tab.h == TRUTH["strip"]["fem_element_size"] == 0.25
    assert tab.interp_error < 0.1 * TRUTH["noise"]["tip_sigma"]      # far below the camera noise
    s = solve_strip(20.0, 5.0, voltage=0.6, beta=TRUTH["params"]["beta"], h=0.25)
    x, z = tab.tip(s.curvature)
    assert np.hypot(x - s.tip[0], z - s.tip[1]) < 0.005
    # mirror symmetry of the laminate: negative curvature mirrors z
    xm, zm = tab.tip(-s.curvature)
    assert xm == pytest.approx(x) and zm == pytest.approx(-z)
    with pytest.raises(ValueError, match="natural curvature must be in"):
        tab.tip(2 * tab.kappa_max)


def test_table_interpolation_and_trajectory():
    tab = fem_strip_table(20.0, 5.0, 0.12, h=1.0, max_step=0.05)
    assert tab.curvature[0] == 0 and tab.curvature[-1] == pytest.approx(0.12)
    # the spline passes through the FEM points; the trajectory is monotone and >= the chord
    x, z = tab.tip(tab.curvature)
    np.testing.assert_allclose(x, tab.x, atol=1e-12)
    k = np.linspace(0, 0.12, 400)
    tl = tab.trajectory_length(k)
    td = np.hypot(tab.tip(k)[0] - 20.0, tab.tip(k)[1])
    assert np.all(np.diff(tl) > 0) and np.all(tl >= td - 1e-9)
    # a FEM solve at an intermediate curvature lies on the interpolated curve
    kk = 0.5 * (tab.curvature[3] + tab.curvature[4])
    s = solve_strip(20.0, 5.0, voltage=0.5, beta=kk / (0.5 * Laminate().curvature_per_volt(1.0)), h=1.0)
    assert np.hypot(*(np.array(tab.tip(kk)) - np.array(s.tip))) < max(0.01, tab.interp_error)


def test_bad_input():
    with pytest.raises(ValueError, match="quantity"):
        calibrate_beta(quantity="height")
    with pytest.raises(ValueError, match="max_step"):
        calibrate_beta(max_step=0.5)
    with pytest.raises(ValueError, match="StripTable.curvature"):
        StripTable(np.array([0.0, 0.1]), np.array([1.0, 1.0]), np.array([0.0, 0.0]), 20.0, 5.0, 1.0)
    tab = StripTable(np.linspace(0, 0.03, 4), np.full(4, 20.0), np.zeros(4), 20.0, 5.0, 1.0)
    with pytest.raises(ValueError, match="table is for a 20 x 5 mm strip"):
        FEMStrip(length=10.0, width=5.0, table=tab)
    with pytest.raises(ValueError, match="finite"):
        tab.tip(float("nan"))
