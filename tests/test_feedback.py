"""Closed-loop control (parmslab.feedback) on the virtual device."""

from __future__ import annotations

import numpy as np
import pytest

from parmslab import ArrayGeometry
from parmslab.control import check_constraints
from parmslab.device import DeviceError, VirtualDevice
from parmslab.device.stages import CrossbarPixels, PlateShape
from parmslab.feedback import (ClosedLoopResult, PlateSurrogate, closed_loop, dls_step, model_jacobian,
                               open_loop)
from parmslab.targets import dome, saddle, wave

G = ArrayGeometry()


@pytest.fixture(scope="module")
def plate_model():
    return PlateSurrogate(G, n=20, m=31)


def _device(unit=3, electrical="ideal", shape=None, **kw):
    return VirtualDevice(G, unit=unit, timescale=float("inf"), electrical=electrical,
                         shape=shape or PlateShape(m=31), **kw)


class _PredictOnly:
    """Hides everything but predict (forces the central-difference Jacobian)."""

    def __init__(self, m):
        self.m, self.n, self.geometry = m, m.n, m.geometry

    def predict(self, V):
        return self.m.predict(V)


# ------------------------------------------------------------------ Jacobian
def test_jacobian_torch_matches_central_differences():
    from parmslab.models import ForwardMLP
    fwd = ForwardMLP(G, n=8, hidden=(16, 16), device="cpu", seed=1)      # untrained: a smooth nonlinear map
    V = np.random.default_rng(0).uniform(-0.5, 0.5, G.shape)
    J = model_jacobian(fwd, V)
    Jfd = model_jacobian(_PredictOnly(fwd), V, step=1e-3)
    assert J.shape == (64, 36)
    scale = np.abs(J).max()
    assert scale > 0
    assert np.abs(J - Jfd).max() < 2e-3 * scale       # float32 predict in the differences


def test_plate_surrogate_is_the_plate_and_linear(plate_model):
    V = np.random.default_rng(1).uniform(-0.6, 0.6, G.shape)
    X, Y = G.sampling_grid(20)
    z_plate = PlateShape(m=31)(V, G, None).z(X, Y)
    assert np.allclose(plate_model.predict(V), z_plate, atol=1e-9 * max(1, np.abs(z_plate).max()))
    Jfd = model_jacobian(_PredictOnly(plate_model), V)
    assert np.allclose(Jfd, plate_model.jacobian(), atol=1e-8)


# ------------------------------------------------------------------ DLS step
def test_dls_step_unconstrained_is_least_squares():
    rng = np.random.default_rng(2)
    J = rng.standard_normal((50, 4))
    r = rng.standard_normal(50) * 0.01
    V = np.zeros((2, 2))
    Vn = dls_step(J, r, V, damping=0.0, neighbour_limit=None)
    ref = np.linalg.lstsq(J, r, rcond=None)[0]
    assert np.allclose(Vn.ravel(), ref, atol=1e-8)
    # damping shrinks the step
    Vd = dls_step(J, r, V, damping=0.5, neighbour_limit=None)
    assert np.linalg.norm(Vd) < np.linalg.norm(Vn)


def test_dls_step_respects_bounds_and_neighbour_limit(plate_model):
    J = plate_model.jacobian()
    V = np.zeros(G.shape)
    # an unreachable target: a checkerboard of +-50 mm pulls every pixel far out
    r = 50.0 * np.sign(np.sin(np.arange(400)))
    Vn = dls_step(J, r, V, damping=0.01)
    rep = check_constraints(Vn, -1.0, 1.0, 1.0)
    assert rep.satisfied, rep
    assert rep.max_neighbour_step < 1.0
    assert np.abs(Vn).max() > 0.5          # it did move


def test_dls_step_ignores_missing_points():
    rng = np.random.default_rng(3)
    J = rng.standard_normal((30, 3))
    x = np.array([0.1, -0.2, 0.05])
    r = J @ x
    r_bad = r.copy()
    r_bad[:5] = np.nan
    V = dls_step(J, r_bad, np.zeros((1, 3)), damping=0.0, neighbour_limit=None)
    assert np.allclose(V.ravel(), x, atol=1e-8)
    with pytest.raises(ValueError, match="no grid point"):
        dls_step(J, np.full(30, np.nan), np.zeros((1, 3)))


# ---------------------------------------------------------------- closed loop
@pytest.mark.parametrize("target", [dome(8.0), saddle(6.0), wave(3.0)], ids=["dome", "saddle", "wave"])
def test_closed_loop_reduces_rmse_on_a_different_unit(plate_model, target):
    """The unit (gain spread, pre-curvature, leakage) and the pixel charging differ from the model."""
    t = target.grid(G, 20)
    dev = _device(unit=3)
    r = closed_loop(t, dev, plate_model, n_iter=3, measure="grid")
    assert isinstance(r, ClosedLoopResult)
    k = 4 + (r.reapplied is not None)           # open loop, 3 corrections [, the best re-applied]
    assert r.n_iter == 3 and r.V.shape == (k, 6, 6) and r.measured.shape == (k, 20, 20) and r.rmse.shape == (k,)
    # the model alone reaches far better than the open-loop measurement: the device differs
    model_rmse = np.sqrt(np.mean((r.predicted[0] - t) ** 2))
    assert r.open_loop_rmse > 1.5 * model_rmse
    assert r.final_rmse < 0.75 * r.open_loop_rmse
    # what is left above the model's own floor (the target's unreachable part) at least halves
    assert r.final_rmse - model_rmse < 0.5 * (r.open_loop_rmse - model_rmse), (r.summary(), model_rmse)
    for rep, V in zip(r.constraints, r.V):
        assert rep.satisfied and check_constraints(V, -1, 1, 1.0).satisfied
        assert np.abs(V).max() <= 1.0 and rep.max_neighbour_step < 1.0


def test_closed_loop_dome_at_least_halves_rmse(plate_model):
    t = dome(8.0).grid(G, 20)
    r = closed_loop(t, _device(unit=5), plate_model, n_iter=3, measure="grid")
    assert r.improvement <= 0.5, r.summary()


def test_closed_loop_through_camera_chain(plate_model):
    from parmslab.device.stages import DepthCameraStage
    t = dome(8.0).grid(G, 20)
    cam = DepthCameraStage(width=320, height=200, clutter=1)
    dev = _device(unit=2, camera=cam)
    r = closed_loop(t, dev, plate_model, n_iter=2, measure="camera")
    assert np.isfinite(r.rmse).all()
    assert r.final_rmse < 0.6 * r.open_loop_rmse, r.summary()


@pytest.fixture(scope="module")
def small_mlp():
    """A small ForwardMLP trained on plate shapes (10 x 10 grid)."""
    from parmslab.models import ForwardMLP
    plate = PlateSurrogate(G, n=10, m=31)
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (400, 6, 6))
    fwd = ForwardMLP(G, n=10, hidden=(64,), device="cpu", seed=0, max_epochs=60, patience=20)
    return fwd.fit(X, plate.predict(X), progress=False)


def test_closed_loop_with_trained_mlp_uses_inverse(small_mlp):
    """A small ForwardMLP trained on plate shapes: V0 via control.inverse, Jacobian via autograd."""
    fwd = small_mlp
    t = dome(8.0).grid(G, 10)
    r = closed_loop(t, _device(unit=4), fwd, n_iter=3, measure="grid", V0="optimise")
    assert all(rep.satisfied for rep in r.constraints)
    assert r.final_rmse < 0.75 * r.open_loop_rmse, r.summary()


def test_dead_band_device_shrinks_window(plate_model):
    from parmslab.circuit import Crossbar
    el = CrossbarPixels(G)
    el.crossbar = Crossbar(G, blockers=True, ion_threshold=0.4)
    dev = _device(unit=1, electrical=el)
    r = closed_loop(saddle(6.0).grid(G, 20), dev, plate_model, n_iter=1, measure="grid")
    assert r.info["offset_V"] == pytest.approx(0.4)
    assert np.abs(r.V).max() <= 0.6 + 1e-9
    assert r.final_rmse < r.open_loop_rmse


class _FailingShape:
    def __init__(self, ok_calls):
        self.ok = ok_calls
        self.calls = 0
        self.plate = PlateShape(m=31)

    def __call__(self, V, g, prev):
        self.calls += 1
        if self.calls > self.ok:
            raise RuntimeError("snap-through: no convergence")
        return self.plate(V, g, prev)


def test_device_error_mid_loop_reports_iteration(plate_model):
    # shape solves (state carried, identified): the state before the open loop, the open loop,
    # correction 1; correction 2 fails
    dev = _device(unit=3, shape=_FailingShape(ok_calls=3))
    with pytest.raises(DeviceError, match="iteration 2") as ei:
        closed_loop(dome(8.0).grid(G, 20), dev, plate_model, n_iter=3, measure="grid", reset=False, identify=True)
    err = ei.value
    assert err.iteration == 2
    assert err.partial is not None and len(err.partial.rmse) == 2


def test_bad_input(plate_model):
    dev = _device()
    t = dome().grid(G, 20)
    with pytest.raises(ValueError, match="target"):
        closed_loop(np.zeros((10, 10)), dev, plate_model)
    with pytest.raises(ValueError, match="NaN"):
        closed_loop(np.full((20, 20), np.nan), dev, plate_model)
    with pytest.raises(ValueError, match="n_iter"):
        closed_loop(t, dev, plate_model, n_iter=-1)
    with pytest.raises(TypeError, match="forward_model"):
        closed_loop(t, dev, object())
    with pytest.raises(ValueError, match="measure"):
        closed_loop(t, dev, plate_model, measure="laser")

    class NoCamera:
        geometry = G

        def apply(self, schedule):
            pass
    with pytest.raises(TypeError, match="measure"):
        closed_loop(t, NoCamera(), plate_model)
    with pytest.raises(ValueError, match="V0"):
        closed_loop(t, dev, plate_model, V0=np.full((6, 6), 2.0))
    with pytest.raises(ValueError, match="damping"):
        dls_step(np.ones((3, 1)), np.ones(3), np.zeros((1, 1)), damping=-1.0)
    n_applied = len(dev.history)
    for bad in (float("nan"), float("inf"), 0.0, -1.0, 2.5, True, "1"):
        with pytest.raises(ValueError, match=r"gain must be a fraction of each correction in \(0, 2\]"):
            closed_loop(t, dev, plate_model, gain=bad)
    for bad in (float("nan"), -0.1, None):
        with pytest.raises(ValueError, match="damping must be a finite number >= 0"):
            closed_loop(t, dev, plate_model, damping=bad)
    assert len(dev.history) == n_applied          # refused before anything was applied


def test_open_loop_linear_model_is_constrained_least_squares(plate_model):
    V_true = np.random.default_rng(7).uniform(-0.4, 0.4, G.shape)
    t = plate_model.predict(V_true)
    V = open_loop(t, plate_model)
    assert np.allclose(plate_model.predict(V), t, atol=0.05 * np.abs(t).max())
    assert check_constraints(V).satisfied


# ------------------------------------------------------------- demo helpers
def test_random_voltages_obey_the_neighbour_limit_and_levels():
    from parmslab.feedback import random_voltages
    V = random_voltages(20, G, seed=5, vmin=-0.6, vmax=0.6)
    assert V.shape == (20, 6, 6)
    for v in V:
        rep = check_constraints(v, -0.6, 0.6, 1.0)
        assert rep.satisfied, rep
    assert np.allclose(np.round(V / 0.05) * 0.05, V, atol=1e-9)       # the paper's 0.05 V levels
    assert V.min() < -0.4 and V.max() > 0.4                            # spans the window
    assert not np.allclose(V[0], V[1])
    with pytest.raises(ValueError, match="k"):
        random_voltages(0, G)


def test_demo_forward_model_refuses_a_poor_shipped_model(tmp_path):
    import json
    from parmslab.feedback import demo_forward_model
    from parmslab.models import ForwardMLP
    p = ForwardMLP(G, hidden=(8,), device="cpu").save(tmp_path / "forward.pt")
    (tmp_path / "metrics.json").write_text(json.dumps({"evaluation": {"forward_r2": -1.0}}))
    m, why = demo_forward_model(str(p))
    assert isinstance(m, PlateSurrogate) and "R2" in why
    (tmp_path / "metrics.json").write_text(json.dumps({"evaluation": {"forward_r2": 0.99}}))
    m, why = demo_forward_model(str(p))
    assert not isinstance(m, PlateSurrogate) and hasattr(m, "torch_module")
    m, why = demo_forward_model(str(tmp_path / "none.pt"))
    assert isinstance(m, PlateSurrogate)


def test_forward_and_inverse_demo_on_the_plate_device(plate_model):
    from parmslab.feedback import forward_demo, inverse_demo
    V = np.random.default_rng(8).uniform(-0.5, 0.5, G.shape)
    # ideal unit and ideal pixels charged by 3 frames: the measurement approaches the plate
    d = forward_demo(V, _device(unit=None), plate_model, reference="plate", frames=3)
    assert d.vs_fem.rmse < 0.2 * (d.fem.max() - d.fem.min())
    assert np.corrcoef(d.fem.ravel(), d.ml.ravel())[0, 1] > 0.98      # plate m=45 vs the m=31 model
    steps = inverse_demo({"dome": dome(8.0).grid(G, 20), "wave": wave(3.0).grid(G, 20)},
                         lambda: _device(unit=2), plate_model, reference="plate")
    assert [s.name for s in steps] == ["dome", "wave"]
    for s in steps:
        assert check_constraints(s.V).satisfied
        assert np.isfinite(s.vs_sim.mae) and s.vs_target.rmse < np.sqrt(np.mean(s.target ** 2))


def test_safeguard_run_keeps_constraints_and_improves(plate_model):
    t = saddle(6.0).grid(G, 20)
    r = closed_loop(t, _device(unit=6), plate_model, n_iter=3, measure="grid", safeguard=True, gain=0.8)
    assert all(c.satisfied for c in r.constraints)
    assert r.rmse.min() < 0.8 * r.open_loop_rmse
    assert r.info["safeguard"] is True


# ------------------------------------------- identification and the fair criterion
def test_unit_estimate_identifies_lag_gain_and_offset():
    """A synthetic plant u' = m u + b V + c: the fit recovers memory and the per-pixel terms."""
    from parmslab.feedback import UnitEstimate
    rng = np.random.default_rng(4)
    m, b, c = 0.45, (1 - 0.45) * rng.uniform(0.85, 1.15, (6, 6)), rng.normal(0.0, 0.02, (6, 6))
    est = UnitEstimate.prior((6, 6))
    u = np.zeros((6, 6))
    for _ in range(4):
        V = rng.uniform(-0.8, 0.8, (6, 6))
        un = m * u + b * V + c + rng.normal(0, 0.003, (6, 6))
        est = est.update(u, V, un)
        u = un
    assert est.memory == pytest.approx(m, abs=0.05)
    assert np.abs(est.gain - b).max() < 0.05
    V = rng.uniform(-0.5, 0.5, (6, 6))
    assert np.abs(est.predict(u, V) - (m * u + b * V + c)).max() < 0.03
    # hold() gives the command that keeps the state
    assert np.allclose(est.predict(u, est.hold(u)), u, atol=1e-9)
    # masked pixels are no data: a wild value there changes nothing
    V2 = rng.uniform(-0.5, 0.5, (6, 6))
    un2 = m * u + b * V2 + c
    bad = un2.copy()
    bad[0, 0] = 50.0
    mask = np.ones((6, 6), bool)
    mask[0, 0] = False
    e1, e2 = est.update(u, V2, un2, mask), est.update(u, V2, bad, mask)
    assert np.allclose(e1.gain, e2.gain) and e1.memory == pytest.approx(e2.memory)


def test_equivalent_voltages_invert_the_model(plate_model):
    from parmslab.feedback import equivalent_voltages
    V = np.random.default_rng(5).uniform(-0.6, 0.6, G.shape)
    z = plate_model.predict(V)
    assert np.abs(equivalent_voltages(plate_model, z) - V).max() < 0.03
    z[:3, :3] = np.nan                                   # holes in the measurement: fitted where there is data
    u = equivalent_voltages(plate_model, z)
    ok = np.isfinite(z)
    assert np.sqrt(np.mean((plate_model.predict(u) - z)[ok] ** 2)) < 0.02 * np.abs(z[ok]).max()


def test_achievable_floor_is_zero_for_a_makeable_target_and_positive_for_a_letter():
    from parmslab.feedback import DeviceResponse, achievable
    from parmslab.targets import letter
    dev = _device(unit=7)
    resp = DeviceResponse(dev, 20)
    V = np.random.default_rng(6).uniform(-0.4, 0.4, G.shape)
    V = np.clip(V, -0.45, 0.45)
    t = resp.predict(V)                                  # made by this very unit
    a = achievable(t, dev)
    assert a.rmse < 0.02 * np.abs(t).max()
    assert check_constraints(a.V).satisfied
    tl = letter("P").grid(G, 20)
    al = achievable(tl, dev)
    assert 0.3 < al.rmse < np.sqrt(np.mean(tl ** 2))
    # the unit's own response differs from the ideal plate (gain spread, pre-curvature)
    ideal = PlateSurrogate(G, n=20, m=31)
    assert np.abs(resp.predict(V) - ideal.predict(V)).max() > 0.05


class _CubeShape:
    """A non-convex shape stage: the plate driven by the cube of the field (zero slope at 0 V)."""

    def __init__(self):
        self.plate = PlateShape(m=31)

    def __call__(self, V, geometry, previous=None):
        return self.plate(np.asarray(V, float) ** 3, geometry, previous)


def test_achievable_is_multi_start_and_keeps_the_best():
    """From zeros the cube stage has a zero Jacobian (a stationary point): Levenberg-Marquardt cannot
    move. The plate's inverse (and a given start) are starts too; the best is kept."""
    from parmslab.feedback import DeviceResponse, achievable
    dev = VirtualDevice(G, unit=None, timescale=float("inf"), electrical="ideal", shape=_CubeShape())
    Vt = np.full(G.shape, 0.7)
    Vt[:, :3] = 0.5
    t = DeviceResponse(dev, 20).predict(Vt)
    scale = float(np.sqrt(np.mean(t ** 2)))
    a = achievable(t, dev, refine=3)
    assert a.tried["zeros"] > 0.9 * scale                # stuck at the stationary point
    assert a.start != "zeros" and a.rmse < 0.15 * scale     # 10 LM steps on a cubic: not converged
    assert a.rmse == pytest.approx(min(a.tried.values()))
    assert check_constraints(a.V).satisfied
    # a start given by the caller (e.g. the open-loop voltages) is one of them
    b = achievable(t, dev, starts={"open loop": Vt}, refine=1)
    assert b.start == "open loop" and b.rmse < 1e-6 * scale
    with pytest.raises(ValueError, match="refine"):
        achievable(t, dev, refine=0)


def test_unit_estimate_gains_stay_in_the_unit_prior_range():
    """Data that would need a gain of 0.05 or 2.6 (a model error, not a unit) is held to the
    unit's plausible 0.7-1.3 (times 1 - memory); inside the range the fit is unchanged."""
    from parmslab.feedback import UnitEstimate
    rng = np.random.default_rng(8)
    b = np.full((6, 6), 1.0)
    b[0, 0], b[1, 1] = 2.6, 0.05
    for bounds, expect_lo, expect_hi in (((0.7, 1.3), 0.7, 1.3), ((0.0, 10.0), 0.0, 10.0)):
        est = UnitEstimate.prior((6, 6), gain_bounds=bounds)
        for _ in range(4):
            V = rng.uniform(-0.8, 0.8, (6, 6))
            est = est.update(np.zeros((6, 6)), V, b * V)
        lo, hi = expect_lo * (1 - est.memory), expect_hi * (1 - est.memory)
        assert est.gain.min() >= lo - 1e-12 and est.gain.max() <= hi + 1e-12
        if bounds == (0.7, 1.3):
            assert est.gain[0, 0] == pytest.approx(hi) and est.gain[1, 1] == pytest.approx(lo)
        else:                                            # unbounded: the data's own gains
            assert est.gain[0, 0] > 2.0 and est.gain[1, 1] < 0.3
        assert np.abs(est.gain[2:, 2:] - 1.0).max() < 0.05


def test_unit_estimate_memory_stays_in_its_physical_range():
    """Transitions that would need a memory of 0.95 (what the FEM device with the plate model and
    a dead band gave: the model error absorbed as a lag) are held to the frame's plausible
    0-0.6 (a PS frame charges ~85 %); a memory inside the range is still recovered; bad bounds raise."""
    from parmslab.feedback import UnitEstimate
    rng = np.random.default_rng(9)

    def fit(m, b, **kw):
        est = UnitEstimate.prior((6, 6), **kw)
        u = np.zeros((6, 6))
        for _ in range(5):
            V = rng.uniform(-0.8, 0.8, (6, 6))
            un = m * u + b * V
            est = est.update(u, V, un)
            u = un
        return est

    wide = fit(0.95, 0.05, memory_bounds=(0.0, 0.95), gain_bounds=(0.0, 10.0))
    assert wide.memory > 0.85                       # the data do say "all memory"
    est = fit(0.95, 0.05)
    assert est.memory <= 0.6 + 1e-12
    assert est.gain.min() >= 0.7 * (1 - est.memory) - 1e-12
    inside = fit(0.3, 0.7)
    assert inside.memory == pytest.approx(0.3, abs=0.03) and np.abs(inside.gain - 0.7).max() < 0.03
    with pytest.raises(ValueError, match="memory_bounds"):
        fit(0.3, 0.7, memory_bounds=(0.0, 1.0))


def _mismatched_model(factor=0.85):
    """The plate as a model whose curvature per volt is off by ``factor`` (like a surrogate of another sheet)."""
    from parmslab.laminate import DEFAULT_BETA, Laminate
    k = Laminate().curvature_per_volt(DEFAULT_BETA, mode="plate")
    return PlateSurrogate(G, n=20, m=31, kappa_per_volt=factor * k)


DEMO = ["dome", "saddle", "ridge", "wave", "letter_P", "letter_U"]


@pytest.fixture(scope="module")
def demo_targets():
    from pathlib import Path
    from parmslab.targets import load_all
    return load_all(Path(__file__).resolve().parents[1] / "data" / "targets", G, 20)


def _fair(r):
    """The criterion of the issue, made fair for targets no voltage can make.

    ``excess_k = sqrt(rmse_k^2 - floor^2)`` with ``floor`` the best RMSE any
    admissible voltages reach on this very unit (``feedback.achievable``): after 3
    corrections the excess is at most half the open loop's. For reachable targets
    (floor ~ 0) it is the plain ratio final / open-loop RMSE.
    """
    assert np.isfinite(r.floor) and r.floor >= 0
    return r.fair_improvement


@pytest.mark.parametrize("unit,factor", [(11, 0.85), (12, 1.15), (13, 1.0)])
def test_closed_loop_halves_the_excess_on_every_static_demo_target(demo_targets, unit, factor):
    """Each unit (gain spread, pre-curvature, leakage, charging lag), a model 15 % off or exact.

    The identified loop that carries the device state (``reset=False, identify=True``) meets the
    fair criterion on every target of the linear plate device. The default (every application
    from a reset, plain Jacobian steps; chosen on the FEM device) never ends worse than the open
    loop and meets it on the shapes; on the letters it converges to the *model's* optimum, not
    the unit's (letter U: excess 0.57-0.82 of the open loop's on these units), which the
    identified per-pixel gains correct."""
    model = _mismatched_model(factor)
    for name in DEMO:
        t = demo_targets[name]
        r = closed_loop(t, _device(unit=unit), model, n_iter=3, measure="grid", floor="device",
                        reset=False, identify=True)
        assert r.n_iter == 3 and all(c.satisfied for c in r.constraints)
        assert r.final_rmse < r.open_loop_rmse, (name, r.summary())
        assert _fair(r) <= 0.5, (name, unit, r.summary())
        if r.floor < 0.1:                               # reachable: the plain criterion of the issue
            assert r.improvement <= 0.5, (name, r.summary())
        d = closed_loop(t, _device(unit=unit), model, n_iter=3, measure="grid", floor=r.floor)
        assert d.info["reset"] == "each" and all(c.satisfied for c in d.constraints)
        assert d.final_rmse < d.open_loop_rmse, (name, d.summary())
        if not name.startswith("letter"):
            assert _fair(d) <= 0.5, (name, unit, d.summary())


@pytest.mark.parametrize("seq,unit", [("sequence1", 14), ("sequence2", 15)])
def test_closed_loop_on_a_dynamic_sequence_carries_state_and_estimate(demo_targets, seq, unit):
    """One device through the six steps: each step starts from the previous shape."""
    model = _mismatched_model(0.9)
    dev = _device(unit=unit)
    est = None
    for k in range(1, 7):
        t = demo_targets[f"{seq}_step{k}"]
        r = closed_loop(t, dev, model, n_iter=3, measure="grid", floor="device", estimate=est,
                        reset=False, identify=True)
        assert _fair(r) <= 0.5, (seq, k, r.summary())
        if est is not None:     # the open loop and 3 corrections added, less any measurement stepped back from
            assert len(r.estimate.transitions) == len(est.transitions) + 4 - len(r.info["step_backs"])
        est = r.estimate


def test_closed_loop_camera_chain_halves_the_excess(demo_targets):
    from parmslab.device.stages import DepthCameraStage
    model = _mismatched_model(0.9)
    for unit, name in ((16, "ridge"), (17, "letter_U")):
        dev = _device(unit=unit, camera=DepthCameraStage(width=256, height=160, clutter=1))
        r = closed_loop(demo_targets[name], dev, model, n_iter=3, measure="camera", floor="device",
                        reset=False, identify=True)
        assert np.isfinite(r.rmse).all()
        assert _fair(r) <= 0.5, (name, r.summary())


def test_identification_beats_the_plain_scheme_on_a_lagging_device(demo_targets):
    """Pixels charged part of the way per frame: stepping from the last command overshoots."""
    model = _mismatched_model(1.0)
    t = demo_targets["dome"]
    new = closed_loop(t, _device(unit=18), model, n_iter=3, measure="grid", reset=False, identify=True)
    old = closed_loop(t, _device(unit=18), model, n_iter=3, measure="grid", reset=False, identify=False,
                      safeguard=False)
    assert new.final_rmse < old.final_rmse
    assert new.estimate is not None and 0.0 <= new.estimate.memory <= 0.6
    assert old.estimate is None


class _NoReset:
    """A device without reset (like a serial link): apply and measure only."""

    def __init__(self, dev):
        self.dev, self.geometry = dev, dev.geometry

    def apply(self, sched, **kw):
        return self.dev.apply(sched, **kw)

    def measure_grid(self, n):
        return self.dev.measure_grid(n)


def test_default_resets_each_application_when_the_device_can_and_identifies_when_not(plate_model):
    """The default (chosen on the FEM device, docs/benchmarks/closed_loop_fem.md): every application
    from a reset, plain Jacobian steps; a device that cannot reset keeps its state and is identified."""
    t = dome(8.0).grid(G, 20)
    dev = _device(unit=5)
    resets = []
    reset0 = dev.reset
    dev.reset = lambda: (resets.append(1), reset0())[1]
    r = closed_loop(t, dev, plate_model, n_iter=2, measure="grid")
    assert r.info["reset"] == "each" and r.info["identify"] is False and r.estimate is None
    assert len(resets) == 3                         # before the open loop and each of the 2 corrections
    assert r.improvement <= 0.5, r.summary()
    nr = closed_loop(t, _NoReset(_device(unit=5)), plate_model, n_iter=2, measure="grid")
    assert nr.info["reset"] is False and nr.info["identify"] is True and nr.estimate is not None
    # an estimate passed in (a sequence) turns the identification on
    est = closed_loop(t, _device(unit=5), plate_model, n_iter=1, measure="grid", estimate=nr.estimate)
    assert est.info["identify"] is True
    with pytest.raises(ValueError, match="reset"):
        closed_loop(t, _device(unit=5), plate_model, n_iter=1, measure="grid", reset="sometimes")
    with pytest.raises(TypeError, match="identify"):
        closed_loop(t, _device(unit=5), plate_model, n_iter=1, measure="grid", identify="yes")


def test_ratchet_step_holds_or_crosses_zero():
    """On a ratchet device a positive pixel is lowered only by a level just below 0 V."""
    from parmslab.feedback import _CROSS, _moves, _ratchet_step
    J = np.eye(4)
    s = np.array([[0.5, 0.5], [-0.3, 0.0]])
    # the lag model wants: pixel 0 a little lower, pixel 1 much lower, pixel 2 higher, pixel 3 up
    V_lin = np.array([[0.45, 0.05], [0.2, 0.3]])
    resid = (V_lin - s).ravel()
    V = _ratchet_step(J, resid, s, V_lin, damping=0.0, weights=None, vmin=-0.6, vmax=0.6,
                      neighbour_limit=None, margin=1e-3, gain=1.0)
    assert V[0, 0] == 0.0                                 # held (crossing would lower it far too much)
    assert V[0, 1] == pytest.approx(-_CROSS)              # crosses 0 V: moves toward 0
    assert V[1, 0] > 0 and V[1, 1] > 0                    # positive levels raise them
    assert _moves(V, s)[1].all()


def test_fem_device_response_has_the_exact_jacobian_and_takes_effective_fields_beyond_1V():
    """DeviceResponse of an FEM-shaped device: the implicit-function Jacobian (through the
    unit's gains) against central differences of its own predictions; the FEM shape stage
    accepts an effective field beyond 1 V (a pixel with gain > 1 at full drive)."""
    from parmslab import ArrayGeometry
    from parmslab.device import VirtualDevice
    from parmslab.device.stages import FEMShape, Unit
    from parmslab.feedback import DeviceResponse
    g = ArrayGeometry(rows=2, cols=2, margin=0.0)
    unit = Unit(np.array([[1.25, 0.9], [1.1, 1.0]]), np.full((2, 2), 0.03))
    dev = VirtualDevice(g, unit=None, timescale=float("inf"), electrical="ideal", shape=FEMShape(n=9))
    dev.unit = unit                                          # a unit with a gain > 1.2
    resp = DeviceResponse(dev, 6)
    V = np.array([[0.3, -0.2], [0.1, 0.25]])
    J = resp.jacobian(V)
    assert J.shape == (36, 4)
    h = 2e-3
    Jfd = np.stack([(resp.predict(V + h * e.reshape(2, 2)) - resp.predict(V - h * e.reshape(2, 2))).ravel() / (2 * h)
                    for e in np.eye(4)], axis=1)
    assert np.abs(J - Jfd).max() < 2e-3 * np.abs(Jfd).max()
    assert np.abs(Jfd[:, 0]).max() > 0.1                      # a real response, mm/V
    stage = FEMShape(n=9)
    z1 = stage(np.full((2, 2), 1.0), g).grid(g, 6)[..., 2]
    z13 = stage(np.full((2, 2), 1.3), g).grid(g, 6)[..., 2]  # 1.3 V effective: no window error
    assert np.abs(z13).max() > np.abs(z1).max() * 1.05


class _Bistable:
    """A toy multistable sheet: the plate's response, but a pixel driven past 0.3 V flips the
    sheet onto a second branch (+4 mm bulge in the middle) where it stays until reset."""

    def __init__(self, model):
        self.geometry, self.model, self.flipped, self.V, self.resets = G, model, False, np.zeros(G.shape), 0

    def reset(self):
        self.flipped, self.V = False, np.zeros(G.shape)
        self.resets += 1

    def apply(self, V):
        self.V = np.asarray(V, float)
        self.flipped |= bool(np.abs(self.V).max() > 0.3)

    def measure_grid(self, n):
        z = 1.3 * self.model.predict(self.V)          # the model under-predicts by 30 %
        if self.flipped:
            X, Y = G.sampling_grid(n)
            z = z + 4.0 * np.exp(-(X ** 2 + Y ** 2) / 200.0)
        return z


def test_trust_region_bounds_the_predicted_change_and_step_back_leaves_a_jumped_branch(plate_model):
    """The trust region caps each correction's predicted change; a correction that carries the
    sheet onto another branch (the measured change far from the prediction, error up) is undone
    by a reset and the best voltages, and the loop then ends better than without it."""
    rng = np.random.default_rng(3)
    Vt = np.clip(rng.normal(0, 0.2, G.shape), -0.25, 0.25)   # reachable without a flip
    t = 1.3 * plate_model.predict(Vt)
    runs = {}
    for sb in (True, False):
        dev = _Bistable(plate_model)
        runs[sb] = closed_loop(t, dev, plate_model, n_iter=4, V0=np.zeros(G.shape), measure="grid",
                               plan=lambda V: V, reset=False, identify=False, safeguard=False, gain=1.6,
                               trust=3.0, step_back=sb)
    r = runs[True]
    for size, radius in zip(r.info["predicted_change_mm"], r.info["trust_mm"]):
        assert size <= radius * 1.05 + 1e-9
    assert r.info["step_backs"], "the flip was not detected"
    assert runs[False].final_rmse > 0.5               # without stepping back it stays on the bulge
    assert r.final_rmse < 0.5 * runs[False].final_rmse
    with pytest.raises(ValueError, match="trust"):
        closed_loop(t, _Bistable(plate_model), plate_model, n_iter=1, measure="grid", plan=lambda V: V, trust=-1.0)



class _LinearDevice:
    """A device whose surface is a known linear map of the applied voltages, not the model's:
    pixels wired in another order (two swapped pairs) and per-pixel gains 0.6-1.4."""

    def __init__(self, model, geometry):
        self.geometry, self.V, self.resets, self.applied = geometry, np.zeros(geometry.shape), 0, 0
        perm = np.arange(geometry.rows * geometry.cols)
        perm[[0, 1]], perm[[7, 8]] = perm[[1, 0]], perm[[8, 7]]
        gains = np.array([1.4, 0.6, 1.0, 1.3, 0.8, 1.0, 0.7, 1.2, 1.0])
        self.A = model.G[:, perm] * gains[None, :]

    def reset(self):
        self.V = np.zeros(self.geometry.shape)
        self.resets += 1

    def apply(self, V):
        self.V = np.asarray(V, float)
        self.applied += 1

    def measure_grid(self, n):
        return (self.A @ self.V.ravel()).reshape(n, n)


def _linear_case():
    g = ArrayGeometry(rows=3, cols=3)
    model = PlateSurrogate(g, n=12, m=23)
    Vt = np.random.default_rng(1).uniform(0.1, 0.4, g.shape)
    dev = _LinearDevice(model, g)
    return g, model, dev, (dev.A @ Vt.ravel()).reshape(12, 12)


def test_broyden_update_learns_the_device_where_the_plain_step_stalls():
    """On a device whose response is a known linear map different from the model's, the plain
    step converges to the model's fixed point slowly or not at all; the Broyden-updated Jacobian
    (``update="broyden"``) learns the measured changes and reaches the target."""
    g, model, dev, t = _linear_case()
    plain = closed_loop(t, dev, model, 5, measure="grid", plan=lambda V: V, update=None, keep_best=False)
    bro = closed_loop(t, _LinearDevice(model, g), model, 5, measure="grid", plan=lambda V: V, update="broyden",
                      keep_best=False)
    assert plain.info["update"] is None and bro.info["update"] == "broyden"
    assert len(bro.info["broyden_updates"]) == 5 and max(bro.info["broyden_updates"]) > 0
    assert plain.rmse[1:].min() > 0.5 * plain.open_loop_rmse, plain.summary()
    assert bro.final_rmse < 0.35 * bro.open_loop_rmse, bro.summary()
    assert all(c.satisfied for c in bro.constraints)
    # the update is the secant condition: the updated Jacobian reproduces a measured change
    from parmslab.feedback.loop import BROYDEN_DELTA, _broyden
    J = model.G.copy()
    dV = np.full(g.shape, 0.3)
    dz = (dev.A @ dV.ravel()).reshape(12, 12)
    J1, rel = _broyden(J, dV, dz)
    d = dV.ravel()
    assert rel > 0
    np.testing.assert_allclose(J1 @ d - J @ d, (dz.ravel() - J @ d) * (d @ d) / (d @ d + BROYDEN_DELTA ** 2))
    assert _broyden(J, np.full(g.shape, 1e-4), dz)[1] == 0.0          # a tiny step is skipped
    with pytest.raises(ValueError, match="update"):
        closed_loop(t, dev, model, 1, measure="grid", plan=lambda V: V, update="secant")
    with pytest.raises(ValueError, match="identify"):
        closed_loop(t, dev, model, 1, measure="grid", plan=lambda V: V, update="broyden", identify=True)


def test_keep_best_ends_on_the_best_measured_voltages():
    """When the last correction is not the best, the best voltages are applied again (from a
    reset) and the result says so; the final state is then the best one."""
    g, model, dev, t = _linear_case()
    runs = {kb: closed_loop(t, _LinearDevice(model, g), model, 3, measure="grid", plan=lambda V: V, update=None,
                            keep_best=kb)
            for kb in (False, True)}
    off, on = runs[False], runs[True]
    np.testing.assert_allclose(on.rmse[:4], off.rmse)                   # the same run up to there
    j = int(np.argmin(off.rmse))
    assert j < 3, "this case should end worse than its best (else the test does not test)"
    assert off.reapplied is None and off.info["final"] == "last correction" and off.final_from == 3
    assert on.reapplied == j and on.final_from == j and on.info["final"] == f"re-applied iteration {j}"
    assert on.n_iter == 3 and len(on.rmse) == 5 and on.final == 4 and on.best == j
    np.testing.assert_allclose(on.V[-1], on.V[j])
    assert on.final_rmse == pytest.approx(off.rmse[j])                  # a noise-free device: the same surface
    assert "re-applied" in on.summary()
    r = closed_loop(t, _LinearDevice(model, g), model, 3, measure="grid", plan=lambda V: V, update="broyden")
    if r.rmse[-1] == r.rmse.min():
        assert r.reapplied is None and r.final_from == r.final


def test_closed_loop_on_the_fem_device_halves_a_reachable_target():
    """A reachable target on the FEM-shaped device (3 x 3 pixels, unit 1, ideal electronics):
    the nominal FEM's surface at known voltages (a cylinder-like gradient 0.2-0.7 V, one branch),
    which the unit (gain spread, +0.03 V pre-curvature, pixels charged to ~0.72 of the level in
    one frame) makes only after corrections. From those voltages, 3 corrections at least halve
    the RMSE, with the default controller (the plate surrogate, Broyden-updated) and with the
    nominal FEM's exact Jacobian. (A pattern near the sheet's bifurcation, e.g. random
    0.15-0.45 V, jumps branches between nearby voltages from flat, and at 0.05-0.2 V the open
    loop is already at the 0.1 mm measurement noise: neither is a test of the loop.)"""
    from parmslab.feedback import demo_device
    from parmslab.fem import FEMForward
    g = ArrayGeometry(rows=3, cols=3)
    Vt = np.array([[0.7, 0.45, 0.2]] * 3)
    t = FEMForward(g, 20).predict(Vt)
    assert np.ptp(t) > 3.0                               # mm: a real shape, not noise
    for model, kw in ((PlateSurrogate(g, n=20), {}), (FEMForward(g, 20), dict(update=None))):
        dev = demo_device("ideal", unit=1, shape="fem", camera=None, geometry=g)
        r = closed_loop(t, dev, model, 3, V0=Vt, measure="grid", **kw)
        assert r.open_loop_rmse > 0.3, r.summary()      # the unit differs: the open loop misses
        assert r.n_iter == 3 and all(c.satisfied for c in r.constraints)
        assert r.improvement <= 0.5, (type(model).__name__, r.summary())


class _Cubic:
    """A nonlinear model: the plate's response to ``V + 0.5 V^3`` (no torch: the generic inverse)."""

    def __init__(self, plate):
        self.plate, self.n, self.geometry = plate, plate.n, plate.geometry

    def predict(self, V):
        V = np.asarray(V, float)
        return self.plate.predict(V + 0.5 * V ** 3)


class _OffsetDevice:
    """The model's own response plus a fixed surface the model does not know (a pre-curvature)."""

    def __init__(self, model, offset):
        self.model, self.offset, self.geometry = model, offset, model.geometry
        self.V = np.zeros(model.geometry.shape)

    def reset(self):
        self.V = np.zeros(self.geometry.shape)

    def apply(self, V):
        self.V = np.asarray(V, float)

    def measure_grid(self, n):
        return self.model.predict(self.V[None])[0] + self.offset


def test_defect_correction_removes_a_defect_the_model_does_not_know():
    """``step="defect"``: the measured defect at the start voltages shifts the target and the
    (nonlinear) model is inverted again. On a device that is the model plus a fixed surface, the
    first defect is that surface exactly and the corrections reach the target (the Jacobian step
    of the same loop is compared); the answer obeys the constraints."""
    g = ArrayGeometry(rows=3, cols=3)
    model = _Cubic(PlateSurrogate(g, n=12, m=23))
    Vt = np.array([[0.5, 0.3, 0.1], [0.4, 0.6, 0.2], [0.2, 0.35, 0.5]])
    X, Y = g.sampling_grid(12)
    c = 0.4 * (X / 27.0) ** 2 - 0.2 * Y / 27.0              # mm: a bowl and a tilt the model lacks
    t = model.predict(Vt[None])[0] + c
    r = closed_loop(t, _OffsetDevice(model, c), model, 3, V0=np.zeros(g.shape), measure="grid",
                    plan=lambda V: V, step="defect")
    assert r.info["step"] == "defect" and r.info["update"] is None
    assert r.info["defect_rmse_mm"][0] == pytest.approx(float(np.sqrt(np.mean(c ** 2))), rel=1e-9)
    assert r.final_rmse < 0.02 * r.open_loop_rmse, r.summary()
    assert all(rep.satisfied for rep in r.constraints)
    jac = closed_loop(t, _OffsetDevice(model, c), model, 3, V0=np.zeros(g.shape), measure="grid",
                      plan=lambda V: V)
    assert r.final_rmse < jac.final_rmse, (r.summary(), jac.summary())
    for bad, match in ((dict(step="newton"), "step"), (dict(step="defect", identify=True), "identify"),
                       (dict(step="defect", update="broyden"), "broyden")):
        with pytest.raises(ValueError, match=match):
            closed_loop(t, _OffsetDevice(model, c), model, 1, measure="grid", plan=lambda V: V, **bad)


def test_defect_correction_with_a_trained_mlp_uses_its_inverse(small_mlp):
    """With a ForwardMLP as the model the defect step goes through ``control.inverse``
    (warm-started from the best voltages): the loop improves on a unit that differs from it."""
    fwd = small_mlp
    t = dome(8.0).grid(G, 10)
    r = closed_loop(t, _device(unit=4), fwd, n_iter=3, measure="grid", V0="optimise", step="defect")
    assert all(rep.satisfied for rep in r.constraints)
    assert len(r.info["defect_rmse_mm"]) == 3
    assert r.final_rmse < 0.75 * r.open_loop_rmse, r.summary()


@pytest.mark.parametrize("electronics", ["ideal", "deadband"])
def test_drive_model_predicts_the_devices_pixel_states_and_chains_the_jacobian(electronics, plate_model):
    from parmslab.feedback import DriveModel, demo_device, device_offset, model_jacobian, random_voltages
    from parmslab.scan import progressive
    dev = demo_device(electronics, unit=1, shape="plate", camera=None)
    m = DriveModel(plate_model, dev)
    V = np.clip(random_voltages(1, dev.geometry, seed=5)[0], m.vmin, m.vmax)
    dev.reset()
    dev.apply(progressive(V, 3.0, offset=device_offset(dev)))
    assert np.sqrt(np.mean((m.pixels(V) - dev.state.pixel) ** 2)) < 0.01       # the nominal drive is the unit's
    assert np.allclose(m.predict(V), plate_model.predict(m.pixels(V)[None])[0])
    J = m.jacobian(V)
    assert J.shape == (400, 36) and m.vmin <= V.min() and V.max() <= m.vmax
    if electronics == "ideal":
        # independent pixels charge to ~0.72 of the level in one frame: the chain rule's drive factor
        P = model_jacobian(plate_model, V)
        f = np.sum(J * P, axis=0) / np.sum(P * P, axis=0)
        assert np.all((f > 0.6) & (f < 0.85))


def test_drive_model_bad_input(plate_model):
    from parmslab.feedback import DriveModel, demo_device
    dev = demo_device("ideal", unit=1, shape="plate", camera=None)
    with pytest.raises(TypeError, match="electrical stage"):
        DriveModel(plate_model, object())
    with pytest.raises(ValueError, match="frames must be"):
        DriveModel(plate_model, dev, frames=0)
    with pytest.raises(TypeError, match="model must have predict"):
        DriveModel(object(), dev)


def test_closed_loop_demo_takes_recorded_floors_per_target(demo_targets):
    """A dict of floors: a named target keeps its recorded floor, the others get the device's search."""
    from parmslab.feedback import achievable, closed_loop_demo
    model = _mismatched_model(0.9)
    two = {k: demo_targets[k] for k in ("dome", "ridge")}
    runs = closed_loop_demo(two, lambda: _device(unit=18), model, n_iter=1, measure="grid",
                            floor={"dome": 0.123})
    assert runs["dome"].floor == 0.123
    searched = achievable(demo_targets["ridge"], _device(unit=18)).rmse
    assert runs["ridge"].floor == pytest.approx(searched, rel=1e-3)     # the plate device: a convex floor
    with pytest.raises(ValueError, match="floor names targets that are not given: wave"):
        closed_loop_demo(two, lambda: _device(unit=18), model, floor={"wave": 1.0})
