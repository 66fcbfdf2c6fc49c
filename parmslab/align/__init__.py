"""Point clouds of the sheet: I/O, automatic cleaning, levelling, resampling, comparison.

The paper measured the sheet with an Intel RealSense D435, cleaned each cloud by hand
(Meshlab, Solidworks), fitted a plane by least squares, rotated it parallel to x-y
and took the nearest cloud point to each of the 20 x 20 grid points. This module does
all of it without hand work::

    z = to_grid(cloud, geometry=g, n=20)     # raw scan -> (20, 20) heights, mm

Frames and conventions
----------------------
* A **raw scan** is in camera coordinates (mm; RealSense/OpenCV axes: x right,
  y down, z forward along the optical axis), tilted, with the table and clutter in
  view.
* The **sheet frame** (what :func:`clean` returns): origin at the centre pin on the
  sheet surface, z along the support (table) normal towards the camera, x along the
  camera's x axis projected on the table (turned by ``yaw`` if the sheet is mounted
  rotated), y = z x x. Heights are measured relative to the pin: **z = 0 at the
  centre patch**, which is also the FEM's pinned reference. The sheet is assumed to
  be mounted on the magnet parallel to the table (``level="table"``); the paper's
  least-squares plane is ``level="fit"``.
* Grids are ``(ny, nx)`` with x along axis 1, as ``ArrayGeometry.sampling_grid``.

Missing data are never filled silently: grid points farther than ``max_distance``
from every cloud point are NaN in the returned :class:`HeightGrid`, listed in its
``missing`` mask, and a warning is raised; a cloud that covers less than
``min_coverage`` of the grid is an error.

File formats (numpy readers/writers with one-line errors; open3d reads and writes the
same files, which the tests cross-check): PLY (ascii / binary, with colour and
normals), STL (ascii / binary; a cloud is written as a height field triangulated in
x-y), XYZ (``x y z`` or ``x y z nx ny nz``) and the paper's TXT (``x y z nx ny nz``:
position and orientation of each point; normals are estimated when absent).

Layout: :mod:`~parmslab.align.cloud` (:class:`PointCloud`), :mod:`~parmslab.align.io`
(files), :mod:`~parmslab.align.plane` (:func:`fit_plane`), :mod:`~parmslab.align.cleaning`
(:func:`clean`), :mod:`~parmslab.align.resampling` (:func:`resample`, :class:`HeightGrid`),
:mod:`~parmslab.align.levelling` (:func:`level_points`, :func:`level_displacement`),
:mod:`~parmslab.align.comparison` (:func:`compare`) and :mod:`~parmslab.align.chain`
(:func:`to_grid`); every name is importable from :mod:`parmslab.align`.
"""

from __future__ import annotations

from .chain import to_grid
from .cleaning import CleanResult, clean
from .cloud import Array, CloudLike, Points, PointCloud, _as_cloud, _check_points
from .comparison import Comparison, compare
from .io import read_cloud, read_mesh, write_cloud, write_mesh
from .levelling import LevelledSurface, level_displacement, level_points
from .plane import PlaneFit, fit_plane, rotation_to_z
from .resampling import HeightGrid, LinearInterpolator, resample

__all__ = [
    "PointCloud", "read_cloud", "write_cloud", "read_mesh", "write_mesh",
    "CleanResult", "clean", "PlaneFit", "fit_plane", "rotation_to_z",
    "HeightGrid", "resample", "Comparison", "compare", "to_grid",
    "LevelledSurface", "level_displacement", "level_points", "LinearInterpolator",
]
