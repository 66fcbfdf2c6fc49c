"""Views for the interactive lab (:mod:`parmslab.widgets`): heat maps and 3-D surfaces.

Compute and plot stay apart: :mod:`parmslab.widgets` keeps the state (voltages,
surfaces, targets) and calls these functions to draw it.

* :func:`heatmap_png` / :func:`heatmap_rgb`: a height map (mm) as a PNG image
  (``origin="lower"``: row 0 at the bottom, as in the paper's plots), fast enough
  to redraw on every slider event (a 20 x 20 map costs well under a millisecond
  to colour and about a millisecond to encode).
* :class:`SurfaceView`: a pyvista 3-D view of the sampled surface (and optional
  points, e.g. a measured cloud over a target). Two backends:

  - ``"trame"``: the interactive pyvista/trame viewer, for a live JupyterLab
    (the trame server runs inside the kernel; the browser opens it in an iframe
    on ``localhost``);
  - ``"static"``: an off-screen render (VTK's EGL/OSMesa window) shown as a PNG
    in an ``ipywidgets.Image``; used under nbval, in headless tests and whenever
    ``PARMSLAB_FAST=1`` or ``PARMSLAB_3D=static``.

  ``"auto"`` picks ``"static"`` under ``FAST`` or ``PARMSLAB_3D=static`` and
  ``"trame"`` otherwise (when trame is importable).
* :func:`plot_surface_pair` / :func:`plot_target_overlay`: matplotlib figures of
  the same data for reports and static notebooks.
"""

from __future__ import annotations

import concurrent.futures
import io
import os
import threading
from typing import Any, Callable, Optional, Sequence

import numpy as np
from numpy.typing import NDArray

# Without an X display VTK would first try (and warn about) an X window: go straight to EGL.
if not os.environ.get("DISPLAY"):
    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")

__all__ = ["heatmap_rgb", "heatmap_png", "SurfaceView", "choose_backend",
           "plot_surface_pair", "plot_target_overlay", "plot_voltage_map"]

Array = NDArray[np.float64]

_LUT_CACHE: dict[str, NDArray[np.uint8]] = {}

# VTK's OpenGL contexts belong to the thread that made them. ipykernel 7 runs widget
# callbacks on subshell threads (JupyterLab 4 sends widget comms there), so every
# off-screen render goes through one dedicated thread; callers wait for it.
_RENDER_POOL: Optional[concurrent.futures.ThreadPoolExecutor] = None
_RENDER_LOCK = threading.Lock()


def _render_pool() -> concurrent.futures.ThreadPoolExecutor:
    global _RENDER_POOL
    with _RENDER_LOCK:
        if _RENDER_POOL is None:
            _RENDER_POOL = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="parms-vtk")
        return _RENDER_POOL


def _on_render_thread(fn: Callable[[], Any]) -> Any:
    if threading.current_thread().name.startswith("parms-vtk"):
        return fn()
    return _render_pool().submit(fn).result()
_NAN_RGB = np.array([200, 200, 200], dtype=np.uint8)


def _lut(cmap: str) -> NDArray[np.uint8]:
    lut = _LUT_CACHE.get(cmap)
    if lut is None:
        import matplotlib
        try:
            cm = matplotlib.colormaps[cmap]
        except KeyError:
            raise ValueError(f"cmap must be a matplotlib colormap name, got {cmap!r}") from None
        lut = (cm(np.linspace(0.0, 1.0, 256))[:, :3] * 255).round().astype(np.uint8)
        _LUT_CACHE[cmap] = lut
    return lut


def heatmap_rgb(z: Array, vmin: float, vmax: float, cmap: str = "viridis") -> NDArray[np.uint8]:
    """Colour a height map: ``(ny, nx)`` mm -> ``(ny, nx, 3)`` uint8, NaN in grey.

    Parameters
    ----------
    z : array_like
        Heights, mm, shape ``(ny, nx)`` (row 0 = lowest y).
    vmin, vmax : float
        Colour range, mm, ``vmin < vmax``.
    cmap : str
        Matplotlib colormap name.
    """
    a = np.asarray(z, dtype=float)
    if a.ndim != 2:
        raise ValueError(f"z must be a 2-D (ny, nx) height map in mm, got shape {a.shape}")
    if not (np.isfinite(vmin) and np.isfinite(vmax) and vmax > vmin):
        raise ValueError(f"vmin, vmax must be finite with vmin < vmax (mm), got {vmin!r}, {vmax!r}")
    t = (a - vmin) / (vmax - vmin)
    bad = ~np.isfinite(t)
    k = np.clip(np.nan_to_num(t, nan=0.0) * 255.0, 0, 255).astype(np.intp)
    rgb = _lut(cmap)[k]
    rgb[bad] = _NAN_RGB
    return rgb


def heatmap_png(z: Array, vmin: float, vmax: float, cmap: str = "viridis", scale: int = 12) -> bytes:
    """A height map as PNG bytes, ``origin="lower"``, each sample a ``scale`` px block.

    Parameters
    ----------
    z : array_like
        Heights, mm, ``(ny, nx)``.
    vmin, vmax : float
        Colour range, mm.
    cmap : str
        Matplotlib colormap name.
    scale : int
        Pixels per sample, 1..64.
    """
    from PIL import Image

    if isinstance(scale, bool) or not isinstance(scale, (int, np.integer)) or not 1 <= scale <= 64:
        raise ValueError(f"scale must be an integer in [1, 64] px, got {scale!r}")
    rgb = heatmap_rgb(z, vmin, vmax, cmap)[::-1]          # origin lower
    rgb = np.repeat(np.repeat(rgb, scale, axis=0), scale, axis=1)
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb)).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def choose_backend(backend: str = "auto") -> str:
    """Resolve a 3-D backend name: ``"static"``, ``"trame"`` or ``"none"``.

    ``"auto"``: ``"static"`` under ``PARMSLAB_FAST=1`` or ``PARMSLAB_3D=static``
    (nbval, CI, headless tests), ``"trame"`` in a live lab when trame is installed.
    """
    if backend not in ("auto", "static", "trame", "none"):
        raise ValueError(f"backend must be 'auto', 'static', 'trame' or 'none', got {backend!r}")
    if backend != "auto":
        return backend
    env = os.environ.get("PARMSLAB_3D", "").strip().lower()
    if env in ("static", "trame", "none"):
        return env
    from .. import FAST
    if FAST or os.environ.get("PARMSLAB_FAST", "").strip() in ("1", "true", "yes", "on"):
        return "static"
    try:
        import trame_pyvista  # noqa: F401  (pyvista's trame viewer; pip install trame-pyvista)
        import trame_vtk  # noqa: F401
    except ImportError:
        return "static"
    return "trame"


class SurfaceView:
    """A pyvista 3-D view of a sampled surface, updated in place.

    Parameters
    ----------
    X, Y : array_like
        Sampling grid, mm, each ``(ny, nx)`` (``geometry.sampling_grid(n)``).
    backend : {"auto", "static", "trame", "none"}
        See :func:`choose_backend`; ``"none"`` keeps the data without drawing.
    clim : (float, float)
        Colour range of the heights, mm.
    window_size : (int, int)
        Render size, px.
    title : str
        Caption above the view.

    The surface data (``view.points`` ``(ny * nx, 3)`` mm) is updated by
    :meth:`update` before anything is drawn, so a caller can check the data
    without a renderer. With ``backend="static"`` the last image is
    ``view.png`` (bytes) and ``view.widget`` is an ``ipywidgets.Image``.

    Examples
    --------
    >>> import numpy as np
    >>> X, Y = np.meshgrid(np.linspace(-27, 27, 5), np.linspace(-27, 27, 5))
    >>> v = SurfaceView(X, Y, backend="none")
    >>> v.update(0.01 * X**2)
    >>> float(v.points[:, 2].max())
    7.29
    """

    def __init__(self, X: Array, Y: Array, backend: str = "auto", clim: tuple[float, float] = (-10.0, 10.0),
                 window_size: tuple[int, int] = (420, 320), title: str = "") -> None:
        X = np.asarray(X, dtype=float)
        Y = np.asarray(Y, dtype=float)
        if X.ndim != 2 or X.shape != Y.shape:
            raise ValueError(f"X and Y must be matching 2-D grids (mm), got {X.shape} and {Y.shape}")
        self.backend = choose_backend(backend)
        self.shape = X.shape
        self.clim = (float(clim[0]), float(clim[1]))
        self.window_size = (int(window_size[0]), int(window_size[1]))
        self.title = title
        self.points = np.column_stack([X.ravel(), Y.ravel(), np.zeros(X.size)])
        self.cloud: Optional[Array] = None
        self.png: bytes = b""
        self.error: str = ""
        self.renders = 0
        self._X, self._Y = X, Y
        self._render_lock = threading.Lock()
        self._dirty = False
        self._new_cloud = False
        self._job: Optional[concurrent.futures.Future] = None
        self._plotter = None
        self._mesh = None
        self._cloud_actor = None
        self._viewer = None
        self.widget = self._make_widget()

    # ------------------------------------------------------------------ setup
    def _make_widget(self):
        import ipywidgets as w

        if self.backend == "none":
            return w.HTML(value=f"<i>{self.title}</i>")
        if self.backend == "static":
            img = w.Image(format="png", layout=w.Layout(width=f"{self.window_size[0]}px",
                                                        height=f"{self.window_size[1]}px"))
            img.add_class("parms-surface3d")
            return img
        # trame: build the plotter now, the viewer widget is created on first show
        self._ensure_plotter()
        try:
            import warnings
            with warnings.catch_warnings():
                warnings.simplefilter("error", UserWarning)      # pyvista warns, then falls back to static
                viewer = self._plotter.show(jupyter_backend="trame", return_viewer=True)
            if not isinstance(viewer, w.Widget):
                raise TypeError(f"pyvista returned a {type(viewer).__name__}, not a widget")
            self._viewer = viewer
            return viewer
        except Exception as e:  # no trame server / no frontend: a static image instead
            self.error = f"trame viewer unavailable ({type(e).__name__}: {e}); static image instead"
            self._plotter.close()
            self._plotter = None
            self.backend = "static"
            img = w.Image(format="png", layout=w.Layout(width=f"{self.window_size[0]}px"))
            img.add_class("parms-surface3d")
            return img

    def _ensure_plotter(self) -> None:
        if self._plotter is not None:
            return
        import pyvista as pv

        grid = pv.StructuredGrid(self._X, self._Y, np.zeros_like(self._X))
        # pyvista orders StructuredGrid points in Fortran order of the (ny, nx) arrays
        self._order = np.arange(self._X.size).reshape(self.shape).ravel(order="F")
        grid["z (mm)"] = np.zeros(self._X.size)
        p = pv.Plotter(off_screen=(self.backend == "static"), window_size=list(self.window_size))
        p.add_mesh(grid, scalars="z (mm)", clim=self.clim, cmap="viridis", show_edges=False,
                   scalar_bar_args={"title": "z (mm)", "vertical": True})
        if self.title:
            p.add_text(self.title, font_size=9)
        p.show_axes()
        p.camera_position = [(95.0, -120.0, 90.0), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0)]
        self._plotter, self._mesh = p, grid

    # ----------------------------------------------------------------- update
    def update(self, z: Array, cloud: Optional[Array] = None, clim: Optional[tuple[float, float]] = None,
               wait: bool = True) -> None:
        """Set the heights (mm, ``(ny, nx)``) and optionally overlay points ``(M, 3)`` mm, then draw.

        The data (``points``, ``cloud``) are updated at once. With the static backend
        the image is rendered on the render thread; ``wait=False`` returns without
        waiting for it (renders requested meanwhile are coalesced into one of the
        latest data: a slider drag never queues stale frames); :meth:`flush` waits.
        """
        z = np.asarray(z, dtype=float)
        if z.shape != self.shape:
            raise ValueError(f"z must have shape {self.shape} (the view's grid), got {z.shape}")
        self.points[:, 2] = np.nan_to_num(z.ravel(), nan=0.0)
        if clim is not None:
            self.clim = (float(clim[0]), float(clim[1]))
        if cloud is not None:
            c = np.asarray(cloud, dtype=float)
            if c.ndim != 2 or c.shape[1] != 3:
                raise ValueError(f"cloud must be (M, 3) points in mm, got shape {c.shape}")
            self.cloud = c
        if self.backend == "static":
            with self._render_lock:
                self._dirty = True
                self._new_cloud = self._new_cloud or cloud is not None
                if self._job is None:
                    self._job = _render_pool().submit(self._render_loop)
            if wait:
                self.flush()
        elif self.backend == "trame":
            self._draw(cloud is not None)

    def _render_loop(self) -> None:
        while True:
            with self._render_lock:
                if not self._dirty:
                    self._job = None
                    return
                self._dirty = False
                new_cloud, self._new_cloud = self._new_cloud, False
            self._draw(new_cloud)
            if self.png:
                self.widget.value = self.png

    def flush(self, timeout: float = 60.0) -> None:
        """Wait until the pending render (if any) is done, at most ``timeout`` s."""
        if threading.current_thread().name.startswith("parms-vtk"):
            return
        while True:
            with self._render_lock:
                job = self._job
            if job is None:
                return
            job.result(timeout)

    def clear_cloud(self) -> None:
        """Remove the overlaid points."""
        self.flush()
        self.cloud = None
        if self._plotter is not None and self._cloud_actor is not None:
            def drop() -> None:
                self._plotter.remove_actor(self._cloud_actor)
                self._cloud_actor = None
                self._draw(False)
            if self.backend == "static":
                _on_render_thread(drop)
                self.widget.value = self.png
            else:
                drop()

    def _draw(self, new_cloud: bool) -> None:
        try:
            self._ensure_plotter()
            zf = self.points[:, 2][self._order]
            pts = np.array(self._mesh.points, copy=True)
            pts[:, 2] = zf
            self._mesh.points = pts                       # a new array marks the VTK data modified
            self._mesh["z (mm)"] = zf
            self._mesh.Modified()
            self._plotter.update_scalar_bar_range(list(self.clim))
            if new_cloud and self.cloud is not None:
                import pyvista as pv
                if self._cloud_actor is not None:
                    self._plotter.remove_actor(self._cloud_actor)
                self._cloud_actor = self._plotter.add_mesh(pv.PolyData(self.cloud), color="black",
                                                           point_size=3, render_points_as_spheres=False)
            if self.backend == "static":
                from PIL import Image
                self._plotter.render()                    # screenshot() alone reuses the last frame
                img = self._plotter.screenshot(return_img=True)
                buf = io.BytesIO()
                Image.fromarray(img).save(buf, format="PNG", compress_level=1)
                self.png = buf.getvalue()
            else:
                self._plotter.render()
                if self._viewer is not None and hasattr(self._viewer, "update"):
                    self._viewer.update()
            self.renders += 1
            self.error = ""
        except Exception as e:  # a broken GL stack must not break the panel
            self.error = f"3-D view not drawn ({type(e).__name__}: {e})"

    def close(self) -> None:
        """Release the renderer."""
        self.flush()
        if self._plotter is not None:
            p, self._plotter = self._plotter, None
            _on_render_thread(p.close) if self.backend == "static" else p.close()


# --------------------------------------------------------------- matplotlib
def plot_voltage_map(V: Array, ax=None, vmin: float = -1.0, vmax: float = 1.0):
    """Pixel voltages ``(rows, cols)`` V as an annotated image (``origin="lower"``)."""
    import matplotlib.pyplot as plt

    V = np.asarray(V, dtype=float)
    if ax is None:
        _, ax = plt.subplots(figsize=(3.2, 3))
    im = ax.imshow(V, origin="lower", cmap="coolwarm", vmin=vmin, vmax=vmax)
    for (i, j), v in np.ndenumerate(V):
        ax.text(j, i, f"{v:+.2f}", ha="center", va="center", fontsize=7)
    ax.set_xlabel("column j (data line)")
    ax.set_ylabel("row i (scan line)")
    ax.figure.colorbar(im, ax=ax, label="V (V)")
    return ax


def plot_surface_pair(surfaces: Sequence[Array], titles: Sequence[str], extent: float = 27.0,
                      clim: Optional[tuple[float, float]] = None):
    """Side-by-side height maps (mm) with a shared colour range; returns the figure."""
    import matplotlib.pyplot as plt

    surfaces = [np.asarray(s, dtype=float) for s in surfaces]
    if len(surfaces) != len(titles) or not surfaces:
        raise ValueError(f"need one title per surface, got {len(surfaces)} surfaces and {len(titles)} titles")
    if clim is None:
        lo = min(float(np.nanmin(s)) for s in surfaces)
        hi = max(float(np.nanmax(s)) for s in surfaces)
        if hi - lo < 1e-9:
            lo, hi = lo - 1, hi + 1
        clim = (lo, hi)
    fig, axes = plt.subplots(1, len(surfaces), figsize=(3.3 * len(surfaces), 3), squeeze=False)
    for ax, s, t in zip(axes[0], surfaces, titles):
        im = ax.imshow(s, origin="lower", extent=(-extent, extent, -extent, extent), cmap="viridis",
                       vmin=clim[0], vmax=clim[1])
        ax.set_title(t, fontsize=9)
        ax.set_xlabel("x (mm)")
    axes[0][0].set_ylabel("y (mm)")
    fig.colorbar(im, ax=axes[0].tolist(), label="z (mm)")
    return fig


def plot_target_overlay(X: Array, Y: Array, target: Array, cloud: Optional[Array] = None, ax=None,
                        title: str = "target and measured cloud"):
    """A target surface (mm) as a 3-D wireframe with measured points ``(M, 3)`` mm over it."""
    import matplotlib.pyplot as plt

    if ax is None:
        fig = plt.figure(figsize=(4.5, 3.6))
        ax = fig.add_subplot(projection="3d")
    ax.plot_surface(np.asarray(X), np.asarray(Y), np.asarray(target), cmap="viridis", alpha=0.6,
                    linewidth=0)
    if cloud is not None:
        c = np.asarray(cloud, dtype=float)
        ax.scatter(c[:, 0], c[:, 1], c[:, 2], s=2, c="k")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.set_title(title, fontsize=9)
    return ax
