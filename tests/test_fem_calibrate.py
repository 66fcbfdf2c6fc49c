"""Calibration of beta with FEM strips."""

from __future__ import annotations

import numpy as np
import pytest

from parmslab.actuator import StripSweep, load_strip_sweep
from parmslab.fem import calibrate_beta, solve_strip


def test_recovers_beta_from_independent_fem_strip_solves():
    beta_true = 0.010
    V = np.array([0.2, 0.5, 0.8])
    tips = [solve_strip(20.0, 5.0, voltage=v, beta=beta_true, h=0.5) for v in V]
    td = np.array([t.tip_displacement for t in tips])
    sweep = StripSweep(voltage=V, tip_displacement=td, trajectory_length=td * np.nan, length=20.0, width=5.0)
    r = calibrate_beta(sweep, quantity="tip_displacement", h=0.5)
    assert r.beta == pytest.approx(beta_true, rel=0.01)
    assert r.r2 > 0.999


def test_fit_to_shipped_strip_sweep():
    sweep = load_strip_sweep()
    r = calibrate_beta(sweep)
    assert r.r2 > 0.98
    # the FEM strip is softer than the cylindrical arc at small curvature (anticlastic
    # bending), so its beta is somewhat larger than the analytic one
    assert 0.9 * r.analytic.params < r.beta < 1.3 * r.analytic.params
    assert r.rmse < 0.05 * np.max(sweep.trajectory_length)
