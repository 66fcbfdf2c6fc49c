"""Tests of parmslab.camera: pose geometry, the sensor model (noise, dropouts, edges),
surfaces from heights / displacements / nodes, PLY output, and recovery of a known
surface through camera + align.

Noise floor asserted through the camera (848 x 480, 300 mm): the depth noise at the
sheet is sigma = 0.001 * 300 mm = 0.30 mm (the +/- 0.2 % taken as 2 sigma). Nearest
neighbour returns one noisy point, off the grid point by up to half a pixel footprint
(0.34 mm) on slopes up to ~0.7, and the pin is located to about half a pixel, so we
assert RMSE <= 1.5 sigma = 0.45 mm; the local plane fit averages ~10 points and must
come under sigma.
"""

from __future__ import annotations

import importlib.util
import math
import warnings

import numpy as np
import pytest

from parmslab import ArrayGeometry
from parmslab.align import clean, compare, level_displacement, read_cloud, to_grid
from parmslab.camera import CameraPose, DepthCamera, RealSenseCamera, SheetSurface, as_surface, simulate

G = ArrayGeometry()
X20, Y20 = G.sampling_grid(20)


def surface(x, y):
    return -8.0 * (x * x + y * y) / 27.0 ** 2 + 3.0 * np.sin(x / 10.0) * np.sin(y / 13.0)


def test_pose_geometry():
    for pose in (CameraPose(), CameraPose(tilt=25, azimuth=30, roll=10, target=(5, -3, 1), distance=250)):
        R, C = pose.camera_to_sheet()
        assert np.allclose(R.T @ R, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
        t = np.asarray(pose.target)
        assert np.isclose(np.linalg.norm(t - C), pose.distance)
        assert np.allclose(R[:, 2], (t - C) / pose.distance)          # optical axis hits the target
        assert np.isclose(math.degrees(math.acos(-R[2, 2])), pose.tilt)
    R, _ = CameraPose(tilt=20).camera_to_sheet()
    assert np.allclose(R[:, 0], [1, 0, 0])                             # image x stays sheet x


def test_target_projects_to_image_centre():
    cam = DepthCamera(width=161, height=91, clutter=0, pose=CameraPose(tilt=10, target=(4.0, 2.0, 0.0)))
    f = cam.capture(lambda x, y: 0.0 * x)
    q = f.sheet_points()
    centre = np.all(f.pixels == [45, 80], axis=1)
    assert centre.sum() == 1
    assert np.linalg.norm(q[centre][0, :2] - [4.0, 2.0]) < 0.5


def test_noise_model_on_table_and_sheet():
    cam = DepthCamera(clutter=0, outliers=0.0, seed=3)
    f = cam.capture(lambda x, y: 0.0 * x)
    q = f.sheet_points()
    table = (f.labels == 3) & (np.hypot(q[:, 0], q[:, 1]) < 100)
    sheet = (f.labels == 0) & (np.hypot(q[:, 0], q[:, 1]) < 20) & (np.hypot(q[:, 0], q[:, 1]) > 3)
    assert table.sum() > 5000 and sheet.sum() > 1000
    assert abs(np.mean(q[table, 2]) + cam.mount_height) < 0.02
    # straight down: z noise is the depth noise; sigma(d) = accuracy / 2 * d^2 / d_ref
    s_tab = np.std(q[table, 2])
    s_sheet = np.std(q[sheet, 2])
    d_tab = cam.pose.distance + cam.mount_height
    assert s_tab == pytest.approx(float(cam.noise_sigma(d_tab)), rel=0.1)
    assert s_sheet == pytest.approx(float(cam.noise_sigma(cam.pose.distance)), rel=0.1)
    assert s_tab > s_sheet                                             # grows with distance
    assert float(cam.noise_sigma(300.0)) == pytest.approx(0.30)


def test_seeded_frames_repeat():
    cam = DepthCamera(width=200, height=120)
    a, b = cam.capture(surface, seed=7), cam.capture(surface, seed=7)
    c = cam.capture(surface, seed=8)
    assert np.array_equal(a.points, b.points)
    assert a.points.shape != c.points.shape or not np.array_equal(a.points, c.points)
    # without a seed, successive frames differ and a same-seed camera repeats them
    f1, f2 = cam.capture(surface), cam.capture(surface)
    assert f1.points.shape != f2.points.shape or not np.array_equal(f1.points, f2.points)
    g1 = DepthCamera(width=200, height=120).capture(surface)
    assert np.array_equal(g1.points, f1.points)


def test_steep_slopes_drop_out():
    """A top view samples x-y uniformly whatever the slope; the dropout model thins the
    band |x| < 1 mm of a 12 mm tanh step (incidence >= 79 deg there: drop p >= 0.7)."""
    steep = lambda x, y: 12.0 * np.tanh(x / 1.5)

    def density_ratio(cam):
        f = cam.capture(steep)
        q = f.sheet_points()[f.labels == 0]
        band = (np.abs(q[:, 0]) < 1.0) & (np.abs(q[:, 1]) < 25)
        flat = (np.abs(q[:, 0]) > 8) & (np.abs(q[:, 0]) < 10) & (np.abs(q[:, 1]) < 25)
        return (band.sum() / 2.0) / (flat.sum() / 4.0)

    base = dict(clutter=0, outliers=0.0, edge_dropout=0.0, flying=0.0)
    assert density_ratio(DepthCamera(slope_start=90.0, slope_end=90.0, **base)) > 0.8
    assert density_ratio(DepthCamera(**base)) < 0.4


def test_edges_make_flying_pixels_that_clean_removes():
    cam = DepthCamera(pose=CameraPose(tilt=15))
    f = cam.capture(surface)
    assert (f.labels == -1).sum() > 50                                 # flying pixels and outliers exist
    res = clean(f.points, G)
    stray = np.mean(f.labels[res.indices] == -1)
    assert stray < 0.01
    assert np.mean(f.labels[res.indices] == 0) > 0.98                  # what is left is the sheet


@pytest.mark.parametrize("pose", [CameraPose(), CameraPose(tilt=15, target=(6.0, -4.0, 0.0)),
                                  CameraPose(tilt=20, distance=320)])
def test_known_surface_recovered_through_camera(pose):
    cam = DepthCamera(pose=pose, seed=11)
    f = cam.capture(surface)
    sigma = float(cam.noise_sigma(pose.distance))
    truth = surface(X20, Y20)
    z = to_grid(f.points, G, 20)
    assert z.coverage == 1.0 and z.info.magnet_found
    assert compare(z, truth).rmse <= 1.5 * sigma
    assert compare(to_grid(f.points, G, 20, method="local"), truth).rmse < sigma


def test_turned_camera_with_auto_yaw():
    """Camera turned about the table normal (azimuth) and rolled: yaw='auto' undoes it."""
    f = DepthCamera(pose=CameraPose(tilt=15, azimuth=30, roll=12)).capture(surface)
    truth = surface(X20, Y20)
    z = to_grid(f.points, G, 20, yaw="auto", method="local")
    assert compare(z, truth).rmse < float(DepthCamera().noise_sigma(300.0))
    with warnings.catch_warnings():                      # turned corners may leave grid points empty
        warnings.simplefilter("ignore", UserWarning)
        assert compare(to_grid(f.points, G, 20, method="local"), truth).rmse > 1.0      # yaw ignored


def test_centre_pin_located():
    for pose, tol in ((CameraPose(), 0.1), (CameraPose(tilt=15), 0.67)):    # 0.67 mm: one pixel at 300 mm
        f = DepthCamera(pose=pose).capture(surface)
        res = clean(f.points, G)
        R, C = f.camera_to_sheet[:3, :3], f.camera_to_sheet[:3, 3]
        pin_cam = R.T @ (np.zeros(3) - C)
        p = res.to_sheet(pin_cam[None])[0]
        assert np.hypot(p[0], p[1]) < tol and abs(p[2]) < 0.1


def cylinder_displacement(R, n=20):
    """Isometric bend about the y axis, radius R (mm): edges up."""
    X, Y = G.sampling_grid(n)
    u = np.zeros((n, n, 3))
    u[..., 0] = R * np.sin(X / R) - X
    u[..., 2] = R * (1 - np.cos(X / R))
    return u


def test_displacement_surface_matches_analytic_cylinder():
    R = 45.0
    s = as_surface(cylinder_displacement(R), G)
    x = np.linspace(-24, 24, 49)
    z = s.heights(x, np.zeros_like(x))
    assert np.max(np.abs(z - (R - np.sqrt(R * R - x * x)))) < 0.02    # Eulerian height of the cylinder
    # the node-based surface agrees
    X, Y = G.sampling_grid(40)
    u = cylinder_displacement(R, 40)
    ref = np.column_stack([X.ravel(), Y.ravel()])
    dfm = np.column_stack([(X + u[..., 0]).ravel(), Y.ravel(), u[..., 2].ravel()])
    zn = SheetSurface.from_nodes(ref, dfm).heights(x, np.zeros_like(x))
    assert np.max(np.abs(zn - (R - np.sqrt(R * R - x * x)))) < 0.05


def test_fem_displacement_through_camera_compared_the_paper_way():
    """An (n, n, 3) displacement -> camera -> to_grid; Eulerian and paper-way (fit) agree."""
    R = 45.0
    u = cylinder_displacement(R)
    f = DepthCamera(pose=CameraPose(tilt=10), seed=5).capture(u, G)
    truth = as_surface(u, G).heights(X20, Y20)
    z = to_grid(f.points, G, 20, method="local")
    assert compare(z, truth).rmse < 0.3
    lv = level_displacement(u, G)                                      # material points, levelled
    zf = to_grid(f.points, G, 20, level="fit", at=lv.at, method="local")
    assert compare(zf, lv.z).rmse < 0.3


def test_write_ply_round_trip(tmp_path):
    f = DepthCamera(width=320, height=180).capture(surface)
    back = read_cloud(f.write_ply(tmp_path / "frame.ply"))
    assert np.allclose(back.points, f.points, atol=1e-9)
    assert np.allclose(back.colors, f.colors, atol=0.5 / 255 + 1e-9)
    assert simulate(surface, G, DepthCamera(width=64, height=36)).depth.shape == (36, 64)


def test_bad_parameters():
    with pytest.raises(ValueError, match="width and height"):
        DepthCamera(width=0)
    with pytest.raises(ValueError, match="tilt"):
        CameraPose(tilt=95)
    with pytest.raises(ValueError, match="distance"):
        CameraPose(distance=-1)
    with pytest.raises(TypeError, match="surface"):
        DepthCamera(width=32, height=18).capture("not a surface")
    with pytest.raises(ValueError, match="displacement"):
        as_surface(np.zeros((5, 5, 2)))
    with pytest.raises(ValueError, match="NaN"):
        as_surface(lambda x, y: np.full_like(x, np.nan))


def test_realsense_adapter_needs_pyrealsense2():
    if importlib.util.find_spec("pyrealsense2") is None:
        with pytest.raises(ImportError, match="pip install pyrealsense2"):
            RealSenseCamera()
    else:   # the package is there: constructing must not need a camera yet
        cam = RealSenseCamera()
        assert hasattr(cam, "capture")


@pytest.mark.parametrize("geom", [ArrayGeometry(rows=4, cols=4, pixel=10, gap=2, margin=5, pin=3),
                                  ArrayGeometry(rows=6, cols=10)])
def test_other_devices_and_grid_sizes(geom):
    """Nothing is tied to the 6 x 6 device or the 20 x 20 grid."""
    hw = geom.active_size[0] / 2
    f = lambda x, y: -6 * (x * x + y * y) / hw ** 2 + 2 * np.sin(x / 8) * np.sin(y / 11)
    frame = DepthCamera(pose=CameraPose(tilt=15)).capture(f, geom)
    sigma = float(DepthCamera().noise_sigma(300.0))
    for n in (12, 33):
        X, Y = geom.sampling_grid(n)
        z = to_grid(frame.points, geom, n)
        assert z.shape == (n, n) and z.coverage == 1.0 and z.info.magnet_found
        assert compare(z, f(X, Y)).rmse <= 1.5 * sigma
