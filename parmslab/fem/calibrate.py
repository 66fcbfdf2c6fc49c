"""Calibration of the electrical expansion coefficient beta with FEM strips.

The strip of the voltage sweep (``parmslab.actuator.load_strip_sweep()``) is
solved once with the shell FEM: its isotropic natural curvature is ramped from
0 to a curvature beyond the largest one the fit can need, and the tip is
recorded at every converged load step, giving the FEM response curves
tip displacement(k) and trajectory length(k) (the path length the tip travels,
the paper's measure). As ``k = c * beta * V`` with the laminate's plate
curvature per volt ``c``, fitting beta is then a one-parameter least-squares
problem on those curves (no more FEM solves). The strip is wide compared with
its curvature, so the FEM bends it cylindrically by itself; the analytic fit
(``parmslab.actuator.fit_strip_sweep``, circular arc with the cylindrical
curvature) is reported alongside.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from ..actuator import FitResult, StripSweep, fit_strip_sweep, load_strip_sweep, r2_score
from ..laminate import Laminate
from .mesh import strip_mesh
from .shell import ShellModel
from .solver import NewtonOptions, continuation

Array = NDArray[np.float64]


@dataclass
class StripResponse:
    """FEM response of a clamped strip to its natural curvature.

    Attributes: curvature (k,) 1/mm (isotropic natural curvature), tip (k, 2) (x, z) mm,
    tip_displacement (k,) mm, trajectory_length (k,) mm.
    """

    curvature: Array
    tip: Array
    tip_displacement: Array
    trajectory_length: Array


def strip_response(length: float, width: float, kappa_max: float, laminate: Laminate = Laminate(),
                   h: float | None = None, max_step: float = 0.02) -> StripResponse:
    """Ramp the isotropic natural curvature of a clamped strip to ``kappa_max`` (1/mm), recording the tip."""
    if not (np.isfinite(kappa_max) and kappa_max > 0):
        raise ValueError(f"kappa_max must be finite and > 0 1/mm, got {kappa_max!r}")
    h = h or min(0.5, width / 5, length / 20)
    mesh = strip_mesh(length, width, h)
    model = ShellModel(mesh, laminate.membrane_stiffness, laminate.bending_stiffness, laminate.nu_eff)
    b0 = np.tile([kappa_max, kappa_max, 0.0], (mesh.n_tris, 1))
    b0[mesh.centroid[:, 0] < 0] = 0.0
    tipn = np.nonzero(np.abs(mesh.nodes[:, 0] - length) < 1e-9)[0]
    rec = [(0.0, float(length), 0.0)]

    def cb(lam, x):
        p = x[tipn].mean(axis=0)
        rec.append((lam * kappa_max, float(p[0]), float(p[2])))

    continuation(model, b0, None, NewtonOptions(first_step=max_step / 2, max_step=max_step), callback=cb)
    r = np.asarray(rec)
    tip = r[:, 1:]
    td = np.hypot(tip[:, 0] - length, tip[:, 1])
    tl = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(tip[:, 0]), np.diff(tip[:, 1])))])
    return StripResponse(r[:, 0], tip, td, tl)


@dataclass
class CalibrationResult:
    """Fitted beta (1/V) with R^2 and RMSE (mm), the analytic fit for comparison and the curves."""

    beta: float
    r2: float
    rmse: float
    quantity: str
    voltage: Array
    measured: Array
    predicted: Array
    analytic: FitResult
    response: StripResponse


def calibrate_beta(measurements: StripSweep | None = None, quantity: str = "trajectory_length",
                   laminate: Laminate = Laminate(), h: float | None = None) -> CalibrationResult:
    """Least-squares fit of beta to a strip voltage sweep with FEM strips.

    Parameters
    ----------
    measurements : StripSweep, optional
        Default ``parmslab.actuator.load_strip_sweep()`` (data/strip/voltage_sweep.csv).
    quantity : {"trajectory_length", "tip_displacement"}
        Fitted measure (the paper: trajectory length).
    laminate : Laminate
    h : float, optional
        Strip element size, mm.

    Returns
    -------
    CalibrationResult
    """
    if quantity not in ("trajectory_length", "tip_displacement"):
        raise ValueError(f"quantity must be 'trajectory_length' or 'tip_displacement', got {quantity!r}")
    sweep = measurements if measurements is not None else load_strip_sweep()
    analytic = fit_strip_sweep(sweep, quantity)
    V = np.asarray(sweep.voltage, float)
    y = np.asarray(getattr(sweep, quantity), float)
    c = laminate.curvature_per_volt(1.0, mode="plate")
    kmax = 2.0 * float(analytic.params) * float(np.max(np.abs(V))) * c * 1.3
    resp = strip_response(sweep.length, sweep.width, kmax, laminate, h)
    curve = resp.trajectory_length if quantity == "trajectory_length" else resp.tip_displacement

    def model(beta: float) -> Array:
        return np.interp(np.abs(beta * V * c), resp.curvature, curve)

    b0 = float(analytic.params)
    sol = least_squares(lambda p: model(p[0]) - y, [b0], bounds=([1e-6], [kmax / (c * np.max(np.abs(V)))]))
    beta = float(sol.x[0])
    pred = model(beta)
    res = pred - y
    return CalibrationResult(beta=beta, r2=r2_score(y, pred), rmse=float(np.sqrt(np.mean(res**2))),
                             quantity=quantity, voltage=V, measured=y, predicted=pred, analytic=analytic,
                             response=resp)
