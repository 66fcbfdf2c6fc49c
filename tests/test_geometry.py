import numpy as np
import pytest

from parmslab import ArrayGeometry


def test_default_device_matches_paper():
    g = ArrayGeometry()
    assert g.shape == (6, 6)
    assert g.pitch == pytest.approx(9.0)
    assert g.active_size == (54.0, 54.0)
    assert g.sample_size == (66.0, 66.0)
    X, Y = g.sampling_grid(20)
    assert X.shape == Y.shape == (20, 20)
    np.testing.assert_allclose(X[0], np.linspace(-27, 27, 20))
    np.testing.assert_allclose(Y[:, 0], np.linspace(-27, 27, 20))
    assert np.all(np.diff(X, axis=1) > 0) and np.all(np.diff(Y, axis=0) > 0)


def test_pixel_centres_and_index_consistent():
    g = ArrayGeometry(rows=4, cols=5, pixel=6.0, gap=2.0)
    xc, yc = g.pixel_centres()
    assert xc.shape == (4, 5)
    idx = g.pixel_index(xc, yc)
    np.testing.assert_array_equal(idx, np.arange(20).reshape(4, 5))
    # row index follows y, column index follows x
    assert np.all(np.diff(yc, axis=0) > 0) and np.all(np.diff(xc, axis=1) > 0)
    # a point in a gap is on no pixel
    assert g.pixel_index(np.array(xc[0, 0] + 3.5), np.array(yc[0, 0])) == -1
    # pixel edges belong to the pixel
    assert g.pixel_index(np.array(xc[1, 1] + 3.0), np.array(yc[1, 1] - 3.0)) == 6


def test_pixel_masks_cover_pixel_area():
    g = ArrayGeometry()
    x = np.linspace(-33, 33, 661)
    X, Y = np.meshgrid(x, x)
    m = g.pixel_masks(X, Y)
    assert m.shape == (6, 6, 661, 661)
    area = m.sum(axis=(2, 3)) * (x[1] - x[0]) ** 2
    np.testing.assert_allclose(area, 7.5**2, rtol=0.03)
    assert not np.any(m.sum(axis=(0, 1)) > 1)


def test_pin_and_sheet():
    g = ArrayGeometry()
    assert g.in_pin(np.array(0.9), np.array(-0.9))
    assert not g.in_pin(np.array(1.2), np.array(0.0))
    assert g.in_sheet(np.array(33.0), np.array(-33.0))
    assert not g.in_sheet(np.array(33.5), np.array(0.0))


@pytest.mark.parametrize("kw, field", [
    ({"pixel": 0}, "pixel"), ({"pixel": -1}, "pixel"), ({"gap": -0.1}, "gap"),
    ({"gap": 20.0}, "gap"), ({"rows": 0}, "rows"), ({"cols": 2.5}, "cols"),
    ({"margin": float("nan")}, "margin"), ({"pin": 100.0}, "pin"), ({"pixel": "big"}, "pixel"),
])
def test_invalid_values_rejected_with_field_name(kw, field):
    with pytest.raises((ValueError, TypeError), match=field):
        ArrayGeometry(**kw)


def test_check_voltages():
    g = ArrayGeometry()
    V = g.check_voltages(np.zeros(36))
    assert V.shape == (6, 6)
    with pytest.raises(ValueError, match=r"\[-1.0, 1.0\]"):
        g.check_voltages(np.full((6, 6), 1.5))
    with pytest.raises(ValueError, match="NaN"):
        g.check_voltages(np.full((6, 6), np.nan))
    with pytest.raises(ValueError, match="shape"):
        g.check_voltages(np.zeros((5, 6)))


def test_other_sizes_work():
    g = ArrayGeometry(rows=12, cols=8, pixel=3.0, gap=1.0, margin=0.0)
    X, Y = g.sampling_grid(11)
    assert float(X.max()) == pytest.approx(16.0) and float(Y.max()) == pytest.approx(24.0)
    assert g.sample_size == (32.0, 48.0)


def test_check_voltages_names_the_window_and_refuses_complex():
    g = ArrayGeometry()
    with pytest.raises(ValueError, match=r"got values in \[1.000001, 1.000001\]"):
        g.check_voltages(np.full(g.shape, 1 + 1e-6))      # not printed as the edge "[1, 1]"
    with pytest.raises(TypeError, match="complex"):
        g.check_voltages(np.full(g.shape, 0.5 + 0.1j))    # NumPy would drop the imaginary part
    with pytest.raises(TypeError, match=r"\[-1.0, 1.0\] V"):
        g.check_voltages("abc")
