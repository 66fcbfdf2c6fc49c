"""What the controller needs of a device: its level offset (:func:`device_offset`), the
levels a scan can send (:func:`level_window`), the camera measurement (:func:`measure_camera`) and a model
seen through the drive (:class:`DriveModel`)."""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .surrogates import Array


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
    from ..actuator import V_MAX, V_MIN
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
    from ..align import to_grid
    cloud = device.measure()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        hg = to_grid(cloud, device.geometry, n, **to_grid_kwargs)
    return np.asarray(hg, dtype=float).view(np.ndarray).copy()


class DriveModel:
    """A forward model seen through a device's drive: commands -> pixel states -> surface.

    ``closed_loop`` and ``open_loop`` treat their model as a map from the *commanded* levels
    to the surface, but a pixel reaches only part of its level in one scan (about 0.72 with
    independent pixels, 0.1-0.75 and pattern-dependent with a dead band). This wrapper predicts
    the pixel states a command reaches after one application from a reset, by running a
    copy of the device's own electrical stage through the same scan
    (``progressive(V, dwell, offset=device_offset(device))``, ``frames`` times), and feeds
    them to ``model``. The copy is made at construction and reset before every prediction;
    it is the *nominal* drive: measured on the demo unit, it matches the device's pixel
    states to 0.002 V rms (the unit's spread is mechanical).

    Measured on the FEM-shaped device (docs/benchmarks/closed_loop_fem.md, session 15, 12 runs):
    the nominal FEM (:class:`parmslab.fem.FEMForward`) seen through the drive as the controller
    (no Broyden update) beats the default loop (plate + Broyden) on the dome and the waves
    (dome 1.51 against 1.65 mm) and on letter P with ideal electronics, and loses on the ridge
    and on both letters with the dead band. Mean final RMSE: 1.93 against 1.96 mm, at 1.5-3x
    the wall time. The linear plate seen through the drive corrects no better than without
    it, but its *open loop* (``closed_loop``'s default ``V0="optimise"`` through this wrapper) asks
    for levels the pixels reach: on the FEM device it is 20-38 % better on the dome, the wave and
    the ridge, both electronics (dome 2.40 -> 1.94 mm), and slightly worse on the saddle; after 3
    Broyden corrections through it the mean final RMSE is 1.99 mm against the default's 1.96 (the
    corrections stall at the same level from the better start).

    Parameters
    ----------
    model : object
        Forward model of the pixel states, ``predict((B, rows, cols) V) -> (B, n, n)`` mm
        (with ``geometry`` and ``n``); its own ``jacobian(V)`` is used when it has one.
    device : VirtualDevice-like
        Has ``electrical`` (a stage with ``step(step, seconds)`` and ``pixel``) and ``geometry``.
    dwell : float
        Row time of the scan, s (as the loop's ``dwell``).
    frames : int
        Scan frames per application (as the loop's ``frames``), 1..20.
    step : float
        Forward-difference step of the drive's Jacobian, V (0.001..0.1).

    Examples
    --------
    >>> from parmslab.feedback import PlateSurrogate, demo_device
    >>> dev = demo_device("ideal", unit=1, shape="plate", camera=None)
    >>> m = DriveModel(PlateSurrogate(), dev)
    >>> p = m.pixels(np.full((6, 6), 0.5))
    >>> bool(0.3 < p.mean() < 0.45)             # about 0.72 of the level in one frame
    True
    """

    def __init__(self, model: Any, device: Any, dwell: float = 3.0, frames: int = 1, step: float = 0.02) -> None:
        import copy

        from ..checks import real
        from ..device import VirtualDevice
        el = getattr(device, "electrical", None)
        if el is None or not callable(getattr(el, "step", None)):
            raise TypeError(f"device must have an electrical stage (VirtualDevice-like), got {type(device).__name__}")
        if not callable(getattr(model, "predict", None)):
            raise TypeError(f"model must have predict(V), got {type(model).__name__}")
        if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or not 1 <= frames <= 20:
            raise ValueError(f"frames must be an int in 1..20, got {frames!r}")
        self.model = model
        self.geometry = getattr(model, "geometry", None) or device.geometry
        self.n = int(getattr(model, "n", 20))
        self.dwell = real("dwell", dwell, "s", 0.001, 3600)
        self.frames = int(frames)
        self.step = real("step", step, "V", 0.001, 0.1)
        self.offset = device_offset(device, self.dwell)
        self.vmin, self.vmax = level_window(device, self.offset)
        stage = copy.deepcopy(el)
        if callable(getattr(stage, "reset", None)):
            stage.reset()
        self._twin = VirtualDevice(geometry=device.geometry, unit=None, timescale=float("inf"),
                                   electrical=stage, shape="plate", camera="simple")
        self.simulations = 0

    def pixels(self, V: ArrayLike) -> Array:
        """Pixel states, V, after one application of the levels ``V`` from a reset."""
        from ..scan import progressive
        V = self.geometry.check_voltages(V, -1.0, 1.0)
        self._twin.reset()
        for _ in range(self.frames):
            self._twin.apply(progressive(np.asarray(V, float), self.dwell, offset=self.offset))
        self.simulations += 1
        return np.asarray(self._twin.state.pixel, dtype=float).copy()

    def predict(self, V: ArrayLike) -> Array:
        """Surface heights, mm, for commanded levels ``(B, rows, cols)`` (or one ``(rows, cols)``)."""
        V = np.asarray(V, dtype=float)
        one = V.ndim == 2
        Vb = V[None] if one else V
        z = np.asarray(self.model.predict(np.array([self.pixels(v) for v in Vb])), dtype=float)
        return z[0] if one else z

    def jacobian(self, V: ArrayLike) -> Array:
        """d surface / d command, ``(n * n, rows * cols)`` mm/V: the model's Jacobian at the
        predicted pixel states times the drive's (forward differences, inside the level window)."""
        from .steps import model_jacobian
        V = np.asarray(V, dtype=float)
        p0 = self.pixels(V)
        Je = np.zeros((V.size, V.size))
        flat = V.ravel()
        for k in range(V.size):
            h = self.step if flat[k] + self.step <= self.vmax else -self.step
            Vk = flat.copy()
            Vk[k] += h
            Je[:, k] = (self.pixels(Vk.reshape(V.shape)) - p0).ravel() / h
        return model_jacobian(self.model, p0) @ Je
