"""The quadratic B-spline shell (``solve_sheet(..., element="spline")``): derivatives, exact
clamp, large rotations, the linear plate, mesh convergence, symmetry, bad input."""

import numpy as np
import pytest

from parmslab import ArrayGeometry
from parmslab.fem import FEMConvergenceError, NewtonOptions, mesh_convergence, solve_sheet
from parmslab.fem.solver import SolverStats, continuation
from parmslab.fem.spline import SplineAxis, spline_model
from parmslab.laminate import Laminate

LAM = Laminate()
SMALL = ArrayGeometry(rows=2, cols=2, margin=2.0)


def _free_state(shell, rng, scale):
    x = shell.reference()
    d = scale * rng.standard_normal(x.shape)
    d.reshape(-1)[np.setdiff1d(np.arange(x.size), shell.free)] = 0.0
    return x + d


def test_basis_reproduces_the_flat_sheet_and_sums_to_one():
    ax = SplineAxis(np.array([-3.0, -1.0, 0.0, 0.5, 2.0, 4.0]))
    x = np.linspace(-3, 4, 41)
    N, N1, N2 = (ax.basis(x, d) for d in range(3))
    assert np.allclose(N.sum(1), 1.0) and np.allclose(N1.sum(1), 0.0) and np.allclose(N2.sum(1), 0.0)
    assert np.allclose(N @ ax.greville, x)            # Greville points reproduce the identity
    m = spline_model(SMALL, 2.0).shell
    x0 = m.reference()
    assert m.energy(x0, np.zeros((m.n_points, 3))) == pytest.approx(0.0, abs=1e-20)
    X, Y = np.meshgrid(np.linspace(-10, 10, 7), np.linspace(-11, 11, 5))
    assert np.allclose(m.surface(x0, X, Y), np.stack([X, Y, 0 * X], -1), atol=1e-12)


def test_rigid_motion_costs_no_energy():
    m = spline_model(SMALL, 2.0).shell
    x0 = m.reference()
    c, s = np.cos(1.1), np.sin(1.1)
    R = np.array([[1, 0, 0], [0, c, -s], [0, s, c]]) @ np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    x = x0 @ R.T + np.array([1.0, -2.0, 3.0])
    assert m.energy(x, np.zeros((m.n_points, 3))) < 1e-18


def test_gradient_and_hessian_match_finite_differences():
    mdl = spline_model(SMALL, 2.0)
    m = mdl.shell
    rng = np.random.default_rng(0)
    x = _free_state(m, rng, 0.3)
    b0 = mdl.natural_curvature(np.array([[0.3, -0.2], [0.5, 0.1]]), 0.0118)
    e, g, K = m.gradient_hessian(x, b0)
    assert e == pytest.approx(m.energy(x, b0), rel=1e-12)
    d = np.zeros(x.size)
    d[m.free] = rng.standard_normal(len(m.free))
    eps = 1e-6
    xp, xm = x + eps * d.reshape(x.shape), x - eps * d.reshape(x.shape)
    fd = (m.energy(xp, b0) - m.energy(xm, b0)) / (2 * eps)
    assert fd == pytest.approx(float(g @ d), rel=1e-6)
    hd = (m.gradient(xp, b0) - m.gradient(xm, b0))[m.free] / (2 * eps)
    Kd = K @ d[m.free]
    assert np.linalg.norm(hd - Kd) < 1e-6 * np.linalg.norm(Kd)
    assert abs(K - K.T).max() < 1e-9 * abs(K).max()


def test_clamp_is_exact_on_the_pin_patch():
    sol = solve_sheet(np.array([[0.6, -0.4], [0.2, 0.8]]), geometry=SMALL, h=1.5, element="spline",
                      stability=False)
    half = SMALL.pin / 2
    X, Y = np.meshgrid(np.linspace(-half, half, 9), np.linspace(-half, half, 9))
    P = sol.surface(X, Y)
    assert np.max(np.abs(P - np.stack([X, Y, 0 * X], -1))) < 1e-12
    assert sol.height_range() > 2.0


def _roll(turn, h):
    """Tip-line error (mm) of a strip clamped across its width with b0 = [k, 0, 0] turning by ``turn``."""
    g = ArrayGeometry(rows=1, cols=5, pixel=9.0, gap=0.0, margin=0.0, pin=9.0)   # clamped across the width
    mdl = spline_model(g, h)
    m = mdl.shell
    L = g.half_extent[0]
    k = turn / (L - g.pin / 2)
    b0 = np.tile([k, 0.0, 0.0], (m.n_points, 1))
    x, _, _ = continuation(m, b0, None, NewtonOptions(), mdl.factoriser, SolverStats())
    s = np.linspace(g.pin / 2, L, 30)
    err = 0.0
    for sign in (1.0, -1.0):
        P = m.surface(x, sign * s, 0 * s)
        a = k * (s - g.pin / 2)
        err = max(err, float(np.max(np.hypot(P[:, 0] - sign * (g.pin / 2 + np.sin(a) / k),
                                             P[:, 2] - (1 - np.cos(a)) / k))))
    return err, L


def test_uniaxial_natural_curvature_rolls_both_halves_into_exact_arcs():
    """A cylinder is isometric to the plane: with b0 = [k, 0, 0] both free halves of a strip clamped
    across its width must roll into circular arcs of radius 1/k from the clamp's edges (large
    rotation: a quarter and a half turn each). The quadratic spline locks in membrane at coarse h
    on tight rolls (R = 5.7 mm for the half turn: 0.13 mm error at h = 1, 0.6 mm at h = 1.5;
    measured), and the error falls at least as h^2 from h = 1 to 0.5."""
    for turn in (np.pi / 2, np.pi):
        err, L = _roll(turn, 0.5)
        assert err < 0.005 * L, (turn, err)
    e1, _ = _roll(np.pi, 1.0)
    assert e1 / err > 4.0, (e1, err)


def test_small_voltage_matches_the_linear_morley_plate():
    from scipy.interpolate import RegularGridInterpolator

    from parmslab.fem.reference import linear_plate_morley
    V = 1e-4 * np.array([[1.0, 0.5], [-0.5, -1.0]])
    xs, ys, w = linear_plate_morley(SMALL, V, 0.0118, 0.375)
    X, Y = SMALL.sampling_grid(15)
    z_ref = RegularGridInterpolator((ys, xs), w)(np.column_stack([Y.ravel(), X.ravel()])).reshape(X.shape)
    sol = solve_sheet(V, geometry=SMALL, beta=0.0118, h=0.75, element="spline", stability=False,
                      options=NewtonOptions(xtol=1e-11))
    z = sol.grid(15)[..., 2]
    assert np.max(np.abs(z - z_ref)) < 0.02 * np.max(np.abs(z_ref))


STRIP2 = ArrayGeometry(rows=1, cols=2, margin=1.5)


def test_mesh_convergence_below_the_bifurcation():
    V = 0.2 * np.array([[0.8, -0.5]])
    st = mesh_convergence(V, STRIP2, ((1.0, 1), (0.5, 1), (0.25, 1)), n=12, element="spline")
    assert all(b == "ramp" for b in st.branch)
    assert st.height_range[-1] > 1.0                    # ten thicknesses: geometrically nonlinear
    assert st.grid_max[0] > 3.0 * st.grid_max[1]        # the grid error falls > 3x on halving h
    assert st.halving_change(1.0) < 0.01


def test_spline_and_triangle_shells_agree_at_large_deflection():
    """Two independent discretisations of the same shell energy, each on a fine mesh (measured: 1.7 %
    of max |z| apart at h = 0.25 mm; the bar is the issue's CalculiX cross-check bar, 3 %)."""
    V = 0.35 * np.array([[0.8, -0.5]])
    a = solve_sheet(V, geometry=STRIP2, h=0.25, element="spline", stability=False)
    b = solve_sheet(V, geometry=STRIP2, h=0.25, gap_elements=8, stability=False)
    za, zb = a.grid(12)[..., 2], b.grid(12)[..., 2]
    assert np.ptp(zb) > 1.5
    assert np.max(np.abs(za - zb)) < 0.03 * np.max(np.abs(zb))
    assert a.height_range() == pytest.approx(b.height_range(), rel=0.02)


def test_mirrored_voltages_give_the_mirrored_shape():
    V = 0.02 * np.array([[1.0, -0.3], [0.6, 0.2]])
    a = solve_sheet(V, geometry=SMALL, element="spline", stability=False).grid(9)
    b = solve_sheet(V[:, ::-1], geometry=SMALL, element="spline", stability=False).grid(9)
    scale = np.abs(a[..., 2]).max()
    assert np.max(np.abs(b[..., 2] - a[:, ::-1, 2])) < 1e-6 * scale
    assert np.max(np.abs(b[..., 0] + a[:, ::-1, 0])) < 1e-6 * scale


def test_stability_continuation_and_bad_input():
    V = np.array([[0.3, -0.2], [0.5, 0.1]])
    s = solve_sheet(V, geometry=SMALL, h=2.0, element="spline")
    assert s.element == "spline" and s.converged and s.stability > 0
    assert s.state.shape == (spline_model(SMALL, 2.0, gap_spans=1).shell.n_nodes, 3)
    assert s.deformed.shape == s.mesh.nodes.shape[:1] + (3,)
    again = solve_sheet(V, geometry=SMALL, h=2.0, element="spline", initial=s, stability=False)
    assert again.branch == "continued" and np.max(np.abs(again.grid(6) - s.grid(6))) < 1e-6
    with pytest.raises(ValueError, match="element must be 'triangle' or 'spline'"):
        solve_sheet(V, geometry=SMALL, element="quad")
    with pytest.raises(ValueError, match="initial was solved with element='spline'"):
        solve_sheet(V, geometry=SMALL, initial=s)
    from parmslab.fem import sheet_sensitivity
    with pytest.raises(ValueError, match="control points"):
        sheet_sensitivity(s, h=1.0)                     # not the solve's spline
    with pytest.raises(ValueError, match="ngauss"):
        spline_model(SMALL, 2.0, ngauss=4)
    with pytest.raises(ValueError, match="strictly increasing"):
        SplineAxis(np.array([0.0, 0.0, 1.0]))
    assert issubclass(FEMConvergenceError, RuntimeError)


def test_sensitivity_of_a_spline_solution_matches_central_differences():
    from parmslab.fem import sheet_sensitivity
    V = np.array([[0.6, -0.3], [0.2, 0.5]])
    opts = NewtonOptions(xtol=1e-10)
    s = solve_sheet(V, geometry=SMALL, h=2.0, element="spline", options=opts)
    assert s.stability > 0
    Jd = sheet_sensitivity(s, 6, h=2.0, component="displacement")
    J = sheet_sensitivity(s, 6, h=2.0)
    assert Jd.shape == (108, 4) and np.allclose(Jd.reshape(36, 3, 4)[:, 2], J)
    d = 1e-4
    for p in range(4):
        e = np.zeros(4)
        e[p] = d
        up = solve_sheet(V + e.reshape(2, 2), geometry=SMALL, h=2.0, element="spline", initial=s,
                         stability=False, options=opts).grid(6)
        um = solve_sheet(V - e.reshape(2, 2), geometry=SMALL, h=2.0, element="spline", initial=s,
                         stability=False, options=opts).grid(6)
        fd = ((up - um) / (2 * d)).reshape(-1)
        assert np.abs(fd - Jd[:, p]).max() < 1e-5 * np.abs(Jd[:, p]).max()
    assert np.abs(J).max() > 0.1


def test_fem_forward_with_the_spline_element():
    from parmslab.fem import FEMForward, sheet_sensitivity
    g = ArrayGeometry(rows=2, cols=2, margin=0.0)
    f = FEMForward(g, n=4, element="spline", h=1.5, follow=False)
    V = np.array([[0.1, -0.05], [0.08, 0.0]])
    s = solve_sheet(V, geometry=g, h=1.5, element="spline", stability=False)
    assert np.allclose(f.predict(V), s.grid(4)[..., 2], atol=1e-9)
    assert np.allclose(f.jacobian(V), sheet_sensitivity(s, 4, h=1.5), atol=1e-9)
