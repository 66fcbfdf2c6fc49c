"""Shared pieces of the lab widgets: constants, status lines, the heat-map pane, the panel base."""

from __future__ import annotations

import functools
import hashlib
import html
import math
import os
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np
from numpy.typing import NDArray

from ..plot.widgets import heatmap_png
Voltages = NDArray[np.float64]
Surface = NDArray[np.float64]

#: Voltage presets of :class:`VoltagePanel`.
PRESETS = ("zero", "random", "checkerboard", "ridge", "dome")
#: Default device: the virtual device, time-scaled so a 36 s frame runs in a fraction of a second.
DEFAULT_URL = "virtual"
#: Virtual seconds per wall second of the default virtual device (a 36 s frame in 0.09 s).
VIRTUAL_TIMESCALE = 400.0
#: Where the shipped models live (override with PARMSLAB_MODELS, as :mod:`parmslab.control` does).
MODELS_DIR = Path(__file__).resolve().parents[2] / "data" / "models"


def _models_dir() -> Path:
    return Path(os.environ.get("PARMSLAB_MODELS", MODELS_DIR))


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


class _Shown:
    """Displays its ``widget`` in a notebook."""

    def _ipython_display_(self) -> None:
        from IPython.display import display
        display(self.widget)


class _FramePanel(_Shown):
    """What the two panels share: guarded button actions and sending a frame with a progress bar.

    Needs ``status`` (HTML), ``progress`` (IntProgress), ``link`` (:class:`DeviceLink`)
    and ``last_frame``.
    """

    def _guard(self, fn: Callable[[], Any]) -> None:
        """Run a button action; any error is shown in the status line instead of raising."""
        try:
            fn()
        except Exception as e:
            self.status.value = _html_status(_short(e), ok=False)

    def _send_frame(self, V, button, again: str):
        """Send ``V`` (V) through the link with the progress bar, ``button`` disabled meanwhile.

        On success the bar is full; on a fault it turns red and the status line says
        what happened (press ``again`` to retry). Returns the :class:`FrameResult`.
        """
        self.progress.value = 0
        self.progress.bar_style = "info"
        button.disabled = True

        def prog(k: int, n: int) -> None:
            self.progress.max = n
            self.progress.value = k

        try:
            res = self.link.send(V, progress=prog)
        finally:
            button.disabled = False
        self.last_frame = res
        if res.ok:
            self.progress.value = self.progress.max
            self.progress.bar_style = "success"
        else:
            self.progress.bar_style = "danger"
            self.status.value = _html_status(res.message + f"; the panel is still usable, press {again} to retry",
                                             ok=False)
        return res
