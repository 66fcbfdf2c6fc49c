"""The paper's levelling: plane fit and rotation of points (:func:`level_points`) and of an
FEM displacement on the sampling grid (:func:`level_displacement`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..geometry import ArrayGeometry
from .cloud import Array, Points, _check_points
from .plane import PlaneFit, fit_plane
from .resampling import LinearInterpolator


def _active(points: Points, g: ArrayGeometry) -> NDArray[np.bool_]:
    w, h = g.active_size
    return (np.abs(points[:, 0]) <= w / 2) & (np.abs(points[:, 1]) <= h / 2)


def level_points(points: Points, geometry: ArrayGeometry | None = None, *,
                 zero: str = "pin", method: str = "svd") -> tuple[Points, PlaneFit]:
    """The paper's levelling: least-squares plane through the points over the active
    area, rotation about the pin making it parallel to x-y.

    Parameters
    ----------
    points : ndarray
        (N, 3) points in the sheet frame (pin at the origin), mm.
    geometry : ArrayGeometry
        Sets the active area used for the fit.
    zero : {"pin", "plane"}
        ``"pin"``: z = 0 stays at the pin (rotation about the pin); ``"plane"``: the
        fitted plane is moved to z = 0.
    method : {"svd", "z"}
        Plane fit, see :func:`fit_plane`.

    Returns
    -------
    levelled points (N, 3) mm, and the PlaneFit.
    """
    g = geometry or ArrayGeometry()
    p = _check_points(points, "points")
    act = _active(p, g)
    fit = fit_plane(p[act] if act.sum() >= 3 else p, method=method)
    out = fit.level(p)
    if zero == "plane":
        out[:, 2] -= float(fit.level(fit.centroid[None])[0, 2])
    elif zero != "pin":
        raise ValueError(f"zero must be 'pin' or 'plane', got {zero!r}")
    return out, fit


@dataclass
class LevelledSurface:
    """Material points of a deformed sheet, levelled the paper's way.

    Attributes
    ----------
    x, y, z : ndarray
        (n, n) levelled positions of the grid's material points, mm.
    plane : PlaneFit or None
        The fitted plane (None for ``level="table"``).

    Examples
    --------
    >>> g = ArrayGeometry()
    >>> lv = level_displacement(np.zeros((20, 20, 3)), g)
    >>> lv.z.shape, float(abs(lv.z).max())
    ((20, 20), 0.0)
    """

    x: Array
    y: Array
    z: Array
    plane: PlaneFit | None

    @property
    def at(self) -> tuple[Array, Array]:
        """(x, y): where to resample a measured cloud to compare the paper's way."""
        return self.x, self.y

    def heights(self, x: Array, y: Array) -> Array:
        """Heights of the levelled surface at fixed (x, y) (linear interpolation of the
        levelled points), mm; NaN outside them (the grid only spans the active area)."""
        f = LinearInterpolator(np.column_stack([self.x.ravel(), self.y.ravel()]), self.z.ravel())
        return f(x, y)


def level_displacement(displacement: Array, geometry: ArrayGeometry | None = None, *,
                       level: str = "fit", zero: str = "pin", method: str = "svd") -> LevelledSurface:
    """Apply the paper's plane-fit-and-rotate to an FEM displacement on the sampling grid.

    Parameters
    ----------
    displacement : ndarray
        (n, n, 3) displacement (ux, uy, uz) of the points of
        ``geometry.sampling_grid(n)``, mm (the pin, at the origin, does not move).
    geometry : ArrayGeometry
        The device, default the paper's.
    level : {"fit", "table"}
        ``"fit"``: least-squares plane through the n x n deformed points, rotated
        parallel to x-y about the pin (the paper); ``"table"``: no rotation (the
        FEM's own frame, matching ``to_grid(..., level="table")``).
    zero, method
        See :func:`level_points`.

    Returns
    -------
    LevelledSurface
        Compare with a scan by ``compare(to_grid(cloud, g, level="fit", at=lv.at), lv.z)``.
    """
    g = geometry or ArrayGeometry()
    u = np.asarray(displacement, dtype=float)
    if u.ndim != 3 or u.shape[2] != 3 or u.shape[0] != u.shape[1]:
        raise ValueError(f"displacement must have shape (n, n, 3) (mm), got {u.shape}")
    if not np.all(np.isfinite(u)):
        raise ValueError("displacement contains NaN or inf")
    X, Y = g.sampling_grid(u.shape[0])
    P = np.stack([X + u[..., 0], Y + u[..., 1], u[..., 2]], axis=-1).reshape(-1, 3)
    plane = None
    if level == "fit":
        P, plane = level_points(P, g, zero=zero, method=method)
    elif level != "table":
        raise ValueError(f"level must be 'fit' or 'table', got {level!r}")
    P = P.reshape(u.shape)
    return LevelledSurface(P[..., 0], P[..., 1], P[..., 2], plane)
