"""Least-squares plane fit of a cloud and the rotation that levels it (:func:`fit_plane`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .cloud import Array, CloudLike, Points, _as_cloud, _check_points


def rotation_to_z(normal: Array) -> Array:
    """The smallest rotation (3, 3) that turns the unit vector ``normal`` into +z."""
    n = np.asarray(normal, dtype=float)
    n = n / np.linalg.norm(n)
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(n, z)
    s, c = np.linalg.norm(v), float(n @ z)
    if s < 1e-15:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = v / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * K + (1 - c) * (K @ K)


@dataclass
class PlaneFit:
    """A least-squares plane ``normal . p + offset = 0`` and the rotation levelling it.

    Attributes
    ----------
    normal : ndarray
        (3,) unit normal with a non-negative z component.
    offset : float
        Plane offset, mm.
    centroid : ndarray
        (3,) mean of the fitted points, mm.
    rms : float
        RMS distance of the points from the plane, mm.
    rotation : ndarray
        (3, 3) rotation turning ``normal`` into +z (the plane becomes parallel to x-y).

    Examples
    --------
    >>> p = np.array([[0, 0, 0], [1, 0, 0.1], [0, 1, 0], [1, 1, 0.1]], float)
    >>> f = fit_plane(p)
    >>> bool(np.allclose(f.rotation @ f.normal, [0, 0, 1]))
    True
    """

    normal: Array
    offset: float
    centroid: Array
    rms: float
    rotation: Array

    @property
    def tilt(self) -> float:
        """Angle between the plane and the x-y plane, degrees."""
        return float(np.degrees(np.arccos(np.clip(self.normal[2], -1, 1))))

    def distance(self, points: Points) -> Array:
        """Signed distance of points from the plane, mm (positive on the normal's side)."""
        return _check_points(points) @ self.normal + self.offset

    def level(self, points: Points, about: Array | None = None) -> Points:
        """Rotate points so the plane is parallel to x-y, about ``about`` (default the origin), mm."""
        p = _check_points(points)
        o = np.zeros(3) if about is None else np.asarray(about, dtype=float)
        return (p - o) @ self.rotation.T + o


def fit_plane(points: CloudLike, method: str = "svd") -> PlaneFit:
    """Least-squares plane through points and the rotation making it parallel to x-y.

    Parameters
    ----------
    points : PointCloud, ndarray or path
        (N >= 3, 3) points, mm.
    method : {"svd", "z"}
        ``"svd"``: total least squares (orthogonal distances; rotation invariant);
        ``"z"``: ordinary least squares of z = a x + b y + c (the textbook form).

    Returns
    -------
    PlaneFit
    """
    p = _as_cloud(points, "points").points
    if len(p) < 3:
        raise ValueError(f"points must hold >= 3 points to fit a plane, got {len(p)}")
    c = p.mean(axis=0)
    if method == "svd":
        _, s, vt = np.linalg.svd(p - c, full_matrices=False)
        if s[1] < 1e-12 * max(s[0], 1e-300):
            raise ValueError("points are collinear: a plane needs points spread in two directions")
        n = vt[-1]
    elif method == "z":
        A = np.column_stack([p[:, 0] - c[0], p[:, 1] - c[1], np.ones(len(p))])
        (a, b, _), *_ = np.linalg.lstsq(A, p[:, 2] - c[2], rcond=None)
        n = np.array([-a, -b, 1.0])
        n /= np.linalg.norm(n)
    else:
        raise ValueError(f"method must be 'svd' or 'z', got {method!r}")
    if n[2] < 0:
        n = -n
    d = -float(n @ c)
    rms = float(np.sqrt(np.mean((p @ n + d) ** 2)))
    return PlaneFit(n, d, c, rms, rotation_to_z(n))
