"""Calibration of the electrical expansion coefficient beta with FEM strips.

The strip of the voltage sweep (``parmslab.actuator.load_strip_sweep()``) is
solved once with the shell FEM: its isotropic natural curvature is ramped from
0 to a curvature beyond the largest one the fit can need, and the tip is
recorded at every converged load step, giving the FEM response curves
tip displacement(k) and trajectory length(k) (the path length the tip travels,
the paper's measure). As ``k = c * beta * V`` with the laminate's plate
curvature per volt ``c``, fitting beta is then a one-parameter least-squares
problem on those curves (no more FEM solves; a cubic spline through the
recorded load steps). The FEM strip finds its own mix of anticlastic
(plate-like: near the clamp and at small curvature) and cylindrical bending;
the analytic fit (``parmslab.actuator.fit_strip_sweep``, circular arc with the
cylindrical curvature everywhere) is reported alongside and underestimates
beta on FEM-like data (about -9 % on the shipped strip data, which the
simulated bench makes with a finer FEM strip, ``parmslab.strip_bench``).

The FEM beta lies between the analytic one and (1 + nu) times it (the strip's
effective curvature is between the plate and the cylindrical value), so the
curve is computed up to ``1.25 * (1 + nu)`` times the analytic estimate and
extended if the fit reaches its end.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import CubicSpline
from scipy.optimize import least_squares

from ..actuator import FitResult, Strip, StripSweep, fit_strip_sweep, load_strip_sweep, r2_score, read_csv
from ..laminate import DEFAULT_BETA, Laminate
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

    # every recorded step converged to the final tolerance (xtol_path = xtol): with the default
    # path tolerance (1e-4 mm) the soft large-rotation mode leaves ~0.01 mm of scatter on the tip
    opts = NewtonOptions(first_step=max_step / 2, max_step=max_step)
    opts.xtol_path = opts.xtol
    continuation(model, b0, None, opts, callback=cb)
    r = np.asarray(rec)
    keep = np.concatenate([[True], np.diff(r[:, 0]) > 1e-12 * kappa_max])
    r = r[keep]
    tip = r[:, 1:]
    td = np.hypot(tip[:, 0] - length, tip[:, 1])
    # trajectory: arc length of the cubic spline through the tip positions (not chords)
    tl = StripTable(r[:, 0], tip[:, 0], tip[:, 1], float(length), float(width), float(h)).trajectory_length(r[:, 0])
    return StripResponse(r[:, 0], tip, td, tl)


@dataclass(frozen=True, eq=False)
class StripTable:
    """FEM response of a clamped strip to its isotropic natural curvature.

    Attributes
    ----------
    curvature : (n,) natural (plate) curvature at the FEM load steps, 1/mm, from 0.
    x, z : (n,) tip mid-line position, mm (flat tip at x = length, z = 0).
    length, width, h : strip free length and width, element size, mm.
    interp_error : float
        Max tip-position error (mm) of the cubic spline through *every other*
        FEM point, measured at the left-out points (an upper bound: the spline
        through all points has about 1/16 of it, cubic convergence h^4).
    seconds : float
        Wall time of the FEM continuation.

    Examples
    --------
    >>> t = StripTable(np.array([0.0, 0.01, 0.02, 0.03]), np.array([20.0, 19.87, 19.47, 18.82]),
    ...                np.array([0.0, 1.99, 3.95, 5.83]), 20.0, 5.0, 0.5)
    >>> round(float(t.tip(0.0)[0]), 3), round(float(t.tip(-0.01)[1]), 3)
    (20.0, -1.99)
    """

    curvature: Array
    x: Array
    z: Array
    length: float
    width: float
    h: float
    interp_error: float = float("nan")
    seconds: float = 0.0
    _sx: CubicSpline = field(init=False, repr=False)
    _sz: CubicSpline = field(init=False, repr=False)
    _grid: Array = field(init=False, repr=False)
    _traj: Array = field(init=False, repr=False)

    def __post_init__(self) -> None:
        k = np.asarray(self.curvature, float)
        if k.ndim != 1 or k.size < 4 or k[0] != 0.0 or np.any(np.diff(k) <= 0):
            raise ValueError("StripTable.curvature must be increasing from 0 with >= 4 points")
        object.__setattr__(self, "_sx", CubicSpline(k, self.x))
        object.__setattr__(self, "_sz", CubicSpline(k, self.z))
        # trajectory length: arc length of the spline tip path on a fine grid
        g = np.linspace(0.0, float(k[-1]), 8001)
        seg = np.hypot(np.diff(self._sx(g)), np.diff(self._sz(g)))
        object.__setattr__(self, "_grid", g)
        object.__setattr__(self, "_traj", np.concatenate([[0.0], np.cumsum(seg)]))

    @property
    def kappa_max(self) -> float:
        """Largest |natural curvature| covered, 1/mm."""
        return float(self.curvature[-1])

    def _k(self, kappa) -> Array:
        k = np.asarray(kappa, dtype=float)
        if not np.all(np.isfinite(k)):
            raise ValueError("natural curvature must be finite (1/mm)")
        if k.size and float(np.max(np.abs(k))) > self.kappa_max * (1 + 1e-12):
            raise ValueError(f"natural curvature must be in [-{self.kappa_max:.4g}, {self.kappa_max:.4g}] 1/mm "
                             f"(the FEM table's range), got {float(np.max(np.abs(k))):.4g}")
        return k

    def tip(self, kappa) -> tuple[Array, Array]:
        """Tip (x, z), mm, at natural curvature(s) ``kappa`` (1/mm); negative kappa mirrors z."""
        k = self._k(kappa)
        a = np.abs(k)
        return self._sx(a), np.sign(k) * self._sz(a)

    def trajectory_length(self, kappa) -> Array:
        """Path length (mm) the tip travels while the natural curvature grows from 0 to |kappa|."""
        return np.interp(np.abs(self._k(kappa)), self._grid, self._traj)

    def to_csv(self, path: str | Path, meta: dict[str, str] | None = None) -> None:
        """Write the FEM points (10 significant digits) with ``# key: value`` metadata."""
        x, z = self.x, self.z
        td = np.hypot(x - self.length, z)
        tl = self.trajectory_length(self.curvature)
        lines = [f"# {k}: {v}" for k, v in (meta or {}).items()]
        lines += [f"# strip_length_mm: {self.length:g}", f"# strip_width_mm: {self.width:g}",
                  f"# element_size_mm: {self.h:g}", f"# interp_error_mm: {self.interp_error:.3g}",
                  "natural_curvature [1/mm],tip_x [mm],tip_z [mm],tip_displacement [mm],trajectory_length [mm]"]
        lines += [",".join(f"{v:.10g}" for v in row) for row in zip(self.curvature, x, z, td, tl)]
        Path(path).write_text("\n".join(lines) + "\n")

    @classmethod
    def from_response(cls, response: "StripResponse", length: float, width: float, h: float) -> "StripTable":
        """Table of a :class:`StripResponse` (e.g. ``CalibrationResult.response``)."""
        k, x, z = response.curvature, response.tip[:, 0], response.tip[:, 1]
        return cls(k, x, z, float(length), float(width), float(h), _leave_out_error(k, x, z))

    @classmethod
    def from_csv(cls, path: str | Path) -> "StripTable":
        """Read a table written by :meth:`to_csv`."""
        d, meta = read_csv(path, {"natural_curvature": "1/mm", "tip_x": "mm", "tip_z": "mm"})
        try:
            return cls(d["natural_curvature"], d["tip_x"], d["tip_z"], float(meta["strip_length_mm"]),
                       float(meta["strip_width_mm"]), float(meta["element_size_mm"]),
                       float(meta.get("interp_error_mm", "nan")))
        except KeyError as e:
            raise ValueError(f"{path}: missing metadata line '# {e.args[0]}: ...'") from None


def _leave_out_error(k: Array, x: Array, z: Array) -> float:
    """Max tip error (mm) of a cubic spline through the even points, at the odd points."""
    ev = np.arange(0, len(k), 2)
    if ev[-1] != len(k) - 1:
        ev = np.append(ev, len(k) - 1)
    od = np.setdiff1d(np.arange(len(k)), ev)
    ex = CubicSpline(k[ev], x[ev])(k[od]) - x[od]
    ez = CubicSpline(k[ev], z[ev])(k[od]) - z[od]
    return float(np.max(np.hypot(ex, ez)))


@functools.lru_cache(maxsize=8)
def fem_strip_table(length: float = 20.0, width: float = 5.0, kappa_max: float | None = None,
                    laminate: Laminate = Laminate(), h: float = 0.5, max_step: float = 0.02) -> StripTable:
    """Solve the clamped FEM strip once, ramping its isotropic natural curvature from 0.

    Parameters
    ----------
    length, width : float
        Free length and width, mm.
    kappa_max : float, optional
        Largest natural curvature, 1/mm (default: 1.05 V at the default beta).
    laminate : Laminate
    h : float
        Element size, mm.
    max_step : float
        Largest continuation step, fraction of ``kappa_max`` (the tip is recorded at every step).

    Returns
    -------
    StripTable (cached per arguments: once per strip geometry).
    """
    if kappa_max is None:
        kappa_max = laminate.curvature_per_volt(DEFAULT_BETA, "plate") * 1.05
    if not (0 < max_step <= 0.1):
        raise ValueError(f"max_step must be in (0, 0.1], got {max_step!r}")
    t0 = time.perf_counter()
    r = strip_response(length, width, kappa_max, laminate, h=h, max_step=max_step)
    t = StripTable.from_response(r, length, width, h)
    object.__setattr__(t, "seconds", time.perf_counter() - t0)
    return t


@dataclass(frozen=True, eq=False)
class FEMStrip(Strip):
    """A :class:`~parmslab.actuator.Strip` whose tip follows a FEM :class:`StripTable`.

    ``curvature(u, beta)`` is the laminate's isotropic (plate) natural curvature;
    ``tip``, ``tip_displacement`` and ``trajectory_length`` interpolate the FEM
    table, so :func:`parmslab.actuator.simulate` and ``fit_actuator`` can use it
    in place of the circular arc.
    """

    table: StripTable | None = None
    mode: str = "plate"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.table is None:
            object.__setattr__(self, "table", fem_strip_table(self.length, self.width, laminate=self.laminate))
        if abs(self.table.length - self.length) > 1e-9 or abs(self.table.width - self.width) > 1e-9:
            raise ValueError(f"FEMStrip: table is for a {self.table.length:g} x {self.table.width:g} mm strip, "
                             f"not {self.length:g} x {self.width:g} mm")

    def tip(self, kappa) -> tuple[Array, Array]:
        return self.table.tip(kappa)

    def trajectory_length(self, kappa) -> Array:
        return self.table.trajectory_length(kappa)


#: Observed convergence order of the calibrated beta in the element size (h = 1, 0.5, 0.25 mm
#: on the 20 x 5 mm strip: beta - beta_fine = -3.37 %, -0.39 % of beta, i.e. about h^3).
MESH_ORDER: float = 3.0


@dataclass
class CalibrationResult:
    """Fitted beta (1/V) with its uncertainty, R^2 and RMSE (mm), the analytic fit and the curves.

    Attributes
    ----------
    beta : float
        Least-squares beta at element size ``h``, 1/V.
    stderr : float
        Stated uncertainty of beta, 1/V: ``hypot(stderr_fit, mesh_error)``.
    stderr_fit : float
        Statistical standard error from the residuals and the Jacobian, 1/V.
    mesh_error : float
        Discretisation error estimate, 1/V: ``(beta(h) - beta(2h)) / (2**MESH_ORDER - 1)``
        (nan when the mesh check is off); ``beta + mesh_error`` is the extrapolated value.
    r2, rmse : goodness of fit (rmse in mm).
    quantity, voltage, measured, predicted : the fitted data and the model at ``beta``.
    analytic : FitResult of the circular-arc model (``actuator.fit_strip_sweep``).
    response : StripResponse of the FEM strip at ``h``.
    h, length, width : mm.
    """

    beta: float
    stderr: float
    stderr_fit: float
    mesh_error: float
    r2: float
    rmse: float
    quantity: str
    voltage: Array
    measured: Array
    predicted: Array
    analytic: FitResult
    response: StripResponse
    h: float = float("nan")
    length: float = 20.0
    width: float = 5.0

    def strip(self, clamp: float = 5.0, laminate: Laminate = Laminate()) -> "FEMStrip":
        """The calibrated FEM strip (its tip response), for ``actuator.simulate`` / ``fit_actuator``."""
        tab = StripTable.from_response(self.response, self.length, self.width, self.h)
        return FEMStrip(length=self.length, width=self.width, clamp=clamp, laminate=laminate, table=tab)


def _fit_on_response(resp: StripResponse, quantity: str, V: Array, y: Array, c: float, b0: float,
                     length: float, width: float):
    tab = StripTable(resp.curvature, resp.tip[:, 0], resp.tip[:, 1], length, width, 1.0)

    def model(beta: float) -> Array:
        k = np.abs(beta * V * c)
        if quantity == "trajectory_length":
            return tab.trajectory_length(k)
        x, z = tab.tip(k)
        return np.hypot(x - length, z)

    bmax = float(resp.curvature[-1]) / (c * float(np.max(np.abs(V))))
    sol = least_squares(lambda p: model(p[0]) - y, [min(b0, 0.9 * bmax)], bounds=([1e-6], [bmax]), x_scale=[b0])
    beta = float(sol.x[0])
    return beta, bmax, model, sol


def calibrate_beta(measurements: StripSweep | None = None, quantity: str = "trajectory_length",
                   laminate: Laminate = Laminate(), h: float | None = None,
                   max_step: float = 0.02, mesh_check: bool = True) -> CalibrationResult:
    """Least-squares fit of beta to a strip voltage sweep with FEM strips.

    Parameters
    ----------
    measurements : StripSweep, optional
        Default ``parmslab.actuator.load_strip_sweep()`` (data/strip/voltage_sweep.csv).
    quantity : {"trajectory_length", "tip_displacement"}
        Fitted measure (the paper: trajectory length).
    laminate : Laminate
    h : float, optional
        Strip element size, mm (default min(0.5, width / 5, length / 20)).
    max_step : float
        Largest continuation step of the FEM response, fraction of its curvature range, in (0, 0.1].
    mesh_check : bool
        Also fit on a mesh of size 2h (a quarter of the cost) to estimate the discretisation error.

    Returns
    -------
    CalibrationResult
    """
    if quantity not in ("trajectory_length", "tip_displacement"):
        raise ValueError(f"quantity must be 'trajectory_length' or 'tip_displacement', got {quantity!r}")
    if not (0 < max_step <= 0.1):
        raise ValueError(f"max_step must be in (0, 0.1], got {max_step!r}")
    sweep = measurements if measurements is not None else load_strip_sweep()
    V = np.asarray(sweep.voltage, float)
    y = np.asarray(getattr(sweep, quantity), float)
    if V.size < 2 or not np.all(np.isfinite(y)) or not np.all(np.isfinite(V)) or np.max(np.abs(V)) == 0:
        raise ValueError(f"measurements must hold >= 2 finite, non-zero voltages (V) and finite {quantity} (mm)")
    analytic = fit_strip_sweep(sweep, quantity)
    h = float(h) if h is not None else min(0.5, sweep.width / 5, sweep.length / 20)
    vmax = float(np.max(np.abs(V)))
    c = laminate.curvature_per_volt(1.0, mode="plate")
    c_cyl = laminate.curvature_per_volt(1.0, mode="cylindrical")
    b0 = float(analytic.params)
    kmax = 1.25 * b0 * vmax * c_cyl
    for _ in range(3):
        resp = strip_response(sweep.length, sweep.width, kmax, laminate, h, max_step=max_step)
        beta, bmax, model, sol = _fit_on_response(resp, quantity, V, y, c, b0, sweep.length, sweep.width)
        if beta < 0.98 * bmax:
            break
        kmax *= 1.6      # the fit reached the end of the curve: extend it
    else:
        raise ValueError(f"calibrate_beta: no beta below {bmax:.4g} 1/V fits the {quantity} data")
    pred = model(beta)
    res = pred - y
    J = sol.jac
    dof = max(1, len(y) - 1)
    stderr_fit = float(np.sqrt(float(res @ res) / dof / max(float(J[:, 0] @ J[:, 0]), 1e-300)))
    mesh_error = float("nan")
    if mesh_check:
        h2 = 2 * h
        if h2 <= min(sweep.length, sweep.width) / 2:
            r2h = strip_response(sweep.length, sweep.width, kmax * 1.3, laminate, h2, max_step=max_step)
            b2h = _fit_on_response(r2h, quantity, V, y, c, beta, sweep.length, sweep.width)[0]
            mesh_error = (beta - b2h) / (2.0**MESH_ORDER - 1)
    stderr = float(np.hypot(stderr_fit, mesh_error)) if np.isfinite(mesh_error) else stderr_fit
    return CalibrationResult(beta=beta, stderr=stderr, stderr_fit=stderr_fit, mesh_error=mesh_error,
                             r2=r2_score(y, pred), rmse=float(np.sqrt(np.mean(res**2))),
                             quantity=quantity, voltage=V, measured=y, predicted=pred, analytic=analytic,
                             response=resp, h=h, length=float(sweep.length), width=float(sweep.width))
