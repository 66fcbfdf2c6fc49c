"""The interactive lab: voltage sliders, target sketching and actuation (ipywidgets).

* :class:`VoltagePanel`: ``rows x cols`` sliders laid out as the array (top row of
  the panel = highest row index, as the paper's plots with ``origin="lower"``),
  presets (zero, random with the neighbour limit, checkerboard, ridge, dome), the
  predicted surface redrawn on every slider event (forward model; FEM on request)
  as a 3-D view and a heat map; *Apply* sends a progressive-scan frame to the
  selected device with a progress bar through the scan steps, then shows the
  measured surface beside the prediction.
* :class:`TargetSketch`: paint heights on a grid of cells, or pick a shape
  (dome, saddle, ridge, wave, letters), or load an STL; *Solve* runs the inverse
  (MLP or optimisation) and previews the reachable surface and its error;
  *Actuate* sends the frame and overlays the measured cloud on the target; a
  sequence mode plays a list of targets as a dynamic morph (the device keeps its
  mechanical state from frame to frame).
* :class:`LabPanel`: both on one page, with a device selector, sharing one
  :class:`DeviceLink` (one device session, so the sheet's history carries over).

Every external component is injectable, with the real one as the default:

* ``predictor``: object with ``predict(V)`` or a callable, ``(rows, cols)`` V ->
  ``(n, n)`` z mm; default the shipped forward MLP ``data/models/forward.pt``
  (:func:`default_predictor`);
* ``fem``: callable ``V -> (n, n)`` z mm, default
  ``parmslab.fem.solve_sheet(V, geometry).grid(n)[..., 2]`` (seconds per call);
* ``inverse``: callable ``(target, method) ->`` voltages (an array, or an object
  with ``V`` and ``residual_rmse``), default :func:`parmslab.control.inverse`;
* ``device_factory``: callable ``url -> device`` with ``run(schedule,
  progress=...)`` (:class:`parmslab.device.SerialDevice` API), default
  :func:`default_device_factory` (``"virtual"`` = the virtual device);
* ``measure``: callable ``device -> cloud`` ((M, 3) mm or PLY path), default the
  device's own camera when it has one (:func:`default_measure`);
* ``shapes``: dict ``name -> callable(geometry, n) -> (n, n) z mm``, default the
  shapes of :mod:`parmslab.targets`.

Everything the widgets do is reachable from Python (``panel.set_pixel``,
``panel.preset``, ``panel.apply``, ``sketch.paint``, ``sketch.solve``,
``sketch.actuate``), which is how the tests drive them. Compute lives here and in
the modules it calls; drawing is in :mod:`parmslab.plot.widgets`.
"""

from __future__ import annotations

import hashlib
import html
import functools
import math
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .geometry import ArrayGeometry
from .plot.widgets import SurfaceView, heatmap_png, heatmap_rgb

__all__ = [
    "VoltagePanel", "TargetSketch", "LabPanel", "DeviceLink", "FrameResult", "InverseOutcome",
    "PlatePredictor", "lab_predictor",
    "PRESETS", "preset_voltages", "max_neighbour_step", "default_predictor", "default_fem",
    "default_inverse", "default_device_factory", "default_measure", "default_shapes", "default_sequence",
    "DEFAULT_URL", "MODELS_DIR",
]

Voltages = NDArray[np.float64]
Surface = NDArray[np.float64]

#: Voltage presets of :class:`VoltagePanel`.
PRESETS = ("zero", "random", "checkerboard", "ridge", "dome")
#: Default device: the virtual device, time-scaled so a 36 s frame runs in a fraction of a second.
DEFAULT_URL = "virtual"
#: Virtual-device URL behind ``"virtual"``.
#: Virtual seconds per wall second of the default virtual device (a 36 s frame in 0.09 s).
VIRTUAL_TIMESCALE = 400.0
#: Where the shipped models live (override with PARMSLAB_MODELS, as :mod:`parmslab.control` does).
MODELS_DIR = Path(__file__).resolve().parent.parent / "data" / "models"


def _models_dir() -> Path:
    return Path(os.environ.get("PARMSLAB_MODELS", MODELS_DIR))


# ============================================================== voltage presets
def _check_window(vmin: float, vmax: float) -> tuple[float, float]:
    try:
        lo, hi = float(vmin), float(vmax)
    except (TypeError, ValueError):
        raise TypeError(f"vmin, vmax must be numbers (V), got {vmin!r}, {vmax!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ValueError(f"the voltage window must be finite with vmin < vmax (V), got [{vmin!r}, {vmax!r}]")
    return lo, hi


def _check_limit(neighbour_limit: Optional[float]) -> Optional[float]:
    if neighbour_limit is None:
        return None
    try:
        L = float(neighbour_limit)
    except (TypeError, ValueError):
        raise TypeError(f"neighbour_limit must be a number (V) or None, got {neighbour_limit!r}") from None
    if not (math.isfinite(L) and L > 0):
        raise ValueError(f"neighbour_limit must be finite and > 0 V (or None), got {neighbour_limit!r}")
    return L


def max_neighbour_step(V: ArrayLike) -> float:
    """Largest ``|V_a - V_b|`` over edge-adjacent pixels, V (0 for a single pixel)."""
    a = np.asarray(V, dtype=float)
    if a.ndim != 2:
        raise ValueError(f"V must be a (rows, cols) array of volts, got shape {a.shape}")
    d = [0.0]
    if a.shape[1] > 1:
        d.append(float(np.abs(np.diff(a, axis=1)).max()))
    if a.shape[0] > 1:
        d.append(float(np.abs(np.diff(a, axis=0)).max()))
    return max(d)


def preset_voltages(name: str, geometry: Optional[ArrayGeometry] = None, *, amplitude: Optional[float] = None,
                    vmin: float = -1.0, vmax: float = 1.0, neighbour_limit: Optional[float] = 1.0,
                    step: float = 0.05, seed: Any = None) -> Voltages:
    """A preset voltage pattern inside the window and the neighbour limit.

    Parameters
    ----------
    name : {"zero", "random", "checkerboard", "ridge", "dome"}
        ``"random"``: pixels drawn uniformly in raster order from the values allowed
        by the window and by the left and lower neighbours (the paper's random
        training/forward-control voltages, "adjacent pixels differ by less than
        1 V"), quantised to ``step``; ``"checkerboard"``: alternating ``+a, -a``;
        ``"ridge"``: the middle column band at ``-a`` (folds down on both sides, a
        ridge along y); ``"dome"``: every pixel at ``-a`` (concave down both ways).
    geometry : ArrayGeometry
        The array (default the paper's 6 x 6).
    amplitude : float, optional
        Pattern amplitude ``a``, V (default the largest the window and the
        neighbour limit allow).
    vmin, vmax : float
        Actuator window, V.
    neighbour_limit : float or None
        Strict limit on ``|V_a - V_b|`` for edge-adjacent pixels, V (paper: 1 V).
    step : float
        Quantisation of the random values, V (paper: 0.05 V); 0 = continuous.
    seed : int or numpy.random.Generator, optional
        Randomness of ``"random"``.

    Returns
    -------
    ndarray
        ``(rows, cols)`` volts with ``vmin <= V <= vmax`` and every neighbour step
        ``< neighbour_limit``.
    """
    g = geometry or ArrayGeometry()
    lo, hi = _check_window(vmin, vmax)
    L = _check_limit(neighbour_limit)
    try:
        step = float(step)
    except (TypeError, ValueError):
        raise TypeError(f"step must be a number of volts >= 0, got {step!r}") from None
    if not (math.isfinite(step) and step >= 0):
        raise ValueError(f"step must be finite and >= 0 V, got {step!r}")
    if name not in PRESETS:
        raise ValueError(f"preset must be one of {PRESETS}, got {name!r}")
    # strictly inside the limit: one quantum (or 1 %) below it
    Ls = None if L is None else (L - step if step > 0 and L > step else 0.99 * L)
    big = max(abs(lo), abs(hi))
    if amplitude is None:
        a = big
    else:
        try:
            a = float(amplitude)
        except (TypeError, ValueError):
            raise TypeError(f"amplitude must be a number of volts, got {amplitude!r}") from None
        if not (math.isfinite(a) and a >= 0):
            raise ValueError(f"amplitude must be finite and >= 0 V, got {amplitude!r}")
    def q(v: float) -> float:             # a pattern level on the slider grid (never rounded up)
        return math.floor(v / step + 1e-9) * step if step > 0 else v

    rows, cols = g.shape
    if name == "zero":
        V = np.zeros(g.shape)
    elif name == "checkerboard":
        c = q(a if Ls is None else min(a, Ls / 2))
        i, j = np.indices(g.shape)
        V = np.where((i + j) % 2 == 0, c, -c)
    elif name == "ridge":
        c = q(a if Ls is None else min(a, Ls))
        V = np.zeros(g.shape)
        mid = [cols // 2] if cols % 2 else [cols // 2 - 1, cols // 2]
        V[:, mid] = -c
    elif name == "dome":
        V = np.full(g.shape, -q(a))
    else:
        V = _random_limited(g.shape, lo, hi, Ls, step, np.random.default_rng(seed), a)
    V = np.clip(V, lo, hi)                      # clipping never widens a neighbour step
    return V + 0.0


def _random_limited(shape, lo, hi, L, step, rng, a) -> Voltages:
    rows, cols = shape
    lo, hi = max(lo, -a), min(hi, a)
    V = np.zeros(shape)
    for i in range(rows):
        for j in range(cols):
            a0, b0 = lo, hi
            if L is not None:
                if j > 0:
                    a0, b0 = max(a0, V[i, j - 1] - L), min(b0, V[i, j - 1] + L)
                if i > 0:
                    a0, b0 = max(a0, V[i - 1, j] - L), min(b0, V[i - 1, j] + L)
            if step > 0:
                qa, qb = math.ceil(a0 / step - 1e-9), math.floor(b0 / step + 1e-9)
                if qa <= qb:
                    V[i, j] = step * int(rng.integers(qa, qb + 1))
                    continue
            V[i, j] = rng.uniform(a0, b0) if b0 > a0 else 0.5 * (a0 + b0)
    return V


# ============================================================ real components
def default_predictor(geometry: Optional[ArrayGeometry] = None, n: int = 20,
                      path: Optional[str | Path] = None):
    """The shipped forward MLP (``data/models/forward.pt``), checked against geometry and n."""
    from .models import load_model

    p = Path(path) if path is not None else _models_dir() / "forward.pt"
    if not p.is_file():
        raise FileNotFoundError(f"no forward model at {p}; train one with `python -m parmslab.models train` "
                                "or pass predictor=... to the panel")
    return load_model(p, geometry=geometry, n=n, device="cpu")


class PlatePredictor:
    """Stand-in forward model while no trained model is shipped: the virtual device's linear plate.

    :class:`parmslab.device.PlateShape` (a Kirchhoff plate with the laminate's natural
    curvature per volt in each pixel, free edges, pinned centre) is linear in ``V``, so
    its response is tabulated once (one solve per pixel) and ``predict`` is a matrix
    product. Small-deflection physics: it overestimates large heights, where the FEM and
    the MLP trained on it are the reference. :meth:`inverse` is the matching inverse
    (least squares under the window and the neighbour limit, SLSQP).

    Parameters
    ----------
    geometry : ArrayGeometry
        The array.
    n : int
        Grid points per side.
    m : int
        Plate nodes per side (odd).

    Examples
    --------
    >>> import numpy as np
    >>> p = PlatePredictor(m=15)
    >>> z = p.predict(np.full((6, 6), 0.5))
    >>> z.shape, bool(z[0, 0] > 0)
    ((20, 20), True)
    """

    def __init__(self, geometry: Optional[ArrayGeometry] = None, n: int = 20, m: int = 25) -> None:
        from .device import PlateShape
        g = self.geometry = geometry or ArrayGeometry()
        self.n = int(n)
        X, Y = g.sampling_grid(self.n)
        plate = PlateShape(m=m)
        self.base = plate(np.zeros(g.shape), g, None).z(X, Y).ravel()
        cols = []
        for k in range(g.n_pixels):
            e = np.zeros(g.n_pixels)
            e[k] = 1.0
            cols.append(plate(e.reshape(g.shape), g, None).z(X, Y).ravel() - self.base)
        self.A = np.column_stack(cols)

    def __repr__(self) -> str:
        r, c = self.geometry.shape
        return f"PlatePredictor(linear-plate stand-in for the forward MLP, {r} x {c}, n={self.n})"

    def predict(self, V: ArrayLike) -> Surface:
        """``(rows, cols)`` V -> ``(n, n)`` z, mm."""
        v = self.geometry.check_voltages(V)
        return (self.A @ v.ravel() + self.base).reshape(self.n, self.n)

    def inverse(self, target: Surface, method: str = "optimise", neighbour_limit: float = 1.0) -> Voltages:
        """Least-squares voltages for a target (mm) within [-1, 1] V and the strict neighbour limit."""
        from scipy.optimize import minimize
        from .control import neighbour_pairs

        t = np.asarray(target, dtype=float).ravel() - self.base
        g = self.geometry
        P = neighbour_pairs(g.shape)
        D = np.zeros((len(P), g.n_pixels))
        D[np.arange(len(P)), P[:, 0]], D[np.arange(len(P)), P[:, 1]] = 1.0, -1.0
        L = neighbour_limit - 1e-3
        H, c = self.A.T @ self.A, self.A.T @ t          # 0.5 |A v - t|^2 = 0.5 v'Hv - c'v + const
        scale = float(np.trace(H)) / len(H) or 1.0
        H, c = H / scale, c / scale
        r = minimize(lambda v: 0.5 * v @ H @ v - c @ v, np.zeros(g.n_pixels),
                     jac=lambda v: H @ v - c, method="SLSQP", bounds=[(-1.0, 1.0)] * g.n_pixels,
                     constraints=[{"type": "ineq", "fun": lambda v: np.concatenate([L - D @ v, L + D @ v]),
                                   "jac": lambda v: np.vstack([-D, D])}], options={"maxiter": 200})
        return np.clip(r.x, -1.0, 1.0).reshape(g.shape)


def lab_predictor(geometry: Optional[ArrayGeometry] = None, n: int = 20):
    """The panels' default forward model: the shipped MLP, or :class:`PlatePredictor` (with a warning)."""
    try:
        return default_predictor(geometry, n)
    except FileNotFoundError as e:
        import warnings
        warnings.warn(f"{e}; the lab uses the linear-plate stand-in (PlatePredictor) meanwhile", stacklevel=2)
        return PlatePredictor(geometry, n)


def default_fem(geometry: Optional[ArrayGeometry] = None, n: int = 20, **options: Any) -> Callable[[Voltages], Surface]:
    """FEM on request: ``V -> solve_sheet(V, geometry, **options).grid(n)[..., 2]``, z mm.

    Seconds to a minute per call at the default mesh (``options`` such as ``h``, the
    element size in mm, go to :func:`parmslab.fem.solve_sheet`).
    """
    g = geometry or ArrayGeometry()

    def fem(V: Voltages) -> Surface:
        from .fem import solve_sheet
        sol = solve_sheet(np.asarray(V, dtype=float), geometry=g, **options)
        grid = np.asarray(sol.grid(n), dtype=float)
        return grid[..., 2] if grid.ndim == 3 else grid
    return fem


def default_inverse(target: Surface, method: str = "optimise"):
    """:func:`parmslab.control.inverse` with its shipped models."""
    from .control import inverse
    return inverse(target, method=method)


def default_device_factory(url: str = DEFAULT_URL):
    """Open a device: ``"virtual"`` -> a :class:`parmslab.device.VirtualDevice`, else ``SerialDevice(url)``.

    Parameters
    ----------
    url : str
        ``"virtual"`` (unit 1, time scaled by ``VIRTUAL_TIMESCALE``; its shape stage
        is the FEM, or under ``PARMSLAB_FAST=1`` the device's fast linear plate), a
        virtual-device URL ``parmssim://?unit=..&timescale=..`` (through the firmware
        protocol), ``socket://127.0.0.1:PORT`` (the firmware on the simulated MCU)
        or a serial port such as ``/dev/ttyACM0``.
    """
    if not isinstance(url, str) or not url.strip():
        raise ValueError(f"device url must be a non-empty string ('virtual', parmssim://..., /dev/tty...), "
                         f"got {url!r}")
    url = url.strip()
    from . import FAST
    from . import device as _dev
    if url == "virtual":
        return _dev.VirtualDevice(unit=1, timescale=VIRTUAL_TIMESCALE, shape="plate" if FAST else "auto")
    return _dev.SerialDevice(url)


def default_measure(device) -> Optional[Any]:
    """The device's own measurement (its camera), or None when it has none.

    A :class:`~parmslab.device.VirtualDevice` measures with its simulated depth
    camera (also when reached through ``SerialDevice("parmssim://...")``); a real
    board has no camera of its own (pass ``measure=`` with e.g. a RealSense capture).
    """
    for obj in (device, getattr(device, "virtual", None)):
        f = getattr(obj, "measure", None)
        if callable(f):
            return f()
    return None


def default_shapes(geometry: Optional[ArrayGeometry] = None) -> dict[str, Callable[[ArrayGeometry, int], Surface]]:
    """Named target shapes of :func:`parmslab.targets.static_targets` (dome, saddle, ridge, wave, letters)."""
    from . import targets as T
    out: dict[str, Callable[[ArrayGeometry, int], Surface]] = {}
    for name, t in T.static_targets(geometry).items():
        out[name] = lambda g, n, t=t: np.asarray(t.grid(g, n), dtype=float)
    return out


def default_sequence(k: int, geometry: Optional[ArrayGeometry] = None, n: int = 20) -> list[tuple[str, Surface]]:
    """The six-step dynamic sequence ``k`` (1 or 2) of :func:`parmslab.targets.sequence` on the grid, mm."""
    from . import targets as T
    g = geometry or ArrayGeometry()
    return [(t.name, np.asarray(t.grid(g, n), dtype=float)) for t in T.sequence(k, g)]


def _as_predictor(obj) -> Callable[[Voltages], Surface]:
    if obj is None:
        return None  # type: ignore[return-value]
    if hasattr(obj, "predict") and callable(obj.predict):
        if hasattr(obj, "torch_module"):
            return _single_thread(lambda V: np.asarray(obj.predict(V), dtype=float))
        return lambda V: np.asarray(obj.predict(V), dtype=float)
    if callable(obj):
        return lambda V: np.asarray(obj(V), dtype=float)
    raise TypeError(f"predictor must have predict(V) or be callable V -> z (mm), got {type(obj).__name__}")


def _single_thread(fn):
    """One sample through a small MLP: torch's intra-op threads only add latency (several
    ms on a loaded 2-core machine instead of < 1 ms), so predict on one thread."""
    import torch

    def run(V):
        n = torch.get_num_threads()
        if n == 1:
            return fn(V)
        torch.set_num_threads(1)
        try:
            return fn(V)
        finally:
            torch.set_num_threads(n)
    return run


def _short(e: BaseException) -> str:
    msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
    return f"{type(e).__name__}: {msg}" if msg else type(e).__name__


def _digest(z: Optional[np.ndarray]) -> str:
    if z is None:
        return "-"
    return hashlib.sha1(np.ascontiguousarray(np.round(z, 6)).tobytes()).hexdigest()[:10]


def _locked(method):
    """Serialise a panel method: ipykernel 7 runs widget callbacks on a subshell thread,
    concurrently with the cells on the main thread."""
    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        with self._lock:
            return method(self, *args, **kwargs)
    return wrapper


# ================================================================ results
@dataclass
class FrameResult:
    """Outcome of sending one frame (Apply / Actuate).

    Attributes
    ----------
    V : ndarray
        ``(rows, cols)`` pixel voltages sent, V.
    url : str
        Device URL.
    steps : int
        Steps in the frame's schedule.
    steps_done : int
        Steps the device started (progress callbacks seen).
    ok : bool
        True when the frame ran to the end (and the measurement, if any, worked).
    message : str
        What happened, one line (the device's error when it dropped).
    measured : ndarray or None
        ``(n, n)`` measured z, mm (:func:`parmslab.align.to_grid` of the cloud).
    cloud : ndarray or None
        ``(M, 3)`` measured points in sheet coordinates, mm (subsampled for display).
    seconds : float
        Wall time, s.
    """

    V: Voltages
    url: str
    steps: int = 0
    steps_done: int = 0
    ok: bool = False
    message: str = ""
    measured: Optional[Surface] = None
    cloud: Optional[np.ndarray] = None
    seconds: float = 0.0


@dataclass
class InverseOutcome:
    """Inverse of a target and the surface the sheet can actually reach.

    Attributes
    ----------
    target : ndarray
        ``(n, n)`` target z, mm.
    V : ndarray
        ``(rows, cols)`` voltages, V.
    reachable : ndarray
        ``(n, n)`` predicted surface of ``V`` (forward model), mm.
    error : ndarray
        ``reachable - target``, mm.
    rmse, max_error : float
        RMS and largest ``|error|``, mm.
    residual : float
        The inverse's own residual RMSE, mm (``rmse`` when it reports none).
    relative : float
        ``rmse`` as a fraction of the target's height range (inf for a flat target with error).
    method : str
        ``"mlp"`` or ``"optimise"``.
    seconds : float
        Wall time, s.
    """

    target: Surface
    V: Voltages
    reachable: Surface
    error: Surface
    rmse: float
    max_error: float
    residual: float
    relative: float
    method: str
    seconds: float = 0.0

    @property
    def reachable_ok(self) -> bool:
        """True when the reachable surface is within 25 % of the target's height range."""
        return self.relative <= 0.25


# ================================================================ device link
class DeviceLink:
    """One device session shared by the panels: opens lazily, drops on a fault.

    Parameters
    ----------
    factory : callable
        ``url -> device`` (default :func:`default_device_factory`).
    url : str
        Device URL (``"virtual"``, ``parmssim://...``, ``socket://...``, a port).
    measure : callable
        ``device -> cloud`` (default :func:`default_measure`).
    geometry : ArrayGeometry
        The array.
    n : int
        Grid points per side of the measured surface.
    dwell : float
        Row time of a progressive-scan frame, s (paper: 3 s; the virtual device
        scales time).

    The device stays open between frames (its mechanical state carries over);
    after a :class:`parmslab.device.DeviceError` it is closed and reopened on the
    next frame. ``frames`` counts the frames that reached the device.

    Examples
    --------
    >>> link = DeviceLink(url="virtual")
    >>> link.url, link.frames
    ('virtual', 0)
    """

    def __init__(self, factory: Optional[Callable[[str], Any]] = None, url: str = DEFAULT_URL,
                 measure: Optional[Callable[[Any], Any]] = None, geometry: Optional[ArrayGeometry] = None,
                 n: int = 20, dwell: float = 3.0) -> None:
        self.factory = factory or default_device_factory
        self.measure = measure or default_measure
        self.geometry = geometry or ArrayGeometry()
        self.n = int(n)
        if not (isinstance(dwell, (int, float)) and math.isfinite(dwell) and dwell > 0):
            raise ValueError(f"dwell must be finite and > 0 s, got {dwell!r}")
        self.dwell = float(dwell)
        self._url = url
        self.device = None
        self.frames = 0
        self.last: Optional[FrameResult] = None
        self._lock = threading.RLock()

    @property
    def url(self) -> str:
        return self._url

    @url.setter
    def url(self, value: str) -> None:
        if not isinstance(value, str) or not value.strip():
            raise ValueError(f"device url must be a non-empty string, got {value!r}")
        if value.strip() != self._url:
            self.close()
            self._url = value.strip()

    @_locked
    def open(self):
        """The open device (opened now if needed)."""
        if self.device is None:
            self.device = self.factory(self._url)
        return self.device

    @_locked
    def close(self) -> None:
        """Close the device (errors while closing are ignored)."""
        dev, self.device = self.device, None
        if dev is not None and hasattr(dev, "close"):
            try:
                dev.close()
            except Exception:
                pass

    @_locked
    def send(self, V: Voltages, progress: Optional[Callable[[int, int], None]] = None) -> FrameResult:
        """Send ``V`` (V) as a progressive-scan frame, then measure; never raises for device faults."""
        from .scan import progressive

        t0 = time.perf_counter()
        V = self.geometry.check_voltages(V)
        sched = progressive(V, dwell=self.dwell)
        res = FrameResult(V=V.copy(), url=self._url, steps=len(sched))

        def cb(k, n=None, step=None):
            res.steps_done = max(res.steps_done, int(k))
            if progress is not None:
                progress(int(k), int(n if n is not None else len(sched)))

        stage = "opening"
        try:
            dev = self.open()
            stage = "running the frame"
            (dev.apply if hasattr(dev, "apply") else dev.run)(sched, progress=cb)
            self.frames += 1
            stage = "measuring"
            cloud = self.measure(dev)
            if cloud is None:
                res.ok, res.message = True, "frame done; this device has no camera, so nothing was measured"
            else:
                from .align import to_grid
                import warnings
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    hg = to_grid(cloud, geometry=self.geometry, n=self.n)
                res.measured = np.asarray(hg, dtype=float)
                info = getattr(hg, "info", None)
                pts = getattr(info, "points", None)
                if pts is not None:
                    pts = np.asarray(pts, dtype=float)
                    if len(pts) > 3000:
                        pts = pts[np.linspace(0, len(pts) - 1, 3000).astype(int)]
                    res.cloud = pts
                res.ok = True
                res.message = f"frame done ({res.steps_done}/{res.steps} steps) and measured"
        except Exception as e:   # a device that drops must leave the panel usable
            self.close()
            where = f"at step {res.steps_done}/{res.steps}" if stage == "running the frame" else f"while {stage}"
            res.ok = False
            res.message = f"device {self._url} failed {where}: {_short(e)}"
        res.seconds = time.perf_counter() - t0
        self.last = res
        return res


# ================================================================= widgets
def _html_status(text: str, ok: bool = True) -> str:
    colour = "#1a7f37" if ok else "#b42318"
    return f"<span style='color:{colour}'>{html.escape(text)}</span>"


class _ImagePane:
    """A captioned heat map (ipywidgets.Image) with a colour range in mm."""

    def __init__(self, title: str, zlim: float, css: str, scale: int = 9, cmap: str = "viridis") -> None:
        import ipywidgets as w
        self.zlim, self.scale, self.cmap = zlim, scale, cmap
        self.image = w.Image(format="png", layout=w.Layout(width="180px", height="180px"))
        self.image.add_class(css)
        self.caption = w.HTML(f"<b>{html.escape(title)}</b>")
        self.box = w.VBox([self.caption, self.image])
        self.box.layout.display = "none"
        self.data: Optional[np.ndarray] = None
        self.lim = zlim

    def show(self, z: Optional[np.ndarray], caption: Optional[str] = None, zlim: Optional[float] = None) -> None:
        if caption is not None:
            self.caption.value = f"<b>{html.escape(caption)}</b>"
        self.data = None if z is None else np.asarray(z, dtype=float).copy()
        if z is None:
            self.image.value = b""
            self.box.layout.display = "none"
            return
        self.box.layout.display = None
        lim = zlim or self.zlim
        top = float(np.nanmax(np.abs(self.data))) if np.isfinite(self.data).any() else 0.0
        if top > lim:                          # never saturate: widen in 5 mm steps
            lim = 5.0 * math.ceil(top / 5.0)
        self.lim = lim
        self.image.value = heatmap_png(self.data, -lim, lim, cmap=self.cmap, scale=self.scale)


class VoltagePanel:
    """``rows x cols`` voltage sliders -> live predicted surface -> Apply to a device.

    Parameters
    ----------
    geometry : ArrayGeometry
        The array (default the paper's 6 x 6).
    predictor : object with ``predict(V)`` or callable
        ``(rows, cols)`` V -> ``(n, n)`` z, mm (default the shipped forward MLP).
    fem : callable, optional
        ``V -> (n, n)`` z mm for the *FEM* button (default :func:`default_fem`).
    link : DeviceLink, optional
        Device session (default a new one on ``device_url``).
    device_factory : callable, optional
        ``url -> device`` for a new link.
    device_url : str
        Device for a new link (default ``"virtual"``).
    n : int
        Grid points per side of the surfaces.
    vmin, vmax : float
        Slider window, V (the actuator window; the sliders cannot leave it).
    neighbour_limit : float or None
        Neighbour limit of the presets, V (paper: adjacent pixels differ by < 1 V).
    step : float
        Slider step, V.
    zlim : float
        Colour range of the heat maps and the 3-D view, +-mm.
    view : {"auto", "static", "trame", "none"}
        3-D backend (:func:`parmslab.plot.widgets.choose_backend`).
    seed : int
        Seed of the random preset (advanced on each use).

    Attributes
    ----------
    V : ndarray
        Current voltages (copy), V.
    z : ndarray
        Current predicted surface, mm.
    revision : int
        Incremented every time the surface data are updated.
    last_update_seconds : float
        Slider change -> updated figure data (prediction, heat map, 3-D view), s.

    Examples
    --------
    >>> import numpy as np
    >>> p = VoltagePanel(predictor=lambda V: np.full((20, 20), V.mean()), view="none")
    >>> p.set_pixel(0, 0, 0.36)
    >>> float(p.z[0, 0]), p.revision
    (0.01, 2)
    """

    def __init__(self, geometry: Optional[ArrayGeometry] = None, predictor=None, fem=None,
                 link: Optional[DeviceLink] = None, device_factory=None, device_url: str = DEFAULT_URL,
                 n: int = 20, vmin: float = -1.0, vmax: float = 1.0, neighbour_limit: Optional[float] = 1.0,
                 step: float = 0.05, zlim: float = 15.0, view: str = "auto", seed: int = 0) -> None:
        import ipywidgets as w

        self._lock = threading.RLock()
        self.geometry = g = geometry or ArrayGeometry()
        self.vmin, self.vmax = _check_window(vmin, vmax)
        self.neighbour_limit = _check_limit(neighbour_limit)
        if not (isinstance(step, (int, float)) and math.isfinite(step) and 0 < step <= self.vmax - self.vmin):
            raise ValueError(f"step must be in (0, {self.vmax - self.vmin}] V, got {step!r}")
        if not (isinstance(zlim, (int, float)) and math.isfinite(zlim) and zlim > 0):
            raise ValueError(f"zlim must be finite and > 0 mm, got {zlim!r}")
        self.n, self.step, self.zlim = int(n), float(step), float(zlim)
        self.predictor = predictor if predictor is not None else lab_predictor(g, self.n)
        self._predict = _as_predictor(self.predictor)
        self._fem = fem if fem is not None else default_fem(g, self.n)
        self.link = link or DeviceLink(device_factory, device_url, geometry=g, n=self.n)
        self._rng = np.random.default_rng(seed)
        self._V = np.zeros(g.shape)
        self._syncing = False
        self.z = np.zeros((self.n, self.n))
        self.fem_z: Optional[Surface] = None
        self.measured: Optional[Surface] = None
        self.revision = 0
        self.last_update_seconds = 0.0
        self.last_change: tuple = ()
        self.last_frame: Optional[FrameResult] = None
        self.X, self.Y = g.sampling_grid(self.n)

        # --- sliders laid out as the array: top row of the grid = highest i (origin lower)
        rows, cols = g.shape
        self.sliders: list[list[Any]] = []
        for i in range(rows):
            line = []
            for j in range(cols):
                s = w.FloatSlider(value=0.0, min=self.vmin, max=self.vmax, step=self.step,
                                  continuous_update=True, readout=True, readout_format="+.2f",
                                  description=f"{i},{j}", tooltip=f"V[{i},{j}] (V)",
                                  layout=w.Layout(width="150px"), style={"description_width": "26px"})
                s.add_class("parms-slider")
                s.add_class(f"parms-v-{i}-{j}")
                s.observe(self._on_slider(i, j), names="value")
                line.append(s)
            self.sliders.append(line)
        grid = w.GridBox([self.sliders[i][j] for i in reversed(range(rows)) for j in range(cols)],
                         layout=w.Layout(grid_template_columns=f"repeat({cols}, 152px)", grid_gap="2px"))
        # --- presets and buttons
        self.preset_menu = w.Dropdown(options=list(PRESETS), value="zero", description="preset",
                                      layout=w.Layout(width="200px"))
        self.preset_button = w.Button(description="Set preset", icon="magic")
        self.preset_button.on_click(lambda _: self._guard(lambda: self.preset(self.preset_menu.value)))
        self.fem_button = w.Button(description="FEM", tooltip="solve the sheet with the FEM (seconds)")
        self.fem_button.on_click(lambda _: self._guard(self.solve_fem))
        self.apply_button = w.Button(description="Apply", button_style="primary", icon="play",
                                     tooltip="send the frame to the device")
        self.apply_button.add_class("parms-apply")
        self.apply_button.on_click(lambda _: self._guard(self.apply))
        self.progress = w.IntProgress(value=0, min=0, max=2 * rows, description="scan",
                                      layout=w.Layout(width="260px"))
        self.readout = w.HTML()
        self.readout.add_class("parms-readout")
        self.status = w.HTML()
        self.status.add_class("parms-status")
        # --- views
        self.view3d = SurfaceView(self.X, self.Y, backend=view, clim=(-self.zlim, self.zlim),
                                  title="predicted surface")
        self.pred_map = _ImagePane("predicted z (mm)", self.zlim, "parms-pred-map")
        self.meas_map = _ImagePane("measured z (mm)", self.zlim, "parms-meas-map")
        self.fem_map = _ImagePane("FEM z (mm)", self.zlim, "parms-fem-map")
        controls = w.HBox([self.preset_menu, self.preset_button, self.fem_button, self.apply_button, self.progress])
        views = w.HBox([self.view3d.widget, self.pred_map.box, self.meas_map.box, self.fem_map.box])
        self.widget = w.VBox([w.HTML("<b>Pixel voltages (V)</b> - top row is row "
                                     f"{rows - 1}, as the array seen from above"),
                              grid, controls, self.readout, views, self.status])
        self.widget.add_class("parms-voltage-panel")
        self._refresh(None)

    # --------------------------------------------------------------- state
    @property
    def V(self) -> Voltages:
        return self._V.copy()

    def _ipython_display_(self) -> None:
        from IPython.display import display
        display(self.widget)

    def _on_slider(self, i: int, j: int):
        def cb(change) -> None:
            with self._lock:
                if self._syncing:
                    return
                self._V[i, j] = float(change["new"])
                self._refresh((i, j))
        return cb

    @_locked
    def set_pixel(self, i: int, j: int, value: float) -> None:
        """Set one pixel, V (as dragging its slider); outside the window -> ValueError."""
        rows, cols = self.geometry.shape
        if not (isinstance(i, (int, np.integer)) and isinstance(j, (int, np.integer))
                and 0 <= i < rows and 0 <= j < cols):
            raise ValueError(f"pixel (i, j) must be in [0, {rows - 1}] x [0, {cols - 1}], got ({i!r}, {j!r})")
        v = float(value)
        if not (math.isfinite(v) and self.vmin - 1e-12 <= v <= self.vmax + 1e-12):
            raise ValueError(f"V[{i},{j}] must lie in the actuator window [{self.vmin}, {self.vmax}] V, got {value!r}")
        self.sliders[i][j].value = v        # the slider's observer refreshes the surface

    @_locked
    def set_voltages(self, V: ArrayLike) -> None:
        """Set all pixels, V (``(rows, cols)``, inside the window, else ValueError); one redraw."""
        a = self.geometry.check_voltages(V, self.vmin, self.vmax)
        self._syncing = True
        try:
            for i in range(a.shape[0]):
                for j in range(a.shape[1]):
                    self.sliders[i][j].value = float(a[i, j])
        finally:
            self._syncing = False
        # the sliders quantise to `step`; the panel keeps what the sliders show
        self._V = np.array([[s.value for s in line] for line in self.sliders], dtype=float)
        self._refresh(None)

    @_locked
    def preset(self, name: str, seed: Any = None, amplitude: Optional[float] = None) -> Voltages:
        """Apply a preset (:func:`preset_voltages`) and return it, V."""
        V = preset_voltages(name, self.geometry, amplitude=amplitude, vmin=self.vmin, vmax=self.vmax,
                            neighbour_limit=self.neighbour_limit, step=self.step,
                            seed=self._rng if seed is None else seed)
        self.set_voltages(V)
        self.status.value = _html_status(f"preset {name}: largest neighbour step "
                                         f"{max_neighbour_step(self._V):.2f} V")
        return self.V

    # ------------------------------------------------------------- refresh
    @_locked
    def _refresh(self, changed: Optional[tuple[int, int]]) -> None:
        t0 = time.perf_counter()
        z = np.asarray(self._predict(self._V.copy()), dtype=float).reshape(self.n, self.n)
        self.z = z
        self.revision += 1
        self.pred_map.show(z)
        lim = self.pred_map.lim                  # the heat map's range (widened, never saturated)
        self.view3d.update(z, clim=(-lim, lim), wait=False)   # the 3-D image follows on the render thread
        self.last_update_seconds = time.perf_counter() - t0
        if changed is not None:
            i, j = changed
            self.last_change = (i, j, float(self._V[i, j]))
        self._write_readout()

    def _write_readout(self) -> None:
        z = self.z
        ch = ""
        if self.last_change:
            i, j, v = self.last_change
            ch = f"V[{i},{j}]={v:+.2f} V; "
        step = max_neighbour_step(self._V)
        warn = ""
        if self.neighbour_limit is not None and step >= self.neighbour_limit:
            warn = f" (above the {self.neighbour_limit:g} V neighbour limit)"
        self.readout.value = (
            f"<code>{ch}z {float(z.min()):+.2f}..{float(z.max()):+.2f} mm; "
            f"surface {_digest(z)}; rev {self.revision}; "
            f"{1e3 * self.last_update_seconds:.1f} ms; neighbour step {step:.2f} V{warn}</code>")

    def surface_digest(self) -> str:
        """Short hash of the current predicted surface (changes whenever the data do)."""
        return _digest(self.z)

    # ----------------------------------------------------------------- FEM
    @_locked
    def solve_fem(self) -> Surface:
        """Solve the current voltages with the FEM (seconds) and show it beside the prediction."""
        self.status.value = _html_status("FEM running ...")
        t0 = time.perf_counter()
        z = np.asarray(self._fem(self._V.copy()), dtype=float).reshape(self.n, self.n)
        self.fem_z = z
        rms = float(np.sqrt(np.mean((z - self.z) ** 2)))
        self.fem_map.show(z, caption=f"FEM z (mm), {time.perf_counter() - t0:.1f} s")
        self.status.value = _html_status(f"FEM done: RMS(model - FEM) = {rms:.2f} mm")
        return z

    # --------------------------------------------------------------- Apply
    @_locked
    def apply(self, url: Optional[str] = None) -> FrameResult:
        """Send the frame to the device (``url`` or the link's), with progress; show the measurement.

        Device faults do not raise: the result (and the status line) say what happened.
        """
        if url is not None:
            self.link.url = url
        self.progress.value = 0
        self.progress.max = 2 * self.geometry.rows
        self.progress.bar_style = "info"
        self.apply_button.disabled = True
        self.status.value = _html_status(f"sending the frame to {self.link.url} ...")

        def prog(k: int, n: int) -> None:
            self.progress.max = n
            self.progress.value = k

        try:
            res = self.link.send(self._V.copy(), progress=prog)
        finally:
            self.apply_button.disabled = False
        self.last_frame = res
        if res.ok:
            self.progress.value = self.progress.max
            self.progress.bar_style = "success"
            if res.measured is not None:
                self.measured = res.measured
                rms = float(np.sqrt(np.nanmean((res.measured - self.z) ** 2)))
                self.meas_map.show(res.measured, caption=f"measured z (mm), RMS vs model {rms:.2f} mm")
                msg = f"{res.message}; RMS(measured - predicted) = {rms:.2f} mm"
            else:
                msg = res.message
            self.status.value = _html_status(msg + f" [{res.seconds:.2f} s]")
        else:
            self.progress.bar_style = "danger"
            self.status.value = _html_status(res.message + "; the panel is still usable, press Apply to retry",
                                             ok=False)
        return res

    def _guard(self, fn: Callable[[], Any]) -> None:
        """Run a button action; any error is shown in the status line instead of raising."""
        try:
            fn()
        except Exception as e:
            self.status.value = _html_status(_short(e), ok=False)


# ============================================================== TargetSketch
class TargetSketch:
    """Draw or choose a target, solve the inverse, preview, actuate, play sequences.

    Parameters
    ----------
    geometry : ArrayGeometry
        The array.
    predictor : object with ``predict(V)`` or callable
        Forward model for the reachable-surface preview (default the shipped MLP).
    inverse : callable, optional
        ``(target (n, n) mm, method) ->`` voltages (default :func:`parmslab.control.inverse`).
    shapes : dict, optional
        ``name -> callable(geometry, n) -> (n, n) z mm`` (default :func:`default_shapes`).
    link, device_factory, device_url :
        Device session, as for :class:`VoltagePanel`.
    n : int
        Target grid points per side (the models' sampling grid, default 20).
    cells : int
        Paint cells per side (the canvas is ``cells x cells`` buttons).
    zlim : float
        Brush range and colour range, +-mm.
    method : {"optimise", "mlp"}
        Default inverse method.
    view : {"auto", "static", "trame", "none"}
        3-D backend.

    Painting: a click on cell ``(r, c)`` (``r`` = 0 at the lowest y) applies the brush
    centred there: weight ``w = exp(-(d / radius)^2)``; mode ``"add"`` adds
    ``height * w``, mode ``"set"`` blends towards ``height`` by ``w``.

    Examples
    --------
    >>> import numpy as np
    >>> sk = TargetSketch(predictor=lambda V: np.zeros((20, 20)), inverse=lambda t, m: np.zeros((6, 6)),
    ...                   shapes={}, view="none")
    >>> sk.paint(5, 5, height=4.0, radius=6.0)
    >>> round(float(sk.target.max()), 2)
    3.65
    """

    def __init__(self, geometry: Optional[ArrayGeometry] = None, predictor=None, inverse=None,
                 shapes: Optional[dict] = None, link: Optional[DeviceLink] = None, device_factory=None,
                 device_url: str = DEFAULT_URL, n: int = 20, cells: int = 10, zlim: float = 15.0,
                 method: str = "optimise", view: str = "auto") -> None:
        import ipywidgets as w

        self._lock = threading.RLock()
        self.geometry = g = geometry or ArrayGeometry()
        if isinstance(cells, bool) or not isinstance(cells, (int, np.integer)) or not 2 <= cells <= 24:
            raise ValueError(f"cells must be an integer in [2, 24], got {cells!r}")
        if not (isinstance(zlim, (int, float)) and math.isfinite(zlim) and zlim > 0):
            raise ValueError(f"zlim must be finite and > 0 mm, got {zlim!r}")
        if method not in ("optimise", "mlp"):
            raise ValueError(f"method must be 'optimise' or 'mlp', got {method!r}")
        self.n, self.cells, self.zlim = int(n), int(cells), float(zlim)
        if predictor is None:
            predictor = lab_predictor(g, self.n)
        self.predictor = predictor
        self._predict = _as_predictor(predictor)
        if inverse is None:
            inverse = predictor.inverse if isinstance(predictor, PlatePredictor) else default_inverse
        self._inverse = inverse
        self.shapes = dict(default_shapes(g) if shapes is None else shapes)
        self.link = link or DeviceLink(device_factory, device_url, geometry=g, n=self.n)
        self.X, self.Y = g.sampling_grid(self.n)
        w_, h_ = g.active_size
        self.cell_x = -w_ / 2 + (np.arange(self.cells) + 0.5) * w_ / self.cells
        self.cell_y = -h_ / 2 + (np.arange(self.cells) + 0.5) * h_ / self.cells
        self.target = np.zeros((self.n, self.n))
        self.outcome: Optional[InverseOutcome] = None
        self.last_frame: Optional[FrameResult] = None
        self.sequence: list[tuple[str, Surface]] = []
        self.history: list[tuple[str, InverseOutcome, FrameResult]] = []
        self.paints = 0
        self._stale = True

        # --- canvas: cells x cells buttons, top row = highest y
        self.canvas: list[list[Any]] = []
        for r in range(self.cells):
            line = []
            for c in range(self.cells):
                b = w.Button(description="", tooltip=f"cell {r},{c}",
                             layout=w.Layout(width="26px", height="26px", padding="0", margin="0"))
                b.add_class("parms-cell")
                b.add_class(f"parms-cell-{r}-{c}")
                b.on_click(lambda _b, r=r, c=c: self._guard(lambda: self.paint(r, c)))
                line.append(b)
            self.canvas.append(line)
        canvas = w.GridBox([self.canvas[r][c] for r in reversed(range(self.cells)) for c in range(self.cells)],
                           layout=w.Layout(grid_template_columns=f"repeat({self.cells}, 26px)", grid_gap="1px"))
        canvas.add_class("parms-canvas")
        self.brush_height = w.FloatSlider(value=4.0, min=-self.zlim, max=self.zlim, step=0.5,
                                          description="height", readout_format="+.1f")
        self.brush_radius = w.FloatSlider(value=8.0, min=2.0, max=30.0, step=1.0, description="radius")
        self.brush_mode = w.ToggleButtons(options=["add", "set"], value="add", description="brush")
        self.clear_button = w.Button(description="Clear", icon="eraser")
        self.clear_button.on_click(lambda _: self._guard(self.clear))
        self.shape_menu = w.Dropdown(options=sorted(self.shapes) or ["(none)"], description="shape",
                                     layout=w.Layout(width="220px"))
        self.shape_button = w.Button(description="Use shape")
        self.shape_button.on_click(lambda _: self._guard(lambda: self.choose(self.shape_menu.value)))
        self.upload = w.FileUpload(accept=".stl", multiple=False, description="STL")
        self.upload.observe(lambda ch: self._guard(lambda: self._on_upload(ch)), names="value")
        self.method_menu = w.Dropdown(options=["optimise", "mlp"], value=method, description="inverse",
                                      layout=w.Layout(width="200px"))
        self.solve_button = w.Button(description="Solve", icon="calculator")
        self.solve_button.on_click(lambda _: self._guard(self.solve))
        self.actuate_button = w.Button(description="Actuate", button_style="primary", icon="play")
        self.actuate_button.add_class("parms-actuate")
        self.actuate_button.on_click(lambda _: self._guard(self.actuate))
        self.progress = w.IntProgress(value=0, min=0, max=2 * g.rows, description="scan",
                                      layout=w.Layout(width="260px"))
        self.add_seq_button = w.Button(description="Add to sequence", icon="plus")
        self.add_seq_button.on_click(lambda _: self._guard(self.add_to_sequence))
        self.play_button = w.Button(description="Play sequence", icon="forward")
        self.play_button.on_click(lambda _: self._guard(self.play_sequence))
        self.clear_seq_button = w.Button(description="Clear sequence")
        self.clear_seq_button.on_click(lambda _: self._guard(self.clear_sequence))
        self.seq_menu = w.Dropdown(options=[("sequence 1 (domes, saddles, ridges)", 1),
                                            ("sequence 2 (travelling wave)", 2)], value=1,
                                   layout=w.Layout(width="260px"))
        self.seq_load_button = w.Button(description="Load sequence")
        self.seq_load_button.on_click(lambda _: self._guard(lambda: self.load_sequence(self.seq_menu.value)))
        self.seq_label = w.HTML("sequence: (empty)")
        self.status = w.HTML()
        self.status.add_class("parms-sketch-status")
        self.target_map = _ImagePane("target z (mm)", self.zlim, "parms-target-map")
        self.reach_map = _ImagePane("reachable z (mm)", self.zlim, "parms-reach-map")
        self.error_map = _ImagePane("error (mm)", self.zlim / 3, "parms-error-map", cmap="coolwarm")
        self.meas_map = _ImagePane("measured z (mm)", self.zlim, "parms-sketch-meas-map")
        self.view3d = SurfaceView(self.X, self.Y, backend=view, clim=(-self.zlim, self.zlim),
                                  title="target (surface) and measured cloud (points)")
        brush = w.VBox([self.brush_height, self.brush_radius, self.brush_mode, self.clear_button,
                        w.HBox([self.shape_menu, self.shape_button]), self.upload])
        actions = w.HBox([self.method_menu, self.solve_button, self.actuate_button, self.progress])
        seq = w.HBox([self.add_seq_button, self.seq_menu, self.seq_load_button, self.play_button,
                      self.clear_seq_button, self.seq_label])
        maps = w.HBox([self.target_map.box, self.reach_map.box, self.error_map.box, self.meas_map.box])
        self.widget = w.VBox([w.HTML("<b>Target sketch</b> - click cells to paint heights"),
                              w.HBox([canvas, brush, self.view3d.widget]), actions, maps, seq, self.status])
        self.widget.add_class("parms-target-sketch")
        self._redraw_target()

    def _ipython_display_(self) -> None:
        from IPython.display import display
        display(self.widget)

    # ------------------------------------------------------------ targets
    @_locked
    def set_target(self, z: ArrayLike, name: str = "target") -> None:
        """Set the target, ``(n, n)`` z mm, finite (any height: unreachable ones get their best approximation)."""
        try:
            a = np.asarray(z, dtype=float)
        except (TypeError, ValueError):
            raise TypeError("target must be an array of heights (mm)") from None
        if a.shape != (self.n, self.n):
            raise ValueError(f"target must have shape ({self.n}, {self.n}) (the sampling grid), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError("target contains NaN or inf; heights must be finite mm")
        self.target = a.copy()
        self._stale = True
        self.status.value = _html_status(f"{name}: heights {a.min():+.1f}..{a.max():+.1f} mm; press Solve or Actuate")
        self._redraw_target()

    @_locked
    def paint(self, r: int, c: int, height: Optional[float] = None, radius: Optional[float] = None,
              mode: Optional[str] = None) -> None:
        """Apply the brush at cell ``(r, c)``: height mm, radius mm, mode ``"add"`` | ``"set"``."""
        if not (isinstance(r, (int, np.integer)) and isinstance(c, (int, np.integer))
                and 0 <= r < self.cells and 0 <= c < self.cells):
            raise ValueError(f"cell (r, c) must be in [0, {self.cells - 1}]^2, got ({r!r}, {c!r})")
        h = float(self.brush_height.value if height is None else height)
        rad = float(self.brush_radius.value if radius is None else radius)
        mode = self.brush_mode.value if mode is None else mode
        if not math.isfinite(h) or abs(h) > 3 * self.zlim:
            raise ValueError(f"brush height must be finite within +-{3 * self.zlim:g} mm, got {h!r}")
        if not (math.isfinite(rad) and rad > 0):
            raise ValueError(f"brush radius must be finite and > 0 mm, got {rad!r}")
        if mode not in ("add", "set"):
            raise ValueError(f"brush mode must be 'add' or 'set', got {mode!r}")
        d2 = (self.X - self.cell_x[c]) ** 2 + (self.Y - self.cell_y[r]) ** 2
        wgt = np.exp(-d2 / rad ** 2)
        if mode == "add":
            self.target = self.target + h * wgt
        else:
            self.target = (1 - wgt) * self.target + wgt * h
        self.paints += 1
        self._stale = True
        self.status.value = _html_status(f"painted cell {r},{c} ({mode} {h:+.1f} mm, radius {rad:g} mm); "
                                         f"target {self.target.min():+.1f}..{self.target.max():+.1f} mm")
        self._redraw_target()

    def clear(self) -> None:
        """Flat target."""
        self.set_target(np.zeros((self.n, self.n)), name="flat")

    @_locked
    def choose(self, name: str) -> None:
        """Use a named shape from ``shapes``."""
        if name not in self.shapes:
            raise ValueError(f"shape must be one of {sorted(self.shapes)}, got {name!r}")
        self.set_target(self.shapes[name](self.geometry, self.n), name=name)

    def load_stl(self, source: str | Path | bytes) -> None:
        """Load a target from an STL file (path or bytes), via :func:`parmslab.targets.sample`.

        The mesh is a height field in mm, centred on the sheet; heights are taken
        relative to the pin (z = 0 at the centre). A mesh larger than the sheet or
        one that does not cover the active area is refused (ValueError).
        """
        import tempfile
        from . import targets as T

        tmp = None
        if isinstance(source, (bytes, bytearray, memoryview)):
            with tempfile.NamedTemporaryFile(suffix=".stl", delete=False) as f:
                f.write(bytes(source))
                tmp = path = f.name
            name = "uploaded STL"
        else:
            path = str(source)
            name = Path(path).name
            if not Path(path).is_file():
                raise ValueError(f"STL file {path!r} does not exist")
        try:
            z = T.sample(path, self.geometry, self.n)
        finally:
            if tmp is not None:
                Path(tmp).unlink(missing_ok=True)
        self.set_target(z, name=name)

    def _on_upload(self, change) -> None:
        files = change["new"]
        if not files:
            return
        f = files[0] if isinstance(files, (list, tuple)) else next(iter(files.values()))
        self.load_stl(bytes(f["content"]))

    def _redraw_target(self) -> None:
        self.target_map.show(self.target)
        self.view3d.update(self.target, wait=False)
        # colour the canvas cells by the target at their centres
        ix = np.clip(np.searchsorted(self.X[0], self.cell_x), 0, self.n - 1)
        iy = np.clip(np.searchsorted(self.Y[:, 0], self.cell_y), 0, self.n - 1)
        rgb = heatmap_rgb(self.target[np.ix_(iy, ix)], -self.zlim, self.zlim)
        for r in range(self.cells):
            for c in range(self.cells):
                self.canvas[r][c].style.button_color = "#%02x%02x%02x" % tuple(int(v) for v in rgb[r, c])

    # ------------------------------------------------------------- inverse
    @_locked
    def solve(self, method: Optional[str] = None) -> InverseOutcome:
        """Inverse of the current target, its reachable surface (forward model) and error."""
        m = method or self.method_menu.value
        if m not in ("optimise", "mlp"):
            raise ValueError(f"method must be 'optimise' or 'mlp', got {m!r}")
        t0 = time.perf_counter()
        out = self._inverse(self.target.copy(), m)
        V = np.asarray(getattr(out, "V", out), dtype=float).reshape(self.geometry.shape)
        V = self.geometry.check_voltages(np.clip(V, -1.0, 1.0))
        reach = np.asarray(self._predict(V), dtype=float).reshape(self.n, self.n)
        err = reach - self.target
        rmse = float(np.sqrt(np.mean(err ** 2)))
        res = getattr(out, "residual_rmse", None)
        if res is None and hasattr(out, "result"):
            res = getattr(out.result, "residual_rmse", None)
        span = float(np.ptp(self.target))
        rel = rmse / span if span > 1e-9 else (0.0 if rmse < 1e-9 else math.inf)
        oc = InverseOutcome(target=self.target.copy(), V=V, reachable=reach, error=err, rmse=rmse,
                            max_error=float(np.abs(err).max()), residual=float(rmse if res is None else res),
                            relative=rel, method=m, seconds=time.perf_counter() - t0)
        self.outcome = oc
        self._stale = False
        self.reach_map.show(reach, caption=f"reachable z (mm), {m}")
        self.error_map.show(err, caption=f"error (mm), RMSE {rmse:.2f}")
        note = ("" if oc.reachable_ok else
                " - beyond what the sheet can do: this is its best reachable approximation")
        self.status.value = _html_status(
            f"inverse ({m}, {oc.seconds * 1e3:.0f} ms): RMSE {rmse:.2f} mm, max {oc.max_error:.2f} mm, "
            f"residual {oc.residual:.2f} mm ({100 * min(rel, 99.99):.0f}% of the height range){note}",
            ok=oc.reachable_ok)
        return oc

    # ------------------------------------------------------------- actuate
    @_locked
    def actuate(self, url: Optional[str] = None) -> FrameResult:
        """Solve if needed, send the frame, overlay the measured cloud on the target."""
        if url is not None:
            self.link.url = url
        if self._stale or self.outcome is None:
            self.solve()
        oc = self.outcome
        self.progress.value = 0
        self.progress.bar_style = "info"
        self.actuate_button.disabled = True

        def prog(k: int, n: int) -> None:
            self.progress.max = n
            self.progress.value = k

        try:
            res = self.link.send(oc.V, progress=prog)
        finally:
            self.actuate_button.disabled = False
        self.last_frame = res
        if res.ok:
            self.progress.value = self.progress.max
            self.progress.bar_style = "success"
            msg = res.message
            if res.measured is not None:
                rms = float(np.sqrt(np.nanmean((res.measured - self.target) ** 2)))
                self.meas_map.show(res.measured, caption=f"measured z (mm), RMSE vs target {rms:.2f}")
                self.view3d.update(self.target, cloud=res.cloud if res.cloud is not None else
                                   np.column_stack([self.X.ravel(), self.Y.ravel(), res.measured.ravel()]))
                msg += f"; RMSE(measured - target) = {rms:.2f} mm"
            self.status.value = _html_status(msg + f" [{res.seconds:.2f} s]")
        else:
            self.progress.bar_style = "danger"
            self.status.value = _html_status(res.message + "; the panel is still usable, press Actuate to retry",
                                             ok=False)
        return res

    # ------------------------------------------------------------ sequence
    @_locked
    def add_to_sequence(self, z: Optional[ArrayLike] = None, name: Optional[str] = None) -> int:
        """Append a target (default the current one) to the sequence; returns its length."""
        t = self.target.copy() if z is None else np.asarray(z, dtype=float)
        if t.shape != (self.n, self.n) or not np.all(np.isfinite(t)):
            raise ValueError(f"sequence targets must be finite ({self.n}, {self.n}) heights in mm, got {t.shape}")
        self.sequence.append((name or f"step {len(self.sequence) + 1}", t))
        self.seq_label.value = "sequence: " + ", ".join(html.escape(nm) for nm, _ in self.sequence)
        return len(self.sequence)

    def load_sequence(self, k: int) -> int:
        """Replace the sequence with the six-step demo sequence ``k`` (1 or 2, :func:`default_sequence`)."""
        self.clear_sequence()
        for name, z in default_sequence(k, self.geometry, self.n):
            self.add_to_sequence(z, name=name)
        return len(self.sequence)

    def clear_sequence(self) -> None:
        """Empty the sequence."""
        self.sequence.clear()
        self.seq_label.value = "sequence: (empty)"

    @_locked
    def play_sequence(self, targets: Optional[Sequence] = None, method: Optional[str] = None,
                      stop_on_error: bool = True) -> list[tuple[str, InverseOutcome, FrameResult]]:
        """Play targets (default the sequence) as a dynamic morph, one frame each.

        The device keeps its mechanical state between frames (the sheet is
        multistable, so the history matters). Returns ``(name, inverse, frame)`` per step.
        """
        seq = list(self.sequence if targets is None else
                   [(t if isinstance(t, tuple) else (f"step {k + 1}", t)) for k, t in enumerate(targets)])
        if not seq:
            raise ValueError("the sequence is empty: add targets first (Add to sequence)")
        out = []
        for k, (name, z) in enumerate(seq):
            self.set_target(z, name=name)
            oc = self.solve(method)
            fr = self.actuate()
            out.append((name, oc, fr))
            self.seq_label.value = f"playing {k + 1}/{len(seq)}: {html.escape(name)}"
            if not fr.ok and stop_on_error:
                break
        self.history.extend(out)
        done = sum(fr.ok for _, _, fr in out)
        self.seq_label.value = f"sequence played: {done}/{len(seq)} frames"
        return out

    def _guard(self, fn: Callable[[], Any]) -> None:
        try:
            fn()
        except Exception as e:
            self.status.value = _html_status(_short(e), ok=False)


# ================================================================== LabPanel
class LabPanel:
    """Voltage sliders and target sketch on one page, with a device selector.

    Parameters
    ----------
    geometry : ArrayGeometry
        The array.
    predictor, fem, inverse, shapes, device_factory, measure :
        Injectable components (see the module docstring); defaults are the real ones.
    device_url : str
        Initial device (``"virtual"`` by default).
    view : str
        3-D backend for both panels.
    dwell : float
        Row time of the frames, s.

    Examples
    --------
    >>> import numpy as np
    >>> lab = LabPanel(predictor=lambda V: np.zeros((20, 20)), inverse=lambda t, m: np.zeros((6, 6)),
    ...                shapes={}, fem=lambda V: np.zeros((20, 20)), view="none")
    >>> lab.voltage.link is lab.sketch.link
    True
    """

    DEVICES = ("virtual", "parmssim://?unit=2&timescale=400", "socket://127.0.0.1:5555", "/dev/ttyACM0")

    def __init__(self, geometry: Optional[ArrayGeometry] = None, predictor=None, fem=None, inverse=None,
                 shapes: Optional[dict] = None, device_factory=None, measure=None,
                 device_url: str = DEFAULT_URL, n: int = 20, view: str = "auto", dwell: float = 3.0,
                 zlim: float = 15.0, cells: int = 10) -> None:
        import ipywidgets as w

        g = geometry or ArrayGeometry()
        if predictor is None:
            predictor = lab_predictor(g, n)
        self.predictor = predictor
        self.link = DeviceLink(device_factory, device_url, measure=measure, geometry=g, n=n, dwell=dwell)
        self.voltage = VoltagePanel(g, predictor=predictor, fem=fem, link=self.link, n=n, view=view, zlim=zlim)
        self.sketch = TargetSketch(g, predictor=predictor, inverse=inverse, shapes=shapes, link=self.link,
                                   n=n, view=view, zlim=zlim, cells=cells)
        self.device_box = w.Combobox(value=device_url, options=list(self.DEVICES), description="device",
                                     ensure_option=False, layout=w.Layout(width="380px"))
        self.device_box.add_class("parms-device")
        self.device_box.observe(self._on_device, names="value")
        self.ping_button = w.Button(description="Connect", icon="plug")
        self.ping_button.on_click(lambda _: self.connect())
        self.device_status = w.HTML()
        self.device_status.add_class("parms-device-status")
        self.to_sliders = w.Button(description="Sketch voltages -> sliders", icon="arrow-up")
        self.to_sliders.on_click(lambda _: self.send_to_sliders())
        header = w.HBox([self.device_box, self.ping_button, self.to_sliders, self.device_status])
        self.widget = w.VBox([header, self.voltage.widget, w.HTML("<hr>"), self.sketch.widget])
        self.widget.add_class("parms-lab")

    def _ipython_display_(self) -> None:
        from IPython.display import display
        display(self.widget)

    def _on_device(self, change) -> None:
        try:
            self.link.url = change["new"]
            self.device_status.value = _html_status(f"device: {self.link.url}")
        except ValueError as e:
            self.device_status.value = _html_status(str(e), ok=False)

    def connect(self) -> bool:
        """Open the selected device now; says what happened (True when open)."""
        try:
            dev = self.link.open()
            info = getattr(dev, "info", None)
            self.device_status.value = _html_status(f"connected to {self.link.url}"
                                                    + (f" ({info.rows} x {info.cols}, firmware {info.firmware})"
                                                       if info is not None else ""))
            return True
        except Exception as e:
            self.link.close()
            self.device_status.value = _html_status(f"cannot open {self.link.url}: {_short(e)}", ok=False)
            return False

    def send_to_sliders(self) -> None:
        """Copy the sketch's solved voltages to the sliders."""
        if self.sketch.outcome is None:
            self.device_status.value = _html_status("solve a target first", ok=False)
            return
        self.voltage.set_voltages(np.clip(self.sketch.outcome.V, self.voltage.vmin, self.voltage.vmax))
