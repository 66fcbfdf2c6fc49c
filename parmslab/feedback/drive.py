"""What the controller needs of a device: its level offset (:func:`device_offset`), the
levels a scan can send (:func:`level_window`) and the camera measurement (:func:`measure_camera`)."""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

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
