"""Tests of parmslab.targets: the shapes, STL round trips, sampling to the grid, the
shipped data/targets files (remade bit for bit by the CLI), bad targets."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from parmslab import ArrayGeometry
from parmslab import targets as T
from parmslab.align import write_cloud

G = ArrayGeometry()
ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "data" / "targets"
X, Y = G.sampling_grid(20)


def test_every_target_is_zero_at_the_pin_and_reasonable():
    ts = T.all_targets(G)
    assert len(ts) == 18
    assert {"dome", "saddle", "ridge", "wave", "letter_P", "letter_U"} <= set(ts)
    for name, t in ts.items():
        z = t.grid(G, 20)
        assert z.shape == (20, 20) and np.all(np.isfinite(z)), name
        assert abs(float(t(np.zeros(1), np.zeros(1))[0])) < 1e-12, name
        assert 2.0 < np.ptp(z) <= 12.5, (name, np.ptp(z))


def test_shapes_analytic():
    d = T.dome(8.0, G)
    assert d(np.array(27.0), np.array(27.0)) == pytest.approx(-8.0)
    assert d(np.array(27.0), np.array(0.0)) == pytest.approx(-4.0)
    s = T.saddle(6.0, 0.0, G)
    assert s(np.array(27.0), np.array(0.0)) == pytest.approx(6.0)
    assert s(np.array(0.0), np.array(27.0)) == pytest.approx(-6.0)
    s45 = T.saddle(6.0, 45.0, G)
    assert np.abs(s45.grid(G, 41)).max() == pytest.approx(6.0)
    r = T.ridge(6.0, 9.0, 0.0)
    assert r(np.array(20.0), np.array(9.0)) == pytest.approx(6.0 * (np.exp(-0.5) - 1))
    w = T.wave(3.0, 36.0, 0.0)
    assert w(np.array(18.0), np.array(5.0)) == pytest.approx(-6.0)


def test_letters_follow_their_strokes():
    P, U = T.letter("P"), T.letter("U")
    # P: on the stem (x = -10) high, in the bowl's hole (2, 10) and right of the stem low
    assert P(np.array(-10.0), np.array(-15.0)) == pytest.approx(0.0, abs=1e-9)
    assert P(np.array(2.0), np.array(10.0)) < -5.0
    assert P(np.array(10.0), np.array(-15.0)) < -5.9
    # U: both uprights and the bottom high, its inside low
    for x, y in ((-12, 15), (12, 15), (0, -18)):
        assert U(np.array(float(x)), np.array(float(y))) > 5.9
    assert U(np.array(0.0), np.array(10.0)) < 0.1
    with pytest.raises(ValueError, match="letter"):
        T.letter("Q")


def test_sequences():
    for k in (1, 2):
        seq = T.sequence(k, G)
        assert [t.name for t in seq] == [f"sequence{k}_step{i}" for i in range(1, 7)]
        grids = [t.grid(G) for t in seq]
        assert all(np.ptp(a - b) > 1.0 for a, b in zip(grids[:-1], grids[1:]))   # each step changes
    with pytest.raises(ValueError, match="sequence"):
        T.sequence(3)


def test_stl_round_trip(tmp_path):
    t = T.saddle(6.0, 30.0, G)
    p = T.write_stl(t, tmp_path / "s.stl", G, spacing=1.5)
    back = T.read_stl(p)
    # a quadratic on a 1.5 mm triangulation: linear interpolation error <= max|z''| h^2 / 4
    err = np.abs(back(X, Y) - t(X, Y)).max()
    assert err < 2 * 6.0 / 27.0 ** 2 * 1.5 ** 2
    assert np.allclose(T.sample(p, G), t.grid(G), atol=err + 1e-9)


def test_shipped_files_are_remade_by_the_cli(tmp_path):
    out = tmp_path / "targets"
    r = subprocess.run([sys.executable, "-m", "parmslab.targets", "--out", str(out)],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    made = sorted(p.name for p in out.iterdir())
    shipped = sorted(p.name for p in DATA.iterdir())
    assert made == shipped
    for name in made:
        a, b = (out / name).read_bytes(), (DATA / name).read_bytes()
        if not name.endswith(".stl"):
            assert a == b, name
            continue
        # binary STL: 80-byte header, triangle count, 50 bytes per triangle (12 float32 + 2);
        # the floats may differ in the last bit across NumPy/BLAS builds, nothing else may
        assert a[:84] == b[:84] and len(a) == len(b), name
        n = int(np.frombuffer(a[80:84], "<u4")[0])
        rec = np.dtype([("f", "<f4", (12,)), ("attr", "<u2")])
        ta, tb = np.frombuffer(a[84:], rec, n), np.frombuffer(b[84:], rec, n)
        assert np.array_equal(ta["attr"], tb["attr"]), name
        assert np.allclose(ta["f"], tb["f"], rtol=1e-6, atol=1e-5), name
    assert "python -m parmslab.targets" in (DATA / "README.md").read_text()


def test_shipped_stl_sample_to_the_functions():
    grids = T.load_all(DATA, G, 20)
    assert sorted(grids) == sorted(T.all_targets(G))
    for name, t in T.all_targets(G).items():
        z = grids[name]
        assert np.abs(z - t.grid(G)).max() < 0.3, name                 # 1.5 mm triangulation
    with pytest.raises(ValueError, match="no .stl"):
        T.load_all(DATA.parent / "nonexistent_folder")


def test_point_set_targets_and_bad_targets(tmp_path):
    t = T.dome(6.0, G)
    xy = np.random.default_rng(0).uniform(-33, 33, (20000, 2))
    pts = np.column_stack([xy, t(xy[:, 0], xy[:, 1]) + 2.0])          # offset: sample re-zeros the pin
    z = T.sample(pts, G)
    assert np.abs(z - t.grid(G)).max() < 0.1
    assert abs(T.sample(write_cloud(tmp_path / "dome.xyz", pts), G) - z).max() < 1e-6   # 9 digits in XYZ
    with pytest.raises(ValueError, match="larger than the sheet"):
        T.sample(pts * np.array([2.0, 2.0, 1.0]), G)
    big = T.sample(pts * np.array([1.2, 1.2, 1.0]), G, crop=True)
    assert big.shape == (20, 20)
    with pytest.raises(ValueError, match="does not cover"):
        T.sample(pts[pts[:, 0] < 10], G)
    with pytest.raises(ValueError, match="height range"):
        T.sample(lambda x, y: 0.2 * x * x, G)
    with pytest.raises(ValueError, match=r"\(M >= 3, 3\)"):
        T.sample(np.zeros((5, 2)), G)
    with pytest.raises(ValueError, match="NaN"):
        T.sample(lambda x, y: np.where(x > 0, np.nan, 0.0), G)
    with pytest.raises(ValueError, match="width"):
        T.ridge(width=0)


def test_target_grid_takes_n_first_as_a_solution_grid_does():
    d = T.dome()
    assert d.grid(20).shape == (20, 20) and np.array_equal(d.grid(7), d.grid(ArrayGeometry(), 7))
    with pytest.raises(TypeError, match="geometry must be an ArrayGeometry"):
        d.grid("6x6")


def test_a_height_field_below_zero_reads_back_with_merged_vertices(tmp_path):
    """Exporters repeat shared vertices a few 1e-7 mm apart: merging them must keep negative heights."""
    from parmslab.align import write_mesh
    xs = np.linspace(-33, 33, 12)
    P = np.array([(x, y, -3.0 + 0.05 * x) for y in xs for x in xs])     # below zero everywhere
    k = np.arange(len(P)).reshape(12, 12)
    a, b, c, d = k[:-1, :-1].ravel(), k[:-1, 1:].ravel(), k[1:, :-1].ravel(), k[1:, 1:].ravel()
    tris = np.concatenate([np.column_stack([a, b, d]), np.column_stack([a, d, c])])
    V = P[tris].reshape(-1, 3)                                   # one vertex per corner, unshared
    V[:, 0] += np.random.default_rng(0).uniform(-2e-7, 2e-7, len(V))
    p = tmp_path / "low.stl"
    write_mesh(p, V, np.arange(len(V)).reshape(-1, 3))
    assert np.allclose(T.read_stl(p)(X, Y), 0.05 * X, atol=1e-5)          # z = 0 at the pin


@pytest.mark.parametrize("rows,cols", [(2, 3), (3, 5), (6, 6)])
def test_dome_and_saddle_keep_their_stated_heights_on_rectangular_arrays(rows, cols):
    g = ArrayGeometry(rows=rows, cols=cols)
    hx, hy = (a / 2 for a in g.active_size)
    Xa, Ya = np.meshgrid(np.linspace(-hx, hx, 301), np.linspace(-hy, hy, 301))
    assert T.dome(8.0, g)(hx, hy) == pytest.approx(-8.0)          # the active area's corners
    for angle in (0.0, 30.0, 45.0):
        assert np.abs(T.saddle(6.0, angle, g)(Xa, Ya)).max() == pytest.approx(6.0, rel=1e-3)


def test_stl_spacing_and_stroke_extent_are_bounded(tmp_path):
    with pytest.raises(ValueError, match=r"spacing must be >= 0.033 mm .* \(at most 4e6 vertices\)"):
        T.write_stl(T.dome(), tmp_path / "d.stl", G, spacing=1e-3)
    with pytest.raises(ValueError, match="spacing must be >="):
        T.write_all(tmp_path / "none", G, spacing=1e-6)
    assert not (tmp_path / "none").exists()                     # refused before the folder was made
    for bad in ([[(0, 0), (1e9, 0)]], [[(0, 0), (np.nan, 1)]]):
        with pytest.raises(ValueError, match=r"every vertex must be finite and within \+-1000 mm"):
            T.strokes(bad)


@pytest.mark.parametrize("make, field", [
    (lambda v: T.saddle(angle=v), "angle"), (lambda v: T.ridge(angle=v), "angle"),
    (lambda v: T.wave(angle=v), "angle"), (lambda v: T.wave(phase=v), "phase")])
def test_angles_must_be_finite_degrees(make, field):
    for bad in (float("nan"), float("inf")):
        with pytest.raises(ValueError, match=f"{field} must be finite degrees"):
            make(bad)
    with pytest.raises(TypeError, match=f"{field} must be a number \\(degrees\\)"):
        make("north")
    assert np.all(np.isfinite(make(30.0).grid(n=7)))
