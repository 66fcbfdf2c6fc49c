"""Automatic cleaning of a raw scan (:func:`clean`): support plane, sheet cluster, sheet frame,
crop, outliers, centre magnet; no hand work."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from ..geometry import ArrayGeometry
from .cloud import Array, CloudLike, Points, _as_cloud, _check_points
from .plane import fit_plane


@dataclass
class CleanResult:
    """The sheet isolated from a raw scan, in the sheet frame.

    Attributes
    ----------
    points : ndarray
        (M, 3) sheet points in the sheet frame (origin at the pin, z = 0 there,
        z up along the table normal), mm; the magnet removed.
    colors : ndarray or None
        (M, 3) their colours.
    indices : ndarray
        Indices of ``points`` in the (finite part of the) input cloud.
    transform : ndarray
        (4, 4) homogeneous transform camera -> sheet frame (mm).
    table_plane : ndarray or None
        (4,) ``a, b, c, d`` of the support plane in camera coordinates (unit normal
        towards the camera), or None when ``support=None``.
    magnet_found : bool
        Whether the centre magnet was located (else the footprint centre was used).
    counts : dict
        Points kept after each stage (input, support removed, cluster, crop, outliers,
        surface_outliers, sheet), plus ``surface_sigma`` (the noise estimate, mm) and
        ``surface_unresolved`` (points dropped in neighbourhoods too contaminated to judge).
    """

    points: Points
    colors: Array | None
    indices: NDArray[np.int64]
    transform: Array
    table_plane: Array | None
    magnet_found: bool
    counts: dict = field(default_factory=dict)

    def __array__(self, dtype=None, copy=None):
        return np.asarray(self.points, dtype=dtype)

    def __len__(self) -> int:
        return len(self.points)

    def to_sheet(self, points: Points) -> Points:
        """Map camera-frame points (N, 3) to the sheet frame, mm."""
        p = _check_points(points)
        return p @ self.transform[:3, :3].T + self.transform[:3, 3]


def _o3d_cloud(points: Points):
    import open3d as o3d
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points)))


def _median_spacing(points: Points, rng: np.random.Generator, k: int = 2000) -> float:
    """Median distance to the nearest distinct point, over the dense part of the cloud.

    The dense part: the points whose 8th neighbour lies within twice the 5th percentile
    of that distance. On a scan this is every point (the 8th-neighbour distance of a
    surface sample varies little); a haze of gross outliers (a camera's stereo
    mismatches, 10-30 % of the pixels spread +/- 30 mm along the rays, outnumbering the
    sheet above the table) is left out: its spacing made DBSCAN's eps so large that the
    haze joined the sheet, the table's clutter and everything else in one cluster.
    """
    from scipy.spatial import cKDTree
    sub = points if len(points) <= k else points[rng.choice(len(points), k, replace=False)]
    # the nearest *distinct* point: a merged or re-saved scan may hold exact duplicates
    # (their zero distances made eps 0 and the chain fail)
    dk, _ = cKDTree(points).query(sub, k=min(len(points), 9))
    d = np.where(dk > 0, dk, np.inf).min(axis=1)
    if not np.isfinite(d).any():            # more than 8 copies of each point
        u = np.unique(points, axis=0)
        return 0.0 if len(u) < 2 else _median_spacing(u, rng, k)
    if dk.shape[1] == 9:
        r8 = dk[:, -1]
        lo = float(np.percentile(r8, 5))
        dense = (r8 <= 2.0 * lo) & np.isfinite(d)
        if lo > 0 and dense.sum() >= 20:
            return float(np.median(d[dense]))
    return float(np.median(d[np.isfinite(d)]))


def _robust_poly(A: Array, Z: Array, n_lin: int = 3, iters: int = 10, floor: float = 1e-3):
    """Robust least-squares fits of heights, batched: Tukey-biweight IRLS from the median.

    ``A`` (M, K, P) design matrices (columns 1, u, v, u^2, uv, v^2 in scaled local
    coordinates), ``Z`` (M, K) heights; NaN in ``Z`` marks padding. The first three
    iterations fit the first ``n_lin`` columns (a plane), the rest all of them. The scale
    is 1.4826 x the median absolute residual, over all points at first, then over the
    points the biweight keeps (so gross outliers do not inflate it), never below ``floor``.
    Returns ``(coef (M, P), residuals (M, K), scale (M,))``.
    """
    M, K, P = A.shape
    valid = np.isfinite(Z)
    Zf = np.where(valid, Z, 0.0)
    Zn = np.where(valid, Z, np.nan)
    coef = np.zeros((M, P))
    coef[:, 0] = np.nanmedian(Zn, axis=1)
    r = Zn - coef[:, :1]
    s = np.maximum(1.4826 * np.nanmedian(np.abs(r), axis=1), floor)
    ridge = 1e-6 * np.eye(P)
    for it in range(iters):
        c = 4.685 * s[:, None]
        a = np.abs(np.nan_to_num(r, nan=np.inf))
        w = np.where(a < c, (1.0 - (a / c) ** 2) ** 2, 0.0)
        p = n_lin if it < 3 else P
        Ap = A[..., :p]
        Aw = Ap * w[..., None]                       # (batched matmuls: 3-operand einsums were 2/3 of the time)
        N = np.matmul(Aw.transpose(0, 2, 1), Ap) + ridge[:p, :p] * np.maximum(w.sum(axis=1), 1.0)[:, None, None]
        b = np.matmul(Aw.transpose(0, 2, 1), Zf[..., None])
        sol = np.linalg.solve(N, b)[..., 0]
        coef = np.zeros((M, P))
        coef[:, :p] = sol
        r = Zn - np.matmul(A, coef[..., None])[..., 0]
        a = np.abs(np.nan_to_num(r, nan=np.inf))
        if it < 3:
            s = np.maximum(1.4826 * np.nanmedian(np.abs(r), axis=1), floor)
        else:
            keep = a < 4.685 * s[:, None]
            ak = np.where(keep, a, np.nan)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)     # a row with no point kept
                sk = 1.4826 * np.nanmedian(ak, axis=1)
            s = np.maximum(np.where(np.isfinite(sk), sk, s), floor)
    return coef, r, s


def _poly_design(u: Array, v: Array) -> Array:
    return np.stack([np.ones_like(u), u, v, u * u, u * v, v * v], axis=-1)


@dataclass
class _SurfaceCheck:
    keep: NDArray[np.bool_]         # points consistent with the local surface
    residual: Array                 # their height residuals, mm
    threshold: Array                # the per-point threshold, mm
    sigma: float                    # the noise estimate (MAD of the residuals), mm
    unresolved: NDArray[np.bool_]   # points in neighbourhoods too contaminated to judge


def _noise_sigma(r: Array, iters: int = 60) -> float:
    """The noise sigma of residuals ``r`` that may be mostly gross outliers, mm.

    EM fit of a zero-mean Gaussian (the noise) plus a uniform background over the
    residuals' range (outliers spread +/- 30 mm), started from the 25th percentile of
    |r| (0.32 sigma for pure noise). A plain MAD is taken over by the outliers once they
    are half the points (it read 5 mm for 0.3 mm noise at 60 % outliers and let them all
    through).
    """
    r = np.asarray(r, float)
    a = np.abs(r)
    W = max(float(np.ptp(r)), 1e-9)
    sig = max(float(np.percentile(a, 25)) / 0.32, 1e-9)
    pi = 0.5
    for _ in range(iters):
        gauss = pi * np.exp(-0.5 * (a / sig) ** 2) / (sig * math.sqrt(2 * math.pi))
        w = gauss / (gauss + (1.0 - pi) / W + 1e-300)
        sw = float(w.sum())
        if sw <= 0:
            break
        pi = min(max(sw / len(a), 1e-6), 1.0 - 1e-9)
        new = max(math.sqrt(float(np.sum(w * a * a)) / sw), 1e-9)
        if abs(new - sig) < 1e-6 * sig:
            sig = new
            break
        sig = new
    return float(sig)


def _surface_outliers(q: Points, rng: np.random.Generator, *, k: float = 4.0, neighbors: int = 48,
                      max_local: float = 0.5, floor: float = 0.2) -> _SurfaceCheck:
    """Points whose height departs from the local surface (gross depth errors near the sheet).

    Robust quadratic fits of z(x, y) (Tukey-biweight IRLS, started from the median) over
    the ``neighbors`` nearest points in x-y of centres on a lattice half a neighbourhood
    radius apart; each point is judged against the fit of its nearest centre. The noise
    sigma is the width of the residuals' central peak (:func:`_noise_sigma`);
    a point is an outlier when ``|residual| > k * clip(local scale, sigma, 2.5 sigma)``
    (at least ``floor`` mm, so that a noise-free scan keeps its points) -- the local
    scale (the fit's own MAD) grows where the quadratic cannot follow the surface (sharp
    features), so real shape is not cut. A centre whose fit is wider than 2.5 sigma or
    whose neighbours are more than ``max_local`` outliers has locked onto outliers: its
    points are ``unresolved`` (not kept).
    """
    from scipy.spatial import cKDTree
    xy, z = q[:, :2], q[:, 2]
    n = len(q)
    K = int(min(neighbors, n))
    tree = cKDTree(xy)
    sub = xy if n <= 2000 else xy[rng.choice(n, 2000, replace=False)]
    dK, _ = tree.query(sub, k=K)
    rK = float(np.median(np.atleast_2d(dK)[:, -1]))
    if not rK > 0:
        rK = 1.0
    h = rK / 2
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    gx = np.arange(lo[0], hi[0] + h, h)
    gy = np.arange(lo[1], hi[1] + h, h)
    C = np.stack(np.meshgrid(gx, gy), axis=-1).reshape(-1, 2)
    dc, _ = tree.query(C, k=1)
    C = C[dc <= h]
    _, nb = tree.query(C, k=K)
    nb = np.atleast_2d(nb).reshape(len(C), K)
    d = (xy[nb] - C[:, None, :]) / rK
    A = _poly_design(d[..., 0], d[..., 1])
    coef, res_c, scale = _robust_poly(A, z[nb])
    # every point against the fit of its nearest centre
    _, own = cKDTree(C).query(xy, k=1)
    dp = (xy - C[own]) / rK
    r = z - np.einsum("ni,ni->n", _poly_design(dp[:, 0], dp[:, 1]), coef[own])
    sig = _noise_sigma(r)
    # the local scale may widen the threshold up to 2.5 x (a quadratic's misfit on the
    # sharpest clean shapes stays under 2.1 sigma); a fit that is wider than that has
    # locked onto outliers, as has one that calls most of its neighbours outliers
    cap = 2.5 * sig
    thr_c = np.maximum(k * np.clip(scale, sig, cap), floor)
    frac = np.mean(np.abs(res_c) > thr_c[:, None], axis=1)
    bad_c = (frac > max_local) | (scale > cap)
    thr = thr_c[own]
    keep = np.abs(r) <= thr
    unresolved = bad_c[own]
    return _SurfaceCheck(keep & ~unresolved, r, thr, sig, unresolved)


def _sheet_fit(q: Points, radius: float, magnet_height: float, half: float, centred: bool = False):
    """The robust quadratic fit of the sheet within ``radius`` of the origin of q (see
    :func:`_find_magnet`). Returns (x, y, z, coef, res, sig), or None with < 12 points."""
    r2 = q[:, 0] ** 2 + q[:, 1] ** 2
    sel = r2 <= radius ** 2
    if sel.sum() < 12:
        return None
    x, y, z = q[sel].T
    A = np.column_stack([np.ones_like(x), x, y, x * x, x * y, y * y])
    use = z <= np.percentile(z, 90)
    ring = np.ones(len(x), bool)
    if centred:
        use &= (np.abs(x) > half + 0.75) | (np.abs(y) > half + 0.75)
        # the magnet's own footprint never holds sheet points: its top, dense and only 1-2
        # sigma above the sheet under 0.5 mm noise, pulled the pin height up by 1.2 mm
        ring = (np.abs(x) > half) | (np.abs(y) > half)
    if use.sum() < 12:
        use = np.ones(len(x), bool)

    def refine(use):
        coef = np.zeros(6)
        for _ in range(6):
            coef, *_ = np.linalg.lstsq(A[use], z[use], rcond=None)
            res = z - A @ coef
            sig = 1.4826 * np.median(np.abs(res[use] - np.median(res[use]))) + 1e-6
            new = (np.abs(res) < max(3 * sig, 0.25 * magnet_height)) & ring
            if new.sum() < 6 or np.array_equal(new, use):
                break
            use = new
        return coef, res, sig, int(new.sum())

    best = refine(use)
    # also from a biweight start: gross depth errors (+/- 30 mm, 10-30 % of the points
    # under a noisy camera) drag the least-squares start off the sheet; the start that
    # ends with more points on the fit wins (ties: the least-squares one)
    sc = np.array([1.0, radius, radius, radius ** 2, radius ** 2, radius ** 2])
    c0 = _robust_poly((A / sc)[None], np.where(use, z, np.nan)[None], floor=1e-6)[0][0] / sc
    r0 = z - A @ c0
    s0 = 1.4826 * np.median(np.abs(r0[use])) + 1e-6
    use0 = (np.abs(r0) < max(3 * s0, 0.25 * magnet_height)) & ring
    if use0.sum() >= 12:
        alt = refine(use0)
        if alt[3] > 1.02 * best[3]:
            best = alt
    coef, res, sig, _ = best
    return x, y, z, coef, res, sig


def _top_band(res: NDArray[np.float64], magnet_height: float, sig: float) -> NDArray[np.bool_]:
    """Points standing about ``magnet_height`` above the sheet fit (residuals ``res``, mm; fit
    scatter ``sig``): the magnet's top face, not gross outliers far above it."""
    return (res > 0.75 * magnet_height) & (res < magnet_height + max(0.5 * magnet_height, 3 * sig))


def _find_magnet(q: Points, radius: float, magnet_height: float, half: float, centred: bool = False,
                 at_origin: bool = False):
    """Locate the magnet top near the origin of q (sheet-ish frame). Returns (cx, cy, z0, ok).

    A robust quadratic fit of the sheet around the origin (a biweight start without the
    highest 10 % of the points, and without the central box when ``centred``; the outlier
    rejection then keeps the box's sheet points, never the magnet's footprint), then
    the top face: the densest magnet-sized group of points standing 0.75-1.5
    magnet_height above the fit. ``z0`` is the fit at the top's centre, or at the origin
    with ``at_origin``.
    """
    fit = _sheet_fit(q, radius, magnet_height, half, centred)
    if fit is None:
        sel = q[:, 0] ** 2 + q[:, 1] ** 2 <= radius ** 2
        return 0.0, 0.0, (float(np.median(q[sel, 2])) if sel.any() else 0.0), False
    x, y, z, coef, res, sig = fit
    # the top face: points standing about magnet_height above the fit (a band: gross
    # outliers far above are not the magnet)
    top = _top_band(res, magnet_height, sig)
    if top.sum() < 2 or at_origin:
        return 0.0, 0.0, float(coef[0]), bool(top.sum() >= 2)
    # the compact group of high points: the densest magnet-sized box of them (stray
    # outliers in the band dropped); it must hold most of them, or be far denser than
    # the rest of the band
    from scipy.spatial import cKDTree
    b = half + 0.75
    xt, yt = x[top], y[top]
    cnt = cKDTree(np.column_stack([xt, yt])).query_ball_point(np.column_stack([xt, yt]), b, p=np.inf,
                                                               return_length=True)
    j = int(np.argmax(cnt))
    box = top & (np.abs(x - xt[j]) <= b) & (np.abs(y - yt[j]) <= b)
    mx, my = np.median(x[box]), np.median(y[box])
    near = top & (np.abs(x - mx) <= b) & (np.abs(y - my) <= b)
    rest = int(top.sum() - near.sum())
    expected = rest * (2 * b) ** 2 / max(math.pi * radius ** 2 - (2 * b) ** 2, (2 * b) ** 2)
    if near.sum() < 2 or (near.sum() < 0.5 * top.sum() and near.sum() < 4 + 4 * expected):
        return 0.0, 0.0, float(coef[0]), False
    cx, cy = float(np.mean(x[near])), float(np.mean(y[near]))
    z0 = float(np.array([1, cx, cy, cx * cx, cx * cy, cy * cy]) @ coef)
    return cx, cy, z0, True


def _pin_by_occupancy(q: Points, magnet_height: float, half: float, step: float = 0.04,
                      edge: float = 0.1, window: float = 1.0, min_top: int = 1):
    """Correct the magnet's x-y (taken at the origin of q, the mean of its top-face pixels) by
    the pixels around it. Returns (dx, dy, ok).

    A depth camera sees the 2 x 2 mm top through a handful of pixels (4-9 at 0.7 mm pitch;
    1-2 of them left under 40 % outliers), so their mean can be a pixel off when some are
    lost or side-wall pixels join them at a tilt, and on a sheet sloping 1.4 at the pin a
    pixel of x-y is 1 mm of z. The sheet's own pixels bound the footprint from outside (no
    sheet is seen under the magnet). The squares that hold the most top-face pixels and the
    fewest sheet-level ones (more than ``edge`` inside their side: a sheet pixel at the very
    edge is allowed) form a plateau of centres, searched within ``window`` of the origin; the
    estimate is the plateau's point nearest to the mean of the top pixels in it. Top pixels
    must be level with the others (the magnet sits on the flat pin patch): a flying pixel at
    its edge lies lower.

    ``ok`` is False unless that square holds at least ``min_top`` top-face pixels and at most
    a third as many sheet-level ones: a group of outliers floating over the sheet has the
    sheet's pixels under it, the magnet hides them (but for a side-wall or edge pixel at a
    tilt). ``ok`` is None where the pixels say nothing: too few of them, or noise that
    blurs the top into the sheet.

    Measured (``benchmarks/bench_measurement.py``: ``DepthCamera``, three FEM sheets, tilts
    0-30 degrees, 4 seeds): the pin's mean x-y error 0.16 -> 0.07 mm without outliers,
    0.26 -> 0.13 mm with 20 % and 0.42 -> 0.26 mm with 40 % of the pixels as outliers.
    """
    fit = _sheet_fit(q, max(6.0, half + 4.0), magnet_height, half, centred=True)
    if fit is None:
        return 0.0, 0.0, None
    x, y, z, coef, res, sig = fit
    if sig > 0.25 * magnet_height:     # noise blurs the top into the sheet: no pixel evidence
        return 0.0, 0.0, None
    top = _top_band(res, magnet_height, sig)
    if top.any():   # the top face is level (the magnet sits on the flat pin patch): a flying
        # pixel at its edge, or a stray point, is lower or higher than the rest of it
        top &= np.abs(z - np.median(z[top])) < max(3 * sig, 0.25 * magnet_height)
    low = np.abs(res) < min(max(3 * sig, 0.25 * magnet_height), 0.5 * magnet_height)
    w = float(window)                                # centres searched within +/- w
    c = np.arange(-w, w + step / 2, step)
    c -= c[np.argmin(np.abs(c))]                     # the origin on the search grid
    near = (np.abs(x) <= w + half + edge) & (np.abs(y) <= w + half + edge)
    t, lo = top & near, low & near
    if not t.any():
        return 0.0, 0.0, False

    def inside(sel, h):
        ix = (np.abs(x[sel][:, None] - c[None, :]) <= h).astype(float)      # (P, G)
        iy = (np.abs(y[sel][:, None] - c[None, :]) <= h).astype(float)
        return ix.T @ iy                                                     # (Gx, Gy)

    n_top, n_low = inside(t, half), inside(lo, half - edge)
    score = n_top - n_low
    best = score.max()
    i, j = np.nonzero(score >= best - 1e-9)
    d = c[i] ** 2 + c[j] ** 2
    k = np.flatnonzero(d <= d.min() + 1e-12)
    # the reference: the mean of the top pixels in that square (the origin's mean may have
    # counted pixels the level test dropped); the plateau's point nearest to it
    sx, sy = float(c[i[k]].mean()), float(c[j[k]].mean())
    inn = t & (np.abs(x - sx) <= half) & (np.abs(y - sy) <= half)
    if inn.any():
        d = (c[i] - x[inn].mean()) ** 2 + (c[j] - y[inn].mean()) ** 2
        k = np.flatnonzero(d <= d.min() + 1e-12)
    nt, nl = n_top[i[k], j[k]].min(), n_low[i[k], j[k]].max()
    ok = bool(nt >= min_top and nl <= nt / 3)
    return float(c[i[k]].mean()), float(c[j[k]].mean()), ok


def _support_plane(P: Points, thr: float, g: ArrayGeometry, rng: np.random.Generator):
    """The table: the largest RANSAC plane, if it is large and has the sheet above it.

    Returns ``(plane (4,) or None, reason)``; the normal points to the viewer.
    """
    sub = P if len(P) <= 60000 else P[rng.choice(len(P), 60000, replace=False)]
    model, _ = _o3d_cloud(sub).segment_plane(thr, 3, 1000)
    n = np.asarray(model[:3], float)
    d = float(model[3]) / np.linalg.norm(n)
    n = n / np.linalg.norm(n)
    inl = np.abs(P @ n + d) < thr
    frac = float(inl.mean())
    if inl.sum() < 100 or frac < 0.05:
        return None, (f"no support plane found: the largest plane holds {100 * frac:.1f}% of "
                      f"{len(P)} points (need >= 5%)")
    fit = fit_plane(P[inl])
    n, d = fit.normal, fit.offset
    # everything a camera sees stands on the table: most off-plane points lie on the
    # normal's side; a tie falls back to the camera at the origin (camera coordinates)
    h = P @ n + d
    up, down = int(np.sum(h > 2 * thr)), int(np.sum(h < -2 * thr))
    if (down > 1.5 * up) or (up <= 1.5 * down and d < 0):
        n, d = -n, -d
    # a table reaches beyond the sheet; a plane inside the sheet's footprint is not one
    e1 = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    q = P[inl]
    # robust extent (1st to 99th percentile): a few stray points that happen to lie in the
    # sheet's own plane must not make a sheet-only scan's sheet look like a table
    ext = max(float(np.subtract(*np.percentile(q @ e, [99.0, 1.0]))) for e in (e1, e2))
    if ext < 1.1 * max(g.sample_size):
        return None, (f"no support plane in view: the largest plane spans {ext:.0f} mm, "
                      f"not more than the {max(g.sample_size):g} mm sheet")
    return np.r_[n, d], ""


def _outline_yaw(xy: Array) -> float:
    """Angle (degrees, in (-45, 45]) of the minimum-area rectangle around the points."""
    from scipy.spatial import ConvexHull
    h = xy[ConvexHull(xy).vertices]
    e = np.diff(np.vstack([h, h[:1]]), axis=0)
    best, best_a = np.inf, 0.0
    for a in np.unique(np.round(np.arctan2(e[:, 1], e[:, 0]) % (np.pi / 2), 9)):
        c, s = math.cos(a), math.sin(a)
        area = np.ptp(h @ [c, s]) * np.ptp(h @ [-s, c])
        if area < best:
            best, best_a = area, a
    d = math.degrees(best_a)
    return d - 90.0 if d > 45.0 else d


def _pick_sheet_cluster(Q: Points, labels: NDArray, normal: Array | None, g: ArrayGeometry) -> int:
    """The DBSCAN label of the sheet: among the big clusters (>= 20 % of the largest),
    the one whose footprint on the table is closest to the sheet's size (a large box
    of clutter can hold more points than the sheet); the largest if none is sized
    like it (0.5-1.6 x)."""
    sizes = np.bincount(labels[labels >= 0])
    order = np.argsort(sizes)[::-1]
    if normal is None or len(order) == 1:
        return int(order[0])
    e1 = np.cross(normal, [1.0, 0, 0] if abs(normal[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    want = float(np.hypot(*g.sample_size))
    best, best_score = int(order[0]), np.inf
    for lab in order[:5]:
        if sizes[lab] < 0.2 * sizes[order[0]]:
            break
        pts = Q[labels == lab]
        u, v = pts @ e1, pts @ e2
        lo_u, hi_u = np.percentile(u, [0.5, 99.5])
        lo_v, hi_v = np.percentile(v, [0.5, 99.5])
        r = float(np.hypot(hi_u - lo_u, hi_v - lo_v)) / want
        if 0.5 <= r <= 1.6 and abs(math.log(r)) < best_score:
            best, best_score = int(lab), abs(math.log(r))
    return best


def _check_surface(q: Points, rng: np.random.Generator, k: int = 16) -> None:
    """Refuse a 'sheet' that is not a surface (a cloud of scattered outliers).

    The test is the thickness of neighbourhoods of ``4 k`` points (smallest over middle
    principal variance): scattered points fill space (> 0.6 at any density), a sheet is
    thin at that scale even under 1 mm depth noise (< 0.4); ``k`` neighbours, the scale
    used before, took a 0.4 mm-noise scan of 3.7 points / mm^2 for outliers.
    """
    from scipy.spatial import cKDTree
    if len(q) < 3 * k:
        raise ValueError(f"only {len(q)} points on the sheet footprint; need >= {3 * k}")
    sub = q[rng.choice(len(q), min(len(q), 400), replace=False)]
    _, nb = cKDTree(q).query(sub, k=min(4 * k, len(q)))
    nbh = q[nb] - q[nb].mean(axis=1, keepdims=True)
    ev = np.linalg.eigvalsh(np.einsum("nki,nkj->nij", nbh, nbh))       # ascending
    ratio = float(np.median(ev[:, 0] / np.maximum(ev[:, 1], 1e-300)))
    if ratio > 0.45:
        raise ValueError(f"the largest cluster is not a surface (local thickness ratio {ratio:.2f}, "
                         f"a sheet gives < 0.45): all outliers?")


def clean(cloud: CloudLike, geometry: ArrayGeometry | None = None, *,
          support: str | None = "auto", plane_threshold: float = 1.5,
          eps: float | None = None, min_points: int = 8,
          nb_neighbors: int = 20, std_ratio: float = 3.0,
          magnet_height: float = 2.0, yaw: float | str = 0.0, centre: str = "magnet",
          surface_k: float | None = 4.0, surface_neighbors: int = 48, max_outliers: float = 0.5,
          seed: int | np.random.Generator | None = 0) -> CleanResult:
    """Isolate the sheet in a raw scan and express it in the sheet frame (no hand work).

    Stages: RANSAC support plane (the table) removed; the largest DBSCAN cluster above
    it kept (the sheet; clutter and stray points dropped); the sheet frame built (z
    along the table normal, x along the camera x projected on the table, origin at the
    footprint centre); crop to the sample footprint; statistical outlier removal;
    removal of points whose height departs from the local surface (gross depth errors
    close to the sheet, which the statistical stage keeps); the centre magnet located (a step of
    ``magnet_height`` on the smooth sheet; its x-y refined to a fraction of a camera pixel by
    the sheet's pixels around it, which it hides; a group of outliers with the sheet's pixels
    under it is not taken for it) to put the origin exactly at the pin, z = 0 at the sheet
    surface there; magnet points removed.
    (The crop follows the RANSAC stage because the footprint is defined in the table
    frame.)

    Parameters
    ----------
    cloud : PointCloud, ndarray or path
        Raw scan in camera coordinates, mm.
    geometry : ArrayGeometry
        The device (sample size and pin), default the paper's.
    support : {"auto", "ransac", None}
        ``"ransac"``: the support plane (table) must be in view and sets the level;
        None: no table in view, the frame comes from the least-squares plane of the
        largest cluster; ``"auto"`` (default): the table if one is found (a RANSAC plane
        holding >= 5 % of the points and reaching beyond the sheet), else as None,
        with a warning.
    plane_threshold : float
        RANSAC inlier distance, mm (> 0; about 3-5 x the depth noise).
    eps : float or None
        DBSCAN neighbourhood radius, mm (default 4 x the median point spacing).
    min_points : int
        DBSCAN core-point count.
    nb_neighbors, std_ratio : int, float
        Statistical outlier removal: neighbours and the allowed mean-distance spread.
    surface_k : float or None
        Local-surface outlier removal: a point is dropped when its height departs from
        a robust (biweight) quadratic fit over its ``surface_neighbors`` nearest points
        in x-y by more than ``surface_k`` x the noise sigma (the width of the residuals'
        central peak, so it adapts to the camera noise; widened up to 2.5 x where the
        quadratic cannot follow sharp shape; at least 0.2 mm). Neighbourhoods where the fit is no better than that, or where outliers
        outnumber the sheet, are dropped whole: their grid points come out without data
        (``missing``). Default 4.0; None skips the stage.
    surface_neighbors : int
        Neighbourhood of that fit, points (default 48: about 2.5 mm across on a D435
        scan at 300 mm; the fits sit half a neighbourhood radius apart).
    max_outliers : float
        Largest fraction of the sheet points that the local-surface stage may drop
        (default 0.5); more is an error (too many outliers to separate the sheet).
    magnet_height : float
        Height of the centre magnet above the sheet, mm (assumed 2 mm: the paper's
        2 x 2 mm magnets taken as 2 mm cubes); 0 disables the magnet search.
    yaw : float or "auto"
        Rotation of the sheet's x axis from the camera's projected x axis, degrees
        (counter-clockwise about the table normal); ``"auto"``: from the sheet's
        outline (the minimum-area rectangle around it, within +/- 45 degrees of the
        camera's x axis; about 1 degree on a deformed sheet).
    centre : {"magnet", "footprint"}
        How the pin is located in x-y (the magnet falls back to the footprint, with a
        warning, when not found).
    seed : int or Generator
        Seeds RANSAC and the subsampling.

    Returns
    -------
    CleanResult
    """
    g = geometry or ArrayGeometry()
    if not (seed is None or isinstance(seed, np.random.Generator)
            or (isinstance(seed, (int, np.integer)) and not isinstance(seed, bool) and seed >= 0)):
        raise TypeError(f"seed must be an int >= 0, a numpy Generator or None, got {type(seed).__name__} {seed!r}")
    rng = np.random.default_rng(seed)
    if not (isinstance(magnet_height, (int, float, np.integer, np.floating)) and not isinstance(magnet_height, bool)
            and math.isfinite(magnet_height) and magnet_height >= 0):
        raise ValueError(f"magnet_height must be a finite height >= 0 mm (0: no magnet search), got {magnet_height!r}")
    if not (isinstance(yaw, str) or (isinstance(yaw, (int, float, np.integer, np.floating))
                                     and not isinstance(yaw, bool) and math.isfinite(yaw))):
        raise ValueError(f"yaw must be a finite angle (degrees) or 'auto', got {yaw!r}")
    if not (isinstance(plane_threshold, (int, float)) and plane_threshold > 0):
        raise ValueError(f"plane_threshold must be > 0 mm, got {plane_threshold!r}")
    if support not in ("auto", "ransac", None):
        raise ValueError(f"support must be 'auto', 'ransac' or None, got {support!r}")
    if centre not in ("magnet", "footprint"):
        raise ValueError(f"centre must be 'magnet' or 'footprint', got {centre!r}")
    if surface_k is not None and not (isinstance(surface_k, (int, float)) and surface_k > 0):
        raise ValueError(f"surface_k must be > 0 (noise sigmas) or None, got {surface_k!r}")
    if isinstance(surface_neighbors, bool) or not isinstance(surface_neighbors, (int, np.integer)) \
            or surface_neighbors < 12:
        raise ValueError(f"surface_neighbors must be an integer >= 12, got {surface_neighbors!r}")
    if not (isinstance(max_outliers, (int, float)) and 0 < max_outliers <= 1):
        raise ValueError(f"max_outliers must be in (0, 1], got {max_outliers!r}")
    pc = _as_cloud(cloud)
    P = pc.points
    counts = {"input": len(P)}
    if len(P) < 50:
        raise ValueError(f"cloud has {len(P)} finite points; need >= 50 to find the sheet")
    import open3d as o3d
    o3d.utility.random.seed(int(rng.integers(2**31)))

    # 1. support plane by RANSAC on a subsample, refined by least squares on all inliers
    idx = np.arange(len(P))
    plane = None
    if support in ("ransac", "auto"):
        plane, why = _support_plane(P, float(plane_threshold), g, rng)
        if plane is None:
            if support == "ransac":
                raise ValueError(f"{why}; all outliers? pass support=None if no table is in view")
            warnings.warn(f"{why}: levelling by the sheet's own plane instead", stacklevel=3)
        else:
            keep = P @ plane[:3] + plane[3] > 2.0 * plane_threshold
            idx = idx[keep]
            counts["above_support"] = len(idx)
            if len(idx) < 50:
                raise ValueError(f"only {len(idx)} points above the support plane: no sheet in view")
    idx_above = idx
    # 2. largest DBSCAN cluster
    Q = P[idx]
    e = float(eps) if eps is not None else 4.0 * _median_spacing(Q, rng)
    if not e > 0:
        if eps is None:
            raise ValueError(f"the {len(Q)} points coincide (no two distinct points): not a scan of the sheet")
        raise ValueError(f"eps must be > 0 mm, got {e!r}")
    labels = np.asarray(_o3d_cloud(Q).cluster_dbscan(eps=e, min_points=int(min_points)))
    if labels.size == 0 or labels.max() < 0:
        raise ValueError(f"no dense cluster in {len(Q)} points (DBSCAN eps={e:.3g} mm): all outliers?")
    big = _pick_sheet_cluster(Q, labels, None if plane is None else plane[:3], g)
    idx = idx[labels == big]
    counts["cluster"] = len(idx)

    # 3. sheet frame: z = table normal (or cluster plane), x = camera x projected
    if plane is None:
        n = fit_plane(P[idx]).normal
        m = P[idx].mean(axis=0)
        if abs(n @ m) < 50.0:      # not camera coordinates (no camera within 50 mm): z up
            n = n if n[2] >= 0 else -n
        elif n @ (-m) < 0:         # towards the camera at the origin
            n = -n
    else:
        n = plane[:3]
    xt = np.array([1.0, 0.0, 0.0]) - n[0] * n
    if np.linalg.norm(xt) < 1e-6:
        xt = np.array([0.0, 1.0, 0.0]) - n[1] * n
    xt /= np.linalg.norm(xt)
    yt = np.cross(n, xt)
    auto_yaw = isinstance(yaw, str)
    if auto_yaw and yaw != "auto":
        raise ValueError(f"yaw must be a number (degrees) or 'auto', got {yaw!r}")
    yaw0 = 0.0 if auto_yaw else float(yaw)
    cy_, sy_ = math.cos(math.radians(yaw0)), math.sin(math.radians(yaw0))
    xt, yt = cy_ * xt + sy_ * yt, -sy_ * xt + cy_ * yt
    R = np.vstack([xt, yt, n])
    q = P[idx] @ R.T
    lo, hi = np.percentile(q[:, :2], [0.2, 99.8], axis=0)
    ext = hi - lo
    sw, sh = g.sample_size
    if ext.max() < 0.3 * min(g.active_size):
        raise ValueError(f"the largest cluster spans only {ext[0]:.1f} x {ext[1]:.1f} mm; "
                         f"the {sw:g} x {sh:g} mm sheet is not in view")
    o = np.r_[(lo + hi) / 2, 0.0]
    q = q - o
    # 4. crop to the sample footprint (generous: the centre is still approximate)
    hx, hy = g.half_extent
    tol = 3.0
    if auto_yaw:     # orientation unknown yet: a round crop
        crop = np.hypot(q[:, 0], q[:, 1]) <= math.hypot(hx, hy) + tol
    else:
        crop = (np.abs(q[:, 0]) <= hx + tol) & (np.abs(q[:, 1]) <= hy + tol)
    idx, q = idx[crop], q[crop]
    counts["crop"] = len(idx)
    _check_surface(q, rng)
    # 5. statistical outlier removal
    if len(idx) > nb_neighbors + 1:
        _, ok = _o3d_cloud(q).remove_statistical_outlier(int(nb_neighbors), float(std_ratio))
        ok = np.asarray(ok, dtype=np.int64)
        idx, q = idx[ok], q[ok]
    counts["outliers_removed"] = len(idx)
    # 5b. gross depth errors close to the sheet (which 5 leaves): residuals against robust
    # local quadratic fits, threshold surface_k x the noise (MAD)
    if surface_k is not None and len(idx) >= 4 * int(surface_neighbors):
        chk = _surface_outliers(q, rng, k=float(surface_k), neighbors=int(surface_neighbors))
        gone = 1.0 - float(chk.keep.mean())
        if gone > max_outliers:
            raise ValueError(
                f"{100 * gone:.0f}% of the {len(idx)} sheet points depart from the local surface by more than "
                f"{surface_k:g} x the {chk.sigma:.2f} mm noise or lie where outliers outnumber the sheet "
                f"(max_outliers={max_outliers:g}): too many outliers to separate the sheet")
        idx, q = idx[chk.keep], q[chk.keep]
        counts["surface_unresolved"] = int(chk.unresolved.sum())
        counts["surface_sigma"] = chk.sigma
    counts["surface_outliers"] = len(idx)
    if auto_yaw:     # the sheet's edges from its outline: turn the frame, re-centre, crop
        th = _outline_yaw(q[:, :2])
        c_, s_ = math.cos(math.radians(th)), math.sin(math.radians(th))
        Rz = np.array([[c_, s_, 0.0], [-s_, c_, 0.0], [0.0, 0.0, 1.0]])
        q = q @ Rz.T
        R = Rz @ R
        o = Rz @ o
        lo, hi = np.percentile(q[:, :2], [0.2, 99.8], axis=0)
        shift = np.r_[(lo + hi) / 2, 0.0]
        q, o = q - shift, o + shift
        crop = (np.abs(q[:, 0]) <= hx + tol) & (np.abs(q[:, 1]) <= hy + tol)
        idx, q = idx[crop], q[crop]
        counts["yaw"] = th
    # 6. the pin: height of the sheet at the centre, x-y from the magnet
    half = g.pin / 2
    z_ref = np.median(q[:, 2])
    q[:, 2] -= z_ref
    found = False
    if centre == "magnet" and magnet_height > 0:
        # search all points above the support: without visible side walls the magnet
        # top is its own DBSCAN cluster
        qa = P[idx_above] @ R.T - o - np.array([0.0, 0.0, z_ref])
        rad = max(10.0, 5 * g.pin)
        qa = qa[qa[:, 0] ** 2 + qa[:, 1] ** 2 <= rad ** 2]
        for r in (rad, 0.6 * rad, 0.4 * rad):        # smaller when the sheet is sharply curved
            cx, cy, z0, found = _find_magnet(qa, r, magnet_height, half)
            if found:
                break
        if found:   # refine centred on the magnet; the pin height from a close ring
            q2 = qa - np.array([cx, cy, 0.0])
            dx, dy, _, found2 = _find_magnet(q2, max(6.0, 3 * g.pin), magnet_height, half, centred=True)
            if found2:
                cx, cy = cx + dx, cy + dy
            # sub-pixel: the square that fits the top-face and sheet pixels best; a group of
            # outliers over the sheet (sheet pixels under it) is not the magnet
            dx, dy, ok = _pin_by_occupancy(qa - np.array([cx, cy, 0.0]), magnet_height, half)
            if ok:
                cx, cy = cx + dx, cy + dy
            elif ok is False:   # the hole the magnet makes in the sheet, near the footprint centre
                hx_, hy_, ok = _pin_by_occupancy(qa, magnet_height, half, window=3.0, min_top=2)
                if ok:
                    cx, cy = hx_, hy_
                found = bool(ok)
        else:       # a magnet seen through two pixels: the hole it makes in the sheet
            cx, cy, ok = _pin_by_occupancy(qa, magnet_height, half, window=3.0, min_top=2)
            found = bool(ok)
        if found:
            q2 = qa - np.array([cx, cy, 0.0])
            _, _, z0, _ = _find_magnet(q2, half + 4.0, magnet_height, half, centred=True, at_origin=True)
    if not found:
        if centre == "magnet" and magnet_height > 0:
            warnings.warn("centre magnet not found: the pin is taken at the footprint centre", stacklevel=2)
        cx, cy = 0.0, 0.0
        # the sheet's height at the footprint centre, from a robust fit that leaves out the
        # central box (where an unrecognised magnet top would lift it)
        _, _, z0, _ = _find_magnet(q, max(6.0, 3 * g.pin), magnet_height if magnet_height > 0 else 1e9, half,
                                   centred=magnet_height > 0, at_origin=True)
    q = q - np.array([cx, cy, z0])
    if magnet_height > 0:
        near = (np.abs(q[:, 0]) <= half + 0.75) & (np.abs(q[:, 1]) <= half + 0.75) & (q[:, 2] > 0.3 * magnet_height)
        idx, q = idx[~near], q[~near]
    # final crop to the sheet
    fin = (np.abs(q[:, 0]) <= hx + 0.5) & (np.abs(q[:, 1]) <= hy + 0.5)
    idx, q = idx[fin], q[fin]
    counts["sheet"] = len(idx)
    origin = o + np.array([cx, cy, z0 + z_ref])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -origin
    return CleanResult(q, None if pc.colors is None else pc.colors[idx], idx, T, plane, found, counts)
