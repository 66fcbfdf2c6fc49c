"""Tests of parmslab.control: constraints, projection, the MLP and optimisation inverses."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.optimize import minimize

from parmslab import ArrayGeometry
from parmslab.control import (InverseResult, _jacobian, check_constraints, inverse, neighbour_pairs,
                              project_voltages)
from parmslab.models import ForwardMLP, InverseMLP

torch.set_num_threads(1)
G = ArrayGeometry()


def random_forward(seed: int = 0, hidden=(64, 64), activation: str = "tanh") -> ForwardMLP:
    """An untrained forward MLP with random weights: a known smooth nonlinear map V -> z."""
    f = ForwardMLP(hidden=hidden, activation=activation, seed=seed, device="cpu")
    with torch.no_grad():
        f.module.y_std.fill_(3.0)              # a few mm of relief
    f.history = None
    return f


def steps(V):
    V = np.asarray(V)
    return np.concatenate([np.abs(np.diff(V, axis=0)).ravel(), np.abs(np.diff(V, axis=1)).ravel()])


# ------------------------------------------------------------ constraints
def test_neighbour_pairs_and_report():
    P = neighbour_pairs((6, 6))
    assert P.shape == (60, 2)
    assert all(abs(a // 6 - b // 6) + abs(a % 6 - b % 6) == 1 for a, b in P)
    V = np.zeros((6, 6))
    V[2, 3] = 1.0
    assert not check_constraints(V).satisfied          # a 1 V step violates the strict < 1 V
    assert check_constraints(V, neighbour_limit=1.01).satisfied
    V[0, 0] = -1.2
    rep = check_constraints(V)
    assert rep.n_violations == 4 + 1 + 2 and rep.v_min == -1.2 and rep.max_neighbour_step == pytest.approx(1.2)


def test_projection_is_feasible_and_euclidean():
    rng = np.random.default_rng(0)
    V = rng.uniform(-2, 2, (4, 6, 6))
    P = project_voltages(V)
    for v, p in zip(V, P):
        assert p.min() >= -1 and p.max() <= 1 and steps(p).max() < 1.0
        # independent check: SLSQP on ||x - v||^2 with the same constraints
        A = np.zeros((60, 36))
        pairs = neighbour_pairs((6, 6))
        A[np.arange(60), pairs[:, 0]], A[np.arange(60), pairs[:, 1]] = 1.0, -1.0
        L = 1.0 - 1e-3
        ref = minimize(lambda x: np.sum((x - v.ravel()) ** 2), np.zeros(36), jac=lambda x: 2 * (x - v.ravel()),
                       method="SLSQP", bounds=[(-1, 1)] * 36,
                       constraints=[{"type": "ineq", "fun": lambda x: np.concatenate([L - A @ x, L + A @ x])}],
                       options={"ftol": 1e-14, "maxiter": 500})
        assert np.linalg.norm(p.ravel() - v.ravel()) == pytest.approx(np.linalg.norm(ref.x - v.ravel()), abs=1e-5)
    ok = project_voltages(np.clip(V[0], -0.3, 0.3))
    assert np.allclose(ok, np.clip(V[0], -0.3, 0.3))    # feasible input is unchanged


def test_exact_projection_matches_the_dykstra_fallback(monkeypatch):
    """The exact least-distance solve (constraint generation over NNLS) and Dykstra's
    iteration (its fallback, forced here) give the same projection, batch or single; where
    they differ, the exact one is the nearer (Dykstra's stopping rule can end up to about
    the margin, 1e-3 V, early on a hard case: sample 0 here, checked against SLSQP)."""
    import parmslab.control as C

    rng = np.random.default_rng(31)
    V = np.concatenate([rng.uniform(-2, 2, (6, 6, 6)), rng.uniform(-1.1, 1.1, (6, 6, 6))])
    exact = project_voltages(V)
    single = np.stack([project_voltages(v, vmin=-0.8, vmax=0.9, neighbour_limit=0.5) for v in V])
    monkeypatch.setattr(C, "_ldp_qp", lambda H, g, A, b: np.full(H.shape[0], np.nan))
    dyk = project_voltages(V)
    dyk_single = np.stack([project_voltages(v, vmin=-0.8, vmax=0.9, neighbour_limit=0.5) for v in V])
    for a, b in ((exact, dyk), (single, dyk_single)):
        da = np.linalg.norm((a - V).reshape(len(V), -1), axis=1)
        db = np.linalg.norm((b - V).reshape(len(V), -1), axis=1)
        assert np.all(da <= db + 1e-9) and np.all(db - da < 1e-3 * da + 1e-12)
        assert np.median(np.abs(a - b).reshape(len(V), -1).max(axis=1)) < 1e-6
    for p in exact:
        assert check_constraints(p).satisfied
    for p in single:
        assert p.min() >= -0.8 and p.max() <= 0.9 and steps(p).max() <= 0.5 - 1e-3 + 1e-9


@pytest.mark.parametrize("group", ["none", "sign", "mirror", "d4", "d4+sign"])
def test_group_pass_matches_the_image_by_image_reference(group):
    """The one-pass group Jacobian and curvature (tangents in x's coordinates, images summed
    before the output layer where the group acts on the outputs by one sign) equal the image
    by image reference, with and without the forward pass's tape."""
    from parmslab.control import _numpy_net, _NumpySymmetric

    net = _numpy_net(random_forward(33, (40, 24), "silu"), group)
    rng = np.random.default_rng(34)
    x, c = rng.uniform(-0.8, 0.8, 36), rng.normal(size=400)
    if isinstance(net, _NumpySymmetric):
        J0, H0 = net.jac_curv_images(x, c)
        assert net.act.uniform == (group == "sign")
    else:
        J0, H0 = net.jac_curv_batch(x[None], c[None])
        J0, H0 = J0[0], H0[0]
    _, tape = net.forward(x, keep=True)
    for kw in ({}, {"tape": tape}):
        J, H = net.jac_curv(x, c, **kw)
        assert np.abs(J - J0).max() < 1e-5 * np.abs(J0).max()
        assert np.abs(H - H0).max() < 1e-5 * np.abs(H0).max()
        assert np.abs(net.jacobian(x, **kw) - J0).max() < 1e-5 * np.abs(J0).max()


def test_one_small_full_step_stops_the_gauss_newton_solver(monkeypatch):
    """With ``atol`` the solver stops after a full step that lowered the RMSE by at most atol:
    fewer Jacobians, and a final RMSE within a few atol of running on (``_STEP_ATOL = 0``)."""
    import parmslab.control as C

    f = random_forward(35)
    rng = np.random.default_rng(36)
    X, Y = G.sampling_grid(20)
    targets = [f.predict(project_voltages(rng.uniform(-0.9, 0.9, (6, 6)))) + 0.3 * np.sin(X / 9.0),
               np.where(X > 0, 3.0, -1.0), f.predict(project_voltages(rng.uniform(-0.9, 0.9, (6, 6))))]
    on = [inverse(t, "optimise", forward=f, warm_start="zeros", atol=0.02, return_result=True) for t in targets]
    monkeypatch.setattr(C, "_STEP_ATOL", 0.0)
    off = [inverse(t, "optimise", forward=f, warm_start="zeros", atol=0.02, return_result=True) for t in targets]
    assert sum(r.info["jacobians"] for r in on) < sum(r.info["jacobians"] for r in off)
    assert any("a full step lowered the RMSE" in r.message for r in on)
    assert not any("a full step lowered the RMSE" in r.message for r in off)
    for a, b in zip(on, off):
        assert a.constraints.satisfied and a.residual_rmse <= b.residual_rmse + 3 * 0.02


@pytest.mark.parametrize("solver", ["gn", "slsqp"])
def test_a_time_budget_returns_the_best_voltages_so_far(solver):
    """``budget``: no solver iteration (Gauss-Newton) or inner run (SLSQP) starts after it; the
    result is feasible, no worse than the warm start and flagged not converged; a generous budget
    changes nothing; bad budgets are refused. On the shipped pair and the saddle (many iterations)."""
    from parmslab.control import default_models
    from parmslab.targets import saddle

    fwd, inv = default_models()
    if fwd is None or inv is None:
        pytest.skip("no shipped models")
    t = saddle().grid(G, 20)
    kw = dict(forward=fwd, inverse_model=inv, solver=solver, return_result=True)
    free = inverse(t, "optimise", **kw)
    tight = inverse(t, "optimise", budget=1e-9, **kw)
    assert free.iterations > (1 if solver == "gn" else 6)
    assert tight.iterations == 1 if solver == "gn" else tight.iterations <= 6
    assert not tight.success and "time budget" in tight.message
    assert tight.constraints.satisfied and tight.residual_rmse <= tight.warm_start_rmse
    assert tight.residual_rmse > free.residual_rmse
    loose = inverse(t, "optimise", budget=60.0, **kw)
    assert np.array_equal(loose.V, free.V) and loose.success == free.success
    for bad in (0, -1.0, float("nan"), True, "1"):
        with pytest.raises(ValueError, match="budget must be a time > 0"):
            inverse(t, "optimise", forward=fwd, budget=bad)


def test_jacobian_matches_finite_differences():
    f = random_forward(1)
    m = f.torch_module()
    x = np.random.default_rng(2).uniform(-1, 1, 36)
    J = _jacobian(m, x)
    h = 1e-6
    with torch.no_grad():
        fd = np.stack([(m(torch.as_tensor(x + h * e).reshape(1, -1))[0] - m(torch.as_tensor(x - h * e).reshape(1, -1))[0]).numpy()
                       / (2 * h) for e in np.eye(36)], axis=1)
    assert np.allclose(J, fd, atol=1e-7 * np.abs(fd).max())


# --------------------------------------------------------------- optimise
def test_optimiser_recovers_a_reachable_target():
    f = random_forward(3)
    rng = np.random.default_rng(4)
    for _ in range(3):
        Vt = project_voltages(rng.uniform(-0.9, 0.9, (6, 6)))
        target = f.predict(Vt)
        r = inverse(target, "optimise", forward=f, warm_start="zeros", return_result=True)
        assert isinstance(r, InverseResult)
        assert r.residual_rmse < 1e-3 * np.abs(target).max()
        assert r.residual_rmse < 0.01 * r.warm_start_rmse
        assert r.constraints.satisfied and np.abs(r.V).max() <= 1 and steps(r.V).max() < 1
        assert np.allclose(r.surface, f.predict(r.V), atol=1e-5)


def test_optimiser_respects_constraints_on_unreachable_targets():
    f = random_forward(5)
    X, Y = G.sampling_grid(20)
    rng = np.random.default_rng(6)
    # a step, a letter-like bar pattern, and a surface made by voltages that break the limits
    Vbad = rng.choice([-1.6, 1.6], size=(6, 6))
    f_wide = ForwardMLP(hidden=(64, 64), activation="tanh", seed=5, vmin=-2, vmax=2)
    f_wide.module.load_state_dict(f.module.state_dict())
    targets = [np.where(X > 0, 4.0, -2.0), 3.0 * ((np.abs(X) < 6) | (np.abs(Y - 20) < 4)), f_wide.predict(Vbad)]
    for t in targets:
        r = inverse(t, "optimise", forward=f, warm_start="zeros", return_result=True)
        assert r.constraints.satisfied, r.constraints
        assert r.V.min() >= -1 and r.V.max() <= 1 and steps(r.V).max() < 1.0
        assert r.residual_rmse == pytest.approx(np.sqrt(np.mean((f.predict(r.V) - t) ** 2)), rel=1e-4)
        assert r.residual_rmse <= r.warm_start_rmse + 1e-12
        # no better than the optimum: compare with the best of many random feasible voltages
        cands = project_voltages(rng.uniform(-1, 1, (200, 6, 6)))
        best_random = np.sqrt(np.mean((f.predict(cands) - t) ** 2, axis=(1, 2))).min()
        assert r.residual_rmse < best_random


def test_free_offset_and_weights():
    f = random_forward(7)
    Vt = project_voltages(np.random.default_rng(8).uniform(-0.8, 0.8, (6, 6)))
    t = f.predict(Vt) + 5.0
    r = inverse(t, "optimise", forward=f, warm_start="zeros", free_offset=True, return_result=True)
    assert r.residual_rmse < 1e-3 and r.offset == pytest.approx(5.0, abs=1e-3)
    r0 = inverse(t, "optimise", forward=f, warm_start="zeros", return_result=True)
    assert r0.residual_rmse > 1.0
    w = np.ones((20, 20))
    w[:, :10] = 0.0
    t2 = f.predict(Vt)
    t2[:, :10] = 100.0                                   # masked nonsense
    rw = inverse(t2, "optimise", forward=f, warm_start="zeros", weights=w, return_result=True)
    assert rw.residual_rmse < 1e-2


def test_mlp_method_and_array_behaviour():
    f = random_forward(9)
    rng = np.random.default_rng(10)
    V = project_voltages(rng.uniform(-1, 1, (300, 6, 6)))
    inv = InverseMLP(hidden=(32,), max_epochs=3).fit(f.predict(V), V, progress=False)
    t = f.predict(V[0])
    Vm = inverse(t, "mlp", forward=f, inverse_model=inv)
    assert Vm.shape == (6, 6) and Vm.constraints.satisfied
    assert np.array_equal(np.asarray(Vm), project_voltages(inv.predict(t)))
    Vo = inverse(t, "optimise", forward=f, inverse_model=inv)
    assert Vo.residual_rmse <= Vm.residual_rmse + 1e-12
    # usable as a plain (6, 6) array
    d = Vo - np.zeros((6, 6))
    assert type(d) is np.ndarray and float(np.abs(Vo).max()) <= 1.0
    assert G.check_voltages(Vo).shape == (6, 6)
    assert torch.as_tensor(np.asarray(Vo)).shape == (6, 6)
    r = inverse(t, "optimize", forward=f, inverse_model=inv, return_result=True)
    assert np.asarray(r).shape == (6, 6) and r.method == "optimise"


def test_inverse_bad_input():
    f = random_forward(11)
    with pytest.raises(ValueError, match=r"\(20, 20\) z map"):
        inverse(np.zeros((10, 10)), "optimise", forward=f)
    with pytest.raises(ValueError, match="NaN"):
        inverse(np.full((20, 20), np.nan), "optimise", forward=f)
    with pytest.raises(TypeError, match=r"target must be real numbers \(mm\), got complex values"):
        inverse(np.zeros((20, 20)) + 1j, "optimise", forward=f)
    with pytest.raises(ValueError, match="method"):
        inverse(np.zeros((20, 20)), "gradient", forward=f)
    with pytest.raises(ValueError, match="needs an inverse model"):
        inverse(np.zeros((20, 20)), "mlp", forward=f)
    with pytest.raises(ValueError, match="vmin"):
        inverse(np.zeros((20, 20)), "optimise", forward=f, vmin=1, vmax=-1)
    with pytest.raises(ValueError, match="weights"):
        inverse(np.zeros((20, 20)), "optimise", forward=f, weights=np.zeros((20, 20)))
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match=r"maxiter must be an int in 1..100000"):
            inverse(np.zeros((20, 20)), "optimise", forward=f, maxiter=bad)
    with pytest.raises(ValueError, match="ftol must be a finite tolerance >= 0"):
        inverse(np.zeros((20, 20)), "optimise", forward=f, ftol=float("nan"))


def test_optimise_through_any_model_with_predict():
    """inverse(..., "optimise") also takes a model without torch (the plate, a device's own response)."""
    from parmslab.feedback import PlateSurrogate
    plate = PlateSurrogate(G, n=20, m=23)
    V_true = np.random.default_rng(3).uniform(-0.4, 0.4, G.shape)
    t = plate.predict(V_true)
    r = inverse(t, "optimise", forward=plate, return_result=True)
    assert r.constraints.satisfied and r.residual_rmse < 0.02 * np.abs(t).max()
    assert r.residual_rmse < r.warm_start_rmse
    V = inverse(t, "optimise", forward=plate, vmin=-0.2, vmax=0.2)
    assert np.abs(V).max() <= 0.2 + 1e-9 and check_constraints(V, -0.2, 0.2).satisfied
    with pytest.raises(ValueError, match="target"):
        inverse(np.zeros((5, 5)), "optimise", forward=plate)


@pytest.mark.parametrize("activation", ["silu", "relu", "tanh"])
@pytest.mark.parametrize("free_offset", [False, True])
def test_numpy_objective_matches_torch(activation, free_offset):
    from parmslab.control import _NumpyMLP, _NumpyObjective, _Objective

    f = ForwardMLP(hidden=(32, 16), activation=activation, seed=3, device="cpu")
    with torch.no_grad():
        f.module.y_std.fill_(3.0)
    m = f.torch_module(torch.float64)
    net = _NumpyMLP.build(m)
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, 36)
    t, w = rng.normal(size=400), rng.uniform(0.5, 1.5, 400)
    a, b = _Objective(m, t, w, free_offset), _NumpyObjective(net, t, w, free_offset)
    assert b.fun(x) == pytest.approx(a.fun(x), rel=1e-5)
    assert np.abs(b.jac(x) - a.jac(x)).max() < 1e-5 * np.abs(a.jac(x)).max()
    assert np.abs(net.jacobian(x) - _jacobian(m, x)).max() < 1e-5 * np.abs(_jacobian(m, x)).max()
    sa, ra, ca = a.evaluate(x)
    sb, rb, cb = b.evaluate(x)
    assert np.abs(sa - sb).max() < 1e-5 * np.abs(sa).max() and rb == pytest.approx(ra, rel=1e-5)
    assert cb == pytest.approx(ca, rel=1e-5, abs=1e-6)
    # a network with another layer type has no NumPy copy (torch path)
    m2 = torch.nn.Module()
    m2.net = torch.nn.Sequential(torch.nn.Linear(36, 4), torch.nn.Softplus(), torch.nn.Linear(4, 400))
    m2.x_mean = torch.zeros(36)
    assert _NumpyMLP.build(m2) is None


def test_numpy_copy_follows_retraining():
    from parmslab.control import _numpy_net

    f = random_forward(5)
    n1 = _numpy_net(f)
    assert _numpy_net(f) is n1                       # cached
    V = np.random.default_rng(1).uniform(-1, 1, (30, 6, 6))
    f.max_epochs = 2
    f.fit(V, np.random.default_rng(2).normal(size=(30, 20, 20)), progress=False)
    n2 = _numpy_net(f)
    x = np.zeros(36)
    assert np.allclose(n2.forward(x)[0], f.predict(x.reshape(6, 6)).ravel(), atol=1e-4)


def test_optimisation_averages_a_mirror_augmented_forward_model_over_its_group():
    """inverse(..., symmetry=None) optimises through the group average when the forward model was
    trained on mirror-augmented data (metadata "augment"), as the bare network otherwise; an
    explicit group overrides; the model's own predictions are untouched."""
    from parmslab.control import _objective_group, _numpy_net

    f = random_forward(7)
    t = f.predict(np.random.default_rng(3).uniform(-0.5, 0.5, (6, 6)))
    assert _objective_group(f, None) == "none"
    plain = inverse(t, "optimise", forward=f, warm_start="zeros", return_result=True)
    f.metadata["augment"] = "d4"
    assert _objective_group(f, None) == "d4" and _objective_group(f, "none") == "none"
    sym = inverse(t, "optimise", forward=f, warm_start="zeros", return_result=True)
    same = inverse(t, "optimise", forward=f, warm_start="zeros", symmetry="d4", return_result=True)
    assert np.allclose(sym.V, same.V) and not np.allclose(sym.V, plain.V, atol=1e-3)
    # the reported surface is the group average's, and the model still predicts as the bare network
    net = _numpy_net(f, "d4")
    assert np.allclose(sym.surface.ravel(), net.forward(sym.V.ravel())[0], atol=1e-5)
    assert f.symmetry == "none"
    # a student distilled with its symmetrised teacher's slopes is used bare; on values alone it is not
    f.metadata["distilled"] = {"teacher_symmetry": "d4", "sobolev": 1.0}
    assert _objective_group(f, None) == "none" and _objective_group(f, "d4") == "d4"
    f.metadata["distilled"] = {"teacher_symmetry": "d4", "sobolev": 0.0}
    assert _objective_group(f, None) == "d4"
    f.symmetry = "mirror"                                   # the model's own group wins
    assert _objective_group(f, None) == "mirror"
    with pytest.raises(ValueError, match="symmetry must be None or one of"):
        inverse(t, "optimise", forward=f, symmetry="c4")


# ------------------------------------------------------------ the solvers
def test_ldp_qp_solves_the_constrained_quadratic():
    """_ldp_qp against the KKT conditions and SLSQP on random strictly convex QPs with active rows."""
    from parmslab.control import _ldp_qp

    rng = np.random.default_rng(11)
    for _ in range(5):
        n, m = 8, 20
        M = rng.normal(size=(30, n))
        H = M.T @ M / 30 + 0.1 * np.eye(n)
        g = rng.normal(size=n) * 3
        A = rng.normal(size=(m, n))
        b = rng.uniform(0.0, 0.5, m)
        d = _ldp_qp(H, g, A, b)
        assert np.all(A @ d <= b + 1e-9)
        ref = minimize(lambda x: 0.5 * x @ H @ x + g @ x, np.zeros(n), jac=lambda x: H @ x + g, method="SLSQP",
                       constraints=[{"type": "ineq", "fun": lambda x: b - A @ x, "jac": lambda x: -A}],
                       options={"ftol": 1e-14, "maxiter": 500})
        f = lambda x: 0.5 * x @ H @ x + g @ x                              # noqa: E731
        assert f(d) == pytest.approx(f(ref.x), rel=1e-7, abs=1e-10)
        act = np.abs(A @ d - b) < 1e-8
        assert act.any()                                                # the test exercises active rows
        lam, *_ = np.linalg.lstsq(A[act].T, -(H @ d + g), rcond=None)   # H d + g + A_act^T lam = 0
        assert np.all(lam > -1e-7) and np.allclose(A[act].T @ lam, -(H @ d + g), atol=1e-7)


@pytest.mark.parametrize("solver", ["gn", "slsqp"])
def test_both_solvers_reach_the_optimum_under_the_constraints(solver):
    """Reachable targets are made exactly and unreachable ones to the same optimum by either solver;
    the Gauss-Newton solver needs several times fewer iterations (one Jacobian each)."""
    f = random_forward(12)
    rng = np.random.default_rng(13)
    X, Y = G.sampling_grid(20)
    Vt = project_voltages(rng.uniform(-0.9, 0.9, (6, 6)))
    for t in (f.predict(Vt), np.where(X > 0, 4.0, -2.0)):
        r = inverse(t, "optimise", forward=f, warm_start="zeros", solver=solver, return_result=True)
        ref = inverse(t, "optimise", forward=f, warm_start="zeros", solver="slsqp", maxiter=400, ftol=1e-12,
                      return_result=True)
        assert r.constraints.satisfied and r.info["solver"] == solver
        assert r.residual_rmse <= ref.residual_rmse * 1.01 + 1e-4
        if solver == "gn":
            assert r.info["jacobians"] <= r.iterations <= ref.iterations
    with pytest.raises(ValueError, match="solver must be one of"):
        inverse(t, "optimise", forward=f, solver="bfgs")


def test_batched_group_jacobian_matches_the_loop():
    from parmslab.control import _numpy_net

    f = random_forward(14)
    x = np.random.default_rng(15).uniform(-0.8, 0.8, 36)
    for group in ("mirror", "d4"):
        net = _numpy_net(f, group)
        assert np.allclose(net.jacobian(x), net.sym.jacobian(net.net.jacobian, x), atol=1e-5)
        f2 = random_forward(14)
        f2.symmetry = group
        assert np.allclose(net.jacobian(x), f2.jacobian(x.reshape(6, 6)), atol=1e-4)


def test_inverse_refuses_a_window_outside_the_models_and_non_numeric_bounds():
    f = ForwardMLP(geometry=ArrayGeometry(rows=2, cols=2), n=4, hidden=(8,))
    t = np.zeros((4, 4))
    with pytest.raises(ValueError, match="does not overlap the forward model's input window"):
        inverse(t, "optimise", forward=f, vmin=2.0, vmax=3.0)
    with pytest.raises(TypeError, match="vmin must be a number"):
        inverse(t, "optimise", forward=f, vmin="a")


@pytest.mark.parametrize("activation", ["silu", "relu", "tanh"])
@pytest.mark.parametrize("group", ["none", "sign", "d4+sign"])
def test_exact_curvature_term_matches_finite_differences(activation, group):
    """``jac_curv``: d^2 (c . y)/dx^2 of the NumPy network (and of its group average) is the
    finite-difference derivative of the exact gradient J^T c; J is the plain Jacobian."""
    from parmslab.control import _numpy_net

    net = _numpy_net(random_forward(21, (48, 32), activation), group)
    rng = np.random.default_rng(22)
    x, c = rng.uniform(-0.8, 0.8, 36), rng.normal(size=400)
    J, H = net.jac_curv(x, c)
    assert np.allclose(J, net.jacobian(x), atol=1e-6 * np.abs(J).max())
    h = 1e-2
    grad = lambda v: net.jacobian(v).T @ c  # noqa: E731
    Hn = np.stack([(grad(x + h * e) - grad(x - h * e)) / (2 * h) for e in np.eye(36)], axis=1)
    scale = np.abs(Hn).max()
    if activation == "relu":
        assert np.abs(H).max() == 0.0          # piecewise linear: no curvature (almost everywhere)
    else:
        assert scale > 0 and np.abs(H - Hn).max() < 2e-2 * scale
        assert np.abs(H - H.T).max() < 1e-5 * scale


def test_exact_model_beats_the_secant_model_on_a_large_residual_target():
    """On the shipped forward model and the saddle (no voltage makes it: a large residual),
    the exact residual curvature (NL2SOL's switch between it and Gauss-Newton's model) reaches
    a lower objective than the secant estimate in fewer Jacobians (measured: 12 against 34)."""
    import parmslab.control as C
    from parmslab.control import default_models
    from parmslab.targets import saddle

    fwd, inv = default_models()
    if fwd is None or inv is None:
        pytest.skip("no shipped models")
    t = saddle().grid(G, 20)
    kw = dict(forward=fwd, inverse_model=inv, return_result=True)
    exact = inverse(t, "optimise", **kw)
    old = C._EXACT
    try:
        C._EXACT = False
        secant = inverse(t, "optimise", **kw)
    finally:
        C._EXACT = old
    assert exact.residual_rmse < secant.residual_rmse
    assert exact.info["jacobians"] < secant.info["jacobians"]


def test_atol_stops_a_reachable_target_once_it_is_made():
    """The default stops at min(0.01 mm, 5e-4 x the height range); atol=0 runs to ftol."""
    f10 = random_forward(21)
    with torch.no_grad():
        f10.module.y_std.fill_(30.0)                             # targets of several mm
    rng = np.random.default_rng(22)
    for _ in range(3):
        Vt = project_voltages(rng.uniform(-0.9, 0.9, (6, 6)))
        t = f10.predict(Vt)
        tol = min(0.01, 5e-4 * float(t.max() - t.min()))
        d = inverse(t, "optimise", forward=f10, warm_start="zeros", return_result=True)
        z = inverse(t, "optimise", forward=f10, warm_start="zeros", atol=0, return_result=True)
        loose = inverse(t, "optimise", forward=f10, warm_start="zeros", atol=0.2, return_result=True)
        assert d.residual_rmse <= tol and "atol" in d.message, d.message
        assert z.residual_rmse < 0.1 * tol and z.iterations >= d.iterations
        assert loose.residual_rmse <= 0.2 and loose.iterations <= d.iterations
    for bad in (-1.0, float("nan"), "0.01", True):
        with pytest.raises(ValueError, match="atol must be"):
            inverse(t, "optimise", forward=f10, atol=bad)


def test_prior_pulls_the_optimum_towards_the_mlp_answer():
    """``prior`` adds lam * mean((V - V_mlp)^2): the default 0.3 from the MLP's answer, 0 otherwise."""
    import parmslab.control as C

    f = random_forward(23)
    with torch.no_grad():
        f.module.y_std.fill_(30.0)
    rng = np.random.default_rng(24)
    V = project_voltages(rng.uniform(-1, 1, (300, 6, 6)))
    inv = InverseMLP(hidden=(32,), max_epochs=3, seed=0).fit(f.predict(V), V, progress=False)
    t = f.predict(project_voltages(rng.uniform(-0.8, 0.8, (6, 6)))) + 2.0 * (G.sampling_grid(20)[0] > 0)
    kw = dict(forward=f, inverse_model=inv, return_result=True, atol=0)
    Vm = np.asarray(inverse(t, "mlp", forward=f, inverse_model=inv))
    free = inverse(t, "optimise", prior=0, **kw)
    assert free.info["prior"] == 0.0
    dflt = inverse(t, "optimise", **kw)
    assert dflt.info["prior"] == C.PRIOR == 0.3
    assert inverse(t, "optimise", warm_start="zeros", **kw).info["prior"] == 0.0
    dist, res = [], []
    for lam in (0.0, 0.3, 3.0, 300.0):
        r = free if lam == 0 else inverse(t, "optimise", prior=lam, **kw)
        assert r.constraints.satisfied
        dist.append(float(np.sqrt(np.mean((r.V - Vm) ** 2))))
        res.append(r.residual_rmse)
        # the solver minimised the regularised objective: no better point on the way to V_mlp
        def J(V):
            return float(np.mean((f.predict(V) - t) ** 2) + lam * np.mean((V - Vm) ** 2))
        for s in (0.05, 0.2):
            assert J(r.V) <= J((1 - s) * r.V + s * Vm) + 1e-9
    assert dist[0] > dist[1] > dist[2] > dist[3] and dist[3] < 0.05 * dist[0]
    assert res[0] <= res[1] <= res[2] <= res[3] <= inverse(t, "mlp", **kw).residual_rmse + 1e-9
    for bad in (-0.1, float("inf"), "1", True):
        with pytest.raises(ValueError, match="prior must be"):
            inverse(t, "optimise", forward=f, inverse_model=inv, prior=bad)
    with pytest.raises(ValueError, match="needs solver='gn'"):
        inverse(t, "optimise", forward=f, inverse_model=inv, prior=0.3, solver="slsqp")
