import numpy as np
import pytest

from parmslab.laminate import (Laminate, Layer, bilayer_curvature_timoshenko, trilayer,
                               trilayer_curvature_closed_form)


def test_thickness_and_symmetry():
    lam = Laminate()
    assert lam.thickness == pytest.approx(0.114)
    zi = lam.interfaces()
    np.testing.assert_allclose(zi, [-0.057, -0.045, 0.045, 0.057])


def test_bending_stiffness_closed_form():
    lam = Laminate()
    nu = 0.3
    a, t = 0.045, 0.012
    D = (2 / 3) * (440 * a**3 + 800 * ((a + t) ** 3 - a**3)) / (1 - nu**2)
    assert lam.bending_stiffness == pytest.approx(D, rel=1e-12)
    A = (440 * 0.09 + 800 * 0.024) / (1 - nu**2)
    assert lam.membrane_stiffness == pytest.approx(A, rel=1e-12)


def test_trilayer_beam_curvature_matches_closed_form():
    lam = Laminate()
    for beta in (0.001, 0.0118, 0.03):
        k = lam.curvature_per_volt(beta, mode="beam")
        assert k == pytest.approx(trilayer_curvature_closed_form(beta, 1.0, 0.09, 0.012, 440, 800), rel=1e-12)
    # equal nu: the free isotropic plate curvature equals the beam value, cylindrical is (1+nu) times it
    assert lam.curvature_per_volt(0.01, "plate") == pytest.approx(lam.curvature_per_volt(0.01, "beam"))
    assert lam.curvature_per_volt(0.01, "cylindrical") == pytest.approx(1.3 * lam.curvature_per_volt(0.01, "beam"))


@pytest.mark.parametrize("t1, t2, E1, E2", [(0.05, 0.05, 100, 100), (0.012, 0.09, 800, 440), (0.2, 0.05, 50, 3000)])
def test_bilayer_matches_timoshenko(t1, t2, E1, E2):
    d_eps = 0.004
    lam = Laminate((Layer("bottom", t1, E1, 0.3, +1), Layer("top", t2, E2, 0.3, 0)))
    k = lam.curvature_per_volt(d_eps, mode="beam")
    assert k == pytest.approx(bilayer_curvature_timoshenko(d_eps, t1, t2, E1, E2), rel=1e-10)


def test_sign_convention_and_linearity():
    lam = Laminate()
    k = lam.natural_curvature(np.array([-1.0, 0.0, 0.5, 1.0]), beta=0.0118)
    assert k[3] > 0 and k[0] == pytest.approx(-k[3]) and k[1] == 0 and k[2] == pytest.approx(k[3] / 2)
    # the default gives the FEM issue's ~0.15 /mm at 1 V
    assert 0.14 < lam.curvature_per_volt(0.0118) < 0.16


def test_equivalent_plate_reproduces_stiffness():
    lam = Laminate()
    E, h, nu = lam.equivalent_plate()
    assert E * h / (1 - nu**2) == pytest.approx(lam.membrane_stiffness)
    assert E * h**3 / 12 / (1 - nu**2) == pytest.approx(lam.bending_stiffness)


def test_bad_layers():
    with pytest.raises(ValueError, match="thickness"):
        Layer("x", -0.01, 800)
    with pytest.raises(ValueError, match="nu"):
        Layer("x", 0.01, 800, nu=0.7)
    with pytest.raises(ValueError, match="mode"):
        Laminate().curvature_per_volt(0.01, mode="shell")
    assert len(trilayer()) == 3
