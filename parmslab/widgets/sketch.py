"""The target sketch (:class:`TargetSketch`): draw or choose a target, inverse, preview,
actuate, sequences."""

from __future__ import annotations

import html
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np
from numpy.typing import ArrayLike

from ..geometry import ArrayGeometry
from ..plot.widgets import SurfaceView, heatmap_rgb
from .common import DEFAULT_URL, Surface, Voltages, _FramePanel, _html_status, _ImagePane, _locked
from .components import PlatePredictor, _as_predictor, default_inverse, default_sequence, default_shapes, lab_predictor
from .link import DeviceLink, FrameResult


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


class TargetSketch(_FramePanel):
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
    ``height * w``, mode ``"set"`` blends towards ``height`` by ``w``. Mode ``"stroke"``
    draws: each click adds a vertex to a polyline, shown at once as a ridge of ``height``
    (:func:`parmslab.targets.strokes`, Gaussian half-width ``radius / 2``) on the target as it
    was before the stroke; "End stroke" (:meth:`end_stroke`) keeps it and starts the next.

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
        self._stroke: list[tuple[float, float]] = []         # the polyline being drawn, mm
        self._stroke_base: Optional[np.ndarray] = None        # the target before it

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
        self.brush_mode = w.ToggleButtons(options=["add", "set", "stroke"], value="add", description="brush")
        self.clear_button = w.Button(description="Clear", icon="eraser")
        self.clear_button.on_click(lambda _: self._guard(self.clear))
        self.end_stroke_button = w.Button(description="End stroke", icon="pencil")
        self.end_stroke_button.on_click(lambda _: self._guard(self.end_stroke))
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
        brush = w.VBox([self.brush_height, self.brush_radius, self.brush_mode,
                        w.HBox([self.clear_button, self.end_stroke_button]),
                        w.HBox([self.shape_menu, self.shape_button]), self.upload])
        actions = w.HBox([self.method_menu, self.solve_button, self.actuate_button, self.progress])
        seq = w.HBox([self.add_seq_button, self.seq_menu, self.seq_load_button, self.play_button,
                      self.clear_seq_button, self.seq_label])
        maps = w.HBox([self.target_map.box, self.reach_map.box, self.error_map.box, self.meas_map.box])
        self.widget = w.VBox([w.HTML("<b>Target sketch</b> - click cells to paint heights"),
                              w.HBox([canvas, brush, self.view3d.widget]), actions, maps, seq, self.status])
        self.widget.add_class("parms-target-sketch")
        self._redraw_target()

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
        self._stroke, self._stroke_base = [], None          # a new target ends a stroke being drawn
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
        if mode not in ("add", "set", "stroke"):
            raise ValueError(f"brush mode must be 'add', 'set' or 'stroke', got {mode!r}")
        if mode == "stroke":
            self._stroke_to(float(self.cell_x[c]), float(self.cell_y[r]), h, rad)
            self.paints += 1
            return
        self._stroke, self._stroke_base = [], None          # another brush ends a stroke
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

    def _stroke_to(self, x: float, y: float, height: float, radius: float) -> None:
        from ..targets import strokes
        if self._stroke_base is None:
            self._stroke_base = self.target.copy()
        if not self._stroke or self._stroke[-1] != (x, y):
            self._stroke.append((x, y))
        t = strokes([self._stroke], height=height, stroke=radius / 2)
        self.target = self._stroke_base + np.asarray(t.func(self.X, self.Y), float)   # as the brush: not pin-referenced
        self._stale = True
        self.status.value = _html_status(f"stroke: {len(self._stroke)} point(s), {height:+.1f} mm high; click more "
                                         f"cells, then End stroke; target {self.target.min():+.1f}.."
                                         f"{self.target.max():+.1f} mm")
        self._redraw_target()

    @_locked
    def end_stroke(self) -> int:
        """Keep the stroke being drawn (the next click starts a new one); its number of points."""
        k = len(self._stroke)
        self._stroke, self._stroke_base = [], None
        self.status.value = _html_status(f"stroke of {k} point(s) kept" if k else "no stroke being drawn")
        return k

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
        from .. import targets as T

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
        if np.any(np.abs(V) > 1.0 + 1e-6):          # round-off is clipped; anything more is the inverse's fault
            raise ValueError(f"the inverse ({m}) returned voltages outside the actuator window [-1, 1] V "
                             f"(max |V| = {float(np.nanmax(np.abs(V))):.4g} V): refused")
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
        res = self._send_frame(oc.V, self.actuate_button, "Actuate")
        if res.ok:
            msg = res.message
            if res.measured is not None:
                rms = float(np.sqrt(np.nanmean((res.measured - self.target) ** 2)))
                self.meas_map.show(res.measured, caption=f"measured z (mm), RMSE vs target {rms:.2f}")
                self.view3d.update(self.target, cloud=res.cloud if res.cloud is not None else
                                   np.column_stack([self.X.ravel(), self.Y.ravel(), res.measured.ravel()]))
                msg += f"; RMSE(measured - target) = {rms:.2f} mm"
            self.status.value = _html_status(msg + f" [{res.seconds:.2f} s]")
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
        try:
            for k, (name, z) in enumerate(seq):
                self.set_target(z, name=name)
                oc = self.solve(method)
                fr = self.actuate()
                out.append((name, oc, fr))
                self.seq_label.value = f"playing {k + 1}/{len(seq)}: {html.escape(name)}"
                if not fr.ok and stop_on_error:
                    break
        finally:
            self.history.extend(out)      # the frames already sent stay on record when a step raises
        done = sum(fr.ok for _, _, fr in out)
        self.seq_label.value = f"sequence played: {done}/{len(seq)} frames"
        return out
