"""Figures for measurement and alignment: height maps, error maps and histograms,
point clouds and depth images (the paper's Fig. 4 M-R and Fig. 5 panels).

Only drawing: the numbers come from :mod:`parmslab.align` and :mod:`parmslab.camera`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..geometry import ArrayGeometry

__all__ = ["plot_heights", "plot_error_map", "plot_error_histogram", "plot_comparison",
           "plot_cloud", "plot_depth"]


def _ax(ax, projection: str | None = None):
    import matplotlib.pyplot as plt
    if ax is None:
        fig = plt.figure(figsize=(4.2, 3.6))
        ax = fig.add_subplot(111, projection=projection)
    return ax


def _extent(z: np.ndarray, geometry: ArrayGeometry | None):
    g = geometry or ArrayGeometry()
    w, h = g.active_size
    ny, nx = z.shape
    dx, dy = w / max(nx - 1, 1), h / max(ny - 1, 1)
    return (-w / 2 - dx / 2, w / 2 + dx / 2, -h / 2 - dy / 2, h / 2 + dy / 2)


def plot_heights(z: Any, geometry: ArrayGeometry | None = None, ax=None, title: str = "",
                 cmap: str = "viridis", vmin: float | None = None, vmax: float | None = None,
                 colorbar: bool = True):
    """Heights on the sampling grid (mm) as an image, origin lower; no-data points grey.

    Parameters
    ----------
    z : array_like
        (n, n) heights, mm (a HeightGrid's NaN are shown grey).
    geometry : ArrayGeometry
        Sets the axes extent (mm).
    """
    import matplotlib.pyplot as plt
    a = np.asarray(z, dtype=float).view(np.ndarray)
    ax = _ax(ax)
    cm = plt.get_cmap(cmap).with_extremes(bad="0.75")
    im = ax.imshow(np.ma.masked_invalid(a), origin="lower", extent=_extent(a, geometry), cmap=cm,
                   vmin=vmin, vmax=vmax, interpolation="nearest")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    if title:
        ax.set_title(title)
    if colorbar:
        ax.figure.colorbar(im, ax=ax, label="z (mm)")
    return ax


def plot_error_map(comparison: Any, geometry: ArrayGeometry | None = None, ax=None, title: str | None = None,
                   limit: float | None = None):
    """Spatial error (measured - reference, mm) with a symmetric diverging scale."""
    e = np.asarray(comparison.error, dtype=float)
    lim = limit if limit is not None else max(float(np.nanmax(np.abs(e))), 1e-9)
    t = title if title is not None else f"error, RMSE {comparison.rmse:.2f} mm ({comparison.percent:.1f} %)"
    ax = plot_heights(e, geometry, ax, t, cmap="RdBu_r", vmin=-lim, vmax=lim, colorbar=False)
    ax.figure.colorbar(ax.images[-1], ax=ax, label="error (mm)")
    return ax


def plot_error_histogram(comparison: Any, ax=None, bins: int = 30, title: str = ""):
    """Histogram of the errors (mm), as the paper's Fig. 4 P-R."""
    e = np.asarray(comparison.error, dtype=float)
    e = e[np.isfinite(e)]
    ax = _ax(ax)
    ax.hist(e, bins=bins, color="0.4")
    ax.axvline(0, color="k", lw=0.8)
    ax.set_xlabel("error (mm)")
    ax.set_ylabel("grid points")
    ax.set_title(title or f"MAE {comparison.mae:.2f} mm, max {comparison.max_abs:.2f} mm")
    return ax


def plot_comparison(measured: Any, reference: Any, geometry: ArrayGeometry | None = None,
                    labels: tuple[str, str] = ("measured", "reference")):
    """Side by side: measured, reference (same colour scale), error map, histogram."""
    import matplotlib.pyplot as plt
    from ..align import compare
    c = compare(measured, reference)
    m = np.asarray(measured, float).view(np.ndarray)
    r = np.asarray(reference, float).view(np.ndarray)
    lo = float(np.nanmin([np.nanmin(m), np.nanmin(r)]))
    hi = float(np.nanmax([np.nanmax(m), np.nanmax(r)]))
    fig, axs = plt.subplots(1, 4, figsize=(16, 3.6))
    plot_heights(m, geometry, axs[0], labels[0], vmin=lo, vmax=hi)
    plot_heights(r, geometry, axs[1], labels[1], vmin=lo, vmax=hi)
    plot_error_map(c, geometry, axs[2])
    plot_error_histogram(c, axs[3])
    fig.tight_layout()
    return fig


def plot_cloud(cloud: Any, ax=None, max_points: int = 20000, seed: int = 0, title: str = "",
               color_by: str = "z"):
    """3-D scatter of a point cloud (mm), subsampled to ``max_points``.

    Parameters
    ----------
    cloud : PointCloud, DepthFrame or (N, 3) array
        Points, mm.
    color_by : {"z", "rgb"}
        Colour by height or by the cloud's own colours.
    """
    pts = np.asarray(cloud, dtype=float)
    cols = getattr(cloud, "colors", None)
    if len(pts) > max_points:
        k = np.random.default_rng(seed).choice(len(pts), max_points, replace=False)
        pts = pts[k]
        cols = None if cols is None else np.asarray(cols)[k]
    ax = _ax(ax, projection="3d")
    if color_by == "rgb" and cols is not None:
        ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=1, c=cols)
    else:
        ax.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=1, c=pts[:, 2], cmap="viridis")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    if title:
        ax.set_title(title)
    return ax


def plot_depth(frame: Any, ax=None, title: str = "depth (mm)"):
    """The depth image of a DepthFrame (mm; no-data pixels grey)."""
    import matplotlib.pyplot as plt
    d = np.asarray(frame.depth, dtype=float)
    ax = _ax(ax)
    cm = plt.get_cmap("magma").with_extremes(bad="0.75")
    im = ax.imshow(np.ma.masked_less_equal(d, 0), cmap=cm)
    ax.set_xlabel("column (pixel)")
    ax.set_ylabel("row (pixel)")
    ax.set_title(title)
    ax.figure.colorbar(im, ax=ax, label="depth (mm)")
    return ax
