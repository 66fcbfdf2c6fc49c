"""The virtual PARMS device: the default device everywhere until a board is flashed.

Inside, a frame goes through the physics in stages, each injectable:

1. **electrical**: the crossbar circuit (:class:`parmslab.circuit.Crossbar`, with
   sneak paths through floating lines, electrode resistance and lateral ionic
   leakage) gives the actuation voltage of every pixel after each step; while
   lines float the pixels hold their charge and relax through leakage. If the
   circuit module cannot be imported, :class:`IdealPixels` (independent pixels,
   the actuator's equivalent circuit) stands in.
2. **unit**: a seeded set of non-idealities (:class:`Unit`): per-pixel gain (a
   spread of the expansion coefficient beta, which in the thermal analogy is a
   per-pixel voltage gain), a slight pre-curvature (an equivalent voltage offset)
   and a spread of relaxation (leakage resistance). ``unit=None`` is ideal.
3. **shape**: ``shape(V_eff, geometry, previous) -> ShapeResult``; default the
   FEM (:func:`parmslab.fem.solve_sheet`, carrying the mechanical state from
   frame to frame, because the sheet is multistable) and :class:`PlateShape`
   (a fast linear plate with eigen-curvature) when the FEM is not importable or
   ``shape="plate"``; any callable (e.g. the trained forward model) fits.
4. **camera**: :class:`parmslab.camera.DepthCamera` when importable, else a
   simple noisy sampler of the surface.

Time scaling: ``timescale=100`` runs a 36 s frame in 0.36 s of wall time; the
physics always integrates the full (virtual) durations.

The same device speaks the firmware's protocol through the pyserial URL handler
``parmssim://`` (:mod:`parmslab.device.protocol_parmssim`), so
``SerialDevice(dev.url)`` drives it like a board.
"""

from __future__ import annotations

import math
import threading
import time
import weakref
from dataclasses import dataclass
from typing import Any, Callable, Optional, Union

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import RegularGridInterpolator
from scipy.linalg import expm

from ..actuator import V_MAX, V_MIN, ActuatorParams
from ..geometry import ArrayGeometry
from ..laminate import DEFAULT_BETA, Laminate
from ..scan import Schedule, Step
from .protocol import DeviceError, WireStep, frame_steps, schedule_wire_steps, volts_to_mv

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
    >>> cp.step(Step(rows=(0.0,) + (None,) * 5, cols=(0.8,) + (None,) * 5, dwell=3.0), 3.0)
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

    def __call__(self, V: Array, geometry: ArrayGeometry, previous: Any = None) -> ShapeResult:
        kw = dict(self.kwargs)
        if previous is not None:
            kw["initial"] = previous
        sol = self._solve(np.asarray(V, dtype=float), geometry=geometry, **kw)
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


# ----------------------------------------------------------------- device
@dataclass
class DeviceState:
    """What the virtual device holds now.

    Attributes
    ----------
    t : float
        Virtual time since creation, s.
    pixel : (rows, cols) array
        Actuation voltage of every pixel, V (what the circuit stage reports).
    effective : (rows, cols) array
        Voltage field the shape stage sees (unit gain and offset applied), V.
    relays : int
        Relay mask now (0: every line floats).
    steps : int
        Steps executed since creation.

    Examples
    --------
    >>> VirtualDevice(unit=None, physics=False).state.relays
    0
    """

    t: float
    pixel: Array
    effective: Array
    relays: int
    steps: int


_REGISTRY: "weakref.WeakValueDictionary[str, VirtualDevice]" = weakref.WeakValueDictionary()
_NEXT_ID = [0]


class VirtualDevice:
    """A simulated PARMS: crossbar -> actuators -> sheet shape -> depth camera.

    Parameters
    ----------
    geometry : ArrayGeometry
        The device (default the paper's 6 x 6).
    unit : int or None
        Seed of the non-idealities (:class:`Unit`); None = ideal device.
    timescale : float
        Virtual seconds per wall second (default 100: a 36 s PS frame takes 0.36 s;
        1 emulates the rig in real time; ``inf`` runs without waiting). The physics
        always integrates the full virtual durations.
    electrical : {"auto", "crossbar", "ideal"} or object
        Circuit stage: the real crossbar (``"auto"`` falls back to :class:`IdealPixels`
        if the circuit module is missing) or an object with ``step(step, duration)``
        and ``pixel``.
    shape : {"auto", "fem", "plate", "mlp"} or callable
        Shape stage ``shape(V_eff, geometry, previous) -> ShapeResult``: the FEM
        (``"auto"`` when importable and ``PARMSLAB_FAST`` is not set; slow: about
        20-60 s per new shape on 2 cores),
        the fast linear :class:`PlateShape`, or the trained forward model
        (:class:`ForwardModelShape`, ``data/models/forward.pt``).
    camera : {"auto", "simple"} or callable
        Camera stage ``camera(shape_result, geometry, rng) -> (N, 3)`` cloud, mm.
    blockers : bool
        Polymer blockers in the gaps (crossbar stage).
    seed : int
        Seed of the camera noise.
    physics : bool
        False skips the electrical stage (protocol-only tests).

    Examples
    --------
    >>> dev = VirtualDevice(unit=1, timescale=float("inf"), electrical="ideal", shape="plate")
    >>> r = dev.apply(np.full((6, 6), 0.5), dwell=3.0)
    >>> r.steps, bool(dev.state.pixel.min() > 0.3)
    (12, True)
    >>> dev.measure_grid(20).shape
    (20, 20)
    """

    def __init__(self, geometry: Optional[ArrayGeometry] = None, unit: Optional[int] = 0,
                 timescale: float = 100.0, electrical: Union[str, Any] = "auto",
                 shape: Union[str, ShapeModel] = "auto", camera: Union[str, Callable] = "auto",
                 blockers: bool = True, seed: int = 0, physics: bool = True) -> None:
        self.geometry = geometry or ArrayGeometry()
        if not isinstance(self.geometry, ArrayGeometry):
            raise TypeError(f"geometry must be an ArrayGeometry, got {type(geometry).__name__}")
        if not (isinstance(timescale, (int, float)) and timescale > 0):
            raise ValueError(f"timescale must be > 0 (virtual s per wall s; inf allowed), got {timescale!r}")
        if unit is not None and not isinstance(unit, (int, np.integer)):
            raise TypeError(f"unit must be an int seed or None (ideal), got {unit!r}")
        self.timescale = float(timescale)
        shp = self.geometry.shape
        self.unit = Unit.ideal(shp) if unit is None else Unit.from_seed(int(unit), shp)
        self.physics = bool(physics)
        self.blockers = blockers
        self._electrical_spec = electrical
        self._electrical = self._make_electrical(electrical) if self.physics else None
        self._shape_spec = shape
        self._shape: Optional[ShapeModel] = None if isinstance(shape, str) else shape
        if isinstance(shape, str) and shape not in ("auto", "fem", "plate", "mlp"):
            raise ValueError(f"shape must be 'auto', 'fem', 'plate', 'mlp' or a callable, got {shape!r}")
        if isinstance(camera, str) and camera not in ("auto", "simple"):
            raise ValueError(f"camera must be 'auto', 'simple' or a callable, got {camera!r}")
        self._camera_spec = camera
        self._camera: Optional[Callable] = None if isinstance(camera, str) else camera
        self._rng = np.random.default_rng(seed)
        self._lock = threading.RLock()
        self.t = 0.0
        self._t_synced = 0.0
        self._relays = 0
        self._steps = 0
        self._shape_result: Optional[ShapeResult] = None
        self._shape_for: Optional[Array] = None
        self.history: list[tuple[float, int]] = []
        _NEXT_ID[0] += 1
        self._id = f"dev{_NEXT_ID[0]}"
        _REGISTRY[self._id] = self

    # ------------------------------------------------------------- stages
    def _make_electrical(self, spec):
        if not isinstance(spec, str):
            return spec
        if spec not in ("auto", "crossbar", "ideal"):
            raise ValueError(f"electrical must be 'auto', 'crossbar', 'ideal' or an object, got {spec!r}")
        if spec in ("auto", "crossbar"):
            try:
                return CrossbarPixels(self.geometry, blockers=self.blockers, leak=self.unit.leak)
            except ImportError:
                if spec == "crossbar":
                    raise
        return IdealPixels(self.geometry, leak=self.unit.leak)

    @property
    def electrical(self):
        return self._electrical

    @property
    def shape_model(self) -> ShapeModel:
        if self._shape is None:
            spec = self._shape_spec
            if spec == "plate":
                self._shape = PlateShape()
            elif spec == "fem":
                self._shape = FEMShape()
            elif spec == "mlp":
                self._shape = ForwardModelShape()
            else:
                self._shape = default_shape()
        return self._shape

    @shape_model.setter
    def shape_model(self, model: ShapeModel) -> None:
        if not callable(model):
            raise TypeError("shape_model must be callable: (V_eff, geometry, previous) -> ShapeResult")
        self._shape = model
        self._shape_for = None

    @property
    def camera(self) -> Callable:
        if self._camera is None:
            if self._camera_spec == "auto":
                try:
                    self._camera = DepthCameraStage()
                except Exception:
                    self._camera = SimpleCamera()
            else:
                self._camera = SimpleCamera()
        return self._camera

    # ---------------------------------------------------------- time base
    @property
    def url(self) -> str:
        """pyserial URL of this very device (``SerialDevice(dev.url)``)."""
        ts = "inf" if math.isinf(self.timescale) else repr(self.timescale)
        return f"parmssim://{self._id}?timescale={ts}"

    @staticmethod
    def from_id(name: str) -> "VirtualDevice":
        try:
            return _REGISTRY[name]
        except KeyError:
            raise DeviceError(f"no virtual device named {name!r} (create it first, use dev.url)") from None

    def wall(self, seconds: float) -> float:
        """Wall time, s, of ``seconds`` of virtual time."""
        return 0.0 if math.isinf(self.timescale) else seconds / self.timescale

    def idle(self, seconds: float) -> None:
        """Let ``seconds`` (virtual) pass with every line floating (pixels hold and relax)."""
        with self._lock:
            self._advance(None, seconds)

    def _advance(self, step: Optional[Step], seconds: float) -> None:
        if seconds <= 0:
            return
        if self._electrical is not None:
            self._electrical.step(step, seconds)
        self.t += seconds

    # -------------------------------------------------- execution (wire level)
    def begin_step(self, wire: WireStep) -> None:
        with self._lock:
            self._relays = wire.relays
            self._steps += 1
            self.history.append((self.t, wire.relays))

    def end_step(self, wire: Optional[WireStep], seconds: float) -> None:
        """Account ``seconds`` (virtual) of ``wire`` driven (or floating when None)."""
        with self._lock:
            step = wire.to_step() if wire is not None else None
            self._advance(step, seconds)

    def float_all(self) -> None:
        """Every line floats (recorded in ``history`` when it changes anything)."""
        with self._lock:
            self._relays = 0
            if self.history and self.history[-1][1] != 0:
                self.history.append((self.t, 0))

    # -------------------------------------------------------- Python API
    def run_wire(self, wires: list[WireStep], progress=None, steps_for_progress=None) -> "RunSummary":
        n = len(wires)
        t0 = time.monotonic()
        for k, w in enumerate(wires, 1):
            t_step = time.monotonic()
            self.begin_step(w)
            if progress is not None:
                progress(k, n, steps_for_progress[k - 1] if steps_for_progress else w.to_step())
            dur = w.dwell_ms / 1000.0
            self.end_step(w, dur)
            rest = self.wall(dur) - (time.monotonic() - t_step)    # the physics ran inside the dwell
            if rest > 0:
                time.sleep(rest)
        self.float_all()
        return RunSummary(n, time.monotonic() - t0, self.t)

    def apply(self, V_or_schedule: Union[Schedule, Array], progress=None, dwell: float = 3.0,
              repeat: int = 1) -> "RunSummary":
        """Apply pixel voltages (V, as ``repeat`` progressive-scan frames of row time ``dwell`` s)
        or a schedule.

        ``progress(k, n, step)`` is called as each step starts. Voltages outside
        [-1, 1] V are refused (ValueError), as the firmware would.
        """
        if isinstance(V_or_schedule, Schedule):
            if V_or_schedule.shape != self.geometry.shape:
                raise ValueError(f"schedule shape {V_or_schedule.shape} does not match the device "
                                 f"{self.geometry.shape}")
            wires = schedule_wire_steps(V_or_schedule, V_MIN, V_MAX)
            return self.run_wire(wires, progress, list(V_or_schedule.steps))
        V = self.geometry.check_voltages(V_or_schedule, V_MIN, V_MAX)
        if not (isinstance(dwell, (int, float)) and 0.001 <= dwell <= 3600):
            raise ValueError(f"dwell must be a row time in [0.001, 3600] s, got {dwell!r}")
        if not (isinstance(repeat, (int, np.integer)) and 1 <= repeat <= 100000):
            raise ValueError(f"repeat must be an int in 1..100000 frames, got {repeat!r}")
        wires = frame_steps(volts_to_mv(V), int(round(dwell * 1000))) * int(repeat)
        return self.run_wire(wires, progress)

    @property
    def state(self) -> DeviceState:
        """Pixel voltages, effective field, relays and time now."""
        with self._lock:
            px = self._electrical.pixel.copy() if self._electrical is not None else np.zeros(self.geometry.shape)
            return DeviceState(self.t, px, self.unit.effective(px), self._relays, self._steps)

    def shape(self) -> ShapeResult:
        """The sheet's shape now (solved lazily; continues from the previous shape).

        Raises DeviceError if the shape stage fails both from the previous shape and from flat.
        """
        with self._lock:
            Veff = self.state.effective
            if self._shape_result is None or self._shape_for is None or not np.allclose(Veff, self._shape_for,
                                                                                          atol=1e-4):
                prev = self._shape_result.state if self._shape_result is not None else None
                try:
                    res = self.shape_model(Veff, self.geometry, prev)
                except Exception as e:          # e.g. an FEM convergence failure on this path
                    if prev is None:
                        raise DeviceError(f"the shape stage {type(self.shape_model).__name__} failed: {e}") from e
                    try:
                        res = self.shape_model(Veff, self.geometry, None)
                    except Exception as e2:
                        raise DeviceError(f"the shape stage {type(self.shape_model).__name__} failed from the "
                                          f"previous shape ({e}) and from flat ({e2})") from e2
                self._shape_result = res
                self._shape_for = Veff.copy()
            return self._shape_result

    def measure(self) -> Array:
        """A point cloud of the sheet from the camera stage, (N, 3), mm."""
        return self.camera(self.shape(), self.geometry, self._rng)

    def measure_grid(self, n: int = 20, noise: float = 0.1) -> Array:
        """Heights z, mm, on ``geometry.sampling_grid(n)`` with ``noise`` mm of Gaussian noise."""
        X, Y = self.geometry.sampling_grid(n)
        return self.shape().z(X, Y) + noise * self._rng.standard_normal(X.shape)

    def reset(self) -> None:
        """Discharge every pixel and flatten the sheet."""
        with self._lock:
            self._electrical = self._make_electrical(self._electrical_spec) if self.physics else None
            self._shape_result = None
            self._shape_for = None
            self._relays = 0

    def __repr__(self) -> str:
        return (f"VirtualDevice({self.geometry.shape}, unit={self.unit.seed}, timescale={self.timescale}, "
                f"electrical={type(self._electrical).__name__})")


@dataclass
class RunSummary:
    """Steps run, wall seconds and the device's virtual time at the end, s.

    Examples
    --------
    >>> VirtualDevice(timescale=float("inf"), physics=False).apply(np.zeros((6, 6)), dwell=0.5).t
    6.0
    """

    steps: int
    seconds: float
    t: float


__all__ = ["VirtualDevice", "Unit", "IdealPixels", "CrossbarPixels", "PlateShape", "FEMShape", "ForwardModelShape",
           "ShapeResult",
           "SimpleCamera", "DepthCameraStage", "DeviceState", "RunSummary", "default_shape"]
