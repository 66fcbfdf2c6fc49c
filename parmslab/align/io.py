"""Point-cloud and mesh files: PLY (ascii / binary, colour, normals), STL, XYZ and the paper's TXT.

numpy readers and writers with one-line errors naming the file and what is wrong;
open3d reads and writes the same files (the tests cross-check).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .cloud import Array, CloudLike, Points, PointCloud, _as_cloud, _check_points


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
    # the 'end_header' line (the word may also appear in a comment above it)
    m = re.search(rb"(?m)^[ \t]*end_header[ \t]*\r?$", data)
    if m is None:
        raise ValueError(f"{path}: malformed PLY header (no 'end_header')")
    end = m.start()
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
    if count == 0:
        raise ValueError(f"{path}: PLY holds 0 vertices")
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
        if np.dtype(types["red"]).kind in "iu":      # uchar 0-255 (ushort 0-65535)
            colors = colors / float(np.iinfo(np.dtype(types["red"])).max)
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
