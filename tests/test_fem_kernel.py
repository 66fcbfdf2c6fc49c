"""The compiled element loop (parmslab.fem.kernel) against the NumPy reference path."""

from __future__ import annotations

import numpy as np
import pytest

from parmslab import ArrayGeometry, Laminate
from parmslab.fem import kernel
from parmslab.fem.mesh import strip_mesh
from parmslab.fem.sheet import sheet_model
from parmslab.fem.shell import ShellModel

pytestmark = pytest.mark.skipif(not kernel.HAVE_NUMBA, reason="numba not installed")


def _state(model, seed):
    rng = np.random.default_rng(seed)
    x = model.reference()
    X, Y = x[:, 0], x[:, 1]
    s = 0.05
    x = np.column_stack([np.sin(s * X) / s, Y * (1 + 0.01 * X), (1 - np.cos(s * X)) / s + 0.02 * X * Y])
    x += 0.01 * rng.standard_normal(x.shape)
    b0 = 0.1 * rng.standard_normal((model.mesh.n_tris, 3))
    return x, b0


def _both(model, x, b0, monkeypatch):
    monkeypatch.setenv("PARMSLAB_FEM_KERNEL", "numba")
    assert kernel.use_kernel()
    a = model.gradient_hessian(x, b0), model.gradient(x, b0), model.energy(x, b0)
    monkeypatch.setenv("PARMSLAB_FEM_KERNEL", "numpy")
    assert not kernel.use_kernel()
    b = model.gradient_hessian(x, b0), model.gradient(x, b0), model.energy(x, b0)
    return a, b


def _same_on_1_and_2_threads(model, x, b0):
    """The assembled energy, gradient and Hessian of ``model`` on 1 and 2 threads: bit-identical."""
    from parmslab.fem import linalg
    try:
        out = []
        for t in (1, 2):
            linalg.set_threads(t)
            out.append(model.gradient_hessian(x, b0))
    finally:
        linalg.set_threads(None)
    (ea, ga, Ka), (eb, gb, Kb) = out
    assert ea == eb and np.array_equal(ga, gb) and np.array_equal(Ka.data, Kb.data)
    return ea, ga, Ka


@pytest.mark.parametrize("which", ["strip", "sheet", "patch"])
def test_kernel_matches_numpy_path(which, monkeypatch):
    lam = Laminate()
    if which == "strip":      # clamped end: fixed DOFs go to the dropped bin
        model = ShellModel(strip_mesh(8.0, 4.0, 1.0), lam.membrane_stiffness, lam.bending_stiffness, lam.nu_eff)
    elif which == "sheet":    # the sheet with its pinned centre patch
        model = sheet_model(ArrayGeometry(rows=2, cols=2, margin=3.0)).shell
    else:                     # the patch membrane: the membrane gradient on all six stencil nodes
        model = sheet_model(ArrayGeometry(rows=2, cols=2, margin=3.0), membrane="patch").shell
        assert np.count_nonzero(model._G[:, 0:2, 3:]) > 0
    x, b0 = _state(model, 3)
    ((e1, g1, K1), gg1, E1), ((e0, g0, K0), gg0, E0) = _both(model, x, b0, monkeypatch)
    assert e1 == pytest.approx(e0, rel=1e-12) and E1 == pytest.approx(E0, rel=1e-12)
    scale = np.abs(g0).max()
    assert np.abs(g1 - g0).max() < 1e-11 * scale
    assert np.abs(gg1 - g1).max() < 1e-12 * scale
    assert K1.shape == K0.shape and K1.nnz == K0.nnz
    assert abs(K1 - K0).max() < 1e-12 * abs(K0).max()
    # the values really depend on the state (not a cached constant)
    x2, b2 = _state(model, 4)
    monkeypatch.setenv("PARMSLAB_FEM_KERNEL", "numba")
    assert abs(model.gradient_hessian(x2, b2)[2] - K1).max() > 1e-3 * abs(K1).max()


def test_partition_is_disjoint_complete_and_thread_count_independent():
    """The parallel element loop: every triangle once; groups of a stage share no node; the
    assembled energy, gradient and Hessian are bit-identical on 1 and 2 threads and agree with
    one serial group to round-off."""

    model = sheet_model(ArrayGeometry(rows=3, cols=3, margin=3.0)).shell
    st = model.mesh.stencil
    elems, groups, n_stages = kernel.partition(st, model.mesh.nodes[:, 0])
    assert n_stages == 2 and len(groups) - 1 == 2 * 4
    assert np.array_equal(np.sort(elems), np.arange(st.shape[0]))
    per = (len(groups) - 1) // n_stages
    for s in range(n_stages):
        seen = np.zeros(model.mesh.n_nodes, dtype=int)
        for c in range(s * per, (s + 1) * per):
            seen[np.unique(st[elems[groups[c]:groups[c + 1]]])] += 1
        assert seen.max() <= 1
    # too small a mesh, or strips narrower than a stencil: the trivial partition
    e1, g1, n1 = kernel.partition(st[:100], model.mesh.nodes[:, 0])
    assert n1 == 1 and np.array_equal(g1, [0, 100])
    x, b0 = _state(model, 5)
    ea, ga, Ka = _same_on_1_and_2_threads(model, x, b0)
    args = model._kernel_args(x, b0)
    e0, g0, d0 = kernel.assemble(*args, 2)                    # one serial group, element order
    assert e0 == pytest.approx(ea, rel=1e-13)
    assert np.abs(g0 - ga).max() < 1e-12 * np.abs(g0).max()
    assert np.abs(d0 - Ka.data).max() < 1e-12 * np.abs(d0).max()
    # symmetric to round-off (the coordinate blocks (p, i) are copied from (i, p))
    assert abs(Ka - Ka.T).max() < 1e-12 * abs(Ka).max()


@pytest.mark.parametrize("ngauss", [2, 3])
def test_wide_kernel_matches_the_spline_shells_numpy_path(monkeypatch, ngauss):
    """The width-9 loop (the spline shell: 3 x 3 control points, its ngauss x ngauss Gauss points
    summed per knot cell before the scatter) gives the NumPy path's energy, gradient and Hessian
    (per point, then summed per cell); the Hessian is exactly symmetric; the parallel partition over
    the cells is bit-identical on 1 and 2 threads; a mis-sized stencil is refused."""
    from parmslab.fem.spline import SplineShell

    lam = Laminate()
    g = ArrayGeometry(rows=3, cols=3, margin=3.0)
    shell = SplineShell(g, 1.0, lam.membrane_stiffness, lam.bending_stiffness, lam.nu_eff, ngauss=ngauss)
    assert shell.cells.shape == (shell.n_points // ngauss**2, ngauss**2)
    assert np.array_equal(np.sort(shell.cells.ravel()), np.arange(shell.n_points))
    rng = np.random.default_rng(7)
    x = shell.reference()
    X, Y = x[:, 0], x[:, 1]
    s = 0.05
    x = np.column_stack([np.sin(s * X) / s, Y * (1 + 0.01 * X), (1 - np.cos(s * X)) / s + 0.02 * X * Y])
    x += 0.01 * rng.standard_normal(x.shape)
    b0 = 0.1 * rng.standard_normal((shell.n_points, 3))
    monkeypatch.setenv("PARMSLAB_FEM_KERNEL", "numba")
    e1, g1, K1 = shell.gradient_hessian(x, b0)
    gg1, E1 = shell.gradient(x, b0), shell.energy(x, b0)
    monkeypatch.setenv("PARMSLAB_FEM_KERNEL", "numpy")
    e0, g0, K0 = shell.gradient_hessian(x, b0)
    gg0, E0 = shell.gradient(x, b0), shell.energy(x, b0)
    assert e1 == pytest.approx(e0, rel=1e-12) and E1 == pytest.approx(E0, rel=1e-12)
    scale = np.abs(g0).max()
    assert np.abs(g1 - g0).max() < 1e-11 * scale and np.abs(gg1 - gg0).max() < 1e-11 * scale
    assert K1.shape == K0.shape
    assert abs(K1 - K0).max() < 1e-12 * abs(K0).max()
    assert abs(K1 - K1.T).max() == 0.0            # every block's lower triangle is its upper's mirror
    monkeypatch.setenv("PARMSLAB_FEM_KERNEL", "numba")
    assert shell._parts[2] == 2                   # the control points split into parallel strips
    _same_on_1_and_2_threads(shell, x, b0)
    args = list(shell._kernel_args(x, b0))
    args[8] = args[8][:-1]                        # pos5 of the wrong length
    with pytest.raises(ValueError, match="pos5"):
        kernel.assemble(*args, 2, cells=shell.cells)
    with pytest.raises(ValueError, match="points per cell"):
        kernel.assemble(*shell._kernel_args(x, b0), 2, cells=shell.cells[:, :2])


def test_linear_strains_are_the_elements_own_at_zero_step_and_first_order_in_it():
    """``linear_strains(x, 0)`` are the element's Green-Lagrange membrane strains and curvature
    change (computed here independently from the NumPy quantities); along a step the
    linearisation error falls as the square of the step."""
    model = sheet_model(ArrayGeometry(rows=2, cols=2, margin=3.0)).shell
    x, b0 = _state(model, 11)
    own = model.linear_strains(x, np.zeros_like(x), b0)
    u = model._unum(x)                                    # [f0 (3), f1 (3), r_,xx r_,yy r_,xy per coordinate]
    f0, f1 = u[:, 0:6:2], u[:, 1:6:2]
    ref = np.column_stack([0.5 * ((f0 * f0).sum(1) - 1), 0.5 * ((f1 * f1).sum(1) - 1), 0.5 * (f0 * f1).sum(1),
                           model.curvature(x) - b0])
    assert np.abs(own - ref).max() < 1e-12 * np.abs(ref).max()
    dx = np.random.default_rng(12).standard_normal(x.shape)
    err = [np.abs(model.linear_strains(x, h * dx, b0) - model.linear_strains(x + h * dx, 0 * dx, b0)).max()
           for h in (1e-3, 1e-4)]
    assert 50 < err[0] / err[1] < 200


def test_geometric_strains_change_only_the_geometric_part_of_the_hessian():
    """With the element's own strains as ``geo`` the Hessian is the exact one; a uniform membrane
    strain added to them changes it by exactly the membrane geometric stiffness, assembled here
    independently (sum over triangles of area * S_ab * g_a g_b^T on each coordinate), and leaves
    the energy and the gradient alone; a bending-only change matters only with ``geo_mode`` 2."""
    model = sheet_model(ArrayGeometry(rows=2, cols=2, margin=3.0)).shell
    x, b0 = _state(model, 13)
    e0, g0, K0 = model.gradient_hessian(x, b0)
    own = model.linear_strains(x, np.zeros_like(x), b0)
    for mode in (1, 2):
        e1, g1, K1 = model.gradient_hessian(x, b0, geo=own, geo_mode=mode)
        assert e1 == e0 and np.array_equal(g1, g0) and abs(K1 - K0).max() < 1e-12 * abs(K0).max()
    eps = 1e-3
    geo = own.copy()
    geo[:, 0] += eps                                       # e00 + eps on every triangle
    e1, g1, K1 = model.gradient_hessian(x, b0, geo=geo, geo_mode=1)
    assert e1 == e0 and np.array_equal(g1, g0)
    A, nu = model.A, model.nu
    S00, S11 = A * eps, A * nu * eps                       # the stress of the added strain
    G = model._G                                            # (m, 5, 6): rows 0, 1 = d f0, d f1 / d x_node
    st, area = model.mesh.stencil, model.mesh.area
    n = model.mesh.n_dof
    Kd = np.zeros((n, n))
    for e in range(st.shape[0]):
        blk = area[e] * (S00 * np.outer(G[e, 0], G[e, 0]) + S11 * np.outer(G[e, 1], G[e, 1]))
        for i in range(3):
            idx = 3 * st[e] + i
            Kd[np.ix_(idx, idx)] += blk
    free = model.free
    Kd = Kd[np.ix_(free, free)]
    assert np.abs((K1 - K0).toarray() - Kd).max() < 1e-9 * np.abs(Kd).max()
    bend = own.copy()
    bend[:, 3:] += 0.05
    assert abs(model.gradient_hessian(x, b0, geo=bend, geo_mode=1)[2] - K0).max() < 1e-12 * abs(K0).max()
    assert abs(model.gradient_hessian(x, b0, geo=bend, geo_mode=2)[2] - K0).max() > 1e-6 * abs(K0).max()
    with pytest.raises(ValueError, match="geo_mode must be"):
        model.gradient_hessian(x, b0, geo=own, geo_mode=3)
    with pytest.raises(ValueError, match="geo must be"):
        model.gradient_hessian(x, b0, geo=own[:-1], geo_mode=1)
