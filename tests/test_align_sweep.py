"""Sweep-found cases for parmslab.align and parmslab.camera (kept fast and deterministic).

Each test reproduces a bug found by sweeping surfaces, poses, geometries, grid sizes and bad
inputs beyond the cases of test_align.py / test_camera.py, and fails without its fix.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from parmslab import ArrayGeometry
from parmslab.align import clean, compare, resample, to_grid
from parmslab.camera import CameraPose, DepthCamera

G = ArrayGeometry()


def test_local_resample_never_amplifies_the_noise():
    """method='local' on a fine grid (n = 32: radius 0.87 mm, ~9 points per neighbourhood) of a
    noisy flat cloud: a grid point whose few neighbours bunch on one side made the least-squares
    plane extrapolate (errors of 2-18 mm at 0.1 mm noise); the estimate must stay at noise level."""
    rng = np.random.default_rng(3)
    sigma = 0.1
    xy = rng.uniform(-33.0, 33.0, (16000, 2))               # 3.7 points / mm^2, as a D435 at 250 mm
    P = np.column_stack([xy, 0.2 * xy[:, 0] - 0.1 * xy[:, 1] + rng.normal(0.0, sigma, len(xy))])
    X, Y = G.sampling_grid(32)
    h = resample(P, (X, Y), "local")
    err = h.z - (0.2 * X - 0.1 * Y)
    ok = ~h.missing
    assert ok.mean() > 0.99
    assert np.sqrt(np.mean(err[ok] ** 2)) < sigma            # it averages the noise down ...
    assert np.abs(err[ok]).max() < 5 * sigma                 # ... and never blows it up


def test_clutter_boxes_stay_off_the_sheet():
    """DepthCamera put clutter boxes (up to 45 mm tall) into the sheet's footprint for some seeds
    (about 1 in 4 on the default device): imaged as part of the sheet, a 6 x 10 device read 17 mm
    too high at its corner with no warning."""
    g6x10 = ArrayGeometry(rows=6, cols=10)
    for g, seeds in ((G, (3, 6, 10)), (g6x10, (6,))):   # 3, 6, 10: boxes over the sheet before
        hx, hy = g.half_extent
        for seed in seeds:
            f = DepthCamera(width=212, height=120, seed=seed,
                            pose=CameraPose(tilt=10, distance=220, azimuth=180)).capture(lambda x, y: 0 * x, g)
            q = f.sheet_points()[f.labels == 4]
            near = (np.abs(q[:, 0]) < hx + 5) & (np.abs(q[:, 1]) < hy + 5)
            assert not near.any(), (g.shape, seed)
    dome = lambda x, y: -7.0 * (x * x + y * y) / 45.0 ** 2
    f = DepthCamera(seed=6, pose=CameraPose(tilt=10, distance=220, azimuth=180)).capture(dome, g6x10)
    X, Y = g6x10.sampling_grid(20)
    c = compare(to_grid(f.points, g6x10, 20, yaw=180.0), dome(X, Y))
    assert c.max_abs < 2.0, c.summary()


def test_local_resample_is_exact_on_a_plane_when_neighbours_are_few():
    """A plane fit reproduces a plane exactly; grid points with only 1-2 points within the
    radius took their mean instead (0.13 mm off on a 0.36 slope with a 0.375 mm radius)."""
    g = ArrayGeometry(rows=3, cols=7, pixel=6, gap=1.5)
    X, Y = g.sampling_grid(31)
    xy = np.random.default_rng(0).uniform([-40, -20], [40, 20], (30000, 2))
    plane = lambda x, y: 0.3 * x - 0.2 * y + 1.0
    h = resample(np.column_stack([xy, plane(xy[:, 0], xy[:, 1])]), (X, Y), "local")
    ok = ~h.missing
    assert ok.mean() > 0.95
    assert np.abs(h.z[ok] - plane(X, Y)[ok]).max() < 1e-9


def _scan(rng, sigma=0.2, n_sheet=16000, mount=30.0):
    """A raw scan in camera coordinates (sheet, 2 mm magnet, table; looking down from 300 mm,
    tilted 10 degrees about x) of ``surface``; ``sigma`` mm of noise along z."""
    hx, hy = G.half_extent
    xy = rng.uniform([-hx, -hy], [hx, hy], (n_sheet, 2))
    xy = xy[~((np.abs(xy[:, 0]) < 1) & (np.abs(xy[:, 1]) < 1))]
    sheet = np.column_stack([xy, surface(xy[:, 0], xy[:, 1])])
    mag = np.column_stack([rng.uniform(-1, 1, (80, 2)), np.full(80, 2.0)])
    tb = rng.uniform([-160, -110], [160, 110], (60000, 2))
    tb = tb[~((np.abs(tb[:, 0]) < hx) & (np.abs(tb[:, 1]) < hy))]
    P = np.vstack([sheet, mag, np.column_stack([tb, np.full(len(tb), -mount)])])
    P[:, 2] += rng.normal(0, sigma, len(P))
    c, s = np.cos(np.radians(10.0)), np.sin(np.radians(10.0))
    A = np.array([[1, 0, 0], [0, c, -s], [0, s, c]]) @ np.diag([1.0, -1.0, -1.0])
    return P @ A.T + A @ np.array([15.0, -10.0, -300.0])


def surface(x, y):
    return -7.0 * (x * x + y * y) / 27.0 ** 2 + 2.5 * np.sin(x / 9.0) * np.sin(y / 11.0)


def test_duplicated_points_do_not_break_the_chain():
    """Two copies of a scan (frames merged, vertices repeated): the median point spacing was 0,
    so DBSCAN's eps was 0 and to_grid failed with 'eps must be > 0 mm, got 0.0'."""
    P = _scan(np.random.default_rng(1))
    X, Y = G.sampling_grid(20)
    one = to_grid(P, G, 20)
    two = to_grid(np.vstack([P, P]), G, 20)
    assert two.coverage == 1.0 and compare(two, surface(X, Y)).rmse < 0.3
    assert compare(two, one).rmse < 0.05
    with pytest.raises(ValueError, match="coincide"), warnings.catch_warnings():
        warnings.simplefilter("ignore")                  # "no support plane found ..."
        to_grid(np.zeros((500, 3)) + [0.0, 0.0, 300.0], G, 20)


@pytest.mark.parametrize("sigma", [0.5, 1.0])
def test_noisy_scan_is_measured_not_called_outliers(sigma):
    """0.5-1 mm depth noise on a 3.7 points / mm^2 scan: 'the largest cluster is not a surface
    ... all outliers?' (the thickness was judged over 16 neighbours, ~1 mm across). The noise
    floor of nearest neighbour is sigma; the local plane fit averages it down."""
    P = _scan(np.random.default_rng(2), sigma=sigma)
    X, Y = G.sampling_grid(20)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)      # the 2 mm magnet may drown at 1 mm noise
        z = to_grid(P, G, 20)
        zl = to_grid(P, G, 20, method="local")
    assert z.coverage == 1.0
    assert compare(z, surface(X, Y)).rmse < 1.3 * sigma + 0.1
    assert compare(zl, surface(X, Y)).rmse < 0.7 * sigma
    if sigma < 1.0:
        return
    # scattered points are still refused
    rng = np.random.default_rng(5)
    with pytest.raises(ValueError, match="not a surface"), warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        to_grid(rng.uniform([-150, -100, 250], [150, 100, 350], (20000, 3)), G)


def test_ply_header_edge_cases(tmp_path):
    """'end_header' inside a comment ended the header there ('no vertex element'); a 0-vertex
    file said 'each line needs 3 numbers'; ushort colours came out up to 257 instead of <= 1."""
    from parmslab.align import read_cloud
    head = "ply\nformat ascii 1.0\ncomment {c}\nelement vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
    p = tmp_path / "comment.ply"
    p.write_text(head.format(c="written before end_header", n=1) + "end_header\n1 2 3\n")
    assert np.array_equal(read_cloud(p).points, [[1.0, 2.0, 3.0]])
    p = tmp_path / "zero.ply"
    p.write_text(head.format(c="x", n=0) + "end_header\n")
    with pytest.raises(ValueError, match="0 vertices") as e:
        read_cloud(p)
    assert "zero.ply" in str(e.value) and "\n" not in str(e.value)
    p = tmp_path / "ushort.ply"
    p.write_text(head.format(c="x", n=1) + "property ushort red\nproperty ushort green\nproperty ushort blue\n"
                 "end_header\n1 2 3 65535 0 32768\n")
    assert np.allclose(read_cloud(p).colors, [[1.0, 0.0, 32768 / 65535]])


# ------------------------------------------------------------------ dense camera outliers
def _steep(x, y):
    """An FEM-like bump 30 mm high off the pin (slope 1.4 at the pin, up to 1.7), zero at the pin."""
    return 30.0 * (np.exp(-((x - 6.0) ** 2 + (y + 4.0) ** 2) / (2 * 11.0 ** 2)) - np.exp(-52.0 / 242.0))


def _dome(x, y):
    from parmslab.targets import dome
    return dome(8.0)(x, y)


def _saddle(x, y):
    from parmslab.targets import saddle
    return saddle(6.0)(x, y)


@pytest.mark.parametrize("shape,fraction,tilt,bound", [(_dome, 0.1, 15, 0.45), (_saddle, 0.2, 0, 0.45),
                                                       (_steep, 0.2, 0, 0.7)])
def test_dense_camera_outliers_are_removed(shape, fraction, tilt, bound):
    """DepthCamera(outliers=0.1-0.2) (gross depth errors +/- 30 mm along the rays): the haze
    of outliers above the table set DBSCAN's eps (it joined sheet, clutter and haze in one
    cluster), the magnet was lost among them and the statistical removal kept those close to
    the sheet: RMSE 2.3-6.6 mm, max 22-30 mm with full coverage and no warning, or a wrong crop.
    Now at the noise floor: 1.5 sigma = 0.45 mm for the dome and saddle (0.30 / 0.33 measured);
    the steep bump, with the pin on a 1.4 slope, pays for the magnet's lost pixels (0.52)."""
    f = DepthCamera(outliers=fraction, seed=3, pose=CameraPose(tilt=tilt)).capture(shape, G)
    X, Y = G.sampling_grid(20)
    z = to_grid(f.points, G, 20)
    c = compare(z, shape(X, Y))
    assert z.coverage == 1.0 and z.info.magnet_found
    assert c.rmse < bound and c.max_abs < 2.5, c.summary()


def test_local_surface_stage_leaves_clean_scans_alone():
    """Outlier-free scans of the steep 30 mm bump and of the letter P (data/targets; strokes 6 mm
    high, 3.5 mm wide): the local-surface stage drops < 0.5 % of the points and moves the grid
    by < 0.02 mm RMS (no real shape is cut)."""
    from pathlib import Path
    from parmslab.targets import read_stl
    letter = read_stl(Path(__file__).resolve().parents[1] / "data" / "targets" / "letter_P.stl")
    X, Y = G.sampling_grid(20)
    for shape, tilt in ((_steep, 0), (letter, 15)):
        f = DepthCamera(outliers=0.0, seed=3, pose=CameraPose(tilt=tilt)).capture(shape, G)
        on = to_grid(f.points, G, 20)
        off = to_grid(f.points, G, 20, surface_k=None)
        n = on.info.counts
        assert n["surface_outliers"] > 0.995 * n["outliers_removed"]
        assert 0.2 < n["surface_sigma"] < 0.4                     # the camera's 0.30 mm noise
        assert compare(on, off).rmse < 0.02
        assert compare(on, shape(X, Y)).rmse < 0.45


def test_outliers_too_dense_to_separate_are_an_error():
    """60 % outliers: the sheet cannot be told from them; the chain returned RMSE 10 mm with
    full coverage and no warning. Now a one-line error naming the problem."""
    f = DepthCamera(outliers=0.6, seed=3).capture(_dome, G)
    with pytest.raises(ValueError, match="too many outliers|not a surface") as e, warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        to_grid(f.points, G, 20)
    assert "\n" not in str(e.value)



def _pin_errors(shapes, fractions, **camera) -> tuple[list[float], list[float]]:
    """x-y distance and |z| of the true pin (the frame's camera_to_sheet) from the pin ``clean``
    found, mm, over the shapes, outlier fractions, tilts 0 and 15 degrees and seeds 3-6."""
    errs, dz = [], []
    for shape in shapes:
        for tilt in (0, 15):
            for fraction in fractions:
                for seed in (3, 4, 5, 6):
                    f = DepthCamera(outliers=fraction, seed=seed, pose=CameraPose(tilt=tilt), **camera).capture(shape, G)
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore", UserWarning)       # "centre magnet not found"
                        r = clean(f.points, G)
                    T = f.camera_to_sheet
                    pin = r.to_sheet((np.linalg.inv(T[:3, :3]) @ -T[:3, 3])[None])[0]
                    errs.append(float(np.hypot(pin[0], pin[1])))
                    dz.append(abs(float(pin[2])))
    return errs, dz


def _fem_sheets(k: int = 2):
    import h5py
    from pathlib import Path
    with h5py.File(Path(__file__).resolve().parents[1] / "data" / "dataset" / "chunk_00000.h5") as h:
        return list(h["disp"][:k])


@pytest.mark.parametrize("shape", [_dome, _saddle])
def test_pin_is_located_to_a_fraction_of_a_camera_pixel(shape):
    """The magnet's 2 x 2 mm top is a handful of 0.7 mm camera pixels (fewer under outliers;
    side-wall pixels join them at a tilt), so the mean of its pixels put the pin 0.23 mm off
    on average and up to 0.49 mm (dome and saddle, tilt 0 and 15 degrees, 0 and 20 %
    outliers, 4 seeds). The sheet's pixels around the magnet bound its footprint: now 0.06
    / 0.10 mm on average, at most 0.16 / 0.21 mm (truth: the frame's camera_to_sheet)."""
    errs, dz = _pin_errors([shape], (0.0, 0.2))
    assert max(dz) < 0.2
    assert np.mean(errs) < 0.13 and np.max(errs) < 0.25, np.round(errs, 2)


def test_pin_under_heavy_outliers_on_fem_sheets():
    """40 % camera outliers on two FEM sheets of the dataset (tilt 0 and 15 degrees, 4 seeds):
    one or two of the magnet's pixels survive, and a group of outliers over the sheet passed
    for it (3.7 mm off; mean 0.53 mm). A magnet hides the sheet under it, a haze does not:
    now 0.23 mm on average, at most 0.62 mm."""
    errs, dz = _pin_errors(_fem_sheets(), (0.4,))
    assert max(dz) < 0.2
    assert np.mean(errs) < 0.35 and np.max(errs) < 1.0, np.round(errs, 2)


def test_no_magnet_in_view_is_not_invented_from_outliers():
    """A scan without the centre magnet (``DepthCamera(magnet_height=0)``), cleaned with the
    default magnet search, 40 % outliers: a group of outliers or one stray point over a gap
    in the sheet's pixels is not a magnet (taking them for one put the pin up to 5.6 mm
    off). The pin falls back to the footprint centre, < 1 mm off."""
    errs, _ = _pin_errors(_fem_sheets(), (0.4,), magnet_height=0.0)
    assert np.max(errs) < 1.0, np.round(errs, 2)
