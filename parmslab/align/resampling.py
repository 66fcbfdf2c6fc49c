"""Resampling a levelled cloud on a grid (:func:`resample`) and the :class:`HeightGrid` it returns."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..geometry import ArrayGeometry
from .cloud import Array, CloudLike, _as_cloud


class HeightGrid(np.ndarray):
    """Heights on a grid, mm: an ndarray with NaN where there is no data, plus metadata.

    Attributes
    ----------
    missing : ndarray of bool
        True at grid points with no cloud point within ``max_distance`` (value NaN).
    distance : ndarray
        Distance in x-y from each grid point to its nearest cloud point, mm.
    x, y : ndarray
        Grid coordinates, mm.
    method : str
        Resampling method.
    info : CleanResult or None
        The cleaning stage (for :func:`to_grid`).

    Examples
    --------
    >>> h = HeightGrid.build(np.zeros((2, 2)), np.array([[False, True], [False, False]]))
    >>> h.coverage, bool(np.isnan(h[0, 1]))
    (0.75, True)
    """

    def __new__(cls, data):
        return np.asarray(data, dtype=float).view(cls)

    @classmethod
    def build(cls, z, missing, distance=None, x=None, y=None, method="", info=None) -> "HeightGrid":
        z = np.array(z, dtype=float)
        missing = np.asarray(missing, dtype=bool)
        z[missing] = np.nan
        h = cls(z)
        h.missing = missing
        h.distance = distance
        h.x, h.y, h.method, h.info = x, y, method, info
        return h

    def __array_finalize__(self, obj) -> None:
        same = obj is not None and getattr(obj, "shape", None) == self.shape
        self.missing = getattr(obj, "missing", None) if same else None
        self.distance = getattr(obj, "distance", None) if same else None
        self.x = getattr(obj, "x", None) if same else None
        self.y = getattr(obj, "y", None) if same else None
        self.method = getattr(obj, "method", "")
        self.info = getattr(obj, "info", None)

    @property
    def valid(self) -> NDArray[np.bool_]:
        """True where the grid point has data."""
        return ~self.missing if self.missing is not None else np.isfinite(np.asarray(self))

    @property
    def coverage(self) -> float:
        """Fraction of grid points with data."""
        return float(np.mean(self.valid))

    @property
    def z(self) -> Array:
        """The heights as a plain ndarray (NaN where missing), mm."""
        return np.asarray(self).view(np.ndarray)


class LinearInterpolator:
    """Piecewise-linear interpolation on the Delaunay triangulation of x-y points.

    (scipy.spatial only: NaN outside the convex hull.)

    Parameters
    ----------
    xy : ndarray
        (M >= 3, 2) sample positions, mm.
    values : ndarray
        (M,) values there.
    """

    def __init__(self, xy: Array, values: Array) -> None:
        from scipy.spatial import Delaunay
        xy = np.asarray(xy, dtype=float)
        self.tri = Delaunay(xy)
        self.values = np.asarray(values, dtype=float)
        # barycentric transforms in numpy (scipy's per-simplex LAPACK calls crawl when
        # OpenBLAS threads compete for the cores); handed to find_simplex as its cache
        v = xy[self.tri.simplices]
        r = v[:, 2]
        a, b = v[:, 0] - r, v[:, 1] - r
        with np.errstate(divide="ignore", invalid="ignore"):
            det = a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1]
            inv = np.stack([np.stack([b[:, 1], -b[:, 0]], 1), np.stack([-a[:, 1], a[:, 0]], 1)], 1) / det[:, None, None]
        self._T = np.concatenate([inv, r[:, None, :]], axis=1)
        try:
            self.tri._transform = self._T
        except AttributeError:  # pragma: no cover - other scipy versions
            self._T = self.tri.transform

    def __call__(self, x, y=None) -> Array:
        if y is None:
            q = np.asarray(x, dtype=float)
            shape = q.shape[:-1]
            q = q.reshape(-1, 2)
        else:
            x, y = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
            shape = x.shape
            q = np.column_stack([x.ravel(), y.ravel()])
        s = self.tri.find_simplex(q)
        out = np.full(len(q), np.nan)
        ok = s >= 0
        T = self._T[s[ok]]
        b = np.einsum("nij,nj->ni", T[:, :2], q[ok] - T[:, 2])
        w = np.column_stack([b, 1 - b.sum(axis=1)])
        out[ok] = np.sum(w * self.values[self.tri.simplices[s[ok]]], axis=1)
        return out.reshape(shape)


def _grid_arrays(grid) -> tuple[Array, Array]:
    if isinstance(grid, ArrayGeometry):
        return grid.sampling_grid(20)
    if isinstance(grid, (int, np.integer)) and not isinstance(grid, bool):
        return ArrayGeometry().sampling_grid(int(grid))
    from ..checks import real_array
    if isinstance(grid, tuple) and len(grid) == 2:
        X, Y = (real_array(f"grid {k}", a, "mm") for k, a in zip("XY", grid))
        if X.shape != Y.shape:
            raise ValueError(f"grid X and Y must have the same shape, got {X.shape} and {Y.shape}")
        return X, Y
    a = real_array("grid", grid, "mm")
    if a.ndim >= 2 and a.shape[-1] in (2, 3):
        return a[..., 0], a[..., 1]
    raise ValueError(f"grid must be (X, Y) arrays or an (..., 2) array of x-y points (mm), got shape {a.shape}")


def _default_max_distance(X: Array, Y: Array) -> float:
    if X.ndim == 2 and min(X.shape) >= 2:
        dx = float(np.abs(X[0, 1] - X[0, 0]))
        dy = float(np.abs(Y[1, 0] - Y[0, 0]))
        step = min(s for s in (dx, dy) if s > 0) if max(dx, dy) > 0 else 3.0
        return 0.5 * step
    return 1.5


def resample(cloud: CloudLike, grid, method: str = "nearest", *,
             max_distance: float | None = None, radius: float | None = None) -> HeightGrid:
    """Heights of a levelled cloud at grid points.

    Parameters
    ----------
    cloud : PointCloud, ndarray or path
        (N, 3) points in the levelled (sheet) frame, mm.
    grid : (X, Y) arrays, (..., 2) array or ArrayGeometry
        Where to sample, mm (an ArrayGeometry means its 20 x 20 sampling grid).
    method : {"nearest", "linear", "local"}
        ``"nearest"``: z of the cloud point nearest in x-y (the paper's choice);
        ``"linear"``: linear interpolation on the Delaunay triangulation in x-y;
        ``"local"``: least-squares plane through the points within ``radius``
        (averages the depth noise down; where the points within ``radius`` are too
        few or too one-sided for the plane to beat a single point, the plane through
        the 12 nearest points, or else the nearest point's z).
    max_distance : float or None
        A grid point farther than this from every cloud point (in x-y) has no data,
        mm; default half the grid spacing (1.5 mm for scattered grids), but at least
        twice the cloud's median point spacing.
    radius : float or None
        Neighbourhood of ``"local"``, mm (default ``max_distance``).

    Returns
    -------
    HeightGrid
        Same shape as the grid; NaN and ``missing`` where there is no data.
    """
    from scipy.spatial import cKDTree
    p = _as_cloud(cloud).points
    X, Y = _grid_arrays(grid)
    tree = cKDTree(p[:, :2])
    if max_distance is None:     # half the grid step, but never below 2 x the point spacing
        sub = p[:: max(1, len(p) // 2000), :2]
        dd, _ = tree.query(sub, k=2) if len(p) > 1 else (np.zeros((1, 2)), None)
        md = max(_default_max_distance(X, Y), 2.0 * float(np.median(dd[:, 1])))
    else:
        md = float(max_distance)
    if not md > 0:
        raise ValueError(f"max_distance must be > 0 mm, got {max_distance!r}")
    q = np.column_stack([X.ravel(), Y.ravel()])
    dist, nn = tree.query(q, k=1)
    missing = dist > md
    if method == "nearest":
        z = p[nn, 2]
    elif method == "linear":
        if len(p) < 3:
            raise ValueError(f"cloud has {len(p)} points; linear interpolation needs >= 3")
        z = LinearInterpolator(p[:, :2], p[:, 2])(q)
        missing |= ~np.isfinite(z)
    elif method == "local":
        r = md if radius is None else float(radius)
        if not r > 0:
            raise ValueError(f"radius must be > 0 mm, got {radius!r}")
        z = np.full(len(q), np.nan)

        def plane_at(k, nb):
            # intercept of the least-squares plane at q[k] and its noise gain w.w (the
            # intercept is w @ heights): ~1/len(nb) for neighbours all around, > 1 when a
            # few points bunched on one side make the plane extrapolate; None if degenerate
            d = p[nb]
            A = np.column_stack([np.ones(len(nb)), d[:, 0] - q[k, 0], d[:, 1] - q[k, 1]])
            U, sv, Vt = np.linalg.svd(A, full_matrices=False)
            if len(sv) < 3 or sv[-1] <= 1e-9 * sv[0]:
                return None, np.inf
            w = (Vt[:, 0] / sv) @ U.T
            return float(w @ d[:, 2]), float(w @ w)

        for k, nb in enumerate(tree.query_ball_point(q, r)):
            if missing[k]:
                continue
            zk, gain = plane_at(k, nb) if len(nb) >= 3 else (None, np.inf)
            if zk is None or gain > 1.0:
                # too few or too one-sided neighbours to beat one point: the plane through the
                # 12 nearest points, or else the nearest point (gain 1)
                zk, gain = plane_at(k, np.atleast_1d(tree.query(q[k], k=min(12, len(p)))[1]))
                if zk is None or gain > 1.0:
                    zk = p[nn[k], 2]
            z[k] = zk
        missing |= ~np.isfinite(z)
    else:
        raise ValueError(f"method must be 'nearest', 'linear' or 'local', got {method!r}")
    return HeightGrid.build(z.reshape(X.shape), missing.reshape(X.shape), dist.reshape(X.shape),
                            X, Y, method)
