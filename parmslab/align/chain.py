"""The whole chain, raw scan -> (n, n) heights (:func:`to_grid`): clean, level, centre, resample."""

from __future__ import annotations

import warnings

from ..checks import real
from ..geometry import ArrayGeometry
from .cleaning import clean
from .cloud import CloudLike
from .levelling import level_points
from .resampling import HeightGrid, _default_max_distance, _grid_arrays, resample


def to_grid(cloud: CloudLike, geometry: ArrayGeometry | None = None, n: int = 20, *,
            level: str = "table", method: str = "nearest", at=None,
            max_distance: float | None = None, min_coverage: float = 0.8,
            **clean_kwargs) -> HeightGrid:
    """Raw scan -> cleaned, levelled, centred on the sheet -> (n, n) heights, mm.

    Parameters
    ----------
    cloud : PointCloud, ndarray or path
        Raw scan (N, 3) in camera coordinates (or a PLY/STL/XYZ/TXT path), mm,
        tilted, with the table and clutter in view.
    geometry : ArrayGeometry
        The device, default the paper's.
    n : int
        Grid points per side (``geometry.sampling_grid(n)``), >= 2.
    level : {"table", "fit"}
        ``"table"`` (default): the RANSAC support plane sets the level (the sheet is
        mounted on the magnet parallel to the table; z = 0 at the centre pin, the
        FEM's pinned reference). ``"fit"``: the paper's least-squares plane through
        the sheet points over the active area, rotated parallel to x-y about the pin.
    method : {"nearest", "linear", "local"}
        Resampling, see :func:`resample` (nearest neighbour is the paper's).
    at : (X, Y) or None
        Resample at these x-y points instead of the sampling grid (e.g. the levelled
        FEM points ``level_displacement(u).at``), mm.
    max_distance : float or None
        No-data distance, mm (default half the grid spacing).
    min_coverage : float
        Smallest allowed fraction of grid points with data, in [0, 1] (default 0.8):
        scattered holes (dropouts) are flagged, a cloud that does not cover the grid
        is an error.
    **clean_kwargs
        Passed to :func:`clean` (``support``, ``yaw``, ``magnet_height``, ``seed``...).

    Returns
    -------
    HeightGrid
        (n, n) heights, mm; NaN and ``missing`` at points without data (with a
        warning); grid points on the clamped pin patch, hidden by the magnet, are
        0 by definition; ``.info`` holds the :class:`CleanResult`.
    """
    if geometry is not None and not isinstance(geometry, ArrayGeometry):
        raise TypeError(f"geometry must be an ArrayGeometry, got {type(geometry).__name__}")
    g = geometry or ArrayGeometry()
    if level not in ("table", "fit"):
        raise ValueError(f"level must be 'table' or 'fit', got {level!r}")
    min_coverage = real("min_coverage", min_coverage, "", 0.0, 1.0)
    if at is None:
        X, Y = g.sampling_grid(n)
    else:
        X, Y = _grid_arrays(at)
    res = clean(cloud, g, **clean_kwargs)
    pts = res.points
    if level == "fit":
        pts, _ = level_points(pts, g)
    if max_distance is None and at is not None:
        Xg, Yg = g.sampling_grid(n if X.ndim != 2 else X.shape[1])
        max_distance = _default_max_distance(Xg, Yg)
    hg = resample(pts, (X, Y), method=method, max_distance=max_distance)
    hg.info = res
    # grid points on the clamped pin patch are z = 0 by definition (the magnet hides them)
    pin = g.in_pin(X, Y)
    if pin.any():
        hg[pin] = 0.0
        hg.missing = hg.missing & ~pin
    cov = hg.coverage
    if cov < min_coverage:
        raise ValueError(f"the cloud covers only {100 * cov:.0f}% of the {X.shape} grid "
                         f"(min_coverage={min_coverage}); the sheet is not fully in view")
    if cov < 1.0:
        warnings.warn(f"{int(hg.missing.sum())} of {hg.size} grid points have no data "
                      f"(NaN, see .missing)", stacklevel=2)
    return hg
