"""A simulated Intel RealSense D435-like depth camera looking down at the sheet.

The scene, in the sheet frame (mm; origin at the centre pin on the sheet surface,
z up): the deformed sheet, the centre magnet (a ``pin x pin`` patch standing
``magnet_height`` above the sheet at the pin), the mounting post under it, the table
``mount_height`` below the pin, and a few clutter boxes on the table. The camera
ray-casts the scene (open3d's ``RaycastingScene``) from a :class:`CameraPose` and
returns a :class:`DepthFrame`: the depth image and the point cloud **in camera
coordinates** (RealSense/OpenCV axes: x right, y down, z forward; mm), with colour,
ready for :func:`parmslab.align.to_grid` or :meth:`DepthFrame.write_ply`.

Sensor model (documented choices, the paper gives only the D435 and +/- 0.2 %):

* resolution 848 x 480 by default (the D435's recommended depth mode; 1280 x 720,
  the paper's, is available), field of view 87 x 58 degrees;
* depth noise: Gaussian along the ray with ``sigma(d) = accuracy / 2 * d * d / d_ref``
  -- the +/- 0.2 % accuracy after self-calibration taken as a 2-sigma bound at the
  reference distance ``d_ref`` (the pose distance), growing with d^2 as stereo depth
  error does;
* dropouts at steep slopes: probability rising linearly from 0 at ``slope_start`` to
  1 at ``slope_end`` (incidence angle, degrees);
* edges (depth jumps > ``edge_jump`` between neighbouring pixels): dropped with
  probability ``edge_dropout``, otherwise "flying pixels" with depths between the
  two sides with probability ``flying``;
* rare stereo mismatches: a fraction ``outliers`` of pixels with a depth error
  uniform in +/- 30 mm.

Surfaces (:func:`as_surface`): a height function ``z = f(x, y)`` on the sheet, an
(n, n, 3) displacement on ``geometry.sampling_grid(n)`` (the FEM's common currency;
the passive margin is extrapolated linearly), an (n, n) height grid on the same
points, reference and deformed mesh nodes ``(ref, deformed)``, an FEM
``SheetSolution`` (its nodes and triangles), or a :class:`SheetSurface`.

:class:`RealSenseCamera` has the same ``capture`` interface for the real camera; it
needs ``pyrealsense2`` (imported lazily).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray

from .align import PointCloud, write_cloud
from .geometry import ArrayGeometry

Array = NDArray[np.float64]

__all__ = ["CameraPose", "SheetSurface", "as_surface", "DepthCamera", "DepthFrame",
           "RealSenseCamera", "simulate"]


def _num(name: str, v: Any, lo: float | None = None, hi: float | None = None, open_lo: bool = False) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a number, got {v!r}") from None
    if not math.isfinite(x) or (lo is not None and (x < lo or (open_lo and x == lo))) or (hi is not None and x > hi):
        lo_s = "-inf" if lo is None else f"{lo:g}"
        hi_s = "inf" if hi is None else f"{hi:g}"
        raise ValueError(f"{name} must be in {'(' if open_lo else '['}{lo_s}, {hi_s}], got {v!r}")
    return x


# =============================================================================
# pose
# =============================================================================
@dataclass(frozen=True)
class CameraPose:
    """Where the camera is, relative to the sheet frame.

    Parameters
    ----------
    distance : float
        Camera centre to ``target`` along the optical axis, mm (> 0).
    tilt : float
        Angle of the optical axis from the table normal, degrees, [0, 80].
    azimuth : float
        Direction the camera is moved to when tilted, degrees about z
        (0: towards -y, so the image x axis stays along the sheet x axis).
    roll : float
        Rotation of the camera about its optical axis, degrees.
    target : tuple of float
        Point the optical axis passes through, sheet frame, mm.

    Examples
    --------
    >>> R, C = CameraPose(distance=300.0).camera_to_sheet()
    >>> [round(float(c), 6) for c in C], [round(float(v), 6) for v in R[:, 2]]
    ([0.0, 0.0, 300.0], [0.0, 0.0, -1.0])
    """

    distance: float = 300.0
    tilt: float = 0.0
    azimuth: float = 0.0
    roll: float = 0.0
    target: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        _num("distance", self.distance, 0.0, None, open_lo=True)
        _num("tilt", self.tilt, 0.0, 80.0)
        _num("azimuth", self.azimuth)
        _num("roll", self.roll)
        t = np.asarray(self.target, dtype=float)
        if t.shape != (3,) or not np.all(np.isfinite(t)):
            raise ValueError(f"target must be 3 finite numbers (mm), got {self.target!r}")

    def camera_to_sheet(self) -> tuple[Array, Array]:
        """Rotation R (3, 3) and centre C (3,): ``sheet = R @ camera + C``, mm."""
        th, ph, ro = (math.radians(v) for v in (self.tilt, self.azimuth, self.roll))
        dvec = np.array([math.sin(ph), -math.cos(ph), 0.0])
        C = np.asarray(self.target, float) + self.distance * (math.sin(th) * dvec + np.array([0, 0, math.cos(th)]))
        f = (np.asarray(self.target, float) - C) / self.distance
        x0 = np.array([math.cos(ph), math.sin(ph), 0.0])
        y0 = np.cross(f, x0)
        x = math.cos(ro) * x0 + math.sin(ro) * y0
        y = -math.sin(ro) * x0 + math.cos(ro) * y0
        return np.column_stack([x, y, f]), C


# =============================================================================
# the sheet surface
# =============================================================================
def _grid_triangles(ny: int, nx: int) -> NDArray[np.int64]:
    k = np.arange(ny * nx).reshape(ny, nx)
    a, b, c, d = k[:-1, :-1].ravel(), k[:-1, 1:].ravel(), k[1:, :-1].ravel(), k[1:, 1:].ravel()
    return np.concatenate([np.column_stack([a, b, d]), np.column_stack([a, d, c])])


@dataclass
class SheetSurface:
    """The deformed sheet as a triangle mesh in the sheet frame (mm).

    Examples
    --------
    >>> s = SheetSurface.from_height(lambda x, y: 0.01 * x * x, ArrayGeometry(), spacing=2.0)
    >>> round(float(s.heights(np.array([11.0]), np.array([1.0]))[0]), 4)   # a mesh node
    1.21
    """

    vertices: Array
    triangles: NDArray[np.int64]

    @classmethod
    def from_height(cls, func: Callable[[Array, Array], Array], geometry: ArrayGeometry | None = None,
                    spacing: float = 0.5) -> "SheetSurface":
        """A height function ``z = func(x, y)`` (mm) over the whole sheet."""
        g = geometry or ArrayGeometry()
        sp = _num("spacing", spacing, 0.0, None, open_lo=True)
        hx, hy = g.half_extent
        xs = np.linspace(-hx, hx, max(3, int(round(2 * hx / sp)) + 1))
        ys = np.linspace(-hy, hy, max(3, int(round(2 * hy / sp)) + 1))
        X, Y = np.meshgrid(xs, ys)
        Z = np.asarray(func(X, Y), dtype=float)
        if Z.shape != X.shape:
            Z = np.broadcast_to(Z, X.shape).astype(float)
        if not np.all(np.isfinite(Z)):
            raise ValueError("the height function returned NaN or inf on the sheet")
        return cls(np.column_stack([X.ravel(), Y.ravel(), Z.ravel()]), _grid_triangles(len(ys), len(xs)))

    @classmethod
    def from_displacement(cls, displacement: Array, geometry: ArrayGeometry | None = None,
                          spacing: float = 0.5) -> "SheetSurface":
        """An (n, n, 3) displacement on ``geometry.sampling_grid(n)``, mm.

        The passive margin beyond the active area is extrapolated linearly (it carries
        no actuation); the surface between grid points is a cubic spline
        (``scipy.ndimage.map_coordinates``).
        """
        from scipy.ndimage import map_coordinates
        g = geometry or ArrayGeometry()
        u = np.asarray(displacement, dtype=float)
        if u.ndim != 3 or u.shape[2] != 3 or u.shape[0] < 2 or u.shape[1] < 2:
            raise ValueError(f"displacement must have shape (n, n, 3) (mm), got {u.shape}")
        if not np.all(np.isfinite(u)):
            raise ValueError("displacement contains NaN or inf")
        ny, nx = u.shape[:2]
        w, h = g.active_size
        dx, dy = w / (nx - 1), h / (ny - 1)
        X, Y = np.meshgrid(np.linspace(-w / 2, w / 2, nx), np.linspace(-h / 2, h / 2, ny))
        P = np.stack([X + u[..., 0], Y + u[..., 1], u[..., 2]], axis=-1)
        # extend into the margin by linear extrapolation, on the same uniform spacing
        kx, ky = int(np.ceil(g.margin / dx - 1e-9)), int(np.ceil(g.margin / dy - 1e-9))
        if kx:
            s = np.arange(1, kx + 1)[None, :, None]
            P = np.concatenate([P[:, :1] + s[:, ::-1] * (P[:, :1] - P[:, 1:2]), P,
                                P[:, -1:] + s * (P[:, -1:] - P[:, -2:-1])], axis=1)
        if ky:
            s = np.arange(1, ky + 1)[:, None, None]
            P = np.concatenate([P[:1] + s[::-1] * (P[:1] - P[1:2]), P, P[-1:] + s * (P[-1:] - P[-2:-1])], axis=0)
        sp = _num("spacing", spacing, 0.0, None, open_lo=True)
        hx, hy = g.half_extent
        fxs = np.linspace(-hx, hx, max(3, int(round(2 * hx / sp)) + 1))
        fys = np.linspace(-hy, hy, max(3, int(round(2 * hy / sp)) + 1))
        FX, FY = np.meshgrid((fxs + w / 2) / dx + kx, (fys + h / 2) / dy + ky)
        order = 3 if min(P.shape[:2]) >= 4 else 1
        comps = [map_coordinates(P[..., c], [FY, FX], order=order, mode="nearest") for c in range(3)]
        V = np.stack(comps, axis=-1).reshape(-1, 3)
        return cls(V, _grid_triangles(len(fys), len(fxs)))

    @classmethod
    def from_nodes(cls, reference: Array, deformed: Array, triangles: NDArray | None = None) -> "SheetSurface":
        """Mesh nodes: reference (M, 3 or 2) and deformed (M, 3) positions, mm.

        Without ``triangles`` the reference x-y positions are Delaunay-triangulated.
        """
        ref = np.asarray(reference, dtype=float)
        dfm = np.asarray(deformed, dtype=float)
        if dfm.ndim != 2 or dfm.shape[1] != 3 or ref.ndim != 2 or ref.shape[0] != dfm.shape[0] or ref.shape[1] < 2:
            raise ValueError(f"reference (M, 2|3) and deformed (M, 3) must match, got {ref.shape} and {dfm.shape}")
        if triangles is None:
            from scipy.spatial import Delaunay
            triangles = Delaunay(ref[:, :2]).simplices
        return cls(dfm, np.asarray(triangles, dtype=np.int64))

    def heights(self, x: Array, y: Array) -> Array:
        """Ground-truth height of the top of the surface at (x, y), mm (NaN off the sheet)."""
        import open3d as o3d
        x, y = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
        sc = o3d.t.geometry.RaycastingScene()
        sc.add_triangles(o3d.core.Tensor(self.vertices.astype(np.float32)),
                         o3d.core.Tensor(self.triangles.astype(np.uint32)))
        top = float(self.vertices[:, 2].max()) + 10.0
        rays = np.zeros((x.size, 6), np.float32)
        rays[:, 0], rays[:, 1], rays[:, 2], rays[:, 5] = x.ravel(), y.ravel(), top, -1.0
        t = sc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(float)
        return np.where(np.isfinite(t), top - t, np.nan).reshape(x.shape)


def as_surface(surface: Any, geometry: ArrayGeometry | None = None, spacing: float = 0.5) -> SheetSurface:
    """Any accepted sheet description -> :class:`SheetSurface` (see the module notes)."""
    g = geometry or ArrayGeometry()
    if isinstance(surface, SheetSurface):
        return surface
    if isinstance(surface, tuple) and len(surface) == 2:
        return SheetSurface.from_nodes(*surface)
    if callable(surface):
        return SheetSurface.from_height(surface, g, spacing)
    if hasattr(surface, "reference") and hasattr(surface, "deformed"):   # an FEM SheetSolution
        tris = getattr(getattr(surface, "mesh", None), "tris", None)
        return SheetSurface.from_nodes(np.asarray(surface.reference), np.asarray(surface.deformed), tris)
    if hasattr(surface, "grid") and callable(surface.grid):      # anything giving (n, n, 3)
        return SheetSurface.from_displacement(surface.grid(33), g, spacing)
    try:
        a = np.asarray(surface, dtype=float)
    except (TypeError, ValueError):
        raise TypeError(f"surface must be a height function, an (n, n, 3) displacement, an (n, n) height "
                        f"grid, (reference, deformed) nodes or a SheetSurface, got {type(surface).__name__}") from None
    if a.ndim == 2:
        u = np.zeros(a.shape + (3,))
        u[..., 2] = a
        return SheetSurface.from_displacement(u, g, spacing)
    return SheetSurface.from_displacement(a, g, spacing)


def _box(cx: float, cy: float, z0: float, sx: float, sy: float, sz: float) -> tuple[Array, NDArray]:
    x0, x1, y0, y1, z1 = cx - sx / 2, cx + sx / 2, cy - sy / 2, cy + sy / 2, z0 + sz
    v = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                  [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], float)
    t = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                  [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])
    return v, t


# =============================================================================
# frames and the camera
# =============================================================================
@dataclass
class DepthFrame:
    """One depth frame.

    Attributes
    ----------
    depth : ndarray
        (height, width) depth along the optical axis, mm; 0 where there is no data.
    points : ndarray
        (N, 3) valid points in camera coordinates, mm.
    colors : ndarray
        (N, 3) RGB in [0, 1].
    pixels : ndarray
        (N, 2) (row, column) of each point.
    intrinsics : tuple
        (fx, fy, cx, cy), pixels.
    pose : CameraPose or None
        The simulated pose (None for a real camera).
    camera_to_sheet : ndarray or None
        (4, 4) true transform camera -> sheet frame (simulation only), mm.
    labels : ndarray or None
        (N,) what each point saw (simulation only): 0 sheet, 1 magnet, 2 post,
        3 table, 4 clutter; -1 a stray point (outlier or flying pixel).
    seconds : float
        Wall time to produce the frame, s.
    """

    depth: Array
    points: Array
    colors: Array
    pixels: NDArray[np.int64]
    intrinsics: tuple[float, float, float, float]
    pose: CameraPose | None = None
    camera_to_sheet: Array | None = None
    labels: NDArray[np.int64] | None = None
    seconds: float = 0.0

    @property
    def cloud(self) -> PointCloud:
        """The frame as a :class:`parmslab.align.PointCloud` (camera coordinates)."""
        return PointCloud(self.points, self.colors)

    def __array__(self, dtype=None, copy=None):
        return np.asarray(self.points, dtype=dtype)

    def write_ply(self, path: str | Path, binary: bool = True) -> Path:
        """Write the cloud (with colour) as PLY, like the RealSense viewer does (mm)."""
        return write_cloud(path, self.cloud, binary=binary)

    def sheet_points(self) -> Array:
        """The points in the true sheet frame (simulation only), mm."""
        if self.camera_to_sheet is None:
            raise ValueError("camera_to_sheet is unknown for this frame (a real camera)")
        T = self.camera_to_sheet
        return self.points @ T[:3, :3].T + T[:3, 3]


_CLUTTER_CLEARANCE = 15.0   #: gap between a clutter box and the sheet's footprint, mm

_LABEL_COLOURS = {0: (0.16, 0.14, 0.13), 1: (0.75, 0.75, 0.78), 2: (0.3, 0.3, 0.3),
                  3: (0.62, 0.50, 0.36), 4: (0.2, 0.35, 0.6)}


@dataclass
class DepthCamera:
    """A simulated D435-like depth camera (see the module notes for the sensor model).

    Parameters
    ----------
    width, height : int
        Depth image size, pixels (848 x 480 default; 1280 x 720 the paper's).
    hfov, vfov : float
        Field of view, degrees (D435 depth: about 87 x 58).
    pose : CameraPose
        Camera pose (default 300 mm straight above the pin).
    accuracy : float
        Relative depth accuracy, taken as 2 sigma at the reference distance (0.002).
    ref_distance : float or None
        Distance where ``accuracy`` holds, mm (default the pose distance).
    slope_start, slope_end : float
        Incidence angles where slope dropouts begin and become certain, degrees.
    edge_jump : float
        Depth jump between neighbouring pixels that counts as an edge, mm.
    edge_dropout, flying : float
        Probability that an edge pixel is dropped / becomes a flying pixel.
    outliers : float
        Fraction of pixels with a gross depth error (+/- 30 mm).
    mount_height : float
        Height of the sheet's pin above the table, mm (the post and lower magnet).
    magnet_height : float
        Height of the top magnet above the sheet, mm (assumed a 2 mm cube).
    clutter : int
        Number of clutter boxes on the table (placed at least 15 mm clear of the sheet).
    min_depth, max_depth : float
        Valid depth range, mm.
    seed : int or None
        Seeds the camera's noise generator: successive frames differ (as a real
        camera's), the sequence repeats for the same seed; a call's own ``seed``
        overrides it for that frame.

    Examples
    --------
    >>> cam = DepthCamera(width=160, height=90, clutter=0)
    >>> f = cam.capture(lambda x, y: 0.0 * x)
    >>> f.depth.shape, f.points.shape[1]
    ((90, 160), 3)
    """

    width: int = 848
    height: int = 480
    hfov: float = 87.0
    vfov: float = 58.0
    pose: CameraPose = field(default_factory=CameraPose)
    accuracy: float = 0.002
    ref_distance: float | None = None
    slope_start: float = 65.0
    slope_end: float = 85.0
    edge_jump: float = 3.0
    edge_dropout: float = 0.5
    flying: float = 0.3
    outliers: float = 5e-4
    mount_height: float = 30.0
    magnet_height: float = 2.0
    clutter: int = 3
    min_depth: float = 100.0
    max_depth: float = 3000.0
    seed: int | None = 0

    def __post_init__(self) -> None:
        for name in ("width", "height", "clutter"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise TypeError(f"{name} must be an integer, got {v!r}")
        if not (2 <= self.width <= 4096 and 2 <= self.height <= 4096):
            raise ValueError(f"width and height must be in [2, 4096] pixels, got {self.width} x {self.height}")
        if not 0 <= self.clutter <= 50:
            raise ValueError(f"clutter must be in [0, 50] boxes, got {self.clutter}")
        _num("hfov", self.hfov, 1.0, 170.0)
        _num("vfov", self.vfov, 1.0, 170.0)
        _num("accuracy", self.accuracy, 0.0, 0.5)
        _num("slope_start", self.slope_start, 0.0, 90.0)
        _num("slope_end", self.slope_end, self.slope_start, 90.0)
        for name in ("edge_dropout", "flying", "outliers"):
            _num(name, getattr(self, name), 0.0, 1.0)
        _num("edge_jump", self.edge_jump, 0.0, None, open_lo=True)
        _num("mount_height", self.mount_height, 0.0, None, open_lo=True)
        _num("magnet_height", self.magnet_height, 0.0, None)
        if not isinstance(self.pose, CameraPose):
            raise TypeError(f"pose must be a CameraPose, got {type(self.pose).__name__}")
        self._rng = np.random.default_rng(self.seed)

    @property
    def intrinsics(self) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) in pixels from the field of view."""
        fx = self.width / 2 / math.tan(math.radians(self.hfov) / 2)
        fy = self.height / 2 / math.tan(math.radians(self.vfov) / 2)
        return fx, fy, (self.width - 1) / 2, (self.height - 1) / 2

    def _rays_cam(self) -> Array:
        """(H*W, 3) ray directions in camera coordinates with unit z (cached)."""
        key = (self.width, self.height, self.hfov, self.vfov)
        cache = getattr(self, "_ray_cache", None)
        if cache is None or cache[0] != key:
            fx, fy, cx, cy = self.intrinsics
            u, v = np.meshgrid(np.arange(self.width), np.arange(self.height))
            d = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones(u.shape)], axis=-1).reshape(-1, 3)
            object.__setattr__(self, "_ray_cache", (key, d))
            cache = (key, d)
        return cache[1]

    def noise_sigma(self, depth: Array | float) -> Array:
        """Depth noise standard deviation at a depth, mm."""
        d_ref = self.ref_distance or self.pose.distance
        d = np.asarray(depth, dtype=float)
        return 0.5 * self.accuracy * d * d / d_ref

    def _scene(self, sheet: SheetSurface, g: ArrayGeometry, rng: np.random.Generator):
        meshes = [(sheet.vertices, sheet.triangles)]
        hp = g.pin
        if self.magnet_height > 0:
            meshes.append(_box(0, 0, 0.0, hp, hp, self.magnet_height))
        else:
            meshes.append(_box(0, 0, -1e3, 1e-3, 1e-3, 1e-3))
        meshes.append(_box(0, 0, -self.mount_height, hp, hp, self.mount_height - 0.05))
        L = 2000.0
        meshes.append((np.array([[-L, -L, -self.mount_height], [L, -L, -self.mount_height],
                                 [L, L, -self.mount_height], [-L, L, -self.mount_height]]),
                       np.array([[0, 1, 2], [0, 2, 3]])))
        hx, hy = g.half_extent
        for _ in range(self.clutter):
            r = rng.uniform(max(hx, hy) + 25, max(hx, hy) + 110)
            a = rng.uniform(0, 2 * np.pi)
            s = rng.uniform(8, 30, 2)
            cx, cy = r * math.cos(a), 0.6 * r * math.sin(a)
            # on the table around the sheet, never under or over it: a box reaching into the
            # sheet's footprint (up to 45 mm tall, the pin stands mount_height above the table)
            # is imaged as part of the sheet; push it out along its direction to clear the
            # sheet by _CLUTTER_CLEARANCE
            t = min(((hx + _CLUTTER_CLEARANCE + s[0] / 2) / abs(cx)) if abs(cx) > 1e-9 else math.inf,
                    ((hy + _CLUTTER_CLEARANCE + s[1] / 2) / abs(cy)) if abs(cy) > 1e-9 else math.inf)
            if t > 1.0:
                cx, cy = t * cx, t * cy
            meshes.append(_box(cx, cy, -self.mount_height, s[0], s[1], rng.uniform(5, 45)))
        return meshes

    def capture(self, surface: Any, geometry: ArrayGeometry | None = None,
                seed: int | np.random.Generator | None = None) -> DepthFrame:
        """Image a sheet surface.

        Parameters
        ----------
        surface : callable, ndarray, tuple or SheetSurface
            The deformed sheet (see :func:`as_surface`), mm.
        geometry : ArrayGeometry
            The device (sheet size, pin), default the paper's.
        seed : int or Generator
            Noise seed for this frame (default: the camera's own generator).

        Returns
        -------
        DepthFrame
            Depth image and cloud in camera coordinates, mm.
        """
        import open3d as o3d
        t0 = time.perf_counter()
        g = geometry or ArrayGeometry()
        rng = self._rng if seed is None else np.random.default_rng(seed)
        sheet = as_surface(surface, g)
        R, C = self.pose.camera_to_sheet()
        sc = o3d.t.geometry.RaycastingScene()
        for v, t in self._scene(sheet, g, np.random.default_rng(0 if self.seed is None else self.seed)):
            sc.add_triangles(o3d.core.Tensor(np.asarray(v, np.float32)), o3d.core.Tensor(np.asarray(t, np.uint32)))
        H, W = self.height, self.width
        fx, fy, cx, cy = self.intrinsics
        dcam = self._rays_cam()
        dw = dcam[:, 0:1] * R[:, 0] + dcam[:, 1:2] * R[:, 1] + dcam[:, 2:3] * R[:, 2]
        rays = np.empty((H * W, 6), np.float32)
        rays[:, :3] = C
        rays[:, 3:] = dw
        ans = sc.cast_rays(o3d.core.Tensor(rays))
        t_hit = ans["t_hit"].numpy()                            # d_cam.z = 1: t is the depth
        hit_idx = np.flatnonzero(np.isfinite(t_hit))
        depth = t_hit[hit_idx].astype(float)
        label = np.minimum(ans["geometry_ids"].numpy()[hit_idx].astype(np.int64), 4)
        nrm = ans["primitive_normals"].numpy()[hit_idx].astype(float)
        dh = dw[hit_idx]
        cosi = np.abs(np.einsum("ij,ij->i", nrm, dh)) / np.sqrt(np.einsum("ij,ij->i", dh, dh))
        n = len(hit_idx)
        # slope dropouts: probability rising with the incidence angle
        inc = np.degrees(np.arccos(np.clip(cosi, 0, 1)))
        span = max(self.slope_end - self.slope_start, 1e-9)
        drop = rng.random(n) < np.clip((inc - self.slope_start) / span, 0, 1)
        # edges: the far side of a depth jump (the occlusion band of a stereo camera)
        D = np.full(H * W, np.nan)
        D[hit_idx] = depth
        D = D.reshape(H, W)
        nearer = np.zeros((H, W))
        other = np.full((H, W), np.nan)
        pairs = (((slice(None), slice(1, None)), (slice(None), slice(None, -1))),
                 ((slice(1, None), slice(None)), (slice(None, -1), slice(None))))
        for sa, sb in pairs:
            for mine, theirs in ((sa, sb), (sb, sa)):
                with np.errstate(invalid="ignore"):
                    j = D[mine] - D[theirs]
                upd = np.nan_to_num(j, nan=0.0) > nearer[mine]
                nearer[mine] = np.where(upd, j, nearer[mine])
                other[mine] = np.where(upd, D[theirs], other[mine])
        nearer, other = nearer.ravel()[hit_idx], other.ravel()[hit_idx]
        edge = nearer > self.edge_jump
        r = rng.random(n)
        drop |= edge & (r < self.edge_dropout)
        fly = edge & ~drop & (r < self.edge_dropout + self.flying)
        depth[fly] += rng.random(int(fly.sum())) * (other[fly] - depth[fly])
        label[fly] = -1
        # noise along the ray and gross outliers
        depth += rng.normal(0.0, 1.0, n) * self.noise_sigma(depth)
        out = rng.random(n) < self.outliers
        depth[out] += rng.uniform(-30.0, 30.0, int(out.sum()))
        label[out] = -1
        ok = ~drop & (depth >= self.min_depth) & (depth <= self.max_depth)
        idx = hit_idx[ok]
        pts = dcam[idx] * depth[ok, None]
        base = np.array([_LABEL_COLOURS.get(int(k), (0.5, 0.5, 0.5)) for k in range(-1, 5)])
        col = base[label[ok] + 1] * (0.45 + 0.55 * cosi[ok])[:, None]
        img = np.zeros(H * W)
        img[idx] = depth[ok]
        img = img.reshape(H, W)
        label = label[ok]
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, C
        rows, cols = np.divmod(idx, W)
        return DepthFrame(img, pts, np.clip(col, 0, 1), np.column_stack([rows, cols]),
                          (fx, fy, cx, cy), self.pose, T, label, time.perf_counter() - t0)


def simulate(surface: Any, geometry: ArrayGeometry | None = None, camera: DepthCamera | None = None,
             seed: int | np.random.Generator | None = None) -> DepthFrame:
    """Image ``surface`` with ``camera`` (default :class:`DepthCamera`); see ``capture``."""
    return (camera or DepthCamera()).capture(surface, geometry, seed=seed)


# =============================================================================
# the real camera
# =============================================================================
class RealSenseCamera:
    """An Intel RealSense camera with the :class:`DepthCamera` interface.

    Needs the ``pyrealsense2`` package and a connected camera; without the package the
    constructor raises ImportError with the fix.

    Parameters
    ----------
    width, height : int
        Depth stream size, pixels (848 x 480 or 1280 x 720 on a D435).
    fps : int
        Frame rate, 1/s.
    serial : str or None
        Serial number of the camera to open (default the first).

    Examples
    --------
    >>> try:
    ...     cam = RealSenseCamera()
    ... except (ImportError, RuntimeError) as e:
    ...     print("no camera")
    no camera
    """

    def __init__(self, width: int = 848, height: int = 480, fps: int = 30, serial: str | None = None) -> None:
        try:
            import pyrealsense2 as rs  # noqa: F401
        except ImportError:
            raise ImportError("RealSenseCamera needs pyrealsense2 (pip install pyrealsense2) and a RealSense "
                              "camera; use parmslab.camera.DepthCamera for the simulated one") from None
        self._rs = rs
        self.width, self.height, self.fps, self.serial = int(width), int(height), int(fps), serial
        self._pipe = None

    def start(self) -> "RealSenseCamera":
        rs = self._rs
        cfg = rs.config()
        if self.serial:
            cfg.enable_device(self.serial)
        cfg.enable_stream(rs.stream.depth, self.width, self.height, rs.format.z16, self.fps)
        cfg.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, self.fps)
        self._pipe = rs.pipeline()
        try:
            self._pipe.start(cfg)
        except RuntimeError as e:
            self._pipe = None
            raise RuntimeError(f"cannot start the RealSense camera: {e}") from None
        return self

    def stop(self) -> None:
        if self._pipe is not None:
            self._pipe.stop()
            self._pipe = None

    def __enter__(self) -> "RealSenseCamera":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def capture(self, surface: Any = None, geometry: ArrayGeometry | None = None,
                seed: Any = None) -> DepthFrame:
        """Grab one frame (``surface``, ``geometry`` and ``seed`` are ignored: the world is real)."""
        rs = self._rs
        t0 = time.perf_counter()
        started = self._pipe is None
        if started:
            self.start()
        try:
            frames = rs.align(rs.stream.depth).process(self._pipe.wait_for_frames())
            dframe, cframe = frames.get_depth_frame(), frames.get_color_frame()
            scale = dframe.get_units() * 1000.0                       # depth units -> mm
            depth = np.asanyarray(dframe.get_data()).astype(float) * scale
            intr = dframe.profile.as_video_stream_profile().intrinsics
            H, W = depth.shape
            u, v = np.meshgrid(np.arange(W), np.arange(H))
            ok = depth > 0
            z = depth[ok]
            pts = np.column_stack([(u[ok] - intr.ppx) / intr.fx * z, (v[ok] - intr.ppy) / intr.fy * z, z])
            rgb = np.asanyarray(cframe.get_data()).reshape(H, W, 3)[ok] / 255.0
            rows, cols = np.nonzero(ok)
            return DepthFrame(depth, pts, rgb, np.column_stack([rows, cols]),
                              (intr.fx, intr.fy, intr.ppx, intr.ppy), None, None, None,
                              time.perf_counter() - t0)
        finally:
            if started:
                self.stop()
