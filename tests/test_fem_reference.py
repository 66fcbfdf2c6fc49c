"""Cross-checks of the shell FEM against CalculiX (Debian calculix-ccx; a missing ccx fails)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from parmslab import ArrayGeometry, Laminate
from parmslab.fem import solve_sheet, solve_strip
from parmslab.fem.reference import (element_voltage, read_frd_displacements, run_ccx, sheet_quad_mesh,
                                    solve_sheet_ccx, solve_strip_ccx, write_deck)

G3 = ArrayGeometry(rows=3, cols=3, margin=3.0)


def test_ccx_is_installed():
    assert shutil.which("ccx") is not None, "install the Debian package calculix-ccx"


def test_strip_quarter_circle_ccx_eigenstrain_matches_arc_and_shell():
    L, k = 54.0, np.pi / 2 / 54.0
    xc, zc = solve_strip_ccx(L, 4.5, k, h=2.0)
    ex = (np.sin(k * L) / k, (1 - np.cos(k * L)) / k)
    assert np.hypot(xc - ex[0], zc - ex[1]) < 0.002 * L
    s = solve_strip(L, 4.5, curvature=k, h=1.0)
    assert np.hypot(s.tip[0] - xc, s.tip[1] - zc) < 0.005 * L


def _rigid_fit_residual(X, Y, d):
    A = np.column_stack([np.ones(d.size), X.ravel(), Y.ravel()])
    c = np.linalg.lstsq(A, d.ravel(), rcond=None)[0]
    return d.ravel() - A @ c


def test_sheet_moderate_deformation_matches_ccx_within_3_percent():
    rng = np.random.default_rng(10)
    V = 0.05 * rng.uniform(-1, 1, G3.shape)
    ref = solve_sheet_ccx(V, G3, h=1.5)
    sol = solve_sheet(V, geometry=G3, stability=False)
    X, Y = G3.sampling_grid(20)
    zc = ref.z_at(X, Y)[..., 2]
    zf = sol.grid(20)[..., 2]
    res = _rigid_fit_residual(X, Y, zf - zc)
    assert np.ptp(zc) > 0.1
    assert np.max(np.abs(res)) < 0.03 * np.max(np.abs(zc))


def test_thermal_analogy_deck_agrees_with_eigenstrain_deck_in_linear_ccx():
    # the paper's *EXPANSION deck (3-layer composite, voltage as temperature) and
    # the eigenstrain deck give the same small-deformation shape
    lam = Laminate()
    rng = np.random.default_rng(11)
    V = 0.2 * rng.uniform(-1, 1, G3.shape)
    qm = sheet_quad_mesh(G3, 1.5)
    ev = element_voltage(G3, qm, V)
    fixed = np.nonzero(G3.in_pin(qm.nodes[:, 0], qm.nodes[:, 1]))[0]
    d1 = write_deck(qm, lam.natural_curvature(ev), fixed, lam, nlgeom=False)
    d2 = write_deck(qm, lam.natural_curvature(ev), fixed, lam, method="expansion", voltage=ev, nlgeom=False)
    assert "*EXPANSION" in d2 and "COMPOSITE" in d2 and "PLASTIC STRAIN" in d1
    _, u1 = run_ccx(d1)
    _, u2 = run_ccx(d2)
    # the expansion deck has nodal temperatures (smoothed at element edges): 5 %
    assert np.max(np.abs(u1[:, 2] - u2[:, 2])) < 0.05 * np.max(np.abs(u1[:, 2]))


def test_frd_reader(tmp_path):
    p = tmp_path / "a.frd"
    p.write_text("    2C                             2                                     1\n"
                 " -1         1 1.00000E+00 2.00000E+00 0.00000E+00\n"
                 " -1         2-1.00000E+00 2.50000E+00 0.00000E+00\n -3\n"
                 "  100CL  101 1.000000000           2                     0    1           1\n"
                 " -4  DISP        4    1\n"
                 " -1         1 1.00000E-01-2.00000E-01 3.00000E-01\n"
                 " -1         2 0.00000E+00 0.00000E+00-1.50000E+00\n -3\n")
    c, d = read_frd_displacements(p)
    assert np.allclose(c[2], [-1.0, 2.5, 0.0]) and np.allclose(d[1], [0.1, -0.2, 0.3]) and d[2][2] == -1.5
