"""The point-cloud data model of :mod:`parmslab.align`: :class:`PointCloud` and input checks.

Every function of :mod:`parmslab.align` accepts a :class:`PointCloud`, an (N, 3)
array (mm) or a file path (:data:`CloudLike`); :func:`_as_cloud` turns any of them
into a :class:`PointCloud` of finite points.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Union

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
Points = NDArray[np.float64]  #: (N, 3) point coordinates, mm


@dataclass
class PointCloud:
    """A point cloud: positions, optional colours and normals.

    Parameters
    ----------
    points : ndarray
        (N, 3) coordinates, mm.
    colors : ndarray or None
        (N, 3) RGB in [0, 1].
    normals : ndarray or None
        (N, 3) unit normals (the paper's "orientation" of each point).

    ``np.asarray(cloud)`` gives ``points``; every function of this module accepts a
    :class:`PointCloud`, an (N, 3) array or a file path.

    Examples
    --------
    >>> c = PointCloud(np.zeros((4, 3)))
    >>> len(c), np.asarray(c).shape
    (4, (4, 3))
    """

    points: Points
    colors: Array | None = None
    normals: Array | None = None

    def __post_init__(self) -> None:
        self.points = _check_points(self.points, "points")
        n = len(self.points)
        for name in ("colors", "normals"):
            v = getattr(self, name)
            if v is None:
                continue
            a = np.asarray(v, dtype=float)
            if a.shape != (n, 3):
                raise ValueError(f"{name} must have shape ({n}, 3) to match points, got {a.shape}")
            setattr(self, name, a)

    def __len__(self) -> int:
        return len(self.points)

    def __array__(self, dtype=None, copy=None):
        return np.asarray(self.points, dtype=dtype)

    @property
    def shape(self) -> tuple[int, int]:
        """Shape of ``points``: (N, 3)."""
        return self.points.shape

    def __getitem__(self, index):
        return self.points[index]

    def select(self, index) -> "PointCloud":
        """The sub-cloud at ``index`` (boolean mask or integer indices)."""
        return PointCloud(self.points[index],
                          None if self.colors is None else self.colors[index],
                          None if self.normals is None else self.normals[index])


CloudLike = Union[PointCloud, NDArray, str, Path]


def _check_points(a: Any, name: str = "cloud") -> Points:
    try:
        p = np.asarray(a, dtype=float)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be an (N, 3) array of numbers (mm), got {type(a).__name__}") from None
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3) (mm), got {p.shape}")
    return p


def _as_cloud(cloud: CloudLike, name: str = "cloud") -> PointCloud:
    """Any accepted cloud input -> PointCloud with finite points only."""
    if isinstance(cloud, (str, Path)):
        from .io import read_cloud
        pc = read_cloud(cloud)
    elif isinstance(cloud, PointCloud):
        pc = cloud
    elif hasattr(cloud, "points") and not isinstance(cloud, np.ndarray):   # open3d cloud
        pc = PointCloud(np.asarray(cloud.points))
    else:
        pc = PointCloud(_check_points(cloud, name))
    ok = np.all(np.isfinite(pc.points), axis=1)
    if not ok.all():
        pc = pc.select(ok)
    if len(pc) == 0:
        raise ValueError(f"{name} is empty: 0 finite points (need a scan of the sheet)")
    return pc
