"""The control demos of notebooks 06 and 07: random voltages, demo devices, the forward demo
(Fig. 4), the inverse demo (Fig. 5), closed loops over several targets and their table."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Union

import numpy as np
from numpy.typing import ArrayLike

from .drive import device_offset, level_window, measure_camera
from .loop import closed_loop, open_loop
from .result import ClosedLoopResult
from .surrogates import Array, Voltages, _predict
from .threads import _one_blas_thread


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
    from ..geometry import ArrayGeometry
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
    from ..device import VirtualDevice
    from ..device.stages import CrossbarPixels, DepthCameraStage
    from ..geometry import ArrayGeometry
    g = geometry or ArrayGeometry()
    if electrical not in ("deadband", "crossbar", "ideal"):
        raise ValueError(f"electrical must be 'deadband', 'crossbar' or 'ideal', got {electrical!r}")
    el: Any = electrical
    if electrical == "deadband":
        from ..circuit import EXPLORATORY_THRESHOLD, Crossbar
        from ..device.stages import Unit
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
        from ..device.stages import PlateShape
        _PLATE.append(PlateShape())
    return _PLATE[0]


def reference_surface(V: ArrayLike, geometry: Any = None, n: int = 20, *, kind: str = "fem") -> Array:
    """The simulated surface for voltages ``V``: (n, n) heights z, mm, on ``sampling_grid(n)``.

    ``kind="fem"``: :func:`parmslab.fem.solve_sheet` ramped from flat (seconds per call: 1.5-10 s
    on 2 cores, ``docs/benchmarks.md``), the FEM's own frame (pinned centre, z = 0 there,
    which is also the frame of ``align.to_grid(..., level="table")``); ``kind="plate"``:
    the fast linear :class:`~parmslab.device.PlateShape` (the stand-in under
    ``PARMSLAB_FAST=1``).
    """
    from ..geometry import ArrayGeometry
    g = geometry or ArrayGeometry()
    V = g.check_voltages(V)
    if kind == "fem":
        from ..fem import solve_sheet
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
    from ..align import compare
    from ..scan import progressive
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
    from ..align import compare
    from ..scan import progressive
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


def closed_loop_demo(targets: dict[str, ArrayLike], device: Any, forward_model: Any, *, sequence: bool = False,
                     n_iter: int = 3, measure: Union[str, Callable[[Any], Array]] = "camera",
                     floor: Union[None, float, str, dict] = "device", **kwargs: Any) -> dict[str, ClosedLoopResult]:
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
        shape and from the previous step's identification (:class:`UnitEstimate`): a
        dynamic morph, so the loop carries the device state (``reset=False,
        identify=True`` unless given in ``kwargs``; :func:`closed_loop`'s own default
        resets before every application).
    floor : float, "device", None or dict
        Passed to :func:`closed_loop`; a dict maps target names to their floors (mm; a
        recorded floor saves the search, 5-15 min per target on the FEM-shaped device),
        and a target missing from it gets ``"device"``.
    n_iter, measure, **kwargs
        Passed to :func:`closed_loop`.

    Returns
    -------
    dict
        Name -> :class:`ClosedLoopResult`.
    """
    if isinstance(floor, dict):
        unknown = sorted(set(floor) - set(targets))
        if unknown:
            raise ValueError(f"floor names targets that are not given: {', '.join(map(str, unknown))} "
                             f"(targets: {', '.join(map(str, targets))})")
    factory = callable(device) and not hasattr(device, "apply")
    dev = device() if (factory and sequence) else device
    out: dict[str, ClosedLoopResult] = {}
    est = None
    if sequence:
        kwargs.setdefault("reset", False)
        kwargs.setdefault("identify", True)
    for name, t in targets.items():
        d = device() if (factory and not sequence) else dev
        fl = floor.get(name, "device") if isinstance(floor, dict) else floor
        r = closed_loop(t, d, forward_model, n_iter, measure=measure, floor=fl,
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
