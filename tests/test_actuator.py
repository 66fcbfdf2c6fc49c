import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from parmslab import actuator as act
from parmslab.actuator import (ActuatorParams, Segment, Strip, drive, float_, ground, simulate)

DATA = Path(__file__).resolve().parent.parent / "data" / "strip"
STRIP = Strip()


def _fig1f(p, mode):
    return simulate(p, [drive(0.8, 30.0), Segment(mode, 180.0)], STRIP.area, dt=0.05, strip=STRIP)


def test_current_falls_853_percent_in_3_s():
    assert act.current_decay_time(ActuatorParams(), 0.853, area=STRIP.area) == pytest.approx(3.0, abs=0.03)
    # the time constant is areal: same for a pixel
    assert act.current_decay_time(ActuatorParams(), 0.853, area=56.25) == pytest.approx(3.0, abs=0.03)


def test_floating_hold_relaxes_about_4_percent_in_3_minutes():
    r = _fig1f(ActuatorParams(), "float")
    on = r.t <= 30.0
    peak = r.tip_displacement[on][-1]
    relax = 1 - r.tip_displacement[-1] / peak
    assert 0.03 < relax < 0.05


def test_grounded_discharges_in_tens_of_seconds_with_residual():
    r = _fig1f(ActuatorParams(), "ground")
    peak = np.interp(30.0, r.t, r.tip_displacement)
    assert r.tip_displacement[-1] == pytest.approx(2.4, abs=0.15)
    # most of the deformation is gone within tens of seconds, but not instantly
    assert np.interp(31.0, r.t, r.tip_displacement) > 0.3 * peak
    assert np.interp(30.0 + 40.0, r.t, r.tip_displacement) < 3.0
    # and grounding removes far more than floating does
    f = _fig1f(ActuatorParams(), "float")
    assert f.tip_displacement[-1] > 5 * r.tip_displacement[-1]


def test_intermittent_charging_steps_up_and_holds():
    proto = [drive(0.8, 1.0), float_(4.0)] * 5
    r = simulate(ActuatorParams(), proto, STRIP.area, dt=0.01, strip=STRIP)
    ends_on = [np.interp(1.0 + 5 * k, r.t, r.tip_displacement) for k in range(5)]
    ends_off = [np.interp(5.0 + 5 * k, r.t, r.tip_displacement) for k in range(5)]
    assert np.all(np.diff(ends_on) > 0)          # steps up
    for on, off in zip(ends_on, ends_off):       # holds, with a small spring-back
        assert 0.0 < on - off < 0.15 * on


def test_circuit_matches_analytic_rc():
    # decouple the reservoir and the leakage: a plain RC
    p = ActuatorParams(r_2=1e12, r_p=1e15, c_2=1e-12)
    pc = p.circuit(100.0)
    r = simulate(p, [drive(0.5, 5.0)], 100.0, dt=0.01)
    expected = 0.5 / pc.R_s * np.exp(-r.t / pc.tau_charge)
    np.testing.assert_allclose(r.current, expected, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(r.v1, 0.5 * (1 - np.exp(-r.t / pc.tau_charge)), atol=1e-9)


def test_charge_conserved_while_floating_without_leak():
    p = ActuatorParams(r_p=1e18)
    pc = p.circuit(50.0)
    r = simulate(p, [drive(1.0, 2.0), float_(30.0)], 50.0, dt=0.01)
    q = pc.C_1 * r.v1 + pc.C_2 * r.v2
    k = r.t >= 2.0
    np.testing.assert_allclose(q[k], q[k][0], rtol=1e-9)
    assert abs(r.v1[-1] - r.v2[-1]) < 1e-3      # redistributed


def test_strip_arc_geometry():
    s = Strip(length=20.0)
    k = np.array([0.0, np.pi / 40, np.pi / 20, 2 * np.pi / 20])
    x, z = s.tip(k)
    np.testing.assert_allclose(x, [20.0, 40 / np.pi, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(z, [0.0, 40 / np.pi, 40 / np.pi, 0.0], atol=1e-9)
    kk = np.linspace(0, 2 * np.pi / 20, 300)
    traj = s.trajectory_length(kk)
    disp = s.tip_displacement(kk)
    assert np.all(np.diff(traj) > 0)
    assert np.all(traj >= disp - 1e-9)
    assert disp[-1] == pytest.approx(20.0, abs=1e-6)   # a full circle brings the tip back to the clamp
    # small curvature: path is almost straight
    assert s.trajectory_length(np.array([1e-3]))[0] == pytest.approx(s.tip_displacement(np.array([1e-3]))[0], rel=1e-3)


def test_fit_strip_sweep_recovers_arc_data():
    # data made by the circular-arc model itself: the arc fit recovers beta exactly
    beta = 0.0118
    v = np.linspace(0.1, 1.0, 10)
    k = STRIP.curvature(v, beta)
    sw = act.StripSweep(v, STRIP.tip_displacement(k), STRIP.trajectory_length(k), STRIP.length, STRIP.width)
    for q in ("trajectory_length", "tip_displacement"):
        f = act.fit_strip_sweep(sw, q)
        assert f.params == pytest.approx(beta, rel=1e-6) and f.r2 > 1 - 1e-10


def test_fit_strip_sweep_on_shipped_data_has_documented_bias():
    """The shipped sweep is made with the FEM shell strip (parmslab.strip_bench): the arc model,
    cylindrical curvature (1 + nu) k0 over the whole strip, overestimates the curvature (the FEM
    strip's effective curvature goes from k0 at small voltage to 1.19 k0 at 1 V), so it
    underestimates beta by 11.5 % (trajectory length) and 13.5 % (tip displacement), and
    misses the shape of the curve (R2 0.993)."""
    truth = json.loads((DATA / "ground_truth.json").read_text())["params"]["beta"]
    sw = act.load_strip_sweep()
    f = act.fit_strip_sweep(sw)
    assert f.params / truth - 1 == pytest.approx(-0.115, abs=0.01)
    assert 0.99 < f.r2 < 0.995
    f2 = act.fit_strip_sweep(sw, "tip_displacement")
    assert f2.params / truth - 1 == pytest.approx(-0.135, abs=0.01)


def _recordings(strip=None):
    recs = [act.load_recording(DATA / f"{n}.csv")
            for n in ("current_decay", "intermittent", "float_hold", "ground_discharge")]
    if strip is not None:
        for r in recs:
            r.strip = strip
    return recs


def test_fit_actuator_recovers_ground_truth_with_fem_strip():
    # the bench's strip physics (its FEM table) as the strip model: every parameter is recovered
    from parmslab.strip_bench import bench_strip
    truth = json.loads((DATA / "ground_truth.json").read_text())["params"]
    strip = bench_strip(response=DATA / "fem_strip_response.csv")
    f = act.fit_actuator(_recordings(strip), beta=truth["beta"])
    assert f.r2 > 0.9999
    for k in ("c_1", "c_2", "r_s", "r_2", "r_p", "rho", "tau_set"):
        assert getattr(f.params, k) == pytest.approx(truth[k], rel=0.02), k
    # tau_recover (1800 s) is weakly seen in 3-minute recordings
    assert abs(f.params.tau_recover - truth["tau_recover"]) < max(0.1 * truth["tau_recover"],
                                                                  3 * f.stderr["tau_recover"])


def test_fit_actuator_with_arc_strip_recovers_circuit():
    # the analytic arc with its own (biased) beta: the circuit seen by the current is recovered,
    # the tip-shape parameters are not (documented in notebook 01)
    truth = json.loads((DATA / "ground_truth.json").read_text())["params"]
    beta_arc = act.fit_strip_sweep(act.load_strip_sweep()).params
    f = act.fit_actuator(_recordings(), beta=beta_arc)
    assert f.r2 > 0.998
    for k in ("c_1", "c_2", "r_s", "r_2"):
        assert getattr(f.params, k) == pytest.approx(truth[k], rel=0.03), k


def test_dwell_from_shipped_current_decay():
    rec = act.load_recording(DATA / "current_decay.csv")
    assert act.dwell_from_current(rec.t, rec.current) == pytest.approx(3.0, abs=0.1)


def test_csv_errors_are_one_line(tmp_path):
    bad = tmp_path / "s.csv"
    bad.write_text("# strip_length_mm: 20\n# strip_width_mm: 5\nvoltage [V],tip_displacement [mm]\n0.1,1\n")
    with pytest.raises(ValueError, match="missing column 'trajectory_length"):
        act.load_strip_sweep(bad)
    bad.write_text("# strip_length_mm: 20\n# strip_width_mm: 5\n"
                   "voltage [mV],tip_displacement [mm],trajectory_length [mm]\n100,1,1\n")
    with pytest.raises(ValueError, match=r"'voltage' must be in \[V\]"):
        act.load_strip_sweep(bad)
    bad.write_text("voltage [V],tip_displacement [mm],trajectory_length [mm]\n0.1,1,1\n")
    with pytest.raises(ValueError, match="strip_length_mm"):
        act.load_strip_sweep(bad)
    bad.write_text("# strip_length_mm: 20\n# strip_width_mm: 5\n"
                   "voltage [V],tip_displacement [mm],trajectory_length [mm]\n0.1,,1\n")
    with pytest.raises(ValueError, match="non-numeric"):
        act.load_strip_sweep(bad)


def test_bad_inputs():
    with pytest.raises(ValueError, match="voltage"):
        drive(float("nan"), 1.0)
    with pytest.raises(ValueError, match="voltage"):
        drive(1.5, 1.0)
    with pytest.raises(ValueError, match="duration"):
        ground(-1)
    with pytest.raises(ValueError, match="area"):
        ActuatorParams().circuit(0)
    with pytest.raises(ValueError, match="rho"):
        ActuatorParams(rho=1.2)
    with pytest.raises(ValueError, match="r_s"):
        replace(ActuatorParams(), r_s=float("nan"))


def test_bench_remakes_identical_data(tmp_path):
    # the FEM table is reused from the shipped data (the FEM itself is checked in test_fem_calibrate)
    from parmslab.strip_bench import make_all
    make_all(tmp_path, seed=2024, response=DATA / "fem_strip_response.csv")
    for name in ("voltage_sweep.csv", "current_decay.csv", "intermittent.csv", "float_hold.csv",
                 "ground_discharge.csv"):
        new, old = (tmp_path / name).read_text(), (DATA / name).read_text()
        assert [ln for ln in new.splitlines() if ln.startswith("#")] == \
            [ln for ln in old.splitlines() if ln.startswith("#")], name
        a, b = (np.array([[float(v) for v in ln.split(",")] for ln in
                          [ln for ln in txt.splitlines() if ln and not ln.startswith("#")][1:]])
                for txt in (new, old))
        np.testing.assert_allclose(a, b, rtol=2e-6, atol=1e-12, err_msg=name)
    assert "SYNTHETIC" in (DATA / "voltage_sweep.csv").read_text().splitlines()[0]
