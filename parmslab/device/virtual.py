"""The virtual PARMS device: the default device everywhere until a board is flashed.

Inside, a frame goes through the physics in stages, each injectable:

1. **electrical**: by default :class:`IdealPixels` (independent pixels, the
   actuator's equivalent circuit with the unit's spread and leak: while lines float
   the pixels hold their charge and relax through leakage); with
   ``electrical="crossbar"`` the crossbar circuit (:class:`parmslab.circuit.Crossbar`,
   with sneak paths through floating lines, electrode resistance and lateral ionic
   leakage) gives the actuation voltage of every pixel after each step.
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

import copy
import math
import threading
import time
import weakref
from dataclasses import dataclass
from typing import Any, Callable, Optional, Union

import numpy as np
from numpy.typing import NDArray

from ..actuator import V_MAX, V_MIN
from ..geometry import ArrayGeometry
from ..scan import Schedule
from .protocol import DeviceError, WireStep, as_volts, frame_steps, schedule_wire_steps, volts_to_mv
from .stages import (CrossbarPixels, DepthCameraStage, FEMShape, ForwardModelShape, IdealPixels, PlateShape,
                     ShapeModel, ShapeResult, SimpleCamera, Unit, default_shape)

Array = NDArray[np.float64]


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
        Circuit stage: ``"auto"`` / ``"ideal"``: independent pixels (:class:`IdealPixels`:
        the pixel RC with the unit's spread and leak; the default, see ``_make_electrical``
        for why); ``"crossbar"``: the passive-matrix network of :mod:`parmslab.circuit`
        (crosstalk through floating lines, electrode IR drop); or an object with
        ``step(step, duration)`` and ``pixel``.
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
        # an injected electrical stage without reset(): its state at creation, restored by reset()
        self._electrical_snapshot = None
        if (self.physics and not isinstance(electrical, str) and not callable(getattr(electrical, "reset", None))
                and hasattr(electrical, "__dict__")):
            try:
                self._electrical_snapshot = copy.deepcopy(electrical.__dict__)
            except Exception:   # not copyable: reset() leaves it as it is
                self._electrical_snapshot = None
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
        if spec == "crossbar":
            return CrossbarPixels(self.geometry, blockers=self.blockers, leak=self.unit.leak)
        # "auto": independent pixels with the unit's spread and leak. The crossbar models of
        # parmslab.circuit (linear, or with Butler-Volmer charge transfer) do not yet hold
        # mixed-sign patterns with floating lines the way the paper's device visibly does
        # (Fig. 5, Table 1: 0.9-2.2 mm shape errors, letters made by PS), so as the default
        # twin they would misrepresent the rig; use electrical="crossbar" for addressing studies.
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
        from ..checks import real
        seconds = real("seconds", seconds, "s", 0.0)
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
        """Drive ``wire`` (the wire-level hook of the firmware model, which has checked the step
        against its configured window; :meth:`run_wire` checks the actuator's window itself)."""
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
        """Run wire steps (relay masks, DAC codes, dwell). Every step is checked first: a step that
        would put a pixel outside the actuator's window [V_MIN, V_MAX] V is refused with
        :class:`DeviceError` (code 5, as the firmware's ``WINDOW``) and nothing is run."""
        lo_mv, hi_mv = int(round(V_MIN * 1000)), int(round(V_MAX * 1000))
        for k, w in enumerate(wires):
            if not isinstance(w, WireStep):
                raise TypeError(f"wires[{k}] must be a WireStep, got {type(w).__name__}")
            if w.rows != self.geometry.rows or len(w.codes) != self.geometry.cols:
                raise ValueError(f"wires[{k}] is for a {w.rows} x {len(w.codes)} array, the device is "
                                 f"{self.geometry.rows} x {self.geometry.cols}")
            if not w.in_window(lo_mv, hi_mv):
                pv = w.pixel_volts()
                bad = np.nanmax(np.abs(pv)) if np.isfinite(pv).any() else float("nan")
                raise DeviceError(f"wires[{k}] would put {bad:.4g} V across a pixel, outside the actuator's "
                                  f"window [{V_MIN:g}, {V_MAX:g}] V: refused, nothing was run", code=5)
        n = len(wires)
        t0 = time.monotonic()
        try:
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
        finally:
            self.float_all()          # also when a progress callback raises: every line floats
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
        V = self.geometry.check_voltages(as_volts(V_or_schedule, V_MIN, V_MAX), V_MIN, V_MAX)
        from ..checks import real
        dwell = real("dwell", dwell, "s", 0.001, 3600)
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
        from ..checks import real
        noise = real("noise", noise, "mm", 0.0)
        X, Y = self.geometry.sampling_grid(n)
        return self.shape().z(X, Y) + noise * self._rng.standard_normal(X.shape)

    def reset(self) -> None:
        """Discharge every pixel and flatten the sheet: every stage's state back to its start.

        A built-in electrical stage is made anew; an injected one is reset with its own
        ``reset()`` (kept as the same object, with its parameters) or, if it has none,
        restored to the state it had when the device was created. The mechanical state
        (the previous shape the FEM continues from) is dropped, and a shape or camera
        stage with a ``reset()`` has it called. The unit and the virtual clock stay.
        """
        with self._lock:
            if not self.physics:
                self._electrical = None
            elif isinstance(self._electrical_spec, str):
                self._electrical = self._make_electrical(self._electrical_spec)
            else:
                el = self._electrical_spec
                if callable(getattr(el, "reset", None)):
                    el.reset()
                elif self._electrical_snapshot is not None:
                    el.__dict__.update(copy.deepcopy(self._electrical_snapshot))
                self._electrical = el
            for stage in (self._shape, self._camera):
                if stage is not None and callable(getattr(stage, "reset", None)):
                    stage.reset()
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
