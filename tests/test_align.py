"""Tests of parmslab.align: I/O round trips (cross-checked with open3d), malformed files,
plane fit, resampling, comparison, and the whole to_grid chain on synthetic scans.

Noise floor used below: nearest-neighbour resampling returns one noisy point, so its
error at a grid point is the depth noise plus the surface slope times the x-y offset
to that point, ``floor = sqrt(sigma^2 + mean((|grad z| * d_nn)^2))`` with ``d_nn`` the
offsets the resampler reports; we assert RMSE <= 1.3 x floor + 0.05 mm (the slack
covers the centring and levelling estimates). The local plane fit averages ~5-10
points, so its RMSE must stay below sigma.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from parmslab import ArrayGeometry
from parmslab import align
from parmslab.align import (PointCloud, clean, compare, fit_plane, level_displacement, read_cloud,
                            read_mesh, resample, to_grid, write_cloud)

G = ArrayGeometry()


def surface(x, y):
    """Known test surface, mm (zero and flat at the pin)."""
    return -7.0 * (x * x + y * y) / 27.0 ** 2 + 2.5 * np.sin(x / 9.0) * np.sin(y / 11.0)


def surface_grad(x, y):
    gx = -14.0 * x / 27.0 ** 2 + 2.5 / 9.0 * np.cos(x / 9.0) * np.sin(y / 11.0)
    gy = -14.0 * y / 27.0 ** 2 + 2.5 / 11.0 * np.sin(x / 9.0) * np.cos(y / 11.0)
    return np.hypot(gx, gy)


def rot(axis, deg):
    a = np.asarray(axis, float)
    a /= np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = math.radians(deg)
    return np.eye(3) + math.sin(t) * K + (1 - math.cos(t)) * K @ K


def synthetic_scan(rng, *, sigma=0.2, tilt=12.0, axis=(1.0, 0.4, 0.0), shift=(18.0, -12.0, 0.0),
                   n_sheet=16000, outliers=0.01, mount=30.0, magnet=2.0, sheet_tilt=None,
                   keep=None):
    """A raw scan in camera coordinates built without parmslab.camera.

    Returns (points in camera coordinates, A, b) with camera = A @ sheet + b.
    """
    hx, hy = G.half_extent
    xy = rng.uniform([-hx, -hy], [hx, hy], (n_sheet, 2))
    z = surface(xy[:, 0], xy[:, 1])
    if sheet_tilt is not None:
        z = z + sheet_tilt[0] * xy[:, 0] + sheet_tilt[1] * xy[:, 1]
    sheet = np.column_stack([xy, z])
    sheet = sheet[~((np.abs(xy[:, 0]) < 1.0) & (np.abs(xy[:, 1]) < 1.0))]     # under the magnet
    if keep is not None:
        sheet = sheet[keep(sheet[:, 0], sheet[:, 1])]
    mag = np.column_stack([rng.uniform(-1, 1, (80, 2)), np.full(80, magnet)]) if magnet else np.zeros((0, 3))
    tb = rng.uniform([-160, -110], [160, 110], (60000, 2))
    tb = tb[~((np.abs(tb[:, 0]) < hx) & (np.abs(tb[:, 1]) < hy))]
    table = np.column_stack([tb, np.full(len(tb), -mount)])
    clutter = []
    for cx, cy, s, h in ((-90, 60, 25, 30), (100, -70, 15, 12), (80, 70, 30, 40)):
        p = rng.uniform([cx - s / 2, cy - s / 2], [cx + s / 2, cy + s / 2], (1500, 2))
        clutter.append(np.column_stack([p, np.full(len(p), -mount + h)]))
    P = np.vstack([sheet, mag, table] + clutter)
    P[:, 2] += rng.normal(0, sigma, len(P))
    n_out = int(outliers * len(P))
    out = rng.uniform([-150, -100, -mount - 20], [150, 100, 40], (n_out, 3))
    P = np.vstack([P, out])
    # camera: looking down from 300 mm, tilted about ``axis``, sheet shifted in view
    down = np.diag([1.0, -1.0, -1.0])
    A = rot(axis, tilt) @ down
    b = A @ (np.asarray(shift) - np.array([0, 0, 300.0]))
    return P @ A.T + b, A, b


def yaw_of(A):
    """Sheet-x angle from the camera's projected x axis (what clean's ``yaw`` means)."""
    return -math.degrees(math.atan2(A[0, 1], A[0, 0]))


def floor(hg, sigma):
    gr = surface_grad(hg.x, hg.y)
    d = np.where(hg.missing, 0.0, hg.distance)
    return math.sqrt(sigma ** 2 + float(np.mean((gr * d) ** 2)))


# ----------------------------------------------------------------------------- chain
@pytest.mark.parametrize("tilt,axis", [(0.0, (1, 0, 0)), (12.0, (1, 0.4, 0)), (25.0, (0.2, 1, 0.3))])
def test_to_grid_recovers_known_surface(tilt, axis):
    rng = np.random.default_rng(1)
    sigma = 0.2
    P, A, _ = synthetic_scan(rng, sigma=sigma, tilt=tilt, axis=axis)
    X, Y = G.sampling_grid(20)
    truth = surface(X, Y)
    z = to_grid(P, G, 20, yaw=yaw_of(A))
    assert z.shape == (20, 20) and z.coverage == 1.0 and z.info.magnet_found
    c = compare(z, truth)
    assert c.rmse <= 1.3 * floor(z, sigma) + 0.05, c.summary()
    zl = to_grid(P, G, 20, method="local", yaw=yaw_of(A))
    assert compare(zl, truth).rmse < sigma
    zi = to_grid(P, G, 20, method="linear", yaw=yaw_of(A))
    assert compare(zi, truth).rmse <= 1.3 * sigma + 0.05


def test_wrong_yaw_is_visible():
    """The yaw really matters: ignoring a 20 degree in-plane turn ruins the match."""
    rng = np.random.default_rng(2)
    P, A, _ = synthetic_scan(rng, tilt=20.0, axis=(0.2, 1, 0.3))
    assert abs(yaw_of(A)) > 1.0
    X, Y = G.sampling_grid(20)
    good = compare(to_grid(P, G, 20, yaw=yaw_of(A), method="local"), surface(X, Y)).rmse
    bad = compare(to_grid(P, G, 20, yaw=yaw_of(A) + 15.0, method="local"), surface(X, Y)).rmse
    assert bad > 3 * good
    # yaw="auto" finds the turn from the sheet's square outline
    za = to_grid(P, G, 20, yaw="auto", method="local")
    assert abs(za.info.counts["yaw"] - yaw_of(A)) < 0.5
    assert compare(za, surface(X, Y)).rmse < 1.2 * good + 0.02
    with pytest.raises(ValueError, match="yaw"):
        clean(P, G, yaw="sideways")


def test_level_fit_removes_mount_tilt():
    """A sheet mounted 2 deg off the table: level='table' keeps the tilt, 'fit' removes it."""
    rng = np.random.default_rng(3)
    t = math.tan(math.radians(2.0))
    P, A, _ = synthetic_scan(rng, sheet_tilt=(t, 0.5 * t), tilt=10.0, axis=(1, 0, 0))
    X, Y = G.sampling_grid(20)
    # the paper's way on the truth: plane through the tilted surface on the grid, rotated
    pts = np.column_stack([X.ravel(), Y.ravel(), (surface(X, Y) + t * X + 0.5 * t * Y).ravel()])
    lev, fit = align.level_points(pts, G)
    assert abs(fit.tilt - math.degrees(math.atan(t * math.hypot(1, 0.5)))) < 0.3
    want = resample(lev, (X, Y), method="linear").z
    zt = to_grid(P, G, 20, level="table", method="local")
    zf = to_grid(P, G, 20, level="fit", method="local")
    ok = np.isfinite(want)
    assert compare(zt[ok], (surface(X, Y) + t * X + 0.5 * t * Y)[ok]).rmse < 0.2
    assert compare(zf[ok], want[ok]).rmse < 0.25
    assert compare(zt[ok], want[ok]).rmse > 0.4


def test_paper_way_comparison_with_fem_displacement():
    """level_displacement + to_grid(level='fit', at=...) compare a scan with an FEM grid."""
    rng = np.random.default_rng(4)
    X, Y = G.sampling_grid(20)
    u = np.zeros((20, 20, 3))
    u[..., 2] = surface(X, Y)                   # vertical displacement only
    lv = level_displacement(u, G)
    P, A, _ = synthetic_scan(rng, tilt=8.0, axis=(1, 0, 0))
    z = to_grid(P, G, 20, level="fit", at=lv.at, method="local")
    c = compare(z, lv.z)
    assert c.n_valid == 400 and c.rmse < 0.25, c.summary()


def test_level_displacement_rigid_tilt_is_flat():
    X, Y = G.sampling_grid(20)
    R = rot((0.3, 1.0, 0.0), 7.0)
    P = np.stack([X, Y, np.zeros_like(X)], -1) @ R.T
    u = P - np.stack([X, Y, np.zeros_like(X)], -1)
    lv = level_displacement(u, G)
    assert np.abs(lv.z).max() < 1e-9
    h = lv.heights(X[2:-2, 2:-2], Y[2:-2, 2:-2])
    assert np.all(np.isfinite(h)) and np.abs(h).max() < 1e-9
    assert abs(lv.plane.tilt - 7.0) < 1e-9
    # level='table' keeps the FEM frame
    assert np.allclose(level_displacement(u, G, level="table").z, P[..., 2])


# ------------------------------------------------------------------------- bad input
def test_empty_and_malformed_clouds():
    with pytest.raises(ValueError, match="empty"):
        to_grid(np.zeros((0, 3)), G)
    with pytest.raises(ValueError, match="empty"):
        to_grid(np.full((10, 3), np.nan), G)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        to_grid(np.zeros((10, 2)), G)
    with pytest.raises(TypeError):
        to_grid(object(), G)
    P = np.random.default_rng(0).uniform(-30, 30, (200, 3))
    for kw, err, msg in ((dict(yaw=np.nan), ValueError, r"yaw must be a finite angle \(degrees\) or 'auto'"),
                         (dict(yaw=True), ValueError, "yaw must be"),
                         (dict(seed="x"), TypeError, "seed must be an int >= 0, a numpy Generator or None"),
                         (dict(seed=-1), TypeError, "seed must be"),
                         (dict(magnet_height=-1.0), ValueError, r"magnet_height must be a finite height >= 0 mm"),
                         (dict(magnet_height=np.inf), ValueError, "magnet_height")):
        with pytest.raises(err, match=msg):
            to_grid(P, G, **kw)


def test_all_outliers_is_an_error():
    rng = np.random.default_rng(5)
    P = rng.uniform([-150, -100, 250], [150, 100, 350], (20000, 3))
    with pytest.raises(ValueError, match="support plane|cluster"), warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)        # "no support plane ... instead"
        to_grid(P, G)
    with pytest.raises(ValueError, match="support plane"):
        to_grid(P, G, support="ransac")


def test_table_only_is_an_error():
    rng = np.random.default_rng(6)
    P = np.column_stack([rng.uniform(-150, 150, (20000, 2)), np.full(20000, 330.0)])
    with pytest.raises(ValueError, match="above the support"):
        to_grid(P, G)


def test_partial_cover_is_flagged_or_refused():
    rng = np.random.default_rng(7)
    # the sheet missing for y > 20 mm: 2 of 20 rows have no data -> flagged, not filled
    P, A, _ = synthetic_scan(rng, tilt=0.0, keep=lambda x, y: y < 20.0)
    with pytest.warns(UserWarning, match="no data"):
        z = to_grid(P, G, 20)
    X, Y = G.sampling_grid(20)
    assert z.missing.any()
    assert np.all(np.isnan(np.asarray(z)[z.missing]))
    assert np.all(Y[z.missing] > 19.0) and z.missing[Y > 22.0].all()   # > 20 mm + max_distance
    X_ok = ~z.missing
    assert compare(z[X_ok], surface(X, Y)[X_ok]).rmse < 0.35
    # the same cloud with a strict coverage demand is refused
    with pytest.raises(ValueError, match="covers only"):
        to_grid(P, G, 20, min_coverage=0.95)
    # half a sheet does not cover the grid: an error by default
    P2, _, _ = synthetic_scan(np.random.default_rng(70), tilt=0.0, keep=lambda x, y: y < 0.0)
    with pytest.raises(ValueError, match="covers only|not in view"), warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        to_grid(P2, G, 20)


def test_big_clutter_box_is_not_taken_for_the_sheet():
    """A 120 x 120 mm box on the table holds more points than the sheet."""
    rng = np.random.default_rng(18)
    P, A, b = synthetic_scan(rng, tilt=5.0, axis=(1, 0, 0))
    box = np.column_stack([rng.uniform([-230, -60], [-110, 60], (40000, 2)), np.full(40000, -30 + 45.0)])
    box[:, 2] += rng.normal(0, 0.2, len(box))
    P = np.vstack([P, box @ A.T + b])
    X, Y = G.sampling_grid(20)
    z = to_grid(P, G, 20, method="local")
    assert compare(z, surface(X, Y)).rmse < 0.2


def test_clean_rejects_tiny_cluster():
    rng = np.random.default_rng(8)
    tb = np.column_stack([rng.uniform(-150, 150, (30000, 2)), np.full(30000, 0.0)])
    blob = np.column_stack([rng.uniform(-3, 3, (2000, 2)), np.full(2000, 10.0)])
    P = np.vstack([tb, blob]) @ np.diag([1.0, -1.0, -1.0]) + np.array([0, 0, 330.0])
    with pytest.raises(ValueError, match="not in view"):
        clean(P, G)


# ------------------------------------------------------------------- plane fit
@pytest.mark.parametrize("method", ["svd", "z"])
def test_fit_plane_recovers_normal(method):
    rng = np.random.default_rng(9)
    n = np.array([0.1, -0.2, 1.0])
    n /= np.linalg.norm(n)
    xy = rng.uniform(-30, 30, (5000, 2))
    z = -(n[0] * xy[:, 0] + n[1] * xy[:, 1] + 4.0) / n[2]
    P = np.column_stack([xy, z]) + rng.normal(0, 0.05, (5000, 3)) * np.array([0, 0, 1])
    f = fit_plane(P, method=method)
    assert np.degrees(np.arccos(min(1.0, f.normal @ n))) < 0.05
    assert abs(f.offset - 4.0) < 0.01
    assert np.allclose(f.rotation @ f.normal, [0, 0, 1])
    assert np.allclose(f.rotation @ f.rotation.T, np.eye(3))
    lev = f.level(P, about=f.centroid)
    assert np.std(lev[:, 2]) < 0.06


def test_fit_plane_bad_input():
    with pytest.raises(ValueError, match="collinear"):
        fit_plane(np.column_stack([np.arange(5.0), np.arange(5.0), np.zeros(5)]))
    with pytest.raises(ValueError, match=">= 3"):
        fit_plane(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="method"):
        fit_plane(np.eye(3), method="x")


def test_rotation_to_z_antiparallel():
    R = align.rotation_to_z([0, 0, -1.0])
    assert np.allclose(R @ [0, 0, -1.0], [0, 0, 1]) and np.isclose(np.linalg.det(R), 1)


# ------------------------------------------------------------------- resample
def test_resample_methods_exact_cases():
    rng = np.random.default_rng(10)
    X, Y = G.sampling_grid(20)
    # nearest: the grid points themselves are in the cloud -> exact
    P = np.column_stack([X.ravel(), Y.ravel(), (X * Y).ravel()])
    P = np.vstack([P, np.column_stack([rng.uniform(-27, 27, (500, 2)), rng.normal(0, 5, 500)])])
    hn = resample(P[:400].copy(), (X, Y), "nearest")
    assert np.array_equal(hn.z, X * Y) and hn.coverage == 1.0
    # linear and local plane fit: exact on a plane
    xy = rng.uniform(-34, 34, (30000, 2))
    plane = np.column_stack([xy, 0.3 * xy[:, 0] - 0.2 * xy[:, 1] + 1.0])
    want = 0.3 * X - 0.2 * Y + 1.0
    assert np.allclose(resample(plane, (X, Y), "linear"), want, atol=1e-9)
    assert np.allclose(resample(plane, (X, Y), "local", radius=2.0), want, atol=1e-9)
    with pytest.raises(ValueError, match="method"):
        resample(plane, (X, Y), "cubic")


def test_resample_flags_holes():
    rng = np.random.default_rng(11)
    X, Y = G.sampling_grid(20)
    xy = rng.uniform(-34, 34, (20000, 2))
    hole = np.hypot(xy[:, 0] - 10, xy[:, 1] - 5) < 6.0
    P = np.column_stack([xy[~hole], np.zeros((~hole).sum())])
    h = resample(P, (X, Y))
    inside = np.hypot(X - 10, Y - 5) < 6.0 - h.distance.max() * 0 - 1.5
    assert inside.any() and h.missing[inside].all()
    assert np.isnan(h[inside]).all()
    far = np.hypot(X - 10, Y - 5) > 7.0
    assert not h.missing[far].any()
    with pytest.raises(ValueError, match="max_distance"):
        resample(P, (X, Y), max_distance=0)


# ------------------------------------------------------------------- compare
def test_compare_values():
    b = np.arange(16.0).reshape(4, 4)
    a = b + np.where(np.arange(16).reshape(4, 4) % 2 == 0, 1.0, -1.0)
    c = compare(a, b)
    assert c.mse == pytest.approx(1.0) and c.rmse == pytest.approx(1.0) and c.mae == pytest.approx(1.0)
    assert c.height_range == 15.0 and c.percent == pytest.approx(100 / 15)
    a[0, 0] = np.nan
    c2 = compare(a, b)
    assert c2.n_valid == 15 and np.isnan(c2.error[0, 0])
    with pytest.raises(ValueError, match="same shape"):
        compare(np.zeros((3, 3)), np.zeros((4, 4)))
    with pytest.raises(ValueError, match="no grid point"):
        compare(np.full((2, 2), np.nan), np.zeros((2, 2)))


# ----------------------------------------------------------------------- I/O
def _cloud(rng, n=300, colors=True, normals=True):
    p = rng.normal(0, 20, (n, 3))
    c = rng.integers(0, 256, (n, 3)) / 255.0 if colors else None
    nr = rng.normal(size=(n, 3)) if normals else None
    if nr is not None:
        nr /= np.linalg.norm(nr, axis=1, keepdims=True)
    return PointCloud(p, c, nr)


@pytest.mark.parametrize("binary", [True, False])
def test_ply_round_trip_and_open3d_cross_check(tmp_path, binary):
    import open3d as o3d
    rng = np.random.default_rng(12)
    pc = _cloud(rng)
    path = write_cloud(tmp_path / "c.ply", pc, binary=binary)
    back = read_cloud(path)
    assert np.allclose(back.points, pc.points, atol=1e-6)
    assert np.allclose(back.colors, pc.colors, atol=0.5 / 255)
    assert np.allclose(back.normals, pc.normals, atol=1e-6)
    # open3d reads our file ...
    o = o3d.io.read_point_cloud(str(path))
    assert np.allclose(np.asarray(o.points), pc.points, atol=1e-6)
    assert np.allclose(np.asarray(o.colors), pc.colors, atol=0.5 / 255)
    # ... and we read open3d's
    o2 = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pc.points))
    o2.colors = o3d.utility.Vector3dVector(pc.colors)
    p2 = tmp_path / "o3d.ply"
    o3d.io.write_point_cloud(str(p2), o2, write_ascii=not binary)
    b2 = read_cloud(p2)
    assert np.allclose(b2.points, pc.points, atol=1e-5)
    assert np.allclose(b2.colors, pc.colors, atol=0.5 / 255)


def test_stl_round_trip_and_open3d_cross_check(tmp_path):
    import open3d as o3d
    rng = np.random.default_rng(13)
    xy = rng.uniform(-30, 30, (400, 2))
    P = np.column_stack([xy, 0.01 * xy[:, 0] ** 2])
    path = write_cloud(tmp_path / "s.stl", P)
    back = read_cloud(path)
    key = lambda a: a[np.lexsort(a.T[::-1])]
    assert back.points.shape == P.shape
    assert np.allclose(key(back.points), key(P), atol=1e-4)       # float32 in STL
    m = o3d.io.read_triangle_mesh(str(path))
    assert np.allclose(key(np.unique(np.asarray(m.vertices), axis=0)), key(P), atol=1e-4)
    # we read an STL written by open3d (binary) ...
    mesh = o3d.geometry.TriangleMesh.create_box(10, 20, 30)
    mesh.compute_triangle_normals()
    p2 = tmp_path / "box.stl"
    o3d.io.write_triangle_mesh(str(p2), mesh)
    v, t = read_mesh(p2)
    assert v.shape == (8, 3) and t.shape == (12, 3)
    assert np.allclose(v.max(axis=0), [10, 20, 30])
    # ... and an ASCII STL written by hand: the same triangles as text
    lines = ["solid box"]
    for tri in v[t]:
        lines += ["facet normal 0 0 0", "outer loop"] + [f"vertex {a} {b} {c}" for a, b, c in tri]
        lines += ["endloop", "endfacet"]
    p3 = tmp_path / "box_ascii.stl"
    p3.write_text("\n".join(lines + ["endsolid box"]) + "\n")
    v3, t3 = read_mesh(p3)
    assert np.allclose(v3, v) and np.array_equal(np.sort(t3, axis=1), np.sort(t, axis=1))


@pytest.mark.parametrize("ext,normals", [(".xyz", False), (".xyz", True), (".txt", True), (".txt", False)])
def test_xyz_txt_round_trip(tmp_path, ext, normals):
    rng = np.random.default_rng(14)
    if normals:
        pc = _cloud(rng, colors=False)
    else:   # a gently curved sheet: estimated normals must point up and be unit
        xy = rng.uniform(-30, 30, (500, 2))
        pc = PointCloud(np.column_stack([xy, 0.002 * xy[:, 0] ** 2]))
    back = read_cloud(write_cloud(tmp_path / f"c{ext}", pc))
    assert np.allclose(back.points, pc.points, atol=1e-6)
    if normals:
        assert np.allclose(back.normals, pc.normals, atol=1e-6)
    elif ext == ".txt":
        assert np.allclose(np.linalg.norm(back.normals, axis=1), 1.0)
        x = pc.points[:, 0]
        want = np.column_stack([-0.004 * x, np.zeros_like(x), np.ones_like(x)])
        want /= np.linalg.norm(want, axis=1, keepdims=True)
        assert np.median(np.sum(back.normals * want, axis=1)) > 0.999


def test_scan_file_to_grid(tmp_path):
    rng = np.random.default_rng(15)
    P, A, _ = synthetic_scan(rng, tilt=0.0)
    path = write_cloud(tmp_path / "scan.ply", P)
    X, Y = G.sampling_grid(20)
    assert compare(to_grid(path, G, 20, method="local"), surface(X, Y)).rmse < 0.2


MALFORMED = {
    "bad_magic.ply": b"plx\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n",
    "no_end.ply": b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n",
    "no_z.ply": b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n1 2\n",
    "short_ascii.ply": (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                        b"property float z\nend_header\n1 2 3\n4 5 6\n"),
    "text_in_data.ply": (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
                         b"property float z\nend_header\n1 a 3\n"),
    "truncated.ply": (b"ply\nformat binary_little_endian 1.0\nelement vertex 10\nproperty float x\n"
                      b"property float y\nproperty float z\nend_header\n" + b"\0" * 50),
    "bad_format.ply": b"ply\nformat ebcdic 1.0\nelement vertex 1\nproperty float x\nend_header\n",
    "garbage.stl": b"this is not an stl",
    "truncated.stl": b"\0" * 80 + np.uint32(5).tobytes() + b"\0" * 100,
    "bad_facets.stl": b"solid x\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nendloop\nendfacet\nendsolid\n",
    "three_cols.txt": b"1 2 3\n4 5 6\n",
    "words.txt": b"1 2 3 0 0 1\n1 2 x 0 0 1\n",
    "four_cols.xyz": b"1 2 3 4\n",
    "empty.xyz": b"# nothing\n",
    "cloud.obj": b"v 1 2 3\n",
}


@pytest.mark.parametrize("name", sorted(MALFORMED))
def test_malformed_files_give_one_line_errors(tmp_path, name):
    p = tmp_path / name
    p.write_bytes(MALFORMED[name])
    with pytest.raises(ValueError) as e:
        read_cloud(p)
    msg = str(e.value)
    assert "\n" not in msg and name in msg


def test_missing_file():
    with pytest.raises(FileNotFoundError, match="no such file"):
        read_cloud("/nonexistent/scan.ply")


def test_world_frame_and_sheet_only_clouds():
    """Not only camera coordinates: a z-up world frame, and a scan with no table in view."""
    rng = np.random.default_rng(16)
    P, A, b = synthetic_scan(rng, tilt=10.0, axis=(1, 0, 0))
    X, Y = G.sampling_grid(20)
    Ps = (P - b) @ A                                       # back to the sheet frame (z up)
    z = to_grid(Ps + np.array([100.0, 50.0, 30.0]), G, 20, method="local")
    assert compare(z, surface(X, Y)).rmse < 0.2
    only = (np.abs(Ps[:, 0]) < 33) & (np.abs(Ps[:, 1]) < 33) & (Ps[:, 2] > -20)
    with pytest.warns(UserWarning, match="no support plane"):
        z = to_grid(P[only], G, 20, level="fit", method="local")
    # the paper's levelling of the true surface (symmetric enough to be nearly flat-fitted)
    lev, _ = align.level_points(np.column_stack([X.ravel(), Y.ravel(), surface(X, Y).ravel()]), G)
    want = resample(lev, (X, Y), method="linear").z
    ok = np.isfinite(want)
    assert compare(z[ok], want[ok]).rmse < 0.25
    with pytest.raises(ValueError, match="support plane"):
        to_grid(P[only], G, 20, support="ransac")
    # a few stray points in the sheet's own plane, beyond its edges, must not turn the sheet into a
    # "table" (the plane's extent is measured robustly, 1st to 99th percentile)
    ang = rng.uniform(0, 2 * np.pi, 50)
    rad = rng.uniform(40.0, 70.0, 50)
    strays = np.column_stack([rad * np.cos(ang), rad * np.sin(ang), rng.normal(0.0, 0.5, 50)])
    Pst = np.vstack([P[only], strays @ np.linalg.inv(A) + b])
    with pytest.warns(UserWarning, match="no support plane"):
        z2 = to_grid(Pst, G, 20, level="fit", method="local")
    assert compare(z2[ok], want[ok]).rmse < 0.25


def test_clean_result_behaves_as_points():
    rng = np.random.default_rng(17)
    P, A, _ = synthetic_scan(rng, tilt=5.0, axis=(1, 0, 0))
    res = clean(P, G)
    pts = np.asarray(res)
    assert pts.shape == (len(res), 3) and res.magnet_found
    hx, hy = G.half_extent
    assert np.all(np.abs(pts[:, 0]) <= hx + 0.5) and np.all(np.abs(pts[:, 1]) <= hy + 0.5)
    # the magnet is removed, the table and clutter are gone
    assert not np.any((np.abs(pts[:, 0]) < 0.9) & (np.abs(pts[:, 1]) < 0.9) & (pts[:, 2] > 1.0))
    assert pts[:, 2].min() > surface(33.0, 33.0) - 1.5          # lowest sheet corner; the table is at -30


def test_plots_draw_the_numbers():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from parmslab.plot import plot_cloud, plot_comparison, plot_depth, plot_error_map, plot_heights
    from parmslab.camera import DepthCamera
    X, Y = G.sampling_grid(20)
    meas = surface(X, Y) + 0.1
    meas[3, 4] = np.nan
    fig = plot_comparison(meas, surface(X, Y), G)
    img = fig.axes[2].images[0].get_array()
    assert np.allclose(img.compressed(), 0.1) and img.mask[3, 4]          # error map shows the error
    ax = plot_heights(surface(X, Y), G)
    assert ax.images[0].get_extent()[0] == pytest.approx(-27 - 27 / 19)   # origin lower, mm extent
    assert ax.images[0].origin == "lower"
    frame = DepthCamera(width=64, height=36, clutter=0).capture(surface)
    plot_depth(frame)
    plot_cloud(frame)
    plot_error_map(compare(meas, surface(X, Y)))
    plt.close("all")


def test_pin_grid_point_is_zero_by_definition():
    """n odd puts a grid point on the pin, under the magnet: z = 0 there, not a hole."""
    rng = np.random.default_rng(19)
    P, A, _ = synthetic_scan(rng, tilt=0.0, axis=(1, 0, 0))
    z = to_grid(P, G, 21)
    assert z.coverage == 1.0 and z[10, 10] == 0.0
    X, Y = G.sampling_grid(21)
    assert compare(z, surface(X, Y)).rmse <= 1.3 * floor(z, 0.2) + 0.05


def test_pin_height_without_a_recognised_magnet_leaves_the_magnet_top_out():
    """A noise-free scan whose densely sampled magnet top is not recognised as one by the top-face
    search (``centre="footprint"`` takes that path now that the default finds this magnet by
    its hole in the sheet): the pin height then comes from a fit of the sheet around the
    footprint centre that must not include the top (it lifted every height by 1.3 mm before
    2026-12-20)."""
    xs = np.arange(-33.0, 33.0 + 1e-9, 0.6)
    X, Y = np.meshgrid(xs, xs)
    sheet = np.column_stack([X.ravel(), Y.ravel(), (-6.0 * (X ** 2 + Y ** 2) / (2 * 27.0 ** 2)).ravel()])
    sheet = sheet[~((np.abs(sheet[:, 0]) <= 1) & (np.abs(sheet[:, 1]) <= 1))]
    m = np.arange(-1, 1.01, 0.2)
    MX, MY = np.meshgrid(m, m)
    top = np.column_stack([MX.ravel(), MY.ravel(), np.full(MX.size, 2.0)])
    t = np.arange(-150, 150, 2.0)
    TX, TY = np.meshgrid(t, t)
    table = np.column_stack([TX.ravel(), TY.ravel(), np.full(TX.size, -30.0)])
    table = table[~((np.abs(table[:, 0]) <= 33) & (np.abs(table[:, 1]) <= 33))]
    P = np.vstack([sheet, top, table]) @ np.diag([1.0, -1.0, -1.0]).T + [10.0, -5.0, 300.0]
    Xg, Yg = G.sampling_grid(20)
    want = -6.0 * (Xg ** 2 + Yg ** 2) / (2 * 27.0 ** 2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = clean(P, G, centre="footprint")
        z = to_grid(P, G, 20, centre="footprint")
    assert not res.magnet_found
    assert abs(float(np.nanmean(np.asarray(z) - want))) < 0.1
    # since 2026-12-24 the default finds this magnet by the hole it leaves in the sheet
    res = clean(P, G)
    assert res.magnet_found
    assert abs(float(np.nanmean(np.asarray(to_grid(P, G, 20)) - want))) < 0.1
