"""One device session shared by the panels (:class:`DeviceLink`) and the outcome of a frame."""

from __future__ import annotations

import functools
import math
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, Optional

import numpy as np

from ..geometry import ArrayGeometry
from .common import DEFAULT_URL, Surface, Voltages, _locked, _short
from .components import default_device_factory, default_measure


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
    offset : float
        Level offset the scan added to every connected pixel's level, V: the device's,
        as the closed loop drives it (:func:`parmslab.feedback.device_offset`; 0 for
        a device without a crossbar stage).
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
    offset: float = 0.0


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
        self.geometry = geometry or ArrayGeometry()
        if not isinstance(self.geometry, ArrayGeometry):
            raise TypeError(f"geometry must be an ArrayGeometry, got {type(geometry).__name__}")
        self.factory = factory or functools.partial(default_device_factory, geometry=self.geometry)
        self.measure = measure or default_measure
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 2 <= n <= 200:
            raise ValueError(f"n must be an int in 2..200 (grid points per side), got {n!r}")
        if not isinstance(url, str) or not url.strip():
            raise ValueError(f"device url must be a non-empty string, got {url!r}")
        self.n = int(n)
        if not (isinstance(dwell, (int, float)) and math.isfinite(dwell) and dwell > 0):
            raise ValueError(f"dwell must be finite and > 0 s, got {dwell!r}")
        self.dwell = float(dwell)
        self._url = url.strip()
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
            dev = self.factory(self._url)
            shape = getattr(getattr(dev, "geometry", None), "shape", None)
            if shape is not None and tuple(shape) != self.geometry.shape:
                if hasattr(dev, "close"):
                    dev.close()
                raise ValueError(f"the device at {self._url!r} is a {shape[0]} x {shape[1]} array, the panel's "
                                 f"geometry is {self.geometry.rows} x {self.geometry.cols}")
            self.device = dev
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
        """Send ``V`` (V) as a progressive-scan frame, then measure; never raises for device faults.

        The scan carries the device's level offset (:func:`parmslab.feedback.device_offset`:
        the crossbar's ``level_offset`` calibration, 0 V for independent pixels), the
        same drive as the closed loop's.
        """
        from ..feedback import device_offset
        from ..scan import progressive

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
            stage = "planning the scan"
            res.offset = device_offset(dev, self.dwell)
            if res.offset:
                sched = progressive(V, dwell=self.dwell, offset=res.offset)
            stage = "running the frame"
            (dev.apply if hasattr(dev, "apply") else dev.run)(sched, progress=cb)
            self.frames += 1
            stage = "measuring"
            cloud = self.measure(dev)
            if cloud is None:
                res.ok, res.message = True, "frame done; this device has no camera, so nothing was measured"
            else:
                from ..align import to_grid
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
            if res.offset:
                res.message += f" (level offset {res.offset:.3f} V, as the closed loop drives)"
        except Exception as e:   # a device that drops must leave the panel usable
            self.close()
            where = f"at step {res.steps_done}/{res.steps}" if stage == "running the frame" else f"while {stage}"
            res.ok = False
            res.message = f"device {self._url} failed {where}: {_short(e)}"
        res.seconds = time.perf_counter() - t0
        self.last = res
        return res
