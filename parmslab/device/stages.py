"""Stages of the virtual device: unit non-idealities, electrical, shape and camera.

Each stage is an object the :class:`~parmslab.device.VirtualDevice` calls; any of
them can be replaced (e.g. the shape stage by the trained forward model).

* electrical: ``step(step, duration)`` and ``pixel`` (actuation voltages, V):
  :class:`CrossbarPixels` (the real crossbar) or :class:`IdealPixels`;
* shape: ``shape(V_eff, geometry, previous) -> ShapeResult``: :class:`FEMShape`,
  :class:`PlateShape`, :class:`ForwardModelShape`;
* camera: ``camera(shape_result, geometry, rng) -> (N, 3)`` cloud, mm:
  :class:`DepthCameraStage`, :class:`SimpleCamera`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Optional

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import RegularGridInterpolator
from scipy.linalg import expm

from ..actuator import ActuatorParams
from ..geometry import ArrayGeometry
from ..laminate import DEFAULT_BETA, Laminate
from ..scan import Schedule, Step

Array = NDArray[np.float64]


# ------------------------------------------------------------------- unit
@dataclass(frozen=True)
class Unit:
    """Seeded non-idealities of one (virtual) physical device.

    Parameters
    ----------
    gain : (rows, cols) array
        Per-pixel actuation gain (beta spread), dimensionless.
    offset : (rows, cols) array
        Equivalent voltage of the pre-curvature, V.
    leak : float
        Factor on the leakage resistance (< 1 relaxes faster).

    Examples
    --------
    >>> u = Unit.from_seed(3, (6, 6))
    >>> u.gain.shape, bool(abs(u.gain.mean() - 1) < 0.1)
    ((6, 6), True)
    >>> Unit.ideal((2, 2)).effective(np.ones((2, 2)))
    array([[1., 1.],
           [1., 1.]])
    """

    gain: Array
    offset: Array
    leak: float = 1.0
    seed: Optional[int] = None

    @classmethod
    def ideal(cls, shape: tuple[int, int]) -> "Unit":
        return cls(np.ones(shape), np.zeros(shape), 1.0, None)

    @classmethod
    def from_seed(cls, seed: int, shape: tuple[int, int], gain_sd: float = 0.08, offset_v: float = 0.03,
                  offset_sd: float = 0.01) -> "Unit":
        """Assumed spreads (no measured values in the paper): gain 8 % sd, pre-curvature
        equivalent to +0.03 V +- 0.01 V, leakage factor log-uniform in [0.6, 1.6]."""
        rng = np.random.default_rng(int(seed))
        gain = np.clip(1.0 + gain_sd * rng.standard_normal(shape), 0.7, 1.3)
        offset = offset_v + offset_sd * rng.standard_normal(shape)
        leak = float(10 ** rng.uniform(math.log10(0.6), math.log10(1.6)))
        return cls(gain, offset, leak, int(seed))

    def effective(self, u: Array) -> Array:
        """Voltage field that the shape stage sees: ``gain * u + offset``, V."""
        return self.gain * np.asarray(u) + self.offset


# ------------------------------------------------------------- electrical
class IdealPixels:
    """Independent pixels, each the actuator's equivalent circuit (no crosstalk).

    Stand-in for :class:`parmslab.circuit.Crossbar`: a pixel charges only when
    both of its lines are driven, through ``R_s`` toward ``col - row``; otherwise
    it floats (holds, leaks through ``R_p``). Exact per step (matrix exponential).

    Examples
    --------
    >>> px = IdealPixels(ArrayGeometry())
    >>> st = Step(rows=(0.0,) + (None,) * 5, cols=(0.8,) + (None,) * 5, dwell=3.0)
    >>> px.step(st, 3.0); bool(0.6 < px.pixel[0, 0] < 0.8), float(px.pixel[1, 1])
    (True, 0.0)
    """

    def __init__(self, geometry: ArrayGeometry, params: Optional[ActuatorParams] = None, leak: float = 1.0):
        self.geometry = geometry
        p = params or ActuatorParams()
        if leak != 1.0:
            from dataclasses import replace
            p = replace(p, r_p=p.r_p * leak)
        self.params = p
        self.circuit = p.circuit(geometry.pixel ** 2)
        shape = geometry.shape
        self.v1 = np.zeros(shape)
        self.v2 = np.zeros(shape)
        self.s = np.zeros(shape)
        self._cache: dict = {}

    def reset(self) -> None:
        """Discharge every pixel (the circuit's state back to zero)."""
        shape = self.geometry.shape
        self.v1 = np.zeros(shape)
        self.v2 = np.zeros(shape)
        self.s = np.zeros(shape)

    def _disc(self, driven: bool, dt: float):
        key = (driven, round(dt, 9))
        if key not in self._cache:
            A, b = self.circuit.state_matrices(driven)
            M = np.zeros((3, 3))
            M[:2, :2] = A * dt
            M[:2, 2] = b * dt
            E = expm(M)
            self._cache[key] = (E[:2, :2], E[:2, 2])
        return self._cache[key]

    def step(self, step: Optional[Step], duration: float) -> None:
        """Advance ``duration`` s with the lines of ``step`` (None: everything floats)."""
        if duration <= 0:
            return
        V = np.full(self.geometry.shape, np.nan)
        if step is not None:
            r = np.array([np.nan if v is None else v for v in step.rows])
            c = np.array([np.nan if v is None else v for v in step.cols])
            V = c[None, :] - r[:, None]
        driven = np.isfinite(V)
        n_sub = max(1, min(50, int(math.ceil(duration / 0.5))))
        dt = duration / n_sub
        p = self.params
        a_set = 1 - math.exp(-dt / p.tau_set)
        a_rec = 1 - math.exp(-dt / p.tau_recover)
        Pd, gd = self._disc(True, dt)
        Pf, _ = self._disc(False, dt)
        Vd = np.where(driven, V, 0.0)
        for _ in range(n_sub):
            x1 = np.where(driven, Pd[0, 0] * self.v1 + Pd[0, 1] * self.v2 + gd[0] * Vd,
                          Pf[0, 0] * self.v1 + Pf[0, 1] * self.v2)
            x2 = np.where(driven, Pd[1, 0] * self.v1 + Pd[1, 1] * self.v2 + gd[1] * Vd,
                          Pf[1, 0] * self.v1 + Pf[1, 1] * self.v2)
            self.v1, self.v2 = x1, x2
            target = p.rho * self.v1
            grow = (target * self.s >= 0) & (np.abs(target) > np.abs(self.s))
            self.s = np.where(grow, self.s + (target - self.s) * a_set, self.s - self.s * a_rec)

    @property
    def pixel(self) -> Array:
        """Actuation voltage of every pixel, V: ``(1 - rho) V_1 + s``."""
        return (1 - self.params.rho) * self.v1 + self.s


class CrossbarPixels:
    """The real crossbar (:class:`parmslab.circuit.Crossbar`) stepped one step at a time.

    The circuit's full state is carried from step to step (and across idle, floating
    intervals), so a run step by step equals the whole schedule simulated at once.

    Examples
    --------
    >>> cp = CrossbarPixels(ArrayGeometry())
    >>> off = cp.crossbar.level_offset(3.0)          # the charge-transfer overdrive, V
    >>> cp.step(Step(rows=(0.0,) + (None,) * 5, cols=(0.8 + off,) + (None,) * 5, dwell=3.0), 3.0)
    >>> bool(cp.pixel[0, 0] > 0.3)
    True
    """

    def __init__(self, geometry: ArrayGeometry, blockers: bool = True, leak: float = 1.0):
        from dataclasses import replace
        from ..circuit import Crossbar
        p = ActuatorParams()
        params = replace(p, r_p=p.r_p * leak) if leak != 1.0 else None
        self.crossbar = Crossbar(geometry, blockers=blockers, params=params)
        self.geometry = geometry
        self.state: Any = None
        self._pixel = np.zeros(geometry.shape)

    def reset(self) -> None:
        """Discharge every pixel: the circuit's state back to the crossbar's initial state
        (whatever electrical model the crossbar has; its parameters are kept)."""
        self.state = None
        self._pixel = np.zeros(self.geometry.shape)

    def step(self, step: Optional[Step], duration: float) -> None:
        if duration <= 0:
            return
        nr, nc = self.geometry.shape
        st = step if step is not None else Step(rows=(None,) * nr, cols=(None,) * nc, dwell=duration)
        st = Step(rows=st.rows, cols=st.cols, dwell=duration, label=st.label)
        tr = self.crossbar.simulate(Schedule([st], shape=(nr, nc), hardware="ideal"), v0=self.state)
        self.state = tr.state
        self._pixel = np.asarray(tr.final, dtype=float)

    @property
    def pixel(self) -> Array:
        return self._pixel


# ------------------------------------------------------------------ shape
@dataclass
class ShapeResult:
    """A sheet shape on a regular grid over the active area.

    Attributes
    ----------
    x, y : 1-D arrays, mm (grid axes); displacement : (ny, nx, 3), mm;
    state : anything the shape stage wants back as ``previous`` (e.g. the FEM solution).

    Examples
    --------
    >>> x = np.linspace(-27, 27, 3)
    >>> u = np.zeros((3, 3, 3)); u[..., 2] = 1.0
    >>> float(ShapeResult(x, x, u).z(np.array(5.0), np.array(-3.0)))
    1.0
    """

    x: Array
    y: Array
    displacement: Array
    state: Any = None

    def z(self, X: Array, Y: Array) -> Array:
        """Height, mm, at points (X, Y) (linear interpolation, clamped at the border)."""
        f = RegularGridInterpolator((self.y, self.x), self.displacement[..., 2], bounds_error=False, fill_value=None)
        Xc, Yc = np.broadcast_arrays(np.clip(X, self.x[0], self.x[-1]), np.clip(Y, self.y[0], self.y[-1]))
        return f(np.stack([Yc.ravel(), Xc.ravel()], axis=-1)).reshape(Xc.shape)

    def grid(self, geometry: ArrayGeometry, n: int = 20) -> Array:
        """Displacement (n, n, 3), mm, at ``geometry.sampling_grid(n)``."""
        X, Y = geometry.sampling_grid(n)
        out = np.zeros((n, n, 3))
        for k in range(3):
            f = RegularGridInterpolator((self.y, self.x), self.displacement[..., k], bounds_error=False,
                                        fill_value=None)
            out[..., k] = f(np.stack([Y, X], axis=-1))
        return out


ShapeModel = Callable[[Array, ArrayGeometry, Any], ShapeResult]


class PlateShape:
    """Fast linear plate with eigen-curvature (finite differences), free edges, pinned centre.

    Minimises the bending energy ``sum (k - k0)^T D (k - k0)`` of a Kirchhoff plate
    on an ``m x m`` node grid over the whole sample, with the natural (stress-free)
    isotropic curvature ``k0 = kappa_per_volt * V`` in each pixel and 0 in the gaps;
    the pin fixes the centre height and tilt. Exact for uniform ``k0`` (a paraboloid
    ``k0 r^2 / 2``); small deflections only (the FEM is the reference at large ones).

    Parameters
    ----------
    m : int
        Nodes per side (odd).
    kappa_per_volt : float, optional
        Natural curvature per volt, 1/mm/V (default from :class:`~parmslab.laminate.Laminate`).
    nu : float
        Poisson ratio.

    Examples
    --------
    >>> g = ArrayGeometry()
    >>> r = PlateShape(m=23)(np.full((6, 6), 0.5), g, None)
    >>> bool(r.z(np.array(20.0), np.array(0.0)) > 0)      # concave up for V > 0
    True
    """

    def __init__(self, m: int = 45, kappa_per_volt: Optional[float] = None, nu: float = 0.3) -> None:
        if not (isinstance(m, int) and m >= 7 and m % 2 == 1):
            raise ValueError(f"m must be an odd int >= 7 (nodes per side), got {m!r}")
        self.m = m
        self.nu = float(nu)
        self.kappa_per_volt = (Laminate().curvature_per_volt(DEFAULT_BETA, mode="plate")
                               if kappa_per_volt is None else float(kappa_per_volt))
        self._cache: dict = {}

    def _setup(self, g: ArrayGeometry):
        key = (g.shape, g.pixel, g.gap, g.margin)
        if key in self._cache:
            return self._cache[key]
        import scipy.sparse as sp
        from scipy.sparse.linalg import factorized
        hx, hy = g.half_extent
        m = self.m
        x = np.linspace(-hx, hx, m)
        y = np.linspace(-hy, hy, m)
        dx, dy = x[1] - x[0], y[1] - y[0]
        idx = np.arange(m * m).reshape(m, m)        # [iy, ix]
        n_in = (m - 2) ** 2
        k_in = np.arange(n_in)
        c_in = idx[1:-1, 1:-1].ravel()
        r3 = np.repeat(k_in, 3)
        w3 = np.tile([1.0, -2.0, 1.0], n_in)
        Dxx = sp.csr_matrix((w3 / dx ** 2, (r3, (c_in[:, None] + np.array([-1, 0, 1])).ravel())),
                            shape=(n_in, m * m))
        Dyy = sp.csr_matrix((w3 / dy ** 2, (r3, (c_in[:, None] + np.array([-m, 0, m])).ravel())),
                            shape=(n_in, m * m))
        n_c = (m - 1) ** 2
        c00 = idx[:-1, :-1].ravel()
        cols4 = np.stack([c00, c00 + m + 1, c00 + 1, c00 + m], axis=1).ravel()
        Dxy = sp.csr_matrix((np.tile([1.0, 1.0, -1.0, -1.0], n_c) / (dx * dy), (np.repeat(np.arange(n_c), 4), cols4)),
                            shape=(n_c, m * m))
        nu = self.nu
        K = (Dxx.T @ Dxx + Dyy.T @ Dyy + nu * (Dxx.T @ Dyy + Dyy.T @ Dxx)) + 2 * (1 - nu) * (Dxy.T @ Dxy)
        # pin: w(0) = 0 and no tilt (symmetric neighbours equal), as stiff penalties
        c = m // 2
        scale = float(K.diagonal().max()) * 1e3
        pen = [(idx[c, c], None), (idx[c, c + 1], idx[c, c - 1]), (idx[c + 1, c], idx[c - 1, c])]
        P = sp.lil_matrix((m * m, m * m))
        for a, b in pen:
            if b is None:
                P[a, a] += 1.0
            else:
                P[a, a] += 1.0
                P[b, b] += 1.0
                P[a, b] -= 1.0
                P[b, a] -= 1.0
        A = (K + scale * P.tocsr()).tocsc()
        solve = factorized(A)
        X, Y = np.meshgrid(x, y)
        pix = g.pixel_index(X[1:-1, 1:-1].ravel(), Y[1:-1, 1:-1].ravel())
        F = (1 + nu) * (Dxx + Dyy).T
        self._cache[key] = (x, y, solve, F, pix)
        return self._cache[key]

    def solve_curvature(self, g: ArrayGeometry, k0_inner: Array) -> ShapeResult:
        """Shape for a natural-curvature field at the interior nodes, 1/mm."""
        x, y, solve, F, _ = self._setup(g)
        w = solve(F @ k0_inner).reshape(self.m, self.m)
        u = np.zeros((self.m, self.m, 3))
        u[..., 2] = w
        return ShapeResult(x, y, u, None)

    def __call__(self, V: Array, geometry: ArrayGeometry, previous: Any = None) -> ShapeResult:
        x, y, solve, F, pix = self._setup(geometry)
        V = np.asarray(V, dtype=float)
        flat = V.ravel()
        k0 = np.where(pix >= 0, flat[np.clip(pix, 0, None)], 0.0) * self.kappa_per_volt
        return self.solve_curvature(geometry, k0)


class FEMShape:
    """The FEM (:func:`parmslab.fem.solve_sheet`) as a shape stage, continuing from the previous shape.

    Slow (tens of seconds per shape on 2 cores); the sheet is multistable, so the
    previous solution is passed as ``initial`` to follow the device's history.

    Examples
    --------
    >>> import inspect
    >>> inspect.signature(FEMShape).parameters["n"].default      # output grid, n x n over the active area
    33
    """

    def __init__(self, n: int = 33, **kwargs: Any) -> None:
        from ..fem import solve_sheet
        self._solve = solve_sheet
        self.n = n
        self.kwargs = kwargs

    @staticmethod
    def equivalent(V: Array, beta: float) -> tuple[Array, float]:
        """``(V / s, beta * s)`` with ``s = max(1, max |V|)``: the same natural curvature
        ``beta * V`` (the thermal analogy and the conduction solve are linear in V) with the
        field inside the FEM's [-1, 1] V window. The shape stage sees the unit's *effective*
        field (gain x pixel voltage + pre-curvature), an equivalent quantity that exceeds
        1 V for a pixel with gain > 1 at full drive; the pixel voltage itself never does."""
        V = np.asarray(V, dtype=float)
        if not np.all(np.isfinite(V)):
            raise ValueError("effective voltage field contains NaN or inf (V)")
        s = max(1.0, float(np.max(np.abs(V))) if V.size else 1.0)
        return V / s, float(beta) * s

    def __call__(self, V: Array, geometry: ArrayGeometry, previous: Any = None) -> ShapeResult:
        from ..laminate import DEFAULT_BETA
        kw = dict(self.kwargs)
        if previous is not None:
            kw["initial"] = previous
        Vs, kw["beta"] = self.equivalent(V, kw.get("beta", DEFAULT_BETA))
        sol = self._solve(Vs, geometry=geometry, **kw)
        hx, hy = geometry.active_size[0] / 2, geometry.active_size[1] / 2
        u = np.asarray(sol.grid(self.n))
        return ShapeResult(np.linspace(-hx, hx, self.n), np.linspace(-hy, hy, self.n), u, sol)


class ForwardModelShape:
    """A trained forward surrogate as the shape stage (fast; no mechanical history).

    Parameters
    ----------
    model : object or str
        Anything with ``predict(V_batch (B, rows, cols)) -> (B, n, n)`` heights, mm, on
        ``geometry.sampling_grid(n)`` (e.g. :class:`parmslab.models.ForwardMLP`), or a
        path for :func:`parmslab.models.load_model` (default ``data/models/forward.pt``).

    Examples
    --------
    >>> class Flat:
    ...     def predict(self, V): return np.zeros((len(V), 20, 20))
    >>> ForwardModelShape(Flat())(np.zeros((6, 6)), ArrayGeometry(), None).displacement.shape
    (20, 20, 3)
    """

    def __init__(self, model: Any = "data/models/forward.pt") -> None:
        if isinstance(model, str):
            from pathlib import Path
            from ..models import load_model
            p = Path(model)
            if not p.is_absolute():
                p = Path(__file__).resolve().parents[2] / p
            model = load_model(p)
        if not hasattr(model, "predict"):
            raise TypeError(f"model must have predict(V_batch), got {type(model).__name__}")
        self.model = model

    def __call__(self, V: Array, geometry: ArrayGeometry, previous: Any = None) -> ShapeResult:
        z = np.asarray(self.model.predict(np.asarray(V, dtype=float)[None]), dtype=float)[0]
        n = z.shape[0]
        X, Y = geometry.sampling_grid(n)
        u = np.zeros((n, n, 3))
        u[..., 2] = z
        return ShapeResult(X[0, :].copy(), Y[:, 0].copy(), u, None)


def default_shape() -> ShapeModel:
    """The FEM when it can be imported, else :class:`PlateShape`; under ``PARMSLAB_FAST=1``
    always the fast plate (the FEM takes tens of seconds per shape)."""
    from .. import FAST
    if FAST:
        return PlateShape()
    try:
        return FEMShape()
    except Exception:  # the FEM is optional for the virtual device
        return PlateShape()


# ----------------------------------------------------------------- camera
class SimpleCamera:
    """Noisy top-view sampling of the sheet: points every ``spacing`` mm, z noise ``sigma`` mm.

    Examples
    --------
    >>> r = PlateShape(m=11)(np.zeros((6, 6)), ArrayGeometry(), None)
    >>> SimpleCamera(spacing=6.0)(r, ArrayGeometry(), np.random.default_rng(0)).shape[1]
    3
    """

    def __init__(self, spacing: float = 1.0, sigma: float = 0.1) -> None:
        self.spacing = float(spacing)
        self.sigma = float(sigma)

    def __call__(self, shape: ShapeResult, geometry: ArrayGeometry, rng: np.random.Generator) -> Array:
        hx, hy = geometry.half_extent
        xs = np.arange(-hx, hx + 1e-9, self.spacing)
        ys = np.arange(-hy, hy + 1e-9, self.spacing)
        X, Y = np.meshgrid(xs, ys)
        Z = shape.z(X, Y) + self.sigma * rng.standard_normal(X.shape)
        return np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)


class DepthCameraStage:
    """The simulated depth camera (:class:`parmslab.camera.DepthCamera`), cloud in camera coordinates.

    Examples
    --------
    >>> cam = DepthCameraStage(width=64, height=48)
    >>> r = PlateShape(m=11)(np.zeros((6, 6)), ArrayGeometry(), None)
    >>> cam(r, ArrayGeometry(), np.random.default_rng(0)).shape[1]
    3
    """

    def __init__(self, **kwargs: Any) -> None:
        from ..camera import DepthCamera
        self.camera = DepthCamera(**kwargs)

    def __call__(self, shape: ShapeResult, geometry: ArrayGeometry, rng: np.random.Generator) -> Array:
        frame = self.camera.capture(shape.grid(geometry, 33), geometry, seed=rng)
        return np.asarray(frame.cloud if hasattr(frame, "cloud") else frame)


__all__ = ["Unit", "IdealPixels", "CrossbarPixels", "ShapeResult", "ShapeModel", "PlateShape", "FEMShape",
           "ForwardModelShape", "default_shape", "SimpleCamera", "DepthCameraStage"]
