"""The slider panel (:class:`VoltagePanel`): ``rows x cols`` voltages -> live surface -> Apply."""

from __future__ import annotations

import math
import threading
import time
from typing import Any, Optional

import numpy as np
from numpy.typing import ArrayLike

from ..actuator import V_MAX, V_MIN
from ..geometry import ArrayGeometry
from ..plot.widgets import SurfaceView
from .common import DEFAULT_URL, Surface, Voltages, _digest, _FramePanel, _html_status, _ImagePane, _locked
from .components import _as_predictor, default_fem, lab_predictor
from .link import DeviceLink, FrameResult
from .presets import PRESETS, _check_limit, _check_window, max_neighbour_step, preset_voltages


class VoltagePanel(_FramePanel):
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
        if self.vmin < V_MIN or self.vmax > V_MAX:
            raise ValueError(f"the slider window [{vmin!r}, {vmax!r}] V must lie within the actuator's window "
                             f"[{V_MIN:g}, {V_MAX:g}] V")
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

    def _on_slider(self, i: int, j: int):
        def cb(change) -> None:
            with self._lock:
                if self._syncing:
                    return
                v = float(change["new"])
                if not math.isfinite(v):        # ipywidgets' clamping lets NaN through: keep the old value
                    self._syncing = True
                    try:
                        self.sliders[i][j].value = float(self._V[i, j])
                    finally:
                        self._syncing = False
                    return
                self._V[i, j] = v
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
        self.progress.max = 2 * self.geometry.rows
        self.status.value = _html_status(f"sending the frame to {self.link.url} ...")
        res = self._send_frame(self._V.copy(), self.apply_button, "Apply")
        if res.ok:
            if res.measured is not None:
                self.measured = res.measured
                rms = float(np.sqrt(np.nanmean((res.measured - self.z) ** 2)))
                self.meas_map.show(res.measured, caption=f"measured z (mm), RMS vs model {rms:.2f} mm")
                msg = f"{res.message}; RMS(measured - predicted) = {rms:.2f} mm"
            else:
                msg = res.message
            self.status.value = _html_status(msg + f" [{res.seconds:.2f} s]")
        return res
