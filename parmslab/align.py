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
"""

from __future__ import annotations

import math
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Union

import numpy as np
from numpy.typing import NDArray

from .geometry import ArrayGeometry

Array = NDArray[np.float64]
Points = NDArray[np.float64]  #: (N, 3) point coordinates, mm

__all__ = [
    "PointCloud", "read_cloud", "write_cloud", "read_mesh", "write_mesh",
    "CleanResult", "clean", "PlaneFit", "fit_plane", "rotation_to_z",
    "HeightGrid", "resample", "Comparison", "compare", "to_grid",
    "LevelledSurface", "level_displacement", "level_points", "LinearInterpolator",
]


# =============================================================================
# data model
# =============================================================================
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


# =============================================================================
# file I/O
# =============================================================================
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _read_ply(path: Path) -> PointCloud:
    data = path.read_bytes()
    if not data.startswith(b"ply"):
        raise ValueError(f"{path}: not a PLY file (first line must be 'ply')")
    end = data.find(b"end_header")
    if end < 0:
        raise ValueError(f"{path}: malformed PLY header (no 'end_header')")
    nl = data.find(b"\n", end)
    body_start = len(data) if nl < 0 else nl + 1
    try:
        header = data[:end].decode("ascii").splitlines()
    except UnicodeDecodeError:
        raise ValueError(f"{path}: malformed PLY header (not ASCII text)") from None
    fmt = None
    elements: list[list] = []   # [name, count, [(prop, dtype) | (prop, None) for lists]]
    for raw in header[1:]:
        tok = raw.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format":
            if len(tok) < 2 or tok[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise ValueError(f"{path}: unsupported PLY format line {raw.strip()!r}")
            fmt = tok[1]
        elif tok[0] == "element":
            if len(tok) != 3 or not tok[2].isdigit():
                raise ValueError(f"{path}: malformed PLY element line {raw.strip()!r}")
            elements.append([tok[1], int(tok[2]), []])
        elif tok[0] == "property":
            if not elements:
                raise ValueError(f"{path}: PLY property before any element: {raw.strip()!r}")
            if len(tok) == 5 and tok[1] == "list":
                elements[-1][2].append((tok[4], None))
            elif len(tok) == 3 and tok[1] in _PLY_TYPES:
                elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]]))
            else:
                raise ValueError(f"{path}: malformed PLY property line {raw.strip()!r}")
        else:
            raise ValueError(f"{path}: unknown PLY header keyword {tok[0]!r}")
    if fmt is None:
        raise ValueError(f"{path}: malformed PLY header (no 'format' line)")
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise ValueError(f"{path}: PLY file has no 'vertex' element")
    vi = names.index("vertex")
    count, props = elements[vi][1], elements[vi][2]
    pnames = [p for p, _ in props]
    for c in "xyz":
        if c not in pnames:
            raise ValueError(f"{path}: PLY vertex element has no '{c}' property (has {pnames})")
    if any(t is None for _, t in props):
        raise ValueError(f"{path}: PLY vertex element with list properties is not supported")
    if fmt == "ascii":
        lines = data[body_start:].decode("ascii", errors="replace").split("\n")
        skip = sum(e[1] for e in elements[:vi])
        rows = [ln for ln in lines if ln.strip()][skip:skip + count]
        if len(rows) < count:
            raise ValueError(f"{path}: truncated PLY: header declares {count} vertices, file holds {len(rows)}")
        try:
            arr = np.array([r.split() for r in rows], dtype=float)
        except ValueError:
            raise ValueError(f"{path}: malformed PLY vertex data (each line needs {len(props)} numbers)") from None
        if arr.ndim != 2 or arr.shape[1] != len(props):
            raise ValueError(f"{path}: malformed PLY vertex data (each line needs {len(props)} numbers)")
        cols = {p: arr[:, k] for k, p in enumerate(pnames)}
        types = dict(props)
    else:
        end_c = "<" if fmt == "binary_little_endian" else ">"
        offset = body_start
        for e in elements[:vi]:
            if any(t is None for _, t in e[2]):
                raise ValueError(f"{path}: PLY element {e[0]!r} with lists before 'vertex' is not supported")
            offset += e[1] * sum(np.dtype(t).itemsize for _, t in e[2])
        dt = np.dtype([(p, end_c + t) for p, t in props])
        need = offset + count * dt.itemsize
        if len(data) < need:
            have = max(0, (len(data) - offset) // dt.itemsize)
            raise ValueError(f"{path}: truncated PLY: header declares {count} vertices, file holds {have}")
        rec = np.frombuffer(data, dtype=dt, count=count, offset=offset)
        cols = {p: rec[p].astype(float) for p in pnames}
        types = dict(props)
    pts = np.column_stack([cols["x"], cols["y"], cols["z"]])
    colors = None
    if all(c in cols for c in ("red", "green", "blue")):
        colors = np.column_stack([cols["red"], cols["green"], cols["blue"]])
        if np.dtype(types["red"]).kind in "iu":
            colors = colors / 255.0
    normals = None
    if all(c in cols for c in ("nx", "ny", "nz")):
        normals = np.column_stack([cols["nx"], cols["ny"], cols["nz"]])
    return PointCloud(pts, colors, normals)


def _write_ply(path: Path, pc: PointCloud, binary: bool = True) -> None:
    n = len(pc)
    props = [("x", "f8"), ("y", "f8"), ("z", "f8")]
    if pc.normals is not None:
        props += [("nx", "f8"), ("ny", "f8"), ("nz", "f8")]
    if pc.colors is not None:
        props += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    tname = {"f8": "double", "u1": "uchar"}
    head = ["ply", f"format {'binary_little_endian' if binary else 'ascii'} 1.0",
            "comment parmslab point cloud, mm", f"element vertex {n}"]
    head += [f"property {tname[t]} {p}" for p, t in props]
    head.append("end_header")
    rec = np.empty(n, dtype=[(p, "<" + t) for p, t in props])
    rec["x"], rec["y"], rec["z"] = pc.points.T
    if pc.normals is not None:
        rec["nx"], rec["ny"], rec["nz"] = pc.normals.T
    if pc.colors is not None:
        c = np.clip(np.round(pc.colors * 255.0), 0, 255).astype(np.uint8)
        rec["red"], rec["green"], rec["blue"] = c.T
    with open(path, "wb") as f:
        f.write(("\n".join(head) + "\n").encode("ascii"))
        if binary:
            f.write(rec.tobytes())
        else:
            fmt = " ".join("%.9g" if t == "f8" else "%d" for _, t in props)
            for r in rec:
                f.write((fmt % tuple(r) + "\n").encode("ascii"))


def _read_stl_triangles(path: Path) -> Array:
    """(T, 3, 3) triangle vertices from an ascii or binary STL."""
    data = path.read_bytes()
    if len(data) >= 84:
        (nt,) = np.frombuffer(data, dtype="<u4", count=1, offset=80)
        if 84 + 50 * int(nt) == len(data):
            rec = np.frombuffer(data, dtype=np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")]),
                                count=int(nt), offset=84)
            return rec["v"].astype(float)
    if data.lstrip()[:5].lower() == b"solid":
        text = data.decode("ascii", errors="replace")
        num = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
        vs = re.findall(rf"vertex\s+({num})\s+({num})\s+({num})", text)
        nf = len(re.findall(r"\bendfacet\b", text))
        if not vs or len(vs) % 3 or len(vs) != 3 * nf:
            raise ValueError(f"{path}: malformed ASCII STL ({len(vs)} vertices in {nf} facets; need 3 per facet)")
        return np.array(vs, dtype=float).reshape(-1, 3, 3)
    if len(data) >= 84:
        raise ValueError(f"{path}: malformed binary STL: header declares {int(nt)} triangles "
                         f"({84 + 50 * int(nt)} bytes), file has {len(data)} bytes")
    raise ValueError(f"{path}: not an STL file ({len(data)} bytes, neither 'solid' text nor binary)")


def read_mesh(path: str | Path) -> tuple[Array, NDArray[np.int64]]:
    """Read an STL (or PLY/STL via numpy) triangle mesh.

    Parameters
    ----------
    path : str or Path
        ``.stl`` file (ascii or binary), coordinates in mm.

    Returns
    -------
    vertices : ndarray
        (V, 3) unique vertices, mm.
    triangles : ndarray
        (T, 3) vertex indices.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    tri = _read_stl_triangles(path)
    if len(tri) == 0:
        raise ValueError(f"{path}: STL holds 0 triangles")
    v, inv = np.unique(tri.reshape(-1, 3), axis=0, return_inverse=True)
    return v, inv.reshape(-1, 3).astype(np.int64)


def write_mesh(path: str | Path, vertices: Array, triangles: NDArray, name: str = "parmslab") -> Path:
    """Write a binary STL.

    Parameters
    ----------
    path : str or Path
        Output ``.stl`` file.
    vertices : ndarray
        (V, 3) vertices, mm.
    triangles : ndarray
        (T, 3) vertex indices (counter-clockwise seen from +z for an upward normal).
    name : str
        Text put in the 80-byte header.
    """
    v = _check_points(vertices, "vertices")
    t = np.asarray(triangles)
    if t.ndim != 2 or t.shape[1] != 3 or not np.issubdtype(t.dtype, np.integer):
        raise ValueError(f"triangles must be an integer (T, 3) array, got {t.dtype} {t.shape}")
    if t.size and (t.min() < 0 or t.max() >= len(v)):
        raise ValueError(f"triangles index vertices in [0, {len(v) - 1}], got [{t.min()}, {t.max()}]")
    tri = v[t]
    nrm = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    ln = np.linalg.norm(nrm, axis=1, keepdims=True)
    nrm = np.divide(nrm, ln, out=np.zeros_like(nrm), where=ln > 0)
    rec = np.zeros(len(t), dtype=np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")]))
    rec["n"], rec["v"] = nrm, tri
    path = Path(path)
    with open(path, "wb") as f:
        f.write(name.encode("ascii", "replace")[:80].ljust(80, b" "))
        f.write(np.uint32(len(t)).astype("<u4").tobytes())
        f.write(rec.tobytes())
    return path


def _read_table(path: Path, ncols: tuple[int, ...], what: str) -> Array:
    rows = []
    text = path.read_text(encoding="ascii", errors="replace")
    for k, line in enumerate(text.splitlines(), 1):
        s = line.split("#", 1)[0].replace(",", " ").strip()
        if not s:
            continue
        tok = s.split()
        if len(tok) not in ncols:
            raise ValueError(f"{path}: line {k} has {len(tok)} columns; {what} needs {' or '.join(map(str, ncols))}")
        try:
            rows.append([float(t) for t in tok])
        except ValueError:
            raise ValueError(f"{path}: line {k} is not numeric: {line.strip()[:60]!r}") from None
    if not rows:
        raise ValueError(f"{path}: no points ({what})")
    width = {len(r) for r in rows}
    if len(width) > 1:
        raise ValueError(f"{path}: rows have differing column counts {sorted(width)}")
    return np.array(rows, dtype=float)


def _estimate_normals(points: Points, k: int = 20) -> Array:
    """Unit normals by local PCA (open3d), oriented towards +z."""
    import open3d as o3d
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=min(k, max(3, len(points)))))
    nrm = np.asarray(pc.normals).copy()
    nrm[nrm[:, 2] < 0] *= -1
    return nrm


def read_cloud(path: str | Path) -> PointCloud:
    """Read a point cloud from PLY, STL, XYZ or the paper's TXT.

    Parameters
    ----------
    path : str or Path
        ``.ply`` (ascii/binary, optional colour and normals), ``.stl`` (its unique
        vertices), ``.xyz`` (``x y z`` or ``x y z nx ny nz``) or ``.txt``
        (``x y z nx ny nz``: position and orientation per point). Coordinates in mm.

    Returns
    -------
    PointCloud
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    ext = path.suffix.lower()
    if ext == ".ply":
        return _read_ply(path)
    if ext == ".stl":
        v, _ = read_mesh(path)
        return PointCloud(v)
    if ext == ".xyz":
        a = _read_table(path, (3, 6), "XYZ (x y z [nx ny nz])")
        return PointCloud(a[:, :3], normals=a[:, 3:6] if a.shape[1] == 6 else None)
    if ext == ".txt":
        a = _read_table(path, (6,), "TXT (x y z nx ny nz: position and orientation)")
        return PointCloud(a[:, :3], normals=a[:, 3:6])
    raise ValueError(f"{path}: unknown point-cloud format {ext!r}; allowed .ply, .stl, .xyz, .txt")


def write_cloud(path: str | Path, cloud: CloudLike, *, binary: bool = True) -> Path:
    """Write a point cloud; the format follows the suffix.

    Parameters
    ----------
    path : str or Path
        ``.ply`` (colour and normals kept), ``.stl`` (height field triangulated in x-y),
        ``.xyz`` (``x y z`` plus normals when present) or ``.txt`` (``x y z nx ny nz``;
        normals estimated by local PCA when absent, oriented towards +z).
    cloud : PointCloud, ndarray or path
        Points in mm.
    binary : bool
        PLY only: binary little-endian (True) or ascii.
    """
    path = Path(path)
    pc = _as_cloud(cloud)
    ext = path.suffix.lower()
    if ext == ".ply":
        _write_ply(path, pc, binary=binary)
    elif ext == ".stl":
        from scipy.spatial import Delaunay
        if len(pc) < 3:
            raise ValueError(f"cloud has {len(pc)} points; STL needs >= 3 to triangulate")
        tri = Delaunay(pc.points[:, :2]).simplices
        write_mesh(path, pc.points, tri)
    elif ext in (".xyz", ".txt"):
        nrm = pc.normals
        if nrm is None and ext == ".txt":
            nrm = _estimate_normals(pc.points)
        a = pc.points if nrm is None else np.column_stack([pc.points, nrm])
        head = "x y z (mm)" if nrm is None else "x y z (mm) nx ny nz (unit normal)"
        np.savetxt(path, a, fmt="%.9g", header=head)
    else:
        raise ValueError(f"{path}: unknown point-cloud format {ext!r}; allowed .ply, .stl, .xyz, .txt")
    return path


# =============================================================================
# plane fit and rotation
# =============================================================================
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


# =============================================================================
# cleaning
# =============================================================================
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
        Points kept after each stage (input, support removed, cluster, crop, outliers).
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
    from scipy.spatial import cKDTree
    sub = points if len(points) <= k else points[rng.choice(len(points), k, replace=False)]
    d, _ = cKDTree(points).query(sub, k=2)
    return float(np.median(d[:, 1]))


def _find_magnet(q: Points, radius: float, magnet_height: float, half: float, centred: bool = False):
    """Locate the magnet top near the origin of q (sheet-ish frame). Returns (cx, cy, z0, ok).

    A robust quadratic fit of the sheet around the origin (started without the highest
    10 % of the points, and without the central box when ``centred``), then the top
    face: the compact group of points standing > 0.75 magnet_height above the fit.
    """
    r2 = q[:, 0] ** 2 + q[:, 1] ** 2
    sel = r2 <= radius ** 2
    if sel.sum() < 12:
        return 0.0, 0.0, (float(np.median(q[sel, 2])) if sel.any() else 0.0), False
    x, y, z = q[sel].T
    A = np.column_stack([np.ones_like(x), x, y, x * x, x * y, y * y])
    use = z <= np.percentile(z, 90)
    if centred:
        use &= (np.abs(x) > half + 0.75) | (np.abs(y) > half + 0.75)
    if use.sum() < 12:
        use = np.ones(len(x), bool)
    coef = np.zeros(6)
    for _ in range(6):
        coef, *_ = np.linalg.lstsq(A[use], z[use], rcond=None)
        res = z - A @ coef
        sig = 1.4826 * np.median(np.abs(res[use] - np.median(res[use]))) + 1e-6
        new = np.abs(res) < max(3 * sig, 0.25 * magnet_height)
        if new.sum() < 6 or np.array_equal(new, use):
            break
        use = new
    top = res > 0.75 * magnet_height
    if top.sum() < 2:
        return 0.0, 0.0, float(coef[0]), False
    # the top face: the compact group of high points (stray outliers dropped)
    mx, my = np.median(x[top]), np.median(y[top])
    near = top & (np.abs(x - mx) <= half + 0.75) & (np.abs(y - my) <= half + 0.75)
    if near.sum() < 2 or near.sum() < 0.5 * top.sum():
        return 0.0, 0.0, float(coef[0]), False
    cx, cy = float(np.mean(x[near])), float(np.mean(y[near]))
    z0 = float(np.array([1, cx, cy, cx * cx, cx * cy, cy * cy]) @ coef)
    return cx, cy, z0, True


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
    ext = max(np.ptp(q @ e1), np.ptp(q @ e2))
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
    """Refuse a 'sheet' that is not a surface (a cloud of scattered outliers)."""
    from scipy.spatial import cKDTree
    if len(q) < 3 * k:
        raise ValueError(f"only {len(q)} points on the sheet footprint; need >= {3 * k}")
    sub = q[rng.choice(len(q), min(len(q), 400), replace=False)]
    _, nb = cKDTree(q).query(sub, k=k)
    nbh = q[nb] - q[nb].mean(axis=1, keepdims=True)
    ev = np.linalg.eigvalsh(np.einsum("nki,nkj->nij", nbh, nbh))       # ascending
    ratio = float(np.median(ev[:, 0] / np.maximum(ev[:, 1], 1e-300)))
    if ratio > 0.3:
        raise ValueError(f"the largest cluster is not a surface (local thickness ratio {ratio:.2f}, "
                         f"a sheet gives < 0.3): all outliers?")


def clean(cloud: CloudLike, geometry: ArrayGeometry | None = None, *,
          support: str | None = "auto", plane_threshold: float = 1.5,
          eps: float | None = None, min_points: int = 8,
          nb_neighbors: int = 20, std_ratio: float = 3.0,
          magnet_height: float = 2.0, yaw: float | str = 0.0, centre: str = "magnet",
          seed: int | np.random.Generator | None = 0) -> CleanResult:
    """Isolate the sheet in a raw scan and express it in the sheet frame (no hand work).

    Stages: RANSAC support plane (the table) removed; the largest DBSCAN cluster above
    it kept (the sheet; clutter and stray points dropped); the sheet frame built (z
    along the table normal, x along the camera x projected on the table, origin at the
    footprint centre); crop to the sample footprint; statistical outlier removal; the
    centre magnet located (a step of ``magnet_height`` on the smooth sheet) to put the
    origin exactly at the pin, z = 0 at the sheet surface there; magnet points removed.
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
    rng = np.random.default_rng(seed)
    if not (isinstance(plane_threshold, (int, float)) and plane_threshold > 0):
        raise ValueError(f"plane_threshold must be > 0 mm, got {plane_threshold!r}")
    if support not in ("auto", "ransac", None):
        raise ValueError(f"support must be 'auto', 'ransac' or None, got {support!r}")
    if centre not in ("magnet", "footprint"):
        raise ValueError(f"centre must be 'magnet' or 'footprint', got {centre!r}")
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
            q2 = qa - np.array([cx, cy, 0.0])
            _, _, z0, _ = _find_magnet(q2, half + 4.0, magnet_height, half, centred=True)
    if not found:
        if centre == "magnet" and magnet_height > 0:
            warnings.warn("centre magnet not found: the pin is taken at the footprint centre", stacklevel=2)
        cx, cy = 0.0, 0.0
        _, _, z0, _ = _find_magnet(q, max(6.0, 3 * g.pin), 1e9, half)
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


# =============================================================================
# resampling and the height grid
# =============================================================================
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
    if isinstance(grid, tuple) and len(grid) == 2:
        X, Y = (np.asarray(a, dtype=float) for a in grid)
        if X.shape != Y.shape:
            raise ValueError(f"grid X and Y must have the same shape, got {X.shape} and {Y.shape}")
        return X, Y
    a = np.asarray(grid, dtype=float)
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
        (averages the depth noise down).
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
        for k, nb in enumerate(tree.query_ball_point(q, r)):
            if len(nb) >= 3:
                d = p[nb]
                A = np.column_stack([np.ones(len(nb)), d[:, 0] - q[k, 0], d[:, 1] - q[k, 1]])
                sol, _, rank, _ = np.linalg.lstsq(A, d[:, 2], rcond=None)
                z[k] = sol[0] if rank == 3 else np.median(d[:, 2])
            elif nb:
                z[k] = np.mean(p[nb, 2])
        missing |= ~np.isfinite(z)
    else:
        raise ValueError(f"method must be 'nearest', 'linear' or 'local', got {method!r}")
    return HeightGrid.build(z.reshape(X.shape), missing.reshape(X.shape), dist.reshape(X.shape),
                            X, Y, method)


# =============================================================================
# levelling
# =============================================================================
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


# =============================================================================
# comparison
# =============================================================================
@dataclass
class Comparison:
    """Error between a measured and a reference surface on the same grid.

    Attributes
    ----------
    error : ndarray
        (n, n) measured - reference, mm (NaN where either has no data).
    mse : float
        Mean squared error, mm^2.
    rmse : float
        Root mean squared error, mm.
    mae : float
        Mean absolute error, mm (the paper's "average error" per step).
    max_abs : float
        Largest absolute error, mm.
    height_range : float
        Maximum height difference of the reference, max - min, mm.
    percent : float
        ``rmse`` as % of ``height_range`` (the paper's 4.2-6.3 %).
    percent_mae : float
        ``mae`` as % of ``height_range``.
    n_valid : int
        Grid points compared.

    The paper quotes its errors as "MSE" in mm (0.86-0.88 mm measured vs FEM, 4.2-6.3 %
    of the height for measured vs ML); a squared error in mm^2 cannot be, so those are
    read as RMSE (``percent``) or mean absolute error (``percent_mae``); both are given.

    Examples
    --------
    >>> c = compare(np.ones((3, 3)), np.zeros((3, 3)) + np.arange(3))
    >>> round(c.rmse, 3), c.height_range
    (0.816, 2.0)
    """

    error: Array
    mse: float
    rmse: float
    mae: float
    max_abs: float
    height_range: float
    percent: float
    percent_mae: float
    n_valid: int

    @property
    def error_map(self) -> Array:
        """Alias of ``error``."""
        return self.error

    @property
    def percent_of_height(self) -> float:
        """Alias of ``percent``."""
        return self.percent

    def summary(self) -> str:
        return (f"RMSE {self.rmse:.3f} mm, MAE {self.mae:.3f} mm, max {self.max_abs:.3f} mm, "
                f"{self.percent:.2f} % of the {self.height_range:.2f} mm height range ({self.n_valid} points)")


def compare(a, b) -> Comparison:
    """Compare a measured surface ``a`` with a reference ``b`` (same grid).

    Parameters
    ----------
    a, b : array_like
        Heights, mm, same shape (NaN = no data; those points are left out).

    Returns
    -------
    Comparison
    """
    try:
        A = np.asarray(a, dtype=float).view(np.ndarray)
        B = np.asarray(b, dtype=float).view(np.ndarray)
    except (TypeError, ValueError):
        raise TypeError("a and b must be arrays of heights (mm)") from None
    if A.shape != B.shape:
        raise ValueError(f"a and b must have the same shape, got {A.shape} and {B.shape}")
    e = A - B
    ok = np.isfinite(e)
    if not ok.any():
        raise ValueError("no grid point has data in both a and b")
    ev = e[ok]
    mse = float(np.mean(ev ** 2))
    rng_ = float(np.nanmax(B[ok]) - np.nanmin(B[ok]))
    rmse = math.sqrt(mse)
    mae = float(np.mean(np.abs(ev)))
    pct = 100 * rmse / rng_ if rng_ > 0 else math.inf
    pmae = 100 * mae / rng_ if rng_ > 0 else math.inf
    return Comparison(np.where(ok, e, np.nan), mse, rmse, mae, float(np.max(np.abs(ev))), rng_,
                      pct, pmae, int(ok.sum()))


# =============================================================================
# the whole chain
# =============================================================================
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
    g = geometry or ArrayGeometry()
    if level not in ("table", "fit"):
        raise ValueError(f"level must be 'table' or 'fit', got {level!r}")
    if not (0.0 <= float(min_coverage) <= 1.0):
        raise ValueError(f"min_coverage must be in [0, 1], got {min_coverage!r}")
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
