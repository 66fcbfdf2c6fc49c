"""Exact FEM sensitivities (implicit function theorem) and the FEM as a forward model."""

from __future__ import annotations

import numpy as np
import pytest

from parmslab import ArrayGeometry
from parmslab.fem import FEMForward, NewtonOptions, sheet_sensitivity, solve_sheet

G = ArrayGeometry(rows=2, cols=2, margin=3.0)
OPTS = NewtonOptions(xtol=1e-10)


@pytest.mark.parametrize("V, membrane", [([[0.6, -0.3], [0.2, 0.5]], "cst"), ([[0.02, -0.01], [0.015, 0.0]], "cst"),
                                        ([[0.6, -0.3], [0.2, 0.5]], "patch")])
def test_sensitivity_matches_central_differences_of_the_fem(V, membrane):
    V = np.array(V)
    s = solve_sheet(V, geometry=G, stability=True, options=OPTS, membrane=membrane)
    assert s.membrane == membrane          # the Jacobian is taken on the solution's own model
    assert s.stability > 0
    J = sheet_sensitivity(s, 8)
    Jd = sheet_sensitivity(s, 8, component="displacement")
    assert J.shape == (64, 4) and Jd.shape == (192, 4)
    assert np.allclose(Jd.reshape(64, 3, 4)[:, 2], J)
    d = 1e-4
    for p in range(4):
        e = np.zeros(4)
        e[p] = d
        e = e.reshape(2, 2)
        up = solve_sheet(V + e, geometry=G, initial=s, stability=False, options=OPTS, membrane=membrane).grid(8)
        um = solve_sheet(V - e, geometry=G, initial=s, stability=False, options=OPTS, membrane=membrane).grid(8)
        fd = ((up - um) / (2 * d)).reshape(-1)
        assert np.abs(fd - Jd[:, p]).max() < 1e-5 * np.abs(Jd[:, p]).max()
    assert np.abs(J).max() > 0.1              # mm/V: a real response, not zeros


def test_fem_forward_predicts_the_fem_and_follows_history():
    V = np.array([[0.5, 0.2], [-0.1, 0.3]])
    fem = FEMForward(G, n=6, options=OPTS)
    z = fem.predict(V)
    assert z.shape == (6, 6)
    assert np.allclose(z, solve_sheet(V, geometry=G, stability=False, options=OPTS).grid(6)[..., 2], atol=1e-6)
    zb = fem.predict(np.stack([V, 0.5 * V]))
    assert zb.shape == (2, 6, 6) and np.allclose(zb[0], z) and fem.solves == 2    # V cached
    J = fem.jacobian(0.5 * V)
    assert J.shape == (36, 4) and fem.solves == 2
    # a small step predicted by the Jacobian
    dV = 0.002 * np.array([[1.0, -1.0], [0.5, 0.0]])
    lin = fem.predict(0.5 * V).ravel() + J @ dV.ravel()
    assert np.abs(fem.predict(0.5 * V + dV).ravel() - lin).max() < 0.01 * np.abs(J @ dV.ravel()).max()
    fem.reset()
    assert fem._last is None


def test_bad_input():
    with pytest.raises(ValueError, match="n must be"):
        FEMForward(G, n=1)
    with pytest.raises(ValueError, match="vmin"):
        FEMForward(G, vmin=-2.0)
    with pytest.raises(TypeError, match="unknown solve_sheet options"):
        FEMForward(G, stability=True)
    with pytest.raises(ValueError, match="membrane must be one of"):
        FEMForward(G, membrane="linear")
    with pytest.raises(ValueError, match="shape"):
        FEMForward(G).predict(np.zeros((3, 3)))
    with pytest.raises(TypeError, match="SheetSolution"):
        sheet_sensitivity(np.zeros(3))
    s = solve_sheet(np.full((2, 2), 0.05), geometry=G, stability=False)
    with pytest.raises(ValueError, match="mesh"):
        sheet_sensitivity(s, h=0.75)
