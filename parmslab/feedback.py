"""Closed-loop shape control (issue 6, beyond the paper's open loop).

The paper actuates the inverse model's voltages once and measures (open loop). Here
the measured surface is fed back. ``V_0`` are the open-loop voltages (by default
``control.inverse(target, "optimise")`` through the forward model ``f``), ``z_k`` the
surface measured after applying ``V_k``. After each measurement

1. the pixels' **model-equivalent voltages** ``u_k = argmin ||f(u) - z_k||`` are
   estimated (:func:`equivalent_voltages`);
2. the device's per-pixel response is **identified** from the transitions seen so far
   (:class:`UnitEstimate`): ``u_{k+1} = m u_k + b * V_{k+1} + c`` with a per-pixel
   gain ``b`` and offset ``c`` (gain spread, pre-curvature, IR drop) and a shared
   memory ``m`` (how much of the previous state an application keeps: partial
   charging of pixels that hold their charge), ridge-regularised toward an ideal
   unit, so one application already gives an estimate;
3. the correction is a damped least-squares step on the *measured* error through the
   model's Jacobian scaled by the identified gains, taken from the voltages that
   hold the present state ``s_k = ((1 - m) u_k - c) / b`` (not from the last
   command: the device carries its state, electrical and mechanical, from frame to
   frame)::

       V_{k+1} = argmin ||J(u_k) diag(b) (V - s_k) - (target - z_k)||^2 + lambda^2 ||V - s_k||^2
                 subject to  vmin <= V <= vmax,  |V_a - V_b| <= neighbour_limit - margin

   (SLSQP on the small QP, then projected onto the constraints);
4. a line search on the measured error (``safeguard``): a correction that made the
   surface worse halves the next step.

On a device with a level offset (a dead band or a charge-transfer overpotential,
:func:`device_offset`) the pixels only move toward a level driven from the zero side
(a **ratchet**); a pixel the step would not move is held (0 V) or driven just across
0 V, whichever is nearer the step (:func:`_ratchet_step`).

**Fair criterion** (targets no voltage can make: letters, steps): the *floor* of a
target is the best RMSE this unit can reach at all (:func:`achievable`: constrained
least squares on the device's own response, pixels anywhere in the actuator's +-1 V
window, neighbour limit kept); the *excess* ``sqrt(rmse^2 - floor^2)`` is a lower
bound on the distance to the best achievable surface; the criterion is
``excess after 3 corrections <= 0.5 x excess of the open loop``
(:attr:`ClosedLoopResult.fair_improvement`), which for reachable targets (floor ~ 0)
is the plain ``final / open-loop RMSE <= 0.5``.

The device is anything with ``apply(V_or_schedule, dwell=...)`` (the voltages are
sent as a schedule from ``plan(V)``, default a progressive scan whose level offset is
the device crossbar's ``level_offset`` calibration or ``ion_threshold``, 0 V if none)
and a measurement: by default the whole camera chain
``align.to_grid(device.measure(), g, n)``; ``measure="grid"`` uses
``device.measure_grid(n)``; or any callable ``measure(device) -> (n, n)`` mm. A
:class:`~parmslab.device.DeviceError` during the loop is re-raised with the iteration
reached (``err.iteration``) and the history so far (``err.partial``).

Note (the circuit engineer's finding): in the linear crossbar, with every line
floating, pixel voltages relax toward the additive form ``phi_col[j] - phi_row[i]``,
so such a device cannot hold an arbitrary pattern and no correction can make it;
with a dead band (``Crossbar(ion_threshold=...)``) or a charge transfer it holds,
and mixed-sign patterns still lose charge to the other round of the scan. Notebook 07
measures the settings side by side.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Callable, Optional, Union

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .control import ConstraintReport, check_constraints, neighbour_pairs, project_voltages

__all__ = ["closed_loop", "ClosedLoopResult", "model_jacobian", "dls_step", "device_offset", "measure_camera",
           "UnitEstimate", "equivalent_voltages", "DeviceResponse", "Achievable", "achievable", "level_window",
           "closed_loop_demo", "closed_loop_table",
           "PlateSurrogate", "demo_forward_model", "open_loop", "random_voltages", "demo_device",
           "ForwardDemo", "forward_demo", "reference_surface", "InverseStep", "inverse_demo"]

Array = NDArray[np.float64]
Voltages = NDArray[np.float64]


def _one_blas_thread(func):
    """Run ``func`` with BLAS on one thread (see :func:`_single_thread`)."""
    import functools

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with _single_thread():
            return func(*args, **kwargs)
    return wrapper


def _single_thread():
    """BLAS on one thread (small dense algebra slows down badly when spread over busy cores)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover
        import contextlib
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


# ================================================================ surrogates
class PlateSurrogate:
    """The linear plate (:class:`parmslab.device.PlateShape`) as a forward model.

    A stand-in forward model with the :class:`~parmslab.models.ForwardMLP` interface
    (``predict``, ``n``, ``geometry``, ``vmin``/``vmax``) for when no trained model is
    shipped: exact for the ideal linear plate, so on a device with a non-ideal unit it
    is a model that differs from the device, as a trained surrogate does. Linear:
    ``z = G V`` with the influence matrix ``G`` (n*n, rows*cols), mm/V.

    Parameters
    ----------
    geometry : ArrayGeometry, optional
        The device (default the paper's).
    n : int
        Sampling-grid points per side.
    m : int
        Plate nodes per side (odd), see :class:`~parmslab.device.PlateShape`.
    kappa_per_volt : float, optional
        Natural curvature per volt, 1/mm/V (default the laminate's).

    Examples
    --------
    >>> import numpy as np
    >>> f = PlateSurrogate(m=23)
    >>> z = f.predict(np.full((2, 6, 6), 0.5))
    >>> z.shape, bool(z[0, 0, 0] > 0)
    ((2, 20, 20), True)
    """

    kind = "forward"
    field = "z"

    def __init__(self, geometry: Any = None, n: int = 20, m: int = 45,
                 kappa_per_volt: float | None = None) -> None:
        from .device.stages import PlateShape
        from .geometry import ArrayGeometry
        self.geometry = geometry or ArrayGeometry()
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
            raise ValueError(f"n must be an int >= 2 (grid points per side), got {n!r}")
        self.n = int(n)
        self.vmin, self.vmax = -1.0, 1.0
        plate = PlateShape(m=m, kappa_per_volt=kappa_per_volt)
        X, Y = self.geometry.sampling_grid(self.n)
        k = self.geometry.rows * self.geometry.cols
        G = np.zeros((self.n * self.n, k))
        for p in range(k):
            e = np.zeros(k)
            e[p] = 1.0
            G[:, p] = plate(e.reshape(self.geometry.shape), self.geometry, None).z(X, Y).ravel()
        self.G = G

    def predict(self, V: ArrayLike) -> Array:
        """Heights, mm, (B, n, n) for (B, rows, cols) voltages, V ((n, n) for one array)."""
        a = np.asarray(V, dtype=float)
        single = a.shape == self.geometry.shape
        b = a.reshape(1, -1) if single else a.reshape(a.shape[0], -1)
        if b.shape[1] != self.G.shape[1] or not np.all(np.isfinite(b)):
            raise ValueError(f"V must be finite with shape {self.geometry.shape} or (B, "
                             f"{self.geometry.rows}, {self.geometry.cols}) volts, got {a.shape}")
        z = (b @ self.G.T).reshape(-1, self.n, self.n)
        return z[0] if single else z

    def jacobian(self, V: ArrayLike | None = None) -> Array:
        """d z / d V, (n*n, rows*cols), mm/V (constant: the plate is linear)."""
        return self.G.copy()


def demo_forward_model(path: str | None = None, geometry: Any = None, n: int = 20,
                       min_r2: float = 0.9) -> tuple[Any, str]:
    """The shipped forward model if it is good enough, else a :class:`PlateSurrogate`; and which.

    The shipped model is used when its ``metrics.json`` (next to it) reports a held-out
    forward R2 of at least ``min_r2``: a surrogate that does not predict the FEM is no
    model to control with (a provisional model trained on a handful of samples has
    R2 < 0). Otherwise the linear plate stands in, and the description says why.

    Parameters
    ----------
    path : str, optional
        Model file (default ``data/models/forward.pt`` via :data:`parmslab.control.MODELS_DIR`).
    geometry : ArrayGeometry, optional
        Device of the fallback surrogate.
    n : int
        Grid of the fallback surrogate.
    min_r2 : float
        Smallest acceptable held-out forward R2 (``-inf`` accepts any shipped model).

    Returns
    -------
    (model, description)
    """
    import json
    from pathlib import Path
    from .control import MODELS_DIR
    p = Path(path) if path is not None else MODELS_DIR / "forward.pt"
    if not p.is_file():
        return PlateSurrogate(geometry, n), "PlateSurrogate (linear plate; no trained model shipped)"
    r2 = float("nan")
    mfile = p.parent / "metrics.json"
    if mfile.is_file():
        try:
            r2 = float(json.loads(mfile.read_text())["evaluation"]["forward_r2"])
        except (KeyError, TypeError, ValueError):
            pass
    if not (r2 >= min_r2) and math.isfinite(min_r2):
        return PlateSurrogate(geometry, n), (f"PlateSurrogate (linear plate): the shipped {p.name} has held-out "
                                             f"forward R2 {r2:.3g} < {min_r2}")
    from .models import load_model
    return load_model(p, device="cpu"), f"trained ForwardMLP ({p.name}, held-out forward R2 {r2:.3g})"


def random_voltages(k: int, geometry: Any = None, *, seed: int | np.random.Generator = 0,
                    neighbour_limit: float = 1.0, step: float = 0.05, vmin: float = -1.0,
                    vmax: float = 1.0) -> Voltages:
    """``k`` random voltage arrays whose edge-adjacent pixels differ by less than ``neighbour_limit``.

    The paper's sampling (a value from -1, -0.95, ..., 1 V per pixel) with its Fig. 4
    restriction: pixels are drawn in row-major order, each uniformly from the levels
    within ``neighbour_limit`` (strict) of its left and upper neighbours.

    Parameters
    ----------
    k : int
        Number of arrays, >= 1.
    geometry : ArrayGeometry, optional
        The device (default the paper's 6 x 6).
    seed : int or Generator
        Randomness.
    neighbour_limit : float
        Strict limit on neighbour differences, V.
    step : float
        Level spacing, V.
    vmin, vmax : float
        Window, V.

    Returns
    -------
    ndarray
        (k, rows, cols) volts.
    """
    from .geometry import ArrayGeometry
    g = geometry or ArrayGeometry()
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise ValueError(f"k must be an int >= 1 (arrays), got {k!r}")
    if not (0 < step <= vmax - vmin):
        raise ValueError(f"step must be in (0, {vmax - vmin}] V, got {step!r}")
    if not neighbour_limit > step:
        raise ValueError(f"neighbour_limit must be > step ({step} V), got {neighbour_limit!r}")
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    # the multiples of step inside [vmin, vmax] (the paper's 0.05 V levels)
    levels = np.round(np.arange(math.ceil(vmin / step - 1e-9), math.floor(vmax / step + 1e-9) + 1) * step, 10)
    if levels.size < 2:
        raise ValueError(f"the window [{vmin}, {vmax}] V holds fewer than 2 levels of {step} V")
    out = np.zeros((int(k),) + g.shape)
    for b in range(int(k)):
        V = out[b]
        for i in range(g.rows):
            for j in range(g.cols):
                ok = np.ones(levels.size, bool)
                if j > 0:
                    ok &= np.abs(levels - V[i, j - 1]) < neighbour_limit - 1e-9
                if i > 0:
                    ok &= np.abs(levels - V[i - 1, j]) < neighbour_limit - 1e-9
                V[i, j] = rng.choice(levels[ok])
    return out


def demo_device(electrical: str = "deadband", unit: int | None = 1, *, shape: Any = "auto",
                camera: tuple[int, int] | None = (424, 240), threshold: float | None = None,
                geometry: Any = None, seed: int = 0) -> Any:
    """A :class:`~parmslab.device.VirtualDevice` for the control demos (no waiting: ``timescale=inf``).

    Parameters
    ----------
    electrical : {"deadband", "crossbar", "ideal"}
        ``"crossbar"``: the crossbar with :class:`parmslab.circuit.Crossbar`'s default
        electrical model, whatever it is (the scan's level offset is then the
        crossbar's own ``level_offset`` calibration when it has one);
        ``"deadband"``: the crossbar with the assumed PPy redox dead band
        ``ion_threshold`` (default :data:`parmslab.circuit.EXPLORATORY_THRESHOLD`, 0.4 V;
        the scan then adds that level offset); ``"ideal"``: independent pixels.
    unit : int or None
        Seed of the unit's non-idealities (None: ideal unit).
    shape : str or callable
        Shape stage (see :class:`~parmslab.device.VirtualDevice`; "auto" is the FEM,
        the plate under ``PARMSLAB_FAST=1``).
    camera : (width, height) or None
        Depth-camera image size, pixels (None: the camera's default 848 x 480).
    threshold : float, optional
        Dead band, V (``"deadband"`` only).
    geometry : ArrayGeometry, optional
    seed : int
        Camera noise seed.
    """
    from .device import VirtualDevice
    from .device.stages import CrossbarPixels, DepthCameraStage
    from .geometry import ArrayGeometry
    g = geometry or ArrayGeometry()
    if electrical not in ("deadband", "crossbar", "ideal"):
        raise ValueError(f"electrical must be 'deadband', 'crossbar' or 'ideal', got {electrical!r}")
    el: Any = electrical
    if electrical == "deadband":
        from .circuit import EXPLORATORY_THRESHOLD, Crossbar
        from .device.stages import Unit
        leak = 1.0 if unit is None else Unit.from_seed(int(unit), g.shape).leak
        el = CrossbarPixels(g, blockers=True, leak=leak)
        th = EXPLORATORY_THRESHOLD if threshold is None else float(threshold)
        el.crossbar = Crossbar(g, blockers=True, ion_threshold=th, params=getattr(el.crossbar, "params", None))
    cam: Any = "auto"
    if camera is not None:
        cam = DepthCameraStage(width=int(camera[0]), height=int(camera[1]), clutter=1)
    return VirtualDevice(g, unit=unit, timescale=float("inf"), electrical=el, shape=shape, camera=cam, seed=seed)


_PLATE: list = []


def _plate():
    """One shared PlateShape (it caches its factorisation per geometry)."""
    if not _PLATE:
        from .device.stages import PlateShape
        _PLATE.append(PlateShape())
    return _PLATE[0]


def reference_surface(V: ArrayLike, geometry: Any = None, n: int = 20, *, kind: str = "fem") -> Array:
    """The simulated surface for voltages ``V``: (n, n) heights z, mm, on ``sampling_grid(n)``.

    ``kind="fem"``: :func:`parmslab.fem.solve_sheet` ramped from flat (slow: minutes per
    call on a loaded 2-core machine), the FEM's own frame (pinned centre, z = 0 there,
    which is also the frame of ``align.to_grid(..., level="table")``); ``kind="plate"``:
    the fast linear :class:`~parmslab.device.PlateShape` (the stand-in under
    ``PARMSLAB_FAST=1``).
    """
    from .geometry import ArrayGeometry
    g = geometry or ArrayGeometry()
    V = g.check_voltages(V)
    if kind == "fem":
        from .fem import solve_sheet
        return np.asarray(solve_sheet(V, geometry=g).grid(n), dtype=float)[..., 2]
    if kind == "plate":
        X, Y = g.sampling_grid(n)
        return _plate()(V, g, None).z(X, Y)
    raise ValueError(f"kind must be 'fem' or 'plate', got {kind!r}")


@dataclass
class ForwardDemo:
    """One forward-control demo (the paper's Fig. 4 column).

    Attributes
    ----------
    V : (rows, cols) voltages, V; fem, ml, measured : (n, n) heights, mm;
    vs_fem, vs_ml : :class:`parmslab.align.Comparison` of measured vs FEM / vs ML;
    reference : which simulation ("fem" or "plate").

    Examples
    --------
    >>> import numpy as np
    >>> from parmslab.align import compare
    >>> z = np.zeros((2, 2)); c = compare(z, z + np.eye(2))
    >>> ForwardDemo(np.zeros((1, 1)), z, z, z, c, c, "plate").vs_fem.rmse
    0.7071067811865476
    """

    V: Voltages
    fem: Array
    ml: Array
    measured: Array
    vs_fem: Any
    vs_ml: Any
    reference: str


@_one_blas_thread
def forward_demo(V: ArrayLike, device: Any, forward_model: Any, *, reference: str = "fem",
                 n: int = 20, dwell: float = 3.0, frames: int = 1) -> ForwardDemo:
    """Apply ``V`` on the device (progressive scan), measure with its camera, and compare
    with the simulation (``reference_surface``) and the forward model.

    Parameters
    ----------
    V : array_like
        (rows, cols) voltages, V.
    device : VirtualDevice
        Starts from its present state (call ``device.reset()`` for a flat start).
    forward_model : object
        ``predict`` -> (n, n) heights, mm.
    reference : {"fem", "plate"}
        Simulation to compare with.
    n : int
        Grid points per side.
    dwell : float
        Row time, s.
    frames : int
        Scan frames applied.
    """
    from .align import compare
    from .scan import progressive
    g = device.geometry
    V = g.check_voltages(V)
    off = device_offset(device, dwell)
    sched = progressive(V, dwell, offset=off, limit=1.0)
    for _ in range(int(frames)):
        device.apply(sched)
    z = measure_camera(device, n)
    fem = reference_surface(V, g, n, kind=reference)
    ml = _predict(forward_model, V[None])[0]
    return ForwardDemo(V, fem, ml, z, compare(z, fem), compare(z, ml), reference)


@dataclass
class InverseStep:
    """One inverse-control step (a Fig. 5 row).

    Attributes
    ----------
    name : str; target, simulated, measured : (n, n) heights, mm; V : (rows, cols) V;
    method : inverse method; vs_sim, vs_target : :class:`parmslab.align.Comparison`
    (measured vs the simulation of ``V``, the paper's per-step error; measured vs target).

    Examples
    --------
    >>> import numpy as np
    >>> from parmslab.align import compare
    >>> z = np.zeros((2, 2)); c = compare(z + 1, z + np.eye(2))
    >>> InverseStep("dome", z, np.zeros((1, 1)), z, z, "optimise", c, c).vs_sim.mae
    0.5
    """

    name: str
    target: Array
    V: Voltages
    simulated: Array
    measured: Array
    method: str
    vs_sim: Any
    vs_target: Any


@_one_blas_thread
def inverse_demo(targets: dict[str, ArrayLike], device: Any, forward_model: Any, *, method: str = "optimise",
                 reference: str = "fem", n: int = 20, dwell: float = 3.0, frames: int = 1) -> list[InverseStep]:
    """Targets -> inverse -> actuate (progressive scan) -> measure (camera) -> compare.

    Parameters
    ----------
    targets : dict
        Name -> (n, n) target heights, mm (e.g. ``targets.load_all()``), in order.
    device : VirtualDevice or callable
        One device for all steps, which carries its state from step to step (a dynamic
        sequence), or a factory ``device()`` called for each step (each from flat).
    forward_model : object
        For ``method="optimise"`` (and the fallback of :func:`open_loop`).
    method : {"optimise", "mlp"}
        Inverse (:func:`open_loop`).
    reference : {"fem", "plate"}
        Simulation of the voltages (:func:`reference_surface`).
    n, dwell, frames
        Grid points per side; row time, s; scan frames per step.
    """
    from .align import compare
    from .scan import progressive
    out = []
    for name, t in targets.items():
        dev = device() if callable(device) and not hasattr(device, "apply") else device
        off = device_offset(dev, dwell)
        lo, hi = level_window(dev, off)
        t = np.asarray(t, dtype=float)
        V = open_loop(t, forward_model, method, vmin=lo, vmax=hi)
        sched = progressive(V, dwell, offset=off)
        for _ in range(int(frames)):
            dev.apply(sched)
        z = measure_camera(dev, n)
        sim = reference_surface(V, dev.geometry, n, kind=reference)
        out.append(InverseStep(name, t, V, sim, z, method, compare(z, sim), compare(z, t)))
    return out


# ===================================================================== helpers
def _predict(model: Any, V: Array) -> Array:
    """Forward model heights for a batch of voltages, (B, n, n) mm."""
    z = np.asarray(model.predict(np.asarray(V, dtype=float)), dtype=float)
    return z


def model_jacobian(model: Any, V: ArrayLike, *, step: float = 1e-3) -> Array:
    """Jacobian of the forward model's surface with respect to the pixel voltages.

    Parameters
    ----------
    model : object
        Forward model with ``predict((B, rows, cols) V) -> (B, n, n)`` heights, mm. A
        :class:`parmslab.models.ForwardMLP` (with ``torch_module``) is differentiated
        exactly by torch autograd (float64); anything else by central differences.
    V : array_like
        ``(rows, cols)`` voltages, V, where to linearise.
    step : float
        Central-difference step, V (only for models without ``torch_module``);
        near a window edge the differences are one-sided inside the window.

    Returns
    -------
    ndarray
        ``(n * n, rows * cols)`` sensitivities, mm/V (row-major grid and pixels).
    """
    V = np.asarray(V, dtype=float)
    if V.ndim != 2 or not np.all(np.isfinite(V)):
        raise ValueError(f"V must be a finite (rows, cols) array of volts, got shape {V.shape}")
    if not (isinstance(step, (int, float)) and 0 < step <= 0.1):
        raise ValueError(f"step must be in (0, 0.1] V, got {step!r}")
    jac = getattr(model, "jacobian", None)
    if callable(jac):
        return np.asarray(jac(V), dtype=float)
    tm = getattr(model, "torch_module", None)
    if callable(tm):
        try:
            import torch
            mod = tm(torch.float64)
            if all(hasattr(mod, a) for a in ("net", "x_mean", "x_std", "y_std")):
                from .control import _jacobian
                return _jacobian(mod, V.ravel())       # forward mode, one pass
            x = torch.as_tensor(V.ravel(), dtype=torch.float64)
            J = torch.autograd.functional.jacobian(lambda v: mod(v.reshape(1, -1))[0], x)
            return J.detach().numpy().reshape(-1, V.size).astype(np.float64)
        except Exception:  # not a plain module: fall back to differences
            pass
    k = V.size
    vmin = float(getattr(model, "vmin", -np.inf))
    vmax = float(getattr(model, "vmax", np.inf))
    plus = np.repeat(V.ravel()[None], k, axis=0)
    minus = plus.copy()
    idx = np.arange(k)
    hi = np.minimum(plus[idx, idx] + step, vmax)
    lo = np.maximum(minus[idx, idx] - step, vmin)
    plus[idx, idx], minus[idx, idx] = hi, lo
    z = _predict(model, np.concatenate([plus, minus]).reshape((2 * k,) + V.shape)).reshape(2 * k, -1)
    return ((z[:k] - z[k:]) / (hi - lo)[:, None]).T.copy()


def dls_step(J: Array, residual: ArrayLike, V: ArrayLike, *, damping: float = 0.05,
             weights: ArrayLike | None = None, vmin: float = -1.0, vmax: float = 1.0,
             neighbour_limit: float | None = 1.0, margin: float = 1e-3,
             gain: float = 1.0, lower: ArrayLike | None = None, upper: ArrayLike | None = None) -> Voltages:
    """One damped-least-squares correction under the device constraints.

    Parameters
    ----------
    J : ndarray
        ``(m, k)`` Jacobian, mm/V (``m`` grid points, ``k`` pixels).
    residual : array_like
        Target minus measured heights, mm, ``m`` values (any shape); NaN = no data (weight 0).
    V : array_like
        ``(rows, cols)`` voltages now, V.
    damping : float
        ``lambda / sigma_max(J)``, >= 0 (0: plain least squares).
    weights : array_like, optional
        Non-negative weights of the grid points (``m`` values).
    vmin, vmax : float
        Voltage bounds, V.
    neighbour_limit : float or None
        Limit on ``|V_a - V_b|`` of edge-adjacent pixels, V (strict: ``margin`` below it).
    margin : float
        Safety margin under the neighbour limit, V.
    gain : float
        Fraction of the correction to take, in (0, 1] ... 2.
    lower, upper : array_like, optional
        Per-pixel bounds, (rows, cols) V, inside ``[vmin, vmax]`` (equal bounds fix a pixel).

    Returns
    -------
    ndarray
        The corrected ``(rows, cols)`` voltages, V, inside the constraints.
    """
    with _single_thread():
        return _dls_step(J, residual, V, damping, weights, vmin, vmax, neighbour_limit, margin, gain,
                         lower, upper)


def _dls_step(J, residual, V, damping, weights, vmin, vmax, neighbour_limit, margin, gain,
              lower=None, upper=None) -> Voltages:
    from scipy.optimize import minimize

    V = np.asarray(V, dtype=float)
    J = np.asarray(J, dtype=float)
    r = np.asarray(residual, dtype=float).ravel()
    if J.ndim != 2 or J.shape != (r.size, V.size):
        raise ValueError(f"J must have shape (residual size, pixels) = ({r.size}, {V.size}), got {J.shape}")
    if not (math.isfinite(damping) and damping >= 0):
        raise ValueError(f"damping must be a finite number >= 0 (fraction of sigma_max), got {damping!r}")
    if not (math.isfinite(gain) and 0 < gain <= 2):
        raise ValueError(f"gain must be in (0, 2], got {gain!r}")
    w = np.ones(r.size) if weights is None else np.asarray(weights, dtype=float).ravel().copy()
    if w.shape != r.shape or np.any(~np.isfinite(w)) or np.any(w < 0):
        raise ValueError(f"weights must be {r.size} finite non-negative values")
    w[~np.isfinite(r)] = 0.0
    if w.sum() <= 0:
        raise ValueError("no grid point with data to correct against (all residuals NaN or weight 0)")
    r = np.where(np.isfinite(r), r, 0.0)
    sw = np.sqrt(w / w.mean())
    A = J * sw[:, None]
    b = r * sw
    AtA = A.T @ A
    smax2 = float(np.linalg.eigvalsh(AtA)[-1]) if A.size else 0.0     # sigma_max(A)^2
    lam2 = damping ** 2 * max(smax2, 0.0) + 1e-12
    H = AtA + lam2 * np.eye(V.size)
    c = A.T @ b
    du_free = np.linalg.solve(H, c) * gain
    x0 = V.ravel()
    lo = np.full(V.size, float(vmin)) if lower is None else np.clip(np.broadcast_to(lower, V.shape).ravel(), vmin, vmax)
    hi = np.full(V.size, float(vmax)) if upper is None else np.clip(np.broadcast_to(upper, V.shape).ravel(), vmin, vmax)
    hi = np.maximum(hi, lo)
    # constraints on x = x0 + d:  lo <= x <= hi, |D x| <= L
    cons_A = [np.eye(V.size), -np.eye(V.size)]
    cons_b = [hi - x0, x0 - lo]
    if neighbour_limit is not None and V.size > 1:
        P = neighbour_pairs(V.shape)
        D = np.zeros((len(P), V.size))
        D[np.arange(len(P)), P[:, 0]] = 1.0
        D[np.arange(len(P)), P[:, 1]] = -1.0
        Lm = float(neighbour_limit) - float(margin)
        cons_A += [D, -D]
        cons_b += [Lm - D @ x0, Lm + D @ x0]
    C = np.vstack(cons_A)
    dvec = np.concatenate(cons_b)
    if np.all(C @ du_free <= dvec + 1e-12):
        d = du_free
    else:
        # gain scales the target of the QP: minimise 1/2 d^T H d - gain c^T d
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = minimize(lambda d: 0.5 * d @ H @ d - gain * c @ d, np.zeros(V.size),
                           jac=lambda d: H @ d - gain * c, method="SLSQP",
                           constraints=[{"type": "ineq", "fun": lambda d: dvec - C @ d, "jac": lambda d: -C}],
                           options={"maxiter": 200, "ftol": 1e-12})
        d = res.x
    x = x0 + d
    if lower is not None or upper is not None:
        x = np.clip(x, lo, hi)
    out = project_voltages(x.reshape(V.shape), vmin=vmin, vmax=vmax,
                           neighbour_limit=neighbour_limit, margin=margin)
    return out


def device_offset(device: Any, dwell: float = 3.0) -> float:
    """The level offset a controller calibrates out, V (0 if none).

    The device crossbar's own calibration ``level_offset(dwell)`` when it has one
    (whatever its electrical model), else its ``ion_threshold``; 0 for a device
    without a crossbar stage.
    """
    el = getattr(device, "electrical", None)
    xb = getattr(el, "crossbar", None)
    if xb is None:
        return 0.0
    cal = getattr(xb, "level_offset", None)
    if callable(cal):
        try:
            return float(cal(dwell))
        except TypeError:
            return float(cal())
    return float(getattr(xb, "ion_threshold", 0.0) or 0.0)


#: Margin under the drive limit left for the DAC's quantisation (two LSBs of 5 V / 4095), V.
DRIVE_MARGIN = 2.5e-3


def level_window(device: Any, offset: float, vmin: float = -1.0, vmax: float = 1.0) -> tuple[float, float]:
    """The pixel levels a scan with level ``offset`` can send, V: ``|V| + offset`` inside the drive window.

    The drive window is the device's ``window`` (a :class:`~parmslab.device.SerialDevice`'s
    configured one) or the actuator's +-1 V, less :data:`DRIVE_MARGIN`; intersected
    with ``[vmin, vmax]``. ValueError when the offset leaves no window.
    """
    from .actuator import V_MAX, V_MIN
    lo_d, hi_d = getattr(device, "window", (V_MIN, V_MAX))
    off = float(offset)
    if off > 0:
        lo = max(float(vmin), float(lo_d) + off + DRIVE_MARGIN)
        hi = min(float(vmax), float(hi_d) - off - DRIVE_MARGIN)
    else:
        lo, hi = max(float(vmin), float(lo_d)), min(float(vmax), float(hi_d))
    if not hi - lo > 0.05:
        raise ValueError(f"the device's level offset {off:.3f} V leaves no pixel window inside its drive window "
                         f"[{lo_d:g}, {hi_d:g}] V (got [{lo:.3f}, {hi:.3f}] V); pass plan=callable(V) -> Schedule")
    return lo, hi


def measure_camera(device: Any, n: int = 20, **to_grid_kwargs: Any) -> Array:
    """Measure a virtual device with its camera stage and the whole align chain.

    ``align.to_grid(device.measure(), device.geometry, n)``: (n, n) heights, mm, NaN
    where the camera had no data (warnings about such holes are silenced: the NaNs
    are the flag).
    """
    from .align import to_grid
    cloud = device.measure()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        hg = to_grid(cloud, device.geometry, n, **to_grid_kwargs)
    return np.asarray(hg, dtype=float).view(np.ndarray).copy()


@_one_blas_thread
def open_loop(target: ArrayLike, forward_model: Any, method: str = "optimise", *, vmin: float = -1.0,
              vmax: float = 1.0, neighbour_limit: float | None = 1.0, margin: float = 1e-3,
              weights: ArrayLike | None = None, iterations: int = 10) -> Voltages:
    """Open-loop voltages for a target through the forward model (what the paper does).

    A :class:`~parmslab.models.ForwardMLP` goes through :func:`parmslab.control.inverse`
    (``method`` "optimise" or "mlp"); any other model (e.g. :class:`PlateSurrogate`) by
    constrained Gauss-Newton (:func:`dls_step` on the model's own residual, damping
    1e-3, ``iterations`` steps; one is exact for a linear model). Returns (rows, cols) V.
    """
    t = np.asarray(target, dtype=float)
    if callable(getattr(forward_model, "torch_module", None)):
        from .control import default_models, inverse
        inv = None
        if method == "mlp":
            inv = default_models()[1]
        return np.asarray(inverse(t, method, forward=forward_model, inverse_model=inv, vmin=vmin, vmax=vmax,
                                  neighbour_limit=neighbour_limit, margin=margin, weights=weights), dtype=float)
    if method not in ("optimise", "optimize"):
        raise ValueError(f"method {method!r} needs a ForwardMLP and the shipped inverse model; "
                         f"{type(forward_model).__name__} supports only 'optimise'")
    g = forward_model.geometry
    V = np.zeros(g.shape)
    for _ in range(int(iterations)):
        z = _predict(forward_model, V[None])[0]
        Vn = dls_step(model_jacobian(forward_model, V), t - z, V, damping=1e-3, weights=weights, vmin=vmin,
                      vmax=vmax, neighbour_limit=neighbour_limit, margin=margin)
        if np.abs(Vn - V).max() < 1e-6:
            V = Vn
            break
        V = Vn
    return V


# ============================================================ identification
@dataclass
class UnitEstimate:
    """Per-pixel response of the device identified from its measurements.

    The state of a pixel is expressed as its **model-equivalent voltage** ``u``: the
    voltages for which the forward model predicts the measured surface
    (:func:`equivalent_voltages`). One application of the commanded voltages ``V``
    moves it as a first-order system

        u_next = memory * u + gain * V + bias          (per pixel; ``memory`` shared)

    which covers a static unit with its own per-pixel gain and pre-curvature
    (``memory = 0``: ``u = gain V + bias``) as well as pixels that charge only part of
    the way in one frame and hold their charge (``memory = 1 - alpha``, the charged
    fraction ``alpha``). The parameters are fitted by ridge-regularised least
    squares to every transition ``(u, V, u_next)`` seen so far (older ones weighted
    by ``forget`` per application), with priors: ``gain`` close to ``1 - memory``
    (a unit's gain near 1; sd ``prior_gain_sd``), ``bias`` near 0 (sd ``prior_bias_sd`` V)
    and ``memory`` weakly near ``prior_memory``. The common shortfall of the first
    application is so attributed to the charging (memory), the per-pixel spread to
    the gain; from the second application on the data separate them.

    Attributes
    ----------
    memory : float
        Fraction of the state kept through one application, in [0, 0.95].
    gain : ndarray
        (rows, cols) response to the commanded voltage, dimensionless, >= 0.05.
    bias : ndarray
        (rows, cols) constant term, V.
    transitions : list of (u, V, u_next, mask)
        The data, each (rows, cols) V (``mask``: the pixels used).

    Examples
    --------
    >>> import numpy as np
    >>> est = UnitEstimate.prior((2, 2))
    >>> rng = np.random.default_rng(0)
    >>> u = np.zeros((2, 2))
    >>> for _ in range(8):                                # a static unit: u_next = 0.8 V + 0.05
    ...     V = rng.uniform(-0.5, 0.5, (2, 2)); un = 0.8 * V + 0.05
    ...     est = est.update(u, V, un); u = un
    >>> bool(np.allclose(est.predict(u, V), 0.8 * V + 0.05, atol=0.02))
    True
    """

    memory: float
    gain: Array
    bias: Array
    transitions: list = field(default_factory=list)
    prior_memory: float = 0.3
    prior_memory_sd: float = 0.5
    prior_gain_sd: float = 0.1
    prior_bias_sd: float = 0.05
    noise_sd: float = 0.02
    forget: float = 0.7

    @classmethod
    def prior(cls, shape: tuple[int, int], **kw: Any) -> "UnitEstimate":
        """The estimate before any measurement: a static ideal unit."""
        return cls(0.0, np.ones(shape), np.zeros(shape), [], **kw)

    def predict(self, u: ArrayLike, V: ArrayLike) -> Array:
        """State after applying ``V`` from state ``u``, V."""
        return self.memory * np.asarray(u, float) + self.gain * np.asarray(V, float) + self.bias

    def hold(self, u: ArrayLike) -> Array:
        """The commanded voltages that keep state ``u``, V."""
        return ((1.0 - self.memory) * np.asarray(u, float) - self.bias) / self.gain

    def update(self, u: ArrayLike, V: ArrayLike, u_next: ArrayLike, mask: ArrayLike | None = None) -> "UnitEstimate":
        """A new estimate with the transition ``(u, V, u_next)`` added and the fit redone.

        ``mask`` (rows, cols) bool: the pixels whose transition is data (False: left
        out, e.g. pixels that were not driven and held).
        """
        from dataclasses import replace
        m = np.ones(np.shape(V), bool) if mask is None else np.asarray(mask, bool)
        tr = list(self.transitions) + [(np.array(u, float), np.array(V, float), np.array(u_next, float), m)]
        est = replace(self, transitions=tr)
        est._fit()
        return est

    def _fit(self) -> None:
        shape = self.gain.shape
        k = int(np.prod(shape))
        # unknowns theta = [memory, gain_1..k, bias_1..k]
        rows, rhs, wts = [], [], []
        n_tr = len(self.transitions)
        for j, (u, V, un, m) in enumerate(self.transitions):
            w = self.forget ** (n_tr - 1 - j) / self.noise_sd ** 2 * m.ravel()
            A = np.zeros((k, 1 + 2 * k))
            A[:, 0] = u.ravel()
            A[np.arange(k), 1 + np.arange(k)] = V.ravel()
            A[np.arange(k), 1 + k + np.arange(k)] = 1.0
            rows.append(A)
            rhs.append(un.ravel())
            wts.append(np.broadcast_to(w, (k,)).astype(float))
        # priors: gain_i + memory = 1, bias_i = 0, memory = prior
        Pg = np.zeros((k, 1 + 2 * k))
        Pg[:, 0] = 1.0
        Pg[np.arange(k), 1 + np.arange(k)] = 1.0
        Pb = np.zeros((k, 1 + 2 * k))
        Pb[np.arange(k), 1 + k + np.arange(k)] = 1.0
        Pm = np.zeros((1, 1 + 2 * k))
        Pm[0, 0] = 1.0
        rows += [Pg, Pb, Pm]
        rhs += [np.ones(k), np.zeros(k), np.array([self.prior_memory])]
        wts += [np.full(k, 1 / self.prior_gain_sd ** 2), np.full(k, 1 / self.prior_bias_sd ** 2),
                np.array([1 / self.prior_memory_sd ** 2])]
        A = np.vstack(rows)
        b = np.concatenate(rhs)
        sw = np.sqrt(np.concatenate(wts))
        theta = np.linalg.lstsq(A * sw[:, None], b * sw, rcond=None)[0]
        self.memory = float(np.clip(theta[0], 0.0, 0.95))
        self.gain = np.clip(theta[1:1 + k], 0.05, None).reshape(shape)
        self.bias = theta[1 + k:].reshape(shape)


def equivalent_voltages(model: Any, z: ArrayLike, u0: ArrayLike | None = None, *, iterations: int = 5,
                        damping: float = 1e-5) -> Array:
    """The model-equivalent voltages of a measured surface: ``argmin_u ||f(u) - z||^2``.

    Gauss-Newton through the forward model ``f`` (Levenberg damping ``damping`` x
    sigma_max, no neighbour limit, ``u`` inside the model's window ``vmin..vmax``),
    from ``u0`` (default 0). NaN heights (no data) are ignored. Returns (rows, cols) V.
    """
    z = np.asarray(z, dtype=float)
    g = forward_geometry(model)
    bounds = (float(getattr(model, "vmin", -1.0)), float(getattr(model, "vmax", 1.0)))
    u = np.zeros(g.shape) if u0 is None else np.clip(np.asarray(u0, dtype=float), *bounds)
    ok = np.isfinite(z).ravel()
    if not ok.any():
        raise ValueError("no grid point with data to estimate the pixel state from")
    zf = np.where(ok, z.ravel(), 0.0)
    for _ in range(int(iterations)):
        f = _predict(model, u[None])[0].ravel()
        J = model_jacobian(model, u)[ok]
        r = (zf - f)[ok]
        H = J.T @ J
        lam = damping * float(np.linalg.eigvalsh(H)[-1]) + 1e-12
        du = np.linalg.solve(H + lam * np.eye(H.shape[0]), J.T @ r)
        u = np.clip(u + du.reshape(u.shape), *bounds)
        if np.abs(du).max() < 1e-4:
            break
    return u


def forward_geometry(model: Any) -> Any:
    g = getattr(model, "geometry", None)
    if g is None:
        from .geometry import ArrayGeometry
        g = ArrayGeometry()
    return g


class DeviceResponse:
    """The virtual device's own steady response as a forward model: ``V -> shape(unit.effective(V))``.

    What the device would show if every pixel reached its commanded voltage (no
    charging lag, no crosstalk): the unit's gain and pre-curvature through its shape
    stage, sampled on ``sampling_grid(n)``. Used for the **achievable floor** of a
    target (:func:`achievable`). A linear shape stage (:class:`~parmslab.device.PlateShape`)
    is tabulated exactly (one solve per pixel); any other stage is called per
    prediction and differentiated by central differences (slow for the FEM).
    """

    kind = "forward"
    field = "z"

    def __init__(self, device: Any, n: int = 20) -> None:
        from .device.stages import PlateShape
        self.device = device
        self.geometry = device.geometry
        self.n = int(n)
        self.vmin, self.vmax = -1.0, 1.0
        self.unit = device.unit
        self._X, self._Y = self.geometry.sampling_grid(self.n)
        shape = device.shape_model
        self._linear = isinstance(shape, PlateShape)
        if self._linear:
            k = self.geometry.rows * self.geometry.cols
            G = np.zeros((self.n * self.n, k))
            for p in range(k):
                e = np.zeros(k)
                e[p] = 1.0
                G[:, p] = shape(e.reshape(self.geometry.shape), self.geometry, None).z(self._X, self._Y).ravel()
            self._G = G
            self._z0 = G @ self.unit.offset.ravel()
            self._Gu = G * self.unit.gain.ravel()[None, :]

    def predict(self, V: ArrayLike) -> Array:
        a = np.asarray(V, dtype=float)
        single = a.ndim == 2
        b = a.reshape(1, -1) if single else a.reshape(a.shape[0], -1)
        if self._linear:
            z = (b @ self._Gu.T + self._z0).reshape(-1, self.n, self.n)
        else:
            sm = self.device.shape_model
            z = np.stack([sm(self.unit.effective(v.reshape(self.geometry.shape)), self.geometry, None)
                          .z(self._X, self._Y) for v in b])
        return z[0] if single else z

    def jacobian(self, V: ArrayLike | None = None) -> Array:
        if self._linear:
            return self._Gu.copy()
        V = np.asarray(V, dtype=float)

        class _P:   # central differences through predict
            pass
        p = _P()
        p.predict, p.vmin, p.vmax = self.predict, self.vmin, self.vmax
        return model_jacobian(p, V, step=1e-2)


@dataclass
class Achievable:
    """The best a device can do for a target: voltages, surface and its RMSE (the floor), mm."""

    V: Voltages
    surface: Array
    rmse: float


def achievable(target: ArrayLike, device: Any, *, n: int | None = None, vmin: float = -1.0, vmax: float = 1.0,
               neighbour_limit: float | None = 1.0, margin: float = 1e-3, iterations: int = 10,
               dwell: float = 3.0, window: str = "actuator") -> Achievable:
    """The achievable floor of a target on a virtual device: the best RMSE any admissible voltages reach.

    ``control.inverse(target, "optimise", forward=DeviceResponse(device))``
    (constrained Gauss-Newton, :func:`open_loop`) on the device's own response
    (:class:`DeviceResponse`: its unit and shape stage, every pixel at the given
    voltage) under the neighbour limit, with the pixel voltages in
    ``window="actuator"``: ``[vmin, vmax]`` (the actuator's +-1 V by default: what
    any addressing could give the pixels, so the floor is a lower bound for every
    device whose pixels stay in that window), or ``window="levels"``: the levels the
    closed loop may command (shrunk by the device's level offset, see
    :func:`level_window`). For a linear shape stage the problem is a convex QP,
    solved exactly. Targets no voltage can make (letters, steps) have a floor > 0;
    it is what a fair comparison subtracts (:attr:`ClosedLoopResult.excess`).
    """
    t = np.asarray(target, dtype=float)
    nn = int(n if n is not None else t.shape[0])
    resp = DeviceResponse(device, nn)
    if window == "levels":
        vmin, vmax = level_window(device, device_offset(device, dwell), vmin, vmax)
    elif window != "actuator":
        raise ValueError(f"window must be 'actuator' or 'levels', got {window!r}")
    from .control import inverse
    V = np.asarray(inverse(t, "optimise", forward=resp, vmin=vmin, vmax=vmax, neighbour_limit=neighbour_limit,
                           margin=margin), dtype=float)
    z = resp.predict(V)
    return Achievable(V, z, float(np.sqrt(np.mean((z - t) ** 2))))


# ====================================================================== result
@dataclass
class ClosedLoopResult:
    """History of a closed-loop run: iteration 0 is the open loop.

    Attributes
    ----------
    target : ndarray
        (n, n) target heights, mm.
    V : ndarray
        (n_iter + 1, rows, cols) voltages applied at each iteration, V.
    measured : ndarray
        (n_iter + 1, n, n) measured heights after each application, mm (NaN: no data).
    predicted : ndarray
        (n_iter + 1, n, n) forward-model heights for each ``V``, mm.
    rmse : ndarray
        (n_iter + 1,) RMSE of measured vs target over the points with data, mm.
    mae : ndarray
        (n_iter + 1,) mean absolute error, mm.
    constraints : list of ConstraintReport
        Bounds and neighbour limit of every applied ``V``.
    seconds : float
        Wall time of the run, s.
    info : dict
        Settings (damping, gain, offset, measurement).

    Examples
    --------
    >>> import numpy as np
    >>> r = ClosedLoopResult(np.zeros((2, 2)), np.zeros((1, 1, 1)), np.ones((1, 2, 2)),
    ...                      np.zeros((1, 2, 2)), np.array([1.0]), np.array([1.0]), [])
    >>> r.open_loop_rmse, r.final_rmse, r.improvement
    (1.0, 1.0, 1.0)
    """

    target: Array
    V: Array
    measured: Array
    predicted: Array
    rmse: Array
    mae: Array
    constraints: list[ConstraintReport]
    seconds: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)
    floor: float = float("nan")
    estimate: Any = None

    @property
    def n_iter(self) -> int:
        """Corrections made (iterations after the open loop)."""
        return len(self.rmse) - 1

    @property
    def open_loop_rmse(self) -> float:
        """RMSE of the open-loop application, mm."""
        return float(self.rmse[0])

    @property
    def final_rmse(self) -> float:
        """RMSE after the last correction, mm."""
        return float(self.rmse[-1])

    @property
    def improvement(self) -> float:
        """``final_rmse / open_loop_rmse`` (the issue asks for <= 0.5)."""
        return float(self.rmse[-1] / self.rmse[0]) if self.rmse[0] > 0 else float("nan")

    @property
    def best(self) -> int:
        """Iteration with the lowest measured RMSE."""
        return int(np.argmin(self.rmse))

    @property
    def excess(self) -> Array:
        """RMSE above the achievable floor per iteration, mm: ``sqrt(max(rmse^2 - floor^2, 0))``.

        For a convex achievable set (a linear shape stage under the window and
        neighbour constraints) and its best surface ``z*`` (:func:`achievable`),
        ``||t - z||^2 >= floor^2 + ||z - z*||^2``, so this is a lower bound on the
        distance between the measured surface and the best achievable one. NaN
        when no floor was given (``closed_loop(..., floor=...)``).
        """
        f = float(self.floor)
        return np.sqrt(np.maximum(np.asarray(self.rmse, float) ** 2 - f * f, 0.0))

    @property
    def fair_improvement(self) -> float:
        """``excess[-1] / excess[0]``: the improvement over what the device can achieve at all."""
        e = self.excess
        return float(e[-1] / e[0]) if e[0] > 0 else float("nan")

    def summary(self) -> str:
        steps = ", ".join(f"{r:.2f}" for r in self.rmse)
        s = (f"RMSE per iteration [{steps}] mm: open loop {self.open_loop_rmse:.2f} mm -> "
             f"{self.final_rmse:.2f} mm after {self.n_iter} corrections ({100 * self.improvement:.0f} %)")
        if math.isfinite(self.floor):
            s += (f"; floor {self.floor:.2f} mm, excess {self.excess[0]:.2f} -> {self.excess[-1]:.2f} mm "
                  f"({100 * self.fair_improvement:.0f} %)")
        return s


# ================================================================= closed loop
@_one_blas_thread
def closed_loop(target: ArrayLike, device: Any, forward_model: Any, n_iter: int = 3, *,
                V0: ArrayLike | str = "optimise", measure: Union[str, Callable[[Any], Array]] = "camera",
                plan: Optional[Callable[[Voltages], Any]] = None, dwell: float = 3.0,
                damping: float = 0.05, gain: float = 1.0, weights: ArrayLike | None = None,
                vmin: float = -1.0, vmax: float = 1.0, neighbour_limit: float | None = 1.0,
                margin: float = 1e-3, reset: bool | str = False, settle: float = 0.0,
                frames: int = 1, safeguard: bool = True, identify: bool = True,
                estimate: Optional[UnitEstimate] = None, ratchet: Optional[bool] = None,
                floor: Union[None, float, str] = None) -> ClosedLoopResult:
    """Measure, compare with the target, correct through the forward model's Jacobian, repeat.

    With ``identify=True`` (default) every measurement is also turned into the
    pixels' model-equivalent voltages (:func:`equivalent_voltages`) and the device's
    per-pixel response is identified from them (:class:`UnitEstimate`: per-pixel
    gain and offset, and how much of the previous state one application keeps,
    which is what a charging lag and the mechanical memory look like). The
    correction is then a damped least-squares step on the measured error through
    the model's Jacobian scaled by the identified gains, taken from the voltages that
    would hold the present state (not from the last command: the device carries its
    state from frame to frame). ``identify=False`` is the plain scheme (model
    Jacobian, step from the last command).

    Parameters
    ----------
    target : array_like
        (n, n) target heights on ``geometry.sampling_grid(n)``, mm, relative to the pin
        (``n`` the forward model's grid).
    device : VirtualDevice or SerialDevice-like
        Has ``apply(schedule)`` (and ``geometry``; ``measure()`` for the camera chain).
    forward_model : object
        ``predict((B, rows, cols) V) -> (B, n, n)`` heights, mm (e.g. a ForwardMLP).
    n_iter : int
        Corrections after the open-loop application, 0..50.
    V0 : array_like or {"optimise", "mlp"}
        Open-loop voltages, V, or the inverse method (:func:`parmslab.control.inverse`
        through ``forward_model``; ``"mlp"`` uses the shipped inverse model).
    measure : {"camera", "grid"} or callable
        ``"camera"``: :func:`measure_camera` (depth camera + align chain); ``"grid"``:
        ``device.measure_grid(n)``; a callable ``measure(device) -> (n, n)`` heights, mm.
    plan : callable, optional
        ``plan(V) -> Schedule``; default ``scan.progressive(V, dwell, offset=device_offset(device))``.
    dwell : float
        Row time of the default progressive scan, s.
    damping : float
        Damping ``lambda / sigma_max(J)`` of the least-squares correction, >= 0.
    gain : float
        Fraction of each correction to apply, in (0, 2].
    weights : array_like, optional
        (n, n) non-negative weights of the grid points.
    vmin, vmax : float
        Voltage bounds, V (default the paper's [-1, 1]).
    neighbour_limit : float or None
        Strict limit on ``|V_a - V_b|`` between edge-adjacent pixels, V (default 1).
    margin : float
        Margin under the neighbour limit, V.
    reset : bool or "each"
        Call ``device.reset()`` before the open-loop application (``"each"``: before
        every application, so each starts discharged and flat).
    settle : float
        Virtual seconds to let pass (``device.idle``) before each measurement, s.
    frames : int
        Scan frames per application, 1..20 (each frame moves the pixels a further
        step toward their levels: the pixels carry charge from one frame to the next).
    safeguard : bool
        Line search on the measured error: a correction that made the measured RMSE
        worse makes the next one half as long (and, with ``identify=False``, start
        again from the best voltages so far); each improvement lets it grow back.
    identify : bool
        Identify the device's per-pixel response from the measurements (see above).
    estimate : UnitEstimate, optional
        Start from this identification (e.g. ``previous_result.estimate`` in a
        dynamic sequence on the same device); default the prior of an ideal unit.
    ratchet : bool, optional
        The pixels hold their charge and move only toward a level driven beyond
        their present state from the zero side (a positive level raises a pixel, a
        negative one lowers it; a pixel at 0 V is not connected and holds), as with
        a calibrated level offset (a redox dead band or a charge-transfer
        overpotential). The correction then lowers a positive pixel by driving it
        just below 0 V or holds it, whichever is nearer the least-squares step, and
        the identification uses only the pixels that moved. Default: True when the
        device has a level offset (:func:`device_offset` > 0).
    floor : float, "device" or None
        The target's achievable floor, mm (stored in the result for
        :attr:`ClosedLoopResult.excess`); ``"device"`` computes it with
        :func:`achievable` (virtual devices only): the best RMSE of this unit with its
        pixel voltages anywhere in the actuator's +-1 V window (a lower bound).

    Returns
    -------
    ClosedLoopResult

    Raises
    ------
    DeviceError
        From the device, with ``.iteration`` (0 = open loop) and ``.partial``
        (a :class:`ClosedLoopResult` of the iterations completed, or None).
    """
    from .device import DeviceError
    from .scan import progressive

    t0 = time.perf_counter()
    if isinstance(n_iter, bool) or not isinstance(n_iter, (int, np.integer)) or not 0 <= n_iter <= 50:
        raise ValueError(f"n_iter must be an int in 0..50 corrections, got {n_iter!r}")
    if not hasattr(forward_model, "predict"):
        raise TypeError(f"forward_model must have predict(V_batch), got {type(forward_model).__name__}")
    if not hasattr(device, "apply"):
        raise TypeError(f"device must have apply(V_or_schedule), got {type(device).__name__}")
    if not (isinstance(dwell, (int, float)) and 0.001 <= dwell <= 3600):
        raise ValueError(f"dwell must be a row time in [0.001, 3600] s, got {dwell!r}")
    if not (isinstance(settle, (int, float)) and 0 <= settle <= 1e6):
        raise ValueError(f"settle must be in [0, 1e6] s, got {settle!r}")
    if not (np.isfinite(vmin) and np.isfinite(vmax) and vmin < vmax):
        raise ValueError(f"need finite vmin < vmax (V), got vmin={vmin!r}, vmax={vmax!r}")
    if estimate is not None and not isinstance(estimate, UnitEstimate):
        raise TypeError(f"estimate must be a UnitEstimate (e.g. result.estimate), got {type(estimate).__name__}")
    g = getattr(device, "geometry", None) or getattr(forward_model, "geometry", None)
    if g is None:
        from .geometry import ArrayGeometry
        g = ArrayGeometry()
    try:
        t = np.asarray(target, dtype=float)
    except (TypeError, ValueError):
        raise TypeError("target must be an array of heights (mm)") from None
    n = int(getattr(forward_model, "n", t.shape[0] if t.ndim == 2 else 0))
    if t.shape == (n, n, 3):
        t = t[..., 2]
    if t.shape != (n, n):
        raise ValueError(f"target must be an ({n}, {n}) height map in mm for the forward model's grid, got {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("target contains NaN or inf (mm)")
    offset = device_offset(device, dwell) if plan is None else 0.0
    vmin, vmax = level_window(device, offset, vmin, vmax)
    if ratchet is None:
        ratchet = bool(device_offset(device, dwell) > 0)
    if reset not in (True, False, "each"):
        raise ValueError(f"reset must be True, False or 'each', got {reset!r}")
    if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or not 1 <= frames <= 20:
        raise ValueError(f"frames must be an int in 1..20, got {frames!r}")
    if isinstance(floor, str):
        if floor != "device":
            raise ValueError(f"floor must be a number (mm), 'device' or None, got {floor!r}")
        if not (hasattr(device, "unit") and hasattr(device, "shape_model")):
            raise TypeError(f"floor='device' needs a VirtualDevice (unit and shape stage), got {type(device).__name__}")
        floor_mm = achievable(t, device, n=n, neighbour_limit=neighbour_limit, margin=margin).rmse
    elif floor is None:
        floor_mm = float("nan")
    else:
        floor_mm = float(floor)
        if not (math.isfinite(floor_mm) and floor_mm >= 0):
            raise ValueError(f"floor must be a finite RMSE >= 0 mm, got {floor!r}")
    # open-loop voltages
    if isinstance(V0, str):
        if V0 not in ("optimise", "optimize", "mlp"):
            raise ValueError(f"V0 must be voltages (V) or 'optimise' / 'mlp', got {V0!r}")
        V = open_loop(t, forward_model, V0, vmin=vmin, vmax=vmax, neighbour_limit=neighbour_limit,
                      margin=margin, weights=weights)
    else:
        V = g.check_voltages(V0, -1.0, 1.0, name="V0")
    V = project_voltages(V, vmin=vmin, vmax=vmax, neighbour_limit=neighbour_limit, margin=margin)
    if plan is None:
        def plan(v):
            return progressive(v, dwell, offset=offset)
    if isinstance(measure, str) and measure in ("camera", "grid") and \
            not hasattr(device, "measure" if measure == "camera" else "measure_grid"):
        raise TypeError(f"device {type(device).__name__} has no {'measure' if measure == 'camera' else 'measure_grid'}(); "
                        "pass measure=callable(device) -> (n, n) heights in mm (e.g. a RealSense capture)")
    if measure == "camera":
        def measure_fn(dev):
            return measure_camera(dev, n)
    elif measure == "grid":
        def measure_fn(dev):
            return np.asarray(dev.measure_grid(n), dtype=float)
    elif callable(measure):
        measure_fn = measure
    else:
        raise ValueError(f"measure must be 'camera', 'grid' or a callable(device) -> ({n}, {n}) mm, got {measure!r}")

    Vs: list[Array] = []
    zs: list[Array] = []
    preds: list[Array] = []
    rmses: list[float] = []
    maes: list[float] = []
    reports: list[ConstraintReport] = []
    info = {"window_V": (vmin, vmax), "frames": frames, "reset": reset, "safeguard": safeguard,
            "damping": damping, "gain": gain, "offset_V": offset, "dwell_s": dwell, "identify": identify, "ratchet": ratchet,
            "measure": measure if isinstance(measure, str) else getattr(measure, "__name__", "callable")}
    est = estimate if estimate is not None else UnitEstimate.prior(g.shape)

    def partial():
        k = len(zs)
        if k == 0:
            return None
        return ClosedLoopResult(t, np.array(Vs[:k]), np.array(zs), np.array(preds[:k]), np.array(rmses),
                                np.array(maes), reports[:k], time.perf_counter() - t0, info, floor_mm,
                                est if identify else None)

    def checked(z, k):
        z = np.asarray(z, dtype=float)
        if z.shape != (n, n):
            raise ValueError(f"measure returned shape {z.shape}, expected ({n}, {n}) heights in mm")
        if not np.isfinite(z).any():
            raise ValueError(f"measurement at iteration {k} has no grid point with data")
        return z

    def device_call(k, fn):
        try:
            return fn()
        except DeviceError as e:
            err = DeviceError(f"closed loop stopped at iteration {k} of {n_iter} "
                              f"({'open loop' if k == 0 else f'correction {k}'}): {e}", code=getattr(e, "code", None))
            err.iteration = k
            err.partial = partial()
            raise err from e

    if reset and hasattr(device, "reset"):
        device.reset()
    u_prev = None
    u_start = None
    if identify:      # the state before the open loop (flat after a reset; a previous shape in a sequence)
        u_prev = u_start = equivalent_voltages(forward_model, checked(device_call(0, lambda: measure_fn(device)), 0))
    best = (V.copy(), None, math.inf)
    scale = 1.0
    for k in range(n_iter + 1):
        rep = check_constraints(V, vmin, vmax, neighbour_limit)
        if not rep.satisfied:  # cannot happen after the projection; never send it
            raise RuntimeError(f"internal error: voltages violate the constraints at iteration {k}: {rep}")
        Vs.append(V.copy())
        reports.append(rep)
        preds.append(_predict(forward_model, V[None])[0])

        def actuate_and_measure():
            if reset == "each" and k > 0 and hasattr(device, "reset"):
                device.reset()
            sched = plan(V)
            for _ in range(int(frames)):
                device.apply(sched)
            if settle > 0 and hasattr(device, "idle"):
                device.idle(float(settle))
            return measure_fn(device)
        z = checked(device_call(k, actuate_and_measure), k)
        ok = np.isfinite(z)
        e_map = z - t
        zs.append(z)
        rmses.append(float(np.sqrt(np.mean(e_map[ok] ** 2))))
        maes.append(float(np.mean(np.abs(e_map[ok]))))
        if identify:
            u_k = equivalent_voltages(forward_model, z, u0=u_prev)
            u_from = u_start if reset == "each" else u_prev
            moved = _moves(V, est.hold(u_from)) if ratchet and reset != "each" else None
            est = est.update(u_from, V, u_k, moved)
            u_prev = u_k
        if k == n_iter:
            break
        # safeguard (a line search on the measured error): a correction that made the
        # measured surface worse makes the next step half as long
        improved = rmses[-1] <= best[2]
        if improved:
            best = (V.copy(), z, rmses[-1])
        if safeguard:
            scale = min(1.0, scale * 1.5) if improved else scale * 0.5
        step_gain = min(2.0, gain * scale)
        if identify:
            if reset == "each":
                base, J = est.hold(u_start), model_jacobian(forward_model, _clip_model(forward_model, u_start))
            else:
                base, J = est.hold(u_k), model_jacobian(forward_model, _clip_model(forward_model, u_k))
            J = J * est.gain.ravel()[None, :]
            if reset == "each":     # from flat: the model of the whole application, not of the step
                resid = t - z + (J @ (V - base).ravel()).reshape(t.shape)
            else:
                resid = t - z
            V = dls_step(J, resid, base, damping=damping, weights=weights, vmin=vmin, vmax=vmax,
                         neighbour_limit=neighbour_limit, margin=margin, gain=step_gain)
            if ratchet and reset != "each":
                V = _ratchet_step(J, resid, base, V, damping=damping, weights=weights, vmin=vmin, vmax=vmax,
                                  neighbour_limit=neighbour_limit, margin=margin, gain=step_gain)
        else:
            Vb, zb, _ = best if safeguard else (V, z, None)
            J = model_jacobian(forward_model, Vb)
            V = dls_step(J, t - zb, Vb, damping=damping, weights=weights, vmin=vmin, vmax=vmax,
                         neighbour_limit=neighbour_limit, margin=margin, gain=step_gain)
    return ClosedLoopResult(t, np.array(Vs), np.array(zs), np.array(preds), np.array(rmses), np.array(maes),
                            reports, time.perf_counter() - t0, info, floor_mm, est if identify else None)


_MOVE_TOL = 2e-3      # V: a level closer to 0 is not connected by the scan (half an LSB is 1.2 mV)
_CROSS = 0.02         # V: the level just across 0 that lowers a positive pixel (raises a negative one)


def _moves(V: Array, s: Array, tol: float = _MOVE_TOL) -> NDArray[np.bool_]:
    """Pixels that a ratchet device moves: a positive level above the state, or a negative one below it."""
    V = np.asarray(V, float)
    s = np.asarray(s, float)
    return ((V > tol) & (V > s)) | ((V < -tol) & (V < s))


def _ratchet_step(J: Array, resid: Array, s: Array, V_lin: Array, **kw: Any) -> Voltages:
    """The least-squares correction made realisable on a ratchet device.

    ``V_lin`` is the step of the (two-way) lag model from the holding voltages ``s``.
    A pixel it would not move (a positive level below a positive state, or a
    negative one above a negative state) is either held (0 V: not connected) or
    driven just across 0 V (``-sign(s) * _CROSS``: moves it toward 0), whichever
    state change is nearer the model's; the others are then re-solved, kept on their
    moving side, with the held pixels' columns out of the model.
    """
    s = np.asarray(s, float)
    mov = _moves(V_lin, s)
    lo = np.full(s.shape, kw["vmin"])
    hi = np.full(s.shape, kw["vmax"])
    Jq = J.copy()
    for idx in zip(*np.nonzero(~mov)):
        f = np.ravel_multi_index(idx, s.shape)
        si = s[idx]
        want = V_lin[idx] - si                        # state change of the lag model, in command volts
        vc = -math.copysign(_CROSS, si) if abs(si) > _CROSS else 0.0
        cross = vc - si
        if vc != 0.0 and abs(want - cross) < abs(want):
            lo[idx] = hi[idx] = vc                     # drive just across 0 V: the pixel moves toward 0
        else:
            lo[idx] = hi[idx] = 0.0                    # not connected: holds
            Jq[:, f] = 0.0
    for idx in zip(*np.nonzero(mov)):                  # moving pixels stay on their moving side
        if V_lin[idx] > 0:
            lo[idx] = max(s[idx], 0.0) + 2 * _MOVE_TOL
        else:
            hi[idx] = min(s[idx], 0.0) - 2 * _MOVE_TOL
        if lo[idx] > hi[idx]:
            lo[idx] = hi[idx] = 0.0
            Jq[:, np.ravel_multi_index(idx, s.shape)] = 0.0
    return dls_step(Jq, resid, s, lower=lo, upper=hi, **kw)


def _clip_model(model: Any, V: Array) -> Array:
    """``V`` clipped to the model's input window (where its Jacobian is meaningful)."""
    return np.clip(V, float(getattr(model, "vmin", -1.0)), float(getattr(model, "vmax", 1.0)))


# =============================================================== demo helpers
def closed_loop_demo(targets: dict[str, ArrayLike], device: Any, forward_model: Any, *, sequence: bool = False,
                     n_iter: int = 3, measure: Union[str, Callable[[Any], Array]] = "camera",
                     floor: Union[None, float, str] = "device", **kwargs: Any) -> dict[str, ClosedLoopResult]:
    """The closed loop on several targets: each on a fresh device, or as one dynamic sequence.

    Parameters
    ----------
    targets : dict
        Name -> (n, n) target heights, mm, in order.
    device : callable or device
        A factory ``device()`` (a fresh device per target; once for a sequence) or one
        device (used for every target, which then carries its state).
    forward_model : object
        The controller's model.
    sequence : bool
        One device through all targets in order, each step starting from the previous
        shape and from the previous step's identification (:class:`UnitEstimate`).
    n_iter, measure, floor, **kwargs
        Passed to :func:`closed_loop`.

    Returns
    -------
    dict
        Name -> :class:`ClosedLoopResult`.
    """
    factory = callable(device) and not hasattr(device, "apply")
    dev = device() if (factory and sequence) else device
    out: dict[str, ClosedLoopResult] = {}
    est = None
    for name, t in targets.items():
        d = device() if (factory and not sequence) else dev
        r = closed_loop(t, d, forward_model, n_iter, measure=measure, floor=floor,
                        estimate=est if sequence else None, **kwargs)
        if sequence:
            est = r.estimate
        out[name] = r
    return out


def closed_loop_table(results: dict[Any, ClosedLoopResult], limit: float = 0.5) -> str:
    """A markdown table of closed-loop results (key -> result): RMSE, floor, both ratios, pass/fail.

    ``pass`` is the fair criterion: ``excess[-1] <= limit * excess[0]`` (see
    :attr:`ClosedLoopResult.excess`), or the plain ratio when no floor is known.
    """
    rows = ["| run | open loop RMSE (mm) | after corrections (mm) | floor (mm) | final / open | "
            "excess final / open | criterion |", "| --- | ---: | ---: | ---: | ---: | ---: | --- |"]
    for key, r in results.items():
        name = " ".join(str(k) for k in key) if isinstance(key, tuple) else str(key)
        fair = r.fair_improvement if math.isfinite(r.floor) else r.improvement
        ok = fair <= limit
        rows.append(f"| {name} | {r.open_loop_rmse:.2f} | {r.final_rmse:.2f} | "
                    f"{r.floor:.2f} | {r.improvement:.2f} | {fair:.2f} | {'pass' if ok else 'FAIL'} |")
    return "\n".join(rows)
