"""Tests of the nonlinear shell FEM (parmslab.fem): derivatives, large rotations,
linear plate theory (scikit-fem Morley), symmetry, stability, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from parmslab import ArrayGeometry, Laminate
from parmslab.fem import FEMConvergenceError, NewtonOptions, solve_sheet, solve_strip
from parmslab.fem.mesh import sheet_mesh, strip_mesh
from parmslab.fem.shell import ShellModel

LAM = Laminate()
SMALL = ArrayGeometry(rows=2, cols=2, margin=3.0)


def _model(h=1.0, membrane="cst"):
    mesh = strip_mesh(8.0, 4.0, h)
    return ShellModel(mesh, LAM.membrane_stiffness, LAM.bending_stiffness, LAM.nu_eff, membrane=membrane)


def _random_state(model, seed=0):
    rng = np.random.default_rng(seed)
    x = model.reference()
    X = x[:, 0]
    # a finite bend + twist + noise: a generic large-deformation state
    x = np.column_stack([np.sin(0.2 * X) / 0.2, x[:, 1] * (1 + 0.01 * X), (1 - np.cos(0.2 * X)) / 0.2 + 0.05 * X * x[:, 1]])
    x += 0.01 * rng.standard_normal(x.shape)
    b0 = 0.1 * rng.standard_normal((model.mesh.n_tris, 3))
    return x, b0


@pytest.mark.parametrize("membrane", ["cst", "patch"])
def test_energy_numpy_matches_torch_and_vanishes_in_natural_state(membrane):
    m = _model(membrane=membrane)
    x, b0 = _random_state(m)
    assert m.energy(x, b0) == pytest.approx(m.energy_torch(x, b0), rel=1e-12)
    # rigid motion of the flat sheet has zero energy
    R = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]) @ np.array([[1, 0, 0], [0, 0.6, -0.8], [0, 0.8, 0.6]])
    xr = m.reference() @ R.T + [1.0, 2.0, 3.0]
    assert abs(m.energy(xr, np.zeros((m.mesh.n_tris, 3)))) < 1e-20


@pytest.mark.parametrize("membrane", ["cst", "patch"])
def test_gradient_and_hessian_match_finite_differences(membrane):
    m = _model(membrane=membrane)
    x, b0 = _random_state(m, 1)
    e, g, K = m.gradient_hessian(x, b0)
    rng = np.random.default_rng(2)
    d = rng.standard_normal(x.shape)
    d.reshape(-1)[np.setdiff1d(np.arange(x.size), m.free)] = 0.0
    eps = 1e-6
    fd = (m.energy(x + eps * d, b0) - m.energy(x - eps * d, b0)) / (2 * eps)
    assert fd == pytest.approx(g @ d.ravel(), rel=1e-6)
    gp = m.gradient(x + eps * d, b0)[m.free]
    gm = m.gradient(x - eps * d, b0)[m.free]
    Hd = K @ d.reshape(-1)[m.free]
    assert np.max(np.abs((gp - gm) / (2 * eps) - Hd)) < 1e-6 * np.max(np.abs(Hd))
    assert abs(K - K.T).max() < 1e-10 * abs(K).max()


@pytest.mark.parametrize("membrane", ["cst", "patch"])
@pytest.mark.parametrize("kl", [np.pi / 2, np.pi, 2 * np.pi])
def test_strip_rolls_into_exact_arc(kl, membrane):
    L = 54.0
    k = kl / L
    s = solve_strip(L, 4.5, curvature=k, h=1.0, membrane=membrane)
    x_ex, z_ex = np.sin(kl) / k, (1 - np.cos(kl)) / k
    err = np.hypot(s.tip[0] - x_ex, s.tip[1] - z_ex)
    assert err < 0.005 * L
    # and the whole mid-line lies on the circle of radius 1/k centred at (0, 1/k)
    c = s.centreline()
    r = np.hypot(c[:, 0], c[:, 1] - 1 / k)
    assert np.max(np.abs(r - 1 / k)) < 0.005 * L


@pytest.mark.parametrize("membrane", ["cst", "patch"])
def test_strip_arc_error_converges_at_second_order(membrane):
    L, k = 54.0, 2 * np.pi / 54.0
    errs = []
    for h in (2.0, 1.0):
        s = solve_strip(L, 4.0, curvature=k, h=h, membrane=membrane)
        errs.append(np.hypot(s.tip[0], s.tip[1]))
    rate = np.log2(errs[0] / errs[1])
    assert rate > 1.6


def test_free_plate_uniform_curvature_small_is_spherical():
    # tiny isotropic natural curvature k on a free plate pinned at its centre: linear
    # theory gives the stress-free cap z = k r^2 / 2 plus the small, log-decaying
    # disturbance of the flat clamped patch (w = A + B log r around a rigid inclusion)
    g = ArrayGeometry(rows=1, cols=1, pixel=20.0, gap=0.0, margin=0.0, pin=2.0)
    sol = solve_sheet([[1e-4]], geometry=g, h=1.0, stability=False, options=NewtonOptions(xtol=1e-10))
    k = LAM.natural_curvature(1e-4)
    x, y, z = sol.reference[:, 0], sol.reference[:, 1], sol.displacement[:, 2]
    r = np.hypot(x, y)
    out = r > 3.0
    A = np.column_stack([np.ones(out.sum()), r[out] ** 2 / 2, np.log(r[out])])
    c, *_ = np.linalg.lstsq(A, z[out], rcond=None)
    assert c[1] == pytest.approx(k, rel=0.01)
    assert np.max(np.abs(A @ c - z[out])) < 0.01 * np.max(np.abs(z))
    # isotropy: the cap is the same along x, y and the diagonal
    from parmslab.fem.sheet import interpolate_nodal
    t = np.linspace(3, 9.5, 8)
    zx = interpolate_nodal(sol.mesh, sol.displacement, t, 0 * t)[:, 2]
    zy = interpolate_nodal(sol.mesh, sol.displacement, 0 * t, t)[:, 2]
    zd = interpolate_nodal(sol.mesh, sol.displacement, t / np.sqrt(2), t / np.sqrt(2))[:, 2]
    assert np.max(np.abs(zx - zy)) < 1e-3 * np.max(np.abs(z))
    assert np.max(np.abs(zx - zd)) < 0.01 * np.max(np.abs(z))


def test_small_voltage_matches_linear_kirchhoff_plate_morley():
    from scipy.interpolate import RegularGridInterpolator

    from parmslab.fem.reference import linear_plate_morley
    rng = np.random.default_rng(3)
    V = 1e-4 * rng.choice([-1.0, -0.5, 0.5, 1.0], size=SMALL.shape)
    V[0, 1], V[1, 0] = 1e-4, -0.5e-4       # not symmetric under x <-> y: a transposed field would fail
    sol = solve_sheet(V, geometry=SMALL, stability=False, options=NewtonOptions(xtol=1e-11))
    xs, ys, w = linear_plate_morley(SMALL, V, 0.0118, 0.375)
    X, Y = SMALL.sampling_grid(15)
    z_fem = sol.grid(15)[..., 2]
    z_ref = RegularGridInterpolator((ys, xs), w)(np.column_stack([Y.ravel(), X.ravel()])).reshape(X.shape)
    assert np.max(np.abs(z_fem - z_ref)) < 0.02 * np.max(np.abs(z_ref))


def test_mirror_symmetry_small_deformation():
    rng = np.random.default_rng(4)
    g = ArrayGeometry(rows=3, cols=3, margin=3.0)
    V = 0.01 * rng.uniform(-1, 1, size=g.shape)
    a = solve_sheet(V, geometry=g, stability=False).grid(12)
    bx = solve_sheet(V[:, ::-1], geometry=g, stability=False).grid(12)
    by = solve_sheet(V[::-1, :], geometry=g, stability=False).grid(12)
    scale = np.abs(a[..., 2]).max()
    assert np.max(np.abs(bx[..., 2] - a[:, ::-1, 2])) < 1e-6 * scale
    assert np.max(np.abs(bx[..., 0] + a[:, ::-1, 0])) < 1e-6 * scale
    assert np.max(np.abs(by[..., 2] - a[::-1, :, 2])) < 1e-6 * scale
    assert np.max(np.abs(by[..., 1] + a[::-1, :, 1])) < 1e-6 * scale


def test_reversed_voltages_mirror_the_sheet_in_z_at_large_deformation():
    """V -> -V reflects the ramped equilibrium in the x-y plane (uz -> -uz, ux and uy unchanged),
    far into the nonlinear regime: the total displacement |u| cannot tell V from -V, so no
    inverse from it can recover the voltages' sign (the models study's inverse 'total' column)."""
    rng = np.random.default_rng(11)
    g = ArrayGeometry(rows=2, cols=2, margin=1.5)
    V = rng.uniform(-1, 1, size=g.shape)
    a = solve_sheet(V, geometry=g, stability=False)
    b = solve_sheet(-V, geometry=g, stability=False)
    ua, ub = a.grid(10), b.grid(10)
    scale = np.abs(ua[..., 2]).max()
    assert a.height_range() > 3.0                                  # well past small deflection
    assert np.max(np.abs(ub[..., 2] + ua[..., 2])) < 1e-9 * scale
    assert np.max(np.abs(ub[..., :2] - ua[..., :2])) < 1e-9 * scale
    assert np.allclose(np.linalg.norm(ua, axis=-1), np.linalg.norm(ub, axis=-1), rtol=0, atol=1e-9 * scale)


def test_equilibrium_is_a_local_energy_minimum():
    rng = np.random.default_rng(5)
    V = 0.3 * rng.uniform(-1, 1, size=SMALL.shape)
    sol = solve_sheet(V, geometry=SMALL)
    from parmslab.fem.sheet import sheet_model
    m = sheet_model(SMALL, 1.5)
    b0 = m.natural_curvature(sol.V, sol.beta)
    e0 = m.shell.energy(sol.deformed, b0)
    assert e0 == pytest.approx(sol.energy, rel=1e-9)
    assert e0 < m.shell.energy(m.shell.reference(), b0)
    free = m.shell.free
    for _ in range(5):
        d = np.zeros(sol.deformed.size)
        d[free] = 1e-3 * rng.standard_normal(free.size)
        assert m.shell.energy(sol.deformed + d.reshape(-1, 3), b0) > e0
    assert sol.stability > 0 and sol.stable


def test_single_pixel_is_bistable_and_rolls_into_a_cylinder():
    # an isotropic natural curvature far past the misfit-plate bifurcation: the
    # stable shapes are cylinders with curvature (1 + nu) k (the minimum of the
    # bending energy at zero transverse curvature), rolled along x or along y:
    # two distinct stable equilibria of equal energy for the same voltage
    g = ArrayGeometry(rows=1, cols=1, pixel=12.0, gap=0.0, margin=0.0, pin=1.0)
    k = LAM.natural_curvature(1.0)
    a = solve_sheet([[1.0]], geometry=g, h=1.0, stabilise=True)
    assert a.stability > 0
    from parmslab.fem.sheet import sheet_model
    shell = sheet_model(g, 1.0).shell
    bt = shell.curvature(a.deformed)
    r = np.hypot(*shell.mesh.centroid.T)
    bm = bt[r > 2.0].mean(axis=0)
    kap = np.linalg.eigvalsh([[bm[0], bm[2]], [bm[2], bm[1]]])
    k1, k2 = kap[np.argmax(np.abs(kap))], kap[np.argmin(np.abs(kap))]
    # (free-edge boundary layers lower the mean a little)
    assert k1 == pytest.approx((1 + LAM.nu_eff) * k, rel=0.07)
    assert abs(k2) < 0.2 * abs(k1)
    # the transposed shape is the other stable state
    P = a.reference
    key = {(round(x, 6), round(y, 6)): i for i, (x, y, _) in enumerate(P)}
    perm = np.array([key[(round(y, 6), round(x, 6))] for x, y, _ in P])
    xt = a.deformed[perm][:, [1, 0, 2]]
    b = solve_sheet([[1.0]], geometry=g, h=1.0, initial=xt)
    assert b.branch == "continued" and b.stability > 0
    assert b.energy == pytest.approx(a.energy, rel=1e-5)
    assert np.max(np.linalg.norm(b.deformed - a.deformed, axis=1)) > 1.0


def test_bad_input_raises_clear_errors():
    with pytest.raises(ValueError, match="NaN"):
        solve_sheet(np.full((6, 6), np.nan))
    with pytest.raises(ValueError, match=r"\[-1"):
        solve_sheet(np.full((6, 6), 1.5))
    with pytest.raises(ValueError, match="shape"):
        solve_sheet(np.zeros((5, 6)))
    with pytest.raises(ValueError, match="h must be"):
        solve_sheet(np.zeros((6, 6)), h=3.5)
    with pytest.raises(TypeError):
        solve_sheet(np.zeros((6, 6)), geometry="6x6")
    with pytest.raises(ValueError, match="beta"):
        solve_sheet(np.zeros((6, 6)), beta=float("nan"))
    with pytest.raises(ValueError, match="exactly one"):
        solve_strip(20.0, 5.0)
    with pytest.raises(ValueError, match="voltage"):
        solve_strip(20.0, 5.0, voltage=2.0)


def test_convergence_failure_reports_load_fraction():
    opts = NewtonOptions(max_iter=1, first_step=0.5, min_step=0.2, allow_snap=False)
    with pytest.raises(FEMConvergenceError) as ei:
        solve_sheet(np.ones(SMALL.shape), geometry=SMALL, options=opts)
    assert 0.0 <= ei.value.load_fraction < 1.0
    assert "load fraction" in str(ei.value)


def test_mesh_convergence_large_deformation_height_range_and_grid():
    """A strongly bent 2 x 2 sheet on the default mesh (h = 1.5 mm, 1 element per half gap), the
    halved one and a reference (h = 0.5 mm): the height range of the default mesh is within 2 %
    of the reference's (measured -1.5 %), the halved mesh's within 0.5 % (+0.2 %), and the grid
    error falls at least 2.5x on halving h (measured 0.27 -> 0.084 mm, 3.2x).

    The issue's criterion (< 1 % change of the height range on halving h) holds here from
    h = 0.75 mm on, not at the default mesh; with 2 elements per half gap (the default before
    2026-12-24) this pattern happened to pass it (+0.75 % against the reference) while two other
    patterns did not (+1.3 %, +1.8 %; docs/benchmarks.md, FEM)."""
    g = ArrayGeometry(rows=2, cols=2, margin=3.0)
    V = np.array([[1.0, -0.6], [0.3, 0.8]])
    a = solve_sheet(V, geometry=g, stability=False)
    b = solve_sheet(V, geometry=g, h=0.75, gap_elements=2, stability=False)
    r = solve_sheet(V, geometry=g, h=0.5, gap_elements=3, stability=False)
    assert r.height_range() > 5.0
    assert abs(a.height_range() - r.height_range()) < 0.02 * r.height_range()
    assert abs(b.height_range() - r.height_range()) < 0.005 * r.height_range()
    za, zb, zr = (s.grid(20)[..., 2] for s in (a, b, r))
    assert np.abs(za - zr).max() > 2.5 * np.abs(zb - zr).max()


def test_patch_membrane_gradient_is_exact_for_quadratics_and_the_cst_is_not():
    from parmslab.fem.mesh import quadratic_gradient_weights
    mesh = sheet_mesh(SMALL, 1.5)
    X, Y = mesh.nodes[:, 0], mesh.nodes[:, 1]
    f = 0.3 * X**2 - 0.2 * X * Y + 0.1 * Y**2 + 0.5 * X - Y + 2.0
    w = quadratic_gradient_weights(mesh.nodes, mesh.stencil, mesh.centroid)
    gp = np.einsum("mak,mk->ma", w, f[mesh.stencil])
    cx, cy = mesh.centroid[:, 0], mesh.centroid[:, 1]
    exact = np.column_stack([0.6 * cx - 0.2 * cy + 0.5, -0.2 * cx + 0.2 * cy - 1.0])
    assert np.abs(gp - exact).max() < 1e-9 * np.abs(exact).max()
    gc = np.einsum("mka,mk->ma", mesh.grad, f[mesh.tris])     # the triangle's own (linear) gradient
    assert np.abs(gc - exact).max() > 0.05


def test_the_two_membranes_discretise_one_shell():
    """membrane="patch" and "cst" differ only in the membrane strain's interpolation: at small
    voltages (pure bending) they give one plate, at large ones they agree on a fine mesh."""
    small = 1e-3 * np.array([[1.0, -0.6], [0.3, 0.8]])
    a, b = (solve_sheet(small, geometry=SMALL, stability=False, membrane=m).grid(10)[..., 2] for m in ("patch", "cst"))
    assert np.abs(a - b).max() < 1e-3 * np.abs(b).max()
    big = np.array([[1.0, -0.6], [0.3, 0.8]])
    a, b = (solve_sheet(big, geometry=SMALL, h=0.75, gap_elements=4, stability=False, membrane=m)
            for m in ("patch", "cst"))
    assert a.membrane == "patch" and b.membrane == "cst"
    za, zb = a.grid(10)[..., 2], b.grid(10)[..., 2]
    assert np.abs(za).max() > 3.0                                  # mm: large rotations
    assert np.abs(za - zb).max() < 0.03 * np.abs(zb).max()        # measured 1.9 %
    with pytest.raises(ValueError, match="membrane"):
        solve_sheet(small, geometry=SMALL, membrane="linear")


def test_mesh_convergence_rate_small_deformation():
    g = ArrayGeometry(rows=2, cols=2, margin=1.5)
    V = 1e-4 * np.array([[1.0, -0.6], [0.3, 0.8]])
    opts = NewtonOptions(xtol=1e-12)
    z = [solve_sheet(V, geometry=g, h=h, gap_elements=ge, stability=False, options=opts).grid(10)[..., 2]
         for h, ge in ((3.0, 1), (1.5, 2), (0.75, 4))]
    d1 = np.max(np.abs(z[0] - z[1]))
    d2 = np.max(np.abs(z[1] - z[2]))
    rate = np.log2(d1 / d2)
    assert rate > 0.8          # observed ~1 (curvature jumps at the pixel edges)
    assert d2 < 0.02 * np.max(np.abs(z[2]))


def test_continuing_from_a_solution_ramps_its_load_and_matches_the_ramp_on_a_unique_branch():
    """solve_sheet(V, initial=previous SheetSolution) ramps the natural curvature from the
    previous pattern's to the new one, starting at the previous shape; at small voltages
    (one branch) it reaches the ramp-from-flat equilibrium, and from the flat solution of
    V = 0 it *is* the ramp from flat."""
    g = ArrayGeometry(rows=2, cols=2, margin=0.0)
    V1 = np.array([[0.10, -0.05], [0.08, 0.02]])
    V2 = np.array([[-0.04, 0.09], [0.03, -0.07]])
    s1 = solve_sheet(V1, geometry=g, stability=False)
    c = solve_sheet(V2, geometry=g, initial=s1, stability=False)
    r = solve_sheet(V2, geometry=g, stability=False)
    assert c.branch == "continued" and c.load_path[0] == 0.0 and c.load_path[-1] == 1.0
    assert np.abs(c.deformed - r.deformed).max() < 1e-4
    flat = solve_sheet(np.zeros((2, 2)), geometry=g, stability=False)
    f = solve_sheet(V2, geometry=g, initial=flat, stability=False)
    assert np.abs(f.deformed - r.deformed).max() < 1e-9


def test_observed_order_recovers_a_known_power_law_and_refuses_bad_sizes():
    from parmslab.fem import observed_order
    for p_true, h in ((0.9, (1.5, 0.75, 0.5)), (2.0, (3.0, 1.5, 0.75)), (3.2, (1.0, 0.6, 0.3))):
        q = [22.0 - 0.7 * v ** p_true for v in h]
        p, lim = observed_order(h, q)
        assert p == pytest.approx(p_true, abs=1e-6) and lim == pytest.approx(22.0, abs=1e-6)
    # differences of opposite sign: no asymptotic range, no order
    assert all(np.isnan(observed_order((1.5, 0.75, 0.5), (1.0, 2.0, 1.5))))
    with pytest.raises(ValueError, match="decreasing"):
        observed_order((0.5, 0.75, 1.5), (1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="three"):
        observed_order((1.5, 0.75), (1.0, 2.0))


def test_mesh_convergence_study_compares_each_mesh_with_the_finest():
    from parmslab.fem import mesh_convergence
    g = ArrayGeometry(rows=2, cols=2, margin=1.5)
    V = 0.3 * np.array([[1.0, -0.6], [0.3, 0.8]])
    levels = ((3.0, 1), (1.5, 2), (1.0, 2), (0.75, 4))
    coarse = solve_sheet(V, geometry=g, h=3.0, gap_elements=1, stability=False)
    st = mesh_convergence(V, g, levels, n=10, solutions={(3.0, 1): coarse})
    assert st.h == (3.0, 1.5, 1.0, 0.75) and st.nodes[0] == coarse.mesh.n_nodes
    assert st.height_range[0] == pytest.approx(coarse.height_range())
    assert list(st.nodes) == sorted(st.nodes) and st.grid_max[-1] == 0.0
    # the grid error shrinks with h, faster than first order on halving 1.5 -> 0.75
    assert st.grid_max[0] > st.grid_max[1] > st.grid_max[2] > 0
    fine = solve_sheet(V, geometry=g, h=0.75, gap_elements=4, stability=False)
    assert st.halving_change(1.5) == pytest.approx(abs(st.height_range[1] - fine.height_range()) / fine.height_range())
    assert st.halving_change(1.0) is None
    # h0 = 3 with h0 / 2 = 1.5 and h0 / 3 = 1.0 present: the order of the height range from those three
    assert np.isfinite(st.order) and st.order > 0.5
    assert "| 3 | 1 |" in st.table() and "(reference)" in st.table()
    with pytest.raises(ValueError, match="coarse to fine"):
        mesh_convergence(V, g, ((1.5, 2), (3.0, 1)))
    with pytest.raises(ValueError, match="at least two"):
        mesh_convergence(V, g, ((1.5, 2),))


def test_bad_initial_shapes_and_a_pin_over_the_whole_sheet_are_refused_clearly():
    g = ArrayGeometry(rows=2, cols=2, margin=0.0)
    n = sheet_mesh(g).n_nodes
    with pytest.raises(ValueError, match="initial contains NaN"):
        solve_sheet(np.full((2, 2), 0.1), geometry=g, initial=np.full((n, 3), np.nan))
    with pytest.raises(TypeError, match="initial must be"):
        solve_sheet(np.full((2, 2), 0.1), geometry=g, initial="flat")
    with pytest.raises(ValueError, match="pin must leave part of the sheet free"):
        solve_sheet(np.full((2, 2), 0.2), geometry=ArrayGeometry(rows=2, cols=2, margin=0.0, pin=18.0))


@pytest.mark.parametrize("kw,err,match", [
    (dict(curvature="abc"), TypeError, "curvature must be a number"),
    (dict(curvature=[0.1]), TypeError, "curvature must be a number"),
    (dict(voltage=np.array([0.5, 0.2])), TypeError, "voltage must be a number"),
    (dict(voltage=0.5, beta="a"), TypeError, "beta must be a number"),
    (dict(voltage=0.5, beta=5.0), ValueError, r"beta must be in \[0, 1\]"),
    (dict(voltage=0.1, laminate="x"), TypeError, "laminate must be a parmslab.Laminate"),
    (dict(voltage=0.1, membrane="linear"), ValueError, "membrane must be one of"),
])
def test_solve_strip_bad_input_names_the_field(kw, err, match):
    with pytest.raises(err, match=match):
        solve_strip(20.0, 5.0, **kw)


def test_numpy_scalars_are_numbers():
    g = ArrayGeometry(rows=2, cols=2, margin=0.0)
    assert solve_sheet(np.zeros((2, 2)), geometry=g, beta=np.float32(0.0118), stability=False).converged
    with pytest.raises(TypeError, match="h must be a number"):
        solve_sheet(np.zeros((2, 2)), geometry=g, h="a")


def test_mixed_integration_point_newton_reaches_the_same_equilibrium():
    """``NewtonOptions(mixed=1 | 2)``: the geometric stresses carried as their own variables change
    the iterates, not the equilibrium (the residual is the exact gradient): a 2 x 2 sheet at large
    deformation ends on the default solver's shape; the option is a no-op for a model whose
    Hessian takes no geometric strains (the NumPy element path)."""
    from parmslab.fem import kernel
    if not kernel.HAVE_NUMBA:
        pytest.skip("numba not installed")
    V = np.array([[0.8, -0.3], [0.5, 0.9]])
    ref = solve_sheet(V, geometry=SMALL, stability=False)
    for mixed in (1, 2):
        s = solve_sheet(V, geometry=SMALL, stability=False, options=NewtonOptions(mixed=mixed))
        assert s.converged and s.branch == ref.branch
        assert np.abs(s.deformed - ref.deformed).max() < 1e-5
        assert s.iterations != ref.iterations or s.factorizations != ref.factorizations   # it did run mixed
    assert ref.height_range() > 3.0                                                       # large deformation
    for bad in (3, -1, True, 1.5):
        with pytest.raises(ValueError, match="mixed must be 0"):
            NewtonOptions(mixed=bad)


def test_the_load_step_schedules_reach_the_same_equilibrium_along_other_load_levels():
    """``load_steps="v1"`` (which made data/dataset) and ``"v3"`` (the default) ramp through other
    load levels to the same equilibrium of a 2 x 2 sheet at large deformation; ``v3`` starts with
    the smaller increment. Bad names and a schedule given twice are refused in one line."""
    from parmslab.fem.solver import DEFAULT_LOAD_STEPS, LOAD_STEPS
    assert DEFAULT_LOAD_STEPS == "v3" and NewtonOptions() == NewtonOptions.schedule("v3")
    assert all(NewtonOptions.schedule(k).min_step == v["min_step"] for k, v in LOAD_STEPS.items())
    V = np.array([[0.8, -0.3], [0.5, 0.9]])
    a = solve_sheet(V, geometry=SMALL, stability=False, load_steps="v1")
    b = solve_sheet(V, geometry=SMALL, stability=False)
    assert a.height_range() > 3.0 and a.branch == b.branch == "ramp"
    assert np.abs(a.deformed - b.deformed).max() < 1e-5
    assert a.load_path[1] == pytest.approx(LOAD_STEPS["v1"]["first_step"])
    assert b.load_path[1] == pytest.approx(LOAD_STEPS["v3"]["first_step"])
    c = solve_sheet(V, geometry=SMALL, stability=False, options=NewtonOptions.schedule("v1"))
    assert c.load_path == a.load_path
    with pytest.raises(ValueError, match="load_steps must be one of 'v1', 'v2', 'v3', got 'v9'"):
        solve_sheet(V, geometry=SMALL, load_steps="v9")
    with pytest.raises(ValueError, match="either as load_steps or in options"):
        solve_sheet(V, geometry=SMALL, load_steps="v1", options=NewtonOptions())
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match="grow_its must be an integer >= 1"):
            NewtonOptions(grow_its=bad)


def test_v3_passes_a_limit_point_to_v2s_equilibrium_with_fewer_factorisations():
    """On a random 6 x 6 pattern that snaps through on the ramp (sample 2 of the paper sampler,
    seed 123), ``v3`` (the limit point detected at an increment of 0.005) ends on ``v2``'s branch
    and equilibrium, after fewer halvings of the failing increments (measured: 131 against 162
    factorisations; 12 % fewer over 48 random samples, docs/benchmarks/fem_load_steps.md)."""
    from parmslab.dataset import sample_voltages
    V = sample_voltages(3, "paper", 123)[2]
    a = solve_sheet(V, stability=False, load_steps="v2")
    b = solve_sheet(V, stability=False)
    assert "snap" in a.branch and "snap" in b.branch
    assert np.abs(a.grid(20) - b.grid(20)).max() < 1e-4
    assert b.factorizations < 0.9 * a.factorizations
