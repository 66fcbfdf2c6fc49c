"""Tests of parmslab.scan: data model, DPA / PS / adaptive planners, validation."""

import json

import numpy as np
import pytest

from parmslab.actuator import ActuatorParams, drive, float_, simulate
from parmslab.scan import (DAC_BITS, VREF, Schedule, Step, adaptive, check_target, demo_patterns,
                           demo_sequence, direct_passive, pixel_voltages, progressive, voltage_error)

RNG = np.random.default_rng(4)


# ------------------------------------------------------------ data model (backward compatible)
def test_step_codes_levels_relays():
    s = Step(rows=(0.0, None, 5.0), cols=(0.8, None), dwell=3.0)
    assert s.dac_codes() == (int(round(0.8 / VREF * ((1 << DAC_BITS) - 1))), None)
    assert s.gpio_levels() == (0, None, 1)
    assert s.relays == (True, False, True, True, False)
    with pytest.raises(ValueError, match="GPIO"):
        Step(rows=(2.5,), cols=(0.0,), dwell=1.0).gpio_levels()


def test_schedule_json_round_trip_of_planned_schedules():
    V = RNG.uniform(-1, 1, (4, 5))
    for sch in (progressive(V), direct_passive(V), adaptive(V)):
        back = Schedule.from_json(sch.to_json())
        assert back == sch
        assert json.loads(sch.to_json())["meta"]["planner"] == sch.meta["planner"]


def test_schedule_rejects_dac_out_of_range_and_wrong_lengths():
    with pytest.raises(ValueError, match="DAC range"):
        Schedule([Step(rows=(0.0,), cols=(5.5,), dwell=1.0)], shape=(1, 1))
    with pytest.raises(ValueError, match="rows"):
        Schedule([Step(rows=(0.0, None), cols=(1.0,), dwell=1.0)], shape=(1, 1))
    with pytest.raises(ValueError, match="dwell"):
        Step(rows=(0.0,), cols=(1.0,), dwell=0.0)
    with pytest.raises(ValueError, match="finite"):
        Step(rows=(float("nan"),), cols=(1.0,), dwell=1.0)


# ------------------------------------------------------------ PS
def test_progressive_structure_matches_the_papers_control_system():
    V = RNG.uniform(-1, 1, (5, 4))
    V[1, 2] = 0.0
    sch = progressive(V, dwell=3.0)
    nr, nc = V.shape
    assert len(sch) == 2 * nr and sch.duration == pytest.approx(6 * nr)
    seen = np.zeros(V.shape, int)
    for k, st in enumerate(sch.steps):
        i, positive = k % nr, k < nr
        assert [r is not None for r in st.rows] == [m == i for m in range(nr)]
        assert st.rows[i] == (0.0 if positive else VREF)
        pv = pixel_voltages(st)
        for j in range(nc):
            on = (V[i, j] > 0) if positive else (V[i, j] < 0)
            assert (st.cols[j] is not None) == on
            if on:
                assert pv[i, j] == pytest.approx(V[i, j])
                seen[i, j] += 1
        st.gpio_levels()                      # rig-compatible
    assert seen[1, 2] == 0                    # zero pixels never connected
    assert np.all(seen[V != 0] == 1)


def test_progressive_bad_input():
    with pytest.raises(ValueError, match="actuator window"):
        progressive([[1.2, 0.0]])
    with pytest.raises(ValueError, match="NaN"):
        progressive([[np.nan, 0.0]])
    with pytest.raises(ValueError, match="2-D"):
        progressive([0.1, 0.2])
    with pytest.raises(TypeError):
        progressive([["a", 0.0]])
    with pytest.raises(ValueError, match="dwell"):
        progressive([[0.1]], dwell=-1)


# ------------------------------------------------------------ DPA
def test_dpa_exact_for_additive_targets_ideal_and_rig():
    r = RNG.uniform(-0.4, 0.4, 5)
    c = RNG.uniform(-0.5, 0.5, 6)
    V = c[None, :] - r[:, None]
    s = direct_passive(V, hardware="ideal")
    assert s.meta["exact"] and s.meta["possible"]
    assert np.allclose(pixel_voltages(s.steps[0]), V, atol=1e-12)
    # the rig cannot: scan lines share one GPIO level
    assert not direct_passive(V, hardware="rig").meta["possible"]
    III = demo_patterns()["III"]
    for hw in ("ideal", "rig"):
        s = direct_passive(III, hardware=hw)
        assert s.meta["exact"], hw
        assert np.allclose(pixel_voltages(s.steps[0]), III)


def test_dpa_demos_I_II_need_floating_lines_and_IV_is_impossible():
    D = demo_patterns()
    for name in ("I", "II"):
        s = direct_passive(D[name])
        assert s.meta["possible"] and not s.meta["exact"]
        pv = pixel_voltages(s.steps[0])
        nz = D[name] != 0
        assert np.allclose(pv[nz], D[name][nz])              # non-zero pixels exact
        assert s.meta["floating_rows"] and s.meta["floating_cols"]
    assert direct_passive(D["II"]).meta["floating_rows"] == [2, 3, 4, 5]
    assert not direct_passive(D["II"], hardware="rig").meta["possible"]   # opposite polarity
    for hw in ("ideal", "rig"):
        assert not direct_passive(D["IV"], hardware=hw).meta["possible"]
        with pytest.raises(ValueError, match="not reachable"):
            direct_passive(D["IV"], hardware=hw, strict=True)


def test_dpa_rig_reaches_far_fewer_random_patterns():
    # random patterns on a few non-zero pixels: count how many each variant can make
    n_ideal = n_rig = 0
    for _ in range(300):
        V = np.zeros((6, 6))
        k = RNG.integers(1, 4)
        idx = RNG.choice(36, k, replace=False)
        V.flat[idx] = RNG.choice([-1.0, -0.5, 0.5, 1.0], k)
        n_ideal += direct_passive(V, "ideal").meta["possible"]
        n_rig += direct_passive(V, "rig").meta["possible"]
    assert n_rig < n_ideal
    assert n_rig <= 0.75 * n_ideal


# ------------------------------------------------------------ adaptive
def test_adaptive_skips_unchanged_and_empty_lines():
    V = np.zeros((4, 4))
    V[2, 1] = 0.6
    s = adaptive(V, previous=V)
    assert len(s) == 1 and s.steps[0].label == "idle"
    s = adaptive(V, crossbar=None)
    assert len(s) == 1 and s.steps[0].rows[2] == 0.0 and s.steps[0].cols[1] == pytest.approx(0.6)
    # a pixel going to 0 from a negative value is discharged in the negative round at DAC = vref
    P = V.copy()
    P[0, 0] = -0.5
    s = adaptive(V, previous=P, crossbar=None)
    assert len(s) == 1 and s.steps[0].rows[0] == VREF and s.steps[0].cols[0] == pytest.approx(VREF)


def test_adaptive_overdrive_follows_the_direction_of_the_change():
    """Lowering a held positive pixel (to 0.3 V) with the redox gates' overdrive (0.5 V) needs a
    drive of 0.3 - 0.5 = -0.2 V: the negative round (scan line at vref, data line at vref - 0.2), not
    0.3 + 0.5 V in the positive round, which would leave the pixel where it is; on the default crossbar
    the planned frame gets there, and no worse than fixed PS from the same state."""
    from parmslab.circuit import Crossbar
    from parmslab.geometry import ArrayGeometry

    P = np.zeros((2, 2))
    P[0, 0] = 0.8
    V = P.copy()
    V[0, 0] = 0.3
    V[1, 1] = 0.4                           # a rising pixel keeps the positive round
    s = adaptive(V, previous=P, crossbar=None, offset=0.5)
    by_label = {st.label: st for st in s.steps}
    assert by_label["row 0 -"].rows[0] == VREF and by_label["row 0 -"].cols[0] == pytest.approx(VREF - 0.2)
    assert by_label["row 1 +"].rows[1] == 0.0 and by_label["row 1 +"].cols[1] == pytest.approx(0.9)
    xb = Crossbar(ArrayGeometry(rows=2, cols=2))
    held = xb.simulate(progressive(P, offset=xb.level_offset()), record="steps")
    s = adaptive(V, previous=held, crossbar=xb)
    got = xb.simulate(s, v0=held.state, record="steps").final
    ps = xb.simulate(progressive(V, offset=xb.level_offset()), v0=held.state, record="steps").final
    # (held at 0.58 V from PS at 0.8 V; PS's positive-round level cannot lower it: it stays at 0.55 V)
    assert ps[0, 0] > 0.5 and abs(got[0, 0] - 0.3) < 0.5 * abs(ps[0, 0] - 0.3) and got[0, 0] < 0.45
    assert np.mean(np.abs(got - V)) <= np.mean(np.abs(ps - V))
    assert s.meta["error"] <= s.meta["ps_error"] + 1e-9
    with pytest.raises(ValueError, match="goal"):
        adaptive(V, previous=held, crossbar=xb, goal=0.0)
    with pytest.raises(ValueError, match="goal"):
        adaptive(V, crossbar=None, goal=1.5)
    with pytest.raises(ValueError, match="disturb_tol"):
        adaptive(V, crossbar=None, disturb_tol=-0.1)


def test_adaptive_dwell_from_predicted_charge_cross_checked_with_actuator_simulate():
    """The dwell leaves, for the biggest change of the step, the charge that fixed PS
    leaves for a 1 V change; checked with the foundation's exact single-actuator simulate."""
    params = ActuatorParams(r_p=1e12)        # leakage off: the prediction neglects it
    area = 56.25
    for change in (0.3, 0.6, 1.0):
        s = adaptive([[change]], area=area, params=params, crossbar=None)
        d = s.steps[0].dwell
        assert d <= 3.0 + 1e-9
        assert (d < 2.9) == (change < 0.95)
        # relaxed voltage after driving `change` for d seconds from rest then floating
        r = simulate(params, [drive(change, d), float_(30.0)], area, dt=0.01)
        missing = change - r.v1[-1]
        r_ps = simulate(params, [drive(1.0, 3.0), float_(30.0)], area, dt=0.01)
        assert missing == pytest.approx(1.0 - r_ps.v1[-1], abs=0.005)


def test_adaptive_bad_input():
    with pytest.raises(ValueError, match="previous"):
        adaptive(np.zeros((2, 2)), previous=np.zeros((3, 2)))
    with pytest.raises(ValueError, match="dwell_min"):
        adaptive(np.zeros((2, 2)), dwell_min=5.0)
    with pytest.raises(ValueError, match="v_limit"):
        adaptive(np.zeros((2, 2)), v_limit=9.0)
    with pytest.raises(ValueError, match="crossbar"):
        adaptive(np.zeros((2, 2)), crossbar="mine")


# ------------------------------------------------------------ helpers
def test_check_target_and_voltage_error():
    with pytest.raises(ValueError, match=r"shape \(2, 2\)"):
        check_target(np.zeros((2, 3)), shape=(2, 2))
    assert voltage_error([[0.5, 0.0]], [[1.0, 0.0]]) == pytest.approx(25.0)
    with pytest.raises(ValueError, match="same shape"):
        voltage_error([[0.5]], [[1.0, 0.0]])


def test_demo_patterns_properties_any_size():
    for shape in ((6, 6), (5, 7), (12, 12)):
        D = demo_patterns(shape)
        assert set(D) == {"I", "II", "III", "IV"}
        assert np.count_nonzero(D["I"]) == 1 and D["I"].max() == 1.0
        assert np.count_nonzero(D["II"]) == 2 and D["II"].sum() == 0
        assert direct_passive(D["III"], "rig").meta["exact"]
        assert np.all(D["IV"] != 0) and not direct_passive(D["IV"]).meta["possible"]
        for V in D.values():
            check_target(V)
    for name in ("wave", "grow"):
        seq = demo_sequence(name, (6, 6), 5)
        assert seq.shape == (5, 6, 6) and np.all(np.abs(seq) <= 1)
    with pytest.raises(ValueError, match="name"):
        demo_sequence("nope")


def test_offset_raises_every_connected_level_by_its_magnitude():
    V = np.array([[0.5, -0.2], [0.0, 1.0]])
    s = progressive(V, offset=0.3)
    assert s.steps[0].cols == (pytest.approx(0.8), None)
    assert s.steps[2].cols == (None, pytest.approx(VREF - 0.5))
    II = demo_patterns()["II"]
    d = direct_passive(II, offset=0.3)
    pv = pixel_voltages(d.steps[0])
    assert pv[0, 0] == pytest.approx(1.3) and pv[1, 1] == pytest.approx(-1.3)
    assert pv[0, 1] == pytest.approx(0.0) and pv[1, 0] == pytest.approx(0.0)
    assert d.meta["target"] == II.tolist()
    with pytest.raises(ValueError, match="offset"):
        progressive(V, offset=-0.1)


def test_compensate_keeps_drives_inside_the_dac_at_the_top_of_v_limit():
    """Inputs are clipped to VREF - level offset as well: v_limit = 5 V (allowed) with an
    unreachable pixel must report it, not build a schedule the DAC cannot send."""
    from parmslab import ArrayGeometry
    from parmslab.circuit import Crossbar
    from parmslab.scan import VREF, compensate
    xb = Crossbar(ArrayGeometry(rows=2, cols=3), sheet_resistance=2000.0)
    c = compensate(np.full((2, 3), 1.0), xb, v_limit=5.0, iterations=10)
    off = xb.level_offset(3.0)
    assert np.all(np.abs(c.inputs) <= VREF - off + 1e-9)
    with pytest.raises(TypeError, match="crossbar must be"):
        compensate(np.zeros((2, 3)), None)
    with pytest.raises(TypeError, match="v_limit must be a number"):
        compensate(np.zeros((2, 3)), xb, v_limit="5")
