"""Tests of parmslab.circuit: the crossbar network, its time stepping, Fig. S7, Table 1, ngspice."""

import shutil

import numpy as np
import pytest

from parmslab import ArrayGeometry
from parmslab.actuator import ActuatorParams, drive, float_, simulate
from parmslab.circuit import (CHARGE_TRANSFER, FAR_PIXEL_FRACTION, LATERAL_CONDUCTANCE, REDOX_GATE, SHEET_RESISTANCE,
                              Crossbar, CrossbarState, Diode, RedoxGate, fit_sheet_resistance, ir_drop_map,
                              run_spice, separator_lateral_conductance, table1_study, to_spice)
from parmslab.scan import (Schedule, Step, adaptive, compensate, demo_patterns, demo_sequence,
                           direct_passive, progressive, voltage_error)


def _ideal_single(dt: float = 0.05) -> Crossbar:
    """A 1 x 1 'array' with ideal lines and drivers and linear interfaces: just the foundation's pixel."""
    return Crossbar(ArrayGeometry(rows=1, cols=1, pin=1.0), sheet_resistance=0.0, lateral_conductance=0.0,
                    dac_resistance=1e-6, gpio_resistance=1e-6, isolation=1e-12, dt=dt, quantise=False,
                    charge_transfer=None)


def _default_single(dt: float = 0.1) -> Crossbar:
    """One isolated pixel of the default crossbar (default interfaces and drivers, no lines, no neighbours)."""
    return Crossbar(ArrayGeometry(rows=1, cols=1, pin=1.0), sheet_resistance=0.0, lateral_conductance=0.0,
                    dt=dt, quantise=False)


def _one_pixel_schedule(v: float, t_on: float, t_off: float) -> Schedule:
    return Schedule([Step(rows=(0.0,), cols=(v,), dwell=t_on), Step(rows=(None,), cols=(None,), dwell=t_off)],
                    shape=(1, 1), hardware="ideal")


# ------------------------------------------------------------ the pixel is the foundation's circuit
def test_single_pixel_matches_foundation_actuator_simulate():
    params = ActuatorParams()
    tr = _ideal_single(0.01).simulate(_one_pixel_schedule(0.8, 3.0, 10.0))
    ref = simulate(params, [drive(0.8, 3.0), float_(10.0)], 56.25, dt=0.01)
    assert tr.t[-1] == pytest.approx(13.0)
    v_ref = np.interp(tr.t, ref.t, ref.v1)
    assert np.max(np.abs(tr.pixel[:, 0, 0] - v_ref)) < 2e-3
    # 85.3 % current decay in 3 s (Fig. S5) seen at the driver
    i = tr.line_currents[tr.step_index == 0, 1]
    assert 1 - i[-1] / (0.8 / params.circuit(56.25).R_s) == pytest.approx(0.853, abs=0.01)


def test_bdf2_converges_at_second_order():
    ref = simulate(ActuatorParams(), [drive(1.0, 3.0)], 56.25, dt=0.001).v1[-1]
    errs = [abs(_ideal_single(dt).simulate(_one_pixel_schedule(1.0, 3.0, 1.0)).step_end[0, 0, 0] - ref)
            for dt in (0.2, 0.1, 0.05)]
    rates = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(rates > 1.7) and np.all(rates < 2.5), rates


# ------------------------------------------------------------ the redox-gate interfaces (default)
def test_default_pixel_against_the_foundation_pixel():
    """One isolated default pixel, 3 s steps of 0.2..1 V (the strip bench's) then 30 s floating: driven
    through the calibrated level offset (= the two faces' redox threshold, 2 h) it follows the
    foundation's V_1 within 0.02 V throughout; at the bare level it stops short by more than h (or, below
    the dead band, hardly moves)."""
    params = ActuatorParams()
    xb = _default_single()
    off = xb.level_offset(3.0)
    h = REDOX_GATE.threshold
    assert off == pytest.approx(2 * h, abs=0.02)                      # documented: 0.50 V
    for v in (0.2, 0.4, 0.6, 0.8, 1.0):
        ref = simulate(params, [drive(v, 3.0), float_(30.0)], 56.25, dt=0.01)
        tr = xb.simulate(_one_pixel_schedule(v + off, 3.0, 30.0))
        assert np.max(np.abs(tr.pixel[:, 0, 0] - np.interp(tr.t, ref.t, ref.v1))) < 0.02, v
        raw = xb.simulate(_one_pixel_schedule(v, 3.0, 0.1), record="steps").step_end[0, 0, 0]
        assert ref.v1[300] - raw > min(0.5 * 2 * h, 0.9 * ref.v1[300]), (v, raw)   # the bare level stops short
    # floating, the isolated pixel keeps its charge exactly like the foundation's (leakage only)
    tr = xb.simulate(Schedule([Step(rows=(None,), cols=(None,), dwell=60.0)], shape=(1, 1)), v0=np.full((1, 1), 0.8))
    ref = simulate(params, [float_(60.0)], 56.25, dt=0.01, state=(0.8, 0.8, 0.0)).v1[-1]
    assert tr.final[0, 0] == pytest.approx(ref, abs=2e-3)


def test_redox_gate_law_and_operating_point():
    """The law is odd, a dead band below h (current < 1e-3 of the ohmic one at h / 2) and ohmic with an
    offset h beyond it; a microsecond into a step the double layers hold no charge and the driver current
    solves V = I (R_ion + R_dac + R_gpio) + 2 eta(I) (two faces in series)."""
    from scipy.optimize import brentq

    gate = REDOX_GATE
    r_s = ActuatorParams().circuit(56.25).R_s
    g = 2.0 / (gate.share * r_s)
    h = gate.threshold
    e = np.linspace(-1, 1, 40001)
    assert np.allclose(gate.current(-e, r_s), -gate.current(e, r_s))
    assert abs(gate.current(h / 2, r_s)) < 1e-3 * g * h / 2
    assert gate.current(h + 0.2, r_s) == pytest.approx(g * 0.2, rel=1e-3)
    assert np.allclose(np.gradient(gate.current(e, r_s), e), gate.conductance(e, r_s), atol=2e-3 * g)
    xb = Crossbar(ArrayGeometry(rows=1, cols=1, pin=1.0), sheet_resistance=0.0, lateral_conductance=0.0,
                  dt=1e-7, quantise=False)
    r = r_s * (1 - gate.share) + xb.dac_resistance + xb.gpio_resistance
    for v in (0.2, 0.6, 1.7):
        tr = xb.simulate(_one_pixel_schedule(v, 2e-7, 1e-7), record="all")
        eta = brentq(lambda u: 2 * u + gate.current(u, r_s) * r - v, 0.0, v / 2)
        assert tr.line_currents[1, 1] == pytest.approx(float(gate.current(eta, r_s)), rel=2e-3, abs=1e-7), v
    with pytest.raises(ValueError, match="threshold"):
        RedoxGate(threshold=0.0)
    with pytest.raises(ValueError, match="share"):
        RedoxGate(threshold=0.1, share=1.5)


def test_wide_dead_band_gate_whose_small_signal_conductance_underflows_still_simulates():
    """threshold / width = 45: the gate's conductance at 0 V is exactly 0.0 in floating point, so its entry
    left the sparse pattern of the compiled Newton (an AssertionError in its setup, seen in a calibration
    scan); the pattern now holds every gate structurally."""
    gate = RedoxGate(threshold=0.45, share=0.5, width=0.01)
    xb = Crossbar(ArrayGeometry(rows=3, cols=3), charge_transfer=gate)
    assert xb._g0 == 0.0
    V = np.zeros((3, 3))
    V[1, 2] = 1.0
    tr = xb.simulate(progressive(V, offset=xb.level_offset()))
    assert np.all(np.isfinite(tr.final)) and 0.5 < tr.final[1, 2] < 1.1
    assert 0.5 < ir_drop_map(xb).far_fraction < 1.0


def test_charge_transfer_option_operating_point_is_the_butler_volmer_series_circuit():
    """The former default (Butler-Volmer, kept as an option): a microsecond into a step the driver
    current solves V = I (R_s + R_dac + R_gpio) + 2 * 2 v_t asinh(I / (2 i0))."""
    from scipy.optimize import brentq

    xb = Crossbar(ArrayGeometry(rows=1, cols=1, pin=1.0), sheet_resistance=0.0, lateral_conductance=0.0,
                  dt=1e-7, quantise=False, charge_transfer=CHARGE_TRANSFER)
    ct, pc = xb.charge_transfer, xb.pixel_circuit
    i0 = ct.j0 * 56.25
    for v in (0.3, 1.0, 1.7):
        tr = xb.simulate(_one_pixel_schedule(v, 2e-7, 1e-7), record="all")
        i_sim = tr.line_currents[1, 1]
        r = pc.R_s + xb.dac_resistance + xb.gpio_resistance
        i_ref = brentq(lambda i: i * r + 4 * ct.v_t * np.arcsinh(i / (2 * i0)) - v, 0.0, v / r)
        assert i_sim == pytest.approx(i_ref, rel=2e-3), (v, i_sim, i_ref)
    assert ct.current(0.1, 56.25) == pytest.approx(2 * i0 * np.sinh(0.1 / (2 * ct.v_t)))


def test_redox_gate_time_step_convergence():
    g = ArrayGeometry(rows=3, cols=3)
    V = np.array([[1.0, 0, 0], [0, -0.5, 0], [0, 0, 0.3]])
    sch = progressive(V, offset=2 * REDOX_GATE.threshold)
    ends = [Crossbar(g, dt=dt).simulate(sch).step_end for dt in (0.2, 0.1, 0.05, 0.025)]
    d = [np.max(np.abs(e - ends[-1])) for e in ends[:-1]]
    assert d[1] < 3e-3 and d[2] < d[1] < d[0], d


def test_lateral_conductance_is_the_wet_separator_across_the_gap():
    """5.5 mS/cm electrolyte x 0.70^1.5 (Bruggeman) x 90 um x 7.5 mm / 1.5 mm = 0.145 mS, the default."""
    g = ArrayGeometry()
    assert separator_lateral_conductance(g) == pytest.approx(5.5e-4 * 0.7 ** 1.5 * 0.09 * 7.5 / 1.5)
    assert LATERAL_CONDUCTANCE == pytest.approx(separator_lateral_conductance(g), rel=0.01)
    assert Crossbar().lateral_conductance == LATERAL_CONDUCTANCE
    with pytest.raises(ValueError, match="porosity"):
        separator_lateral_conductance(g, porosity=1.5)


def test_default_crossbar_holds_a_non_additive_pattern_over_a_frame():
    """All lines floating for one PS frame time (12 x 3 s): a random non-additive +-0.5 V pattern
    changes by less than 8 % of full scale on average (at most 0.35 V) with the default redox gates;
    the linear network relaxes it more than three times as much (towards its additive projection)."""
    V = np.round(np.random.default_rng(0).uniform(-0.5, 0.5, (6, 6)), 2)
    idle = Schedule([Step(rows=(None,) * 6, cols=(None,) * 6, dwell=36.0)], shape=(6, 6))
    held = np.abs(Crossbar().simulate(idle, v0=V, record="steps").final - V)
    lin = np.abs(Crossbar(charge_transfer=None).simulate(idle, v0=V, record="steps").final - V)
    assert held.mean() < 0.08 and held.max() < 0.35, (held.mean(), held.max())
    assert lin.mean() > 3.0 * held.mean()


# ------------------------------------------------------------ fast solver against the reference solver
def _random_target(seed: int = 7, shape=(6, 6)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    V = np.round(rng.uniform(-1.0, 1.0, shape), 2)
    V[rng.random(shape) < 0.3] = 0.0
    return V


@pytest.mark.parametrize("planner", ["PS", "DPA"])
def test_fast_solver_matches_the_reference_solver_on_a_random_frame(planner):
    """The compiled sparse Newton (default) and the former solver (dense Newton on the conducting gates,
    the others lagged one step) integrate the same network on the same BDF2 grid: every pixel at every
    time step within 1e-3 V (observed ~2e-5 V, the lag of the reference), line currents within 1e-5 A,
    and the final states continue alike."""
    V = _random_target()
    xb = Crossbar()
    if planner == "PS":
        sch = progressive(V, dwell=3.0, offset=xb.level_offset(3.0))
    else:
        sch = direct_passive(V, dwell=36.0, offset=xb.level_offset(36.0))
    fast = xb.simulate(sch, method="fast")
    ref = xb.simulate(sch, method="reference")
    assert fast.pixel.shape == ref.pixel.shape and np.array_equal(fast.t, ref.t)
    assert np.array_equal(fast.step_index, ref.step_index)
    assert np.max(np.abs(fast.pixel - ref.pixel)) < 1e-3
    assert np.max(np.abs(fast.line_currents - ref.line_currents)) < 1e-5
    assert np.max(np.abs(fast.state.v - ref.state.v)) < 1e-3
    assert np.abs(fast.final).max() > 0.1                      # something was written
    # continuing from either state with the other solver gives the same pixels
    idle = Schedule([Step(rows=(None,) * 6, cols=(None,) * 6, dwell=3.0)], shape=(6, 6))
    a = xb.simulate(idle, v0=fast.state, method="reference", record="steps").final
    b = xb.simulate(idle, v0=ref.state, method="fast", record="steps").final
    assert np.max(np.abs(a - b)) < 1e-3
    # record="steps" keeps the step ends of the full record
    st = xb.simulate(sch, record="steps")
    assert np.allclose(st.step_end, fast.step_end, atol=1e-12) and st.t.size == len(sch) + 1


def test_fast_solver_butler_volmer_option_and_method_checks():
    g = ArrayGeometry(rows=3, cols=3)
    V = np.array([[1.0, 0, 0], [0, -0.5, 0], [0, 0, 0.3]])
    xb = Crossbar(g, charge_transfer=CHARGE_TRANSFER)
    sch = progressive(V, offset=xb.level_offset(3.0))
    d = np.abs(xb.simulate(sch, method="fast").pixel - xb.simulate(sch, method="reference").pixel).max()
    assert d < 1e-3, d
    with pytest.raises(ValueError, match="method"):
        xb.simulate(sch, method="dense")
    with pytest.raises(ValueError, match="linear"):
        Crossbar(g, charge_transfer=None).simulate(sch, method="fast")


def test_partial_refactorisation_equals_the_full_one():
    """The fast path's numeric LDL^T on the precomputed row patterns: after a change of a few gate
    conductances, recomputing only the rows above them (elimination-tree ancestors) gives the same
    factors as a full factorisation, and the full one solves the system."""
    from parmslab import circuit as C

    xb = Crossbar()
    fs = xb._fast_setup()
    n = fs["n"]
    Lx, D, Y = fs["work"]
    Rp, Ri, Rpos, mark = fs["rows"]
    A = fs["Gval"] + fs["Cval"] * 15.0
    A[fs["pad_pos"]] += 1.0
    args = (n, fs["Ap"], fs["Ai"])
    assert C._ldl_rows_numeric(*args, A, fs["Lp"], fs["Li"], Lx, D, Y, Rp, Ri, Rpos, mark, False)
    rng = np.random.default_rng(3)
    A2 = A.copy()
    for j in rng.choice(fs["gp"].size, 4, replace=False):
        for pos, sgn in ((fs["pos_pp"], 1), (fs["pos_qq"], 1), (fs["pos_pq"], -1)):
            A2[pos[j]] += sgn * 0.05
        for i in (fs["gp"][j], fs["gq"][j]):
            while i != -1 and mark[i] == 0:
                mark[i] = 1
                i = fs["Parent"][i]
    assert 0 < mark.sum() < n
    assert C._ldl_rows_numeric(*args, A2, fs["Lp"], fs["Li"], Lx, D, Y, Rp, Ri, Rpos, mark, True)
    assert mark.sum() == 0 and not Y.any()
    Lp_, Dp_ = Lx.copy(), D.copy()
    assert C._ldl_rows_numeric(*args, A2, fs["Lp"], fs["Li"], Lx, D, Y, Rp, Ri, Rpos, mark, False)
    assert np.array_equal(Lp_, Lx) and np.array_equal(Dp_, D)
    b = rng.standard_normal(n)
    x = b.copy()
    C._ldl_solve(n, fs["Lp"], fs["Li"], Lx, D, x)
    y = np.empty(n)
    C._symv(n, fs["Ap"], fs["Ai"], A2, x, y)
    assert np.max(np.abs(y - b)) < 1e-9 * np.max(np.abs(b)) * 1e3


def test_fast_ir_drop_matches_the_reference_dc_solve():
    """Both protocols; at 8 x 8 the one-pixel protocol's compiled Newton needs the cluster shifts of the
    transient (it stalled on nearly floating islands, and ``method="fast"`` raised)."""
    from parmslab.circuit import _ir_drop_nonlinear, _ohmic_state

    for n in (4, 8):
        xb = Crossbar(ArrayGeometry(rows=n, cols=n))
        a = _ir_drop_nonlinear(xb, method="fast").fraction
        b = _ir_drop_nonlinear(xb, method="reference").fraction
        assert np.max(np.abs(a - b)) < 1e-5, n
        assert np.all((a > 0.5) & (a < 1.0))
    xf = _ohmic_state(xb, np.arange(8), np.arange(8), method="fast")
    xr = _ohmic_state(xb, np.arange(8), np.arange(8), method="reference")
    assert np.max(np.abs(xf - xr)) < 1e-5


# ------------------------------------------------------------ network physics
def test_additive_pattern_held_floating_and_non_additive_relaxes_to_its_projection():
    """Linear interfaces: at rest with every line floating a pixel pattern is an equilibrium iff it is
    phi_col[j] - phi_row[i]; anything else relaxes through the loops of the
    crossbar towards its additive projection (row mean + column mean - mean)."""
    g = ArrayGeometry(rows=4, cols=4)
    xb = Crossbar(g, lateral_conductance=0.0, charge_transfer=None)
    idle = Schedule([Step(rows=(None,) * 4, cols=(None,) * 4, dwell=30.0)], shape=(4, 4))
    rng = np.random.default_rng(1)
    r, c = rng.uniform(-0.3, 0.3, 4), rng.uniform(-0.5, 0.5, 4)
    A = c[None, :] - r[:, None]
    assert np.allclose(xb.simulate(idle, v0=A).final, A, atol=0.01)
    B = rng.uniform(-1, 1, (4, 4))
    proj = B.mean(0)[None, :] + B.mean(1)[:, None] - B.mean()
    out = xb.simulate(idle, v0=B).final
    assert np.max(np.abs(out - proj)) < 0.03
    assert np.max(np.abs(out - B)) > 0.3


def test_dpa_of_an_additive_target_is_exact_at_steady_state():
    """Linear interfaces: exact but for the leakage through the lines. Default interfaces: one frame
    (36 s) with the calibrated 36 s offset gets within 3 % (the gates' dead band ends the approach early)."""
    V = demo_patterns()["III"]
    for blk in (False, True):
        a = Crossbar(blockers=blk, charge_transfer=None).simulate(direct_passive(V), record="steps").final
        assert voltage_error(a, V) < 1.5
        xb = Crossbar(blockers=blk)
        a = xb.simulate(direct_passive(V, offset=xb.level_offset(36.0)), record="steps").final
        assert voltage_error(a, V) < 3.0


def test_state_carries_between_calls():
    xb = Crossbar(ArrayGeometry(rows=3, cols=3))
    V1 = np.array([[0.5, -0.2, 0.0], [0.0, 0.9, -0.7], [0.3, 0.0, 0.1]])
    s1, s2 = progressive(V1), progressive(-V1)
    whole = Schedule(s1.steps + s2.steps, shape=(3, 3))
    a = xb.simulate(s1)
    b = xb.simulate(s2, v0=a.state)
    ref = xb.simulate(whole)
    assert np.allclose(b.final, ref.final, atol=1e-9)
    assert isinstance(b.state, CrossbarState) and b.state.t == pytest.approx(whole.duration)
    assert b.pixel.shape[1:] == (3, 3) and b.line_currents.shape[1] == 6


def test_line_currents_obey_charge_balance():
    """Driver currents sum to ~0: only the isolation shunts (1 nS per node) take current to ground."""
    xb = Crossbar()
    tr = xb.simulate(progressive(demo_patterns()["IV"]))
    leak = xb.isolation * xb.n_nodes * 5.0        # the isolation shunt at every node, at most 5 V each
    assert np.max(np.abs(tr.line_currents.sum(axis=1))) < leak
    assert np.max(np.abs(tr.line_currents)) > 1e-3


# ------------------------------------------------------------ Fig. S7
def test_far_pixel_gets_79_6_percent_and_fit_recovers_the_default():
    """Fig. S7 (the default "array" protocol: every pixel at 1 V at once); the "pixel" protocol (one at a
    time, the rest floating) loses less on the same lines (one pixel's current per line)."""
    m = ir_drop_map(Crossbar())
    one = ir_drop_map(Crossbar(), "pixel")
    assert np.all(one.fraction > m.fraction + 0.01) and one.far_fraction > m.far_fraction + 0.05
    with pytest.raises(ValueError, match="protocol"):
        ir_drop_map(Crossbar(), "all")
    with pytest.raises(ValueError, match="protocol"):
        fit_sheet_resistance(protocol="all")
    assert m.far_pixel == (5, 5)
    assert m.far_fraction == pytest.approx(FAR_PIXEL_FRACTION, abs=0.03)
    f = m.fraction
    assert f[0, 0] == f.max() and f[-1, -1] < f.min() + 0.005              # contacts at row 0 / col 0
    assert np.all(np.diff(f[:-1, :-1], axis=0) < 0) and np.all(np.diff(f[:-1, :-1], axis=1) < 0)
    lin = ir_drop_map(Crossbar(charge_transfer=None))
    # linear interfaces draw the full 1 V / R_s at t = 0+: on the same lines the far pixel would get ~54 %
    assert lin.far_fraction < m.far_fraction - 0.2
    assert fit_sheet_resistance() == pytest.approx(SHEET_RESISTANCE, rel=0.01)
    # no electrode resistance: the whole voltage is across every pixel
    assert np.allclose(ir_drop_map(Crossbar(sheet_resistance=0.0)).fraction, 1.0, atol=1e-5)
    # the far pixel loses more on a bigger array of the same lines (both pixels; the default one's DC
    # solves use the compiled Newton of the fast solver)
    lin8 = ir_drop_map(Crossbar(ArrayGeometry(rows=8, cols=8), charge_transfer=None))
    assert lin8.far_fraction < lin.far_fraction - 0.04
    m8 = ir_drop_map(Crossbar(ArrayGeometry(rows=8, cols=8)))
    assert m8.far_fraction < m.far_fraction - 0.03


def test_ir_drop_matches_a_transient_ohmic_reading():
    """The divider of ir_drop_map equals the device voltage a few microseconds into
    the Fig. S7 step, simulated in time with near-ideal drivers: one pixel ("pixel") and every pixel
    at once ("array", every pixel of the map)."""
    g = ArrayGeometry(rows=3, cols=3)
    xb = Crossbar(g, dac_resistance=1e-6, gpio_resistance=1e-6, dt=1e-5, quantise=False)
    sch = Schedule([Step(rows=(None, None, 0.0), cols=(None, None, 1.0), dwell=2e-5)], shape=(3, 3),
                   hardware="ideal")
    tr = xb.simulate(sch)
    x = tr.state.v
    v_dev = x[xb._node("c", 2, 2)] - x[xb._node("r", 2, 2)]
    assert v_dev == pytest.approx(ir_drop_map(xb, "pixel").fraction[2, 2], abs=2e-3)
    sch = Schedule([Step(rows=(0.0,) * 3, cols=(1.0,) * 3, dwell=2e-5)], shape=(3, 3), hardware="ideal")
    x = xb.simulate(sch).state.v
    I, J = np.meshgrid(np.arange(3), np.arange(3), indexing="ij")
    v_dev = x[xb._node("c", I, J)] - x[xb._node("r", I, J)]
    m = ir_drop_map(xb)
    assert np.allclose(v_dev, m.fraction, atol=2e-3) and m.far_fraction < ir_drop_map(xb, "pixel").far_fraction


# ------------------------------------------------------------ Table 1
def test_table1_ordering_of_the_paper():
    """The default parameters give every ordering of the paper's Table 1: PS < DPA for I and II, DPA < PS
    for III, blockers lower every PS error, IV not possible by DPA (the redox gate's h = 0.25 V is the
    least-RMS point of the grid that gives them all, :func:`table1_fit`). Not reproduced (documented in
    the module and notebook 02): the size of the blocker effect (paper 30-65 %; here 0.4-23 %, and on
    Demo IV 0.4 %: IV's error is the electronic sneak path of the negative round)."""
    from parmslab.circuit import paper_orderings

    st = table1_study()
    e = st.error
    od = paper_orderings(e)
    assert all(od.values()), od
    for blk in (False, True):
        assert e[("I", "PS", blk)] < e[("I", "DPA", blk)]
        assert e[("II", "PS", blk)] < e[("II", "DPA", blk)]
        assert e[("III", "DPA", blk)] < e[("III", "PS", blk)]
        assert np.isnan(e[("IV", "DPA", blk)])
    for n in ("I", "II", "III", "IV"):
        assert e[(n, "PS", True)] < e[(n, "PS", False)], n
    assert e[("II", "PS", True)] < 0.85 * e[("II", "PS", False)]        # the cross of Demo II: lateral, in part
    for n in ("III", "IV"):
        assert abs(e[(n, "PS", True)] - e[(n, "PS", False)]) < 1.5, n     # far from the paper's 30-65 %
    # Demo IV within the paper's two rows; Demo III's PS between them and twice the paper's
    assert 11.1 < e[("IV", "PS", True)] < 33.1 and 11.1 < e[("IV", "PS", False)] < 33.1
    assert 9.2 < e[("III", "PS", True)] < 2 * 15.6
    assert st.possible == {"I": True, "II": True, "III": True, "IV": False}
    assert "N/A" in st.table()
    # the orderings check itself: a study whose blockers raise Demo IV's PS error fails one
    bad = dict(e)
    bad[("IV", "PS", True)] = e[("IV", "PS", False)] + 1.0
    assert paper_orderings(bad)["blockers lower PS, IV"] is False and sum(not v for v in paper_orderings(bad).values()) == 1


def test_table1_fit_picks_the_least_rms_threshold_that_gives_every_ordering():
    """The calibration procedure of the default gate on a coarse grid: each point re-fits the sheet
    resistance to Fig. S7, the chosen point is the least RMS among those with every ordering."""
    from parmslab.circuit import PAPER_TABLE1, table1_fit

    fit = table1_fit(thresholds=(0.15, 0.25))
    assert len(fit.rows) == 2 and fit.protocol == "array"
    lo, mid = fit.rows
    assert lo["sheet_resistance"] < mid["sheet_resistance"]                 # a wider dead band draws less current
    for r in fit.rows:
        assert ir_drop_map(Crossbar(charge_transfer=RedoxGate(threshold=r["threshold"], width=0.01),
                                    sheet_resistance=r["sheet_resistance"])).far_fraction == pytest.approx(0.796,
                                                                                                           abs=1e-3)
        rms = np.sqrt(np.mean([(r["error"][k] - v) ** 2 for k, v in PAPER_TABLE1.items()]))
        assert r["rms"] == pytest.approx(rms)
    assert not lo["ok"] and mid["ok"] and fit.best is mid                   # h = 0.15 V: blockers raise IV
    assert mid["threshold"] == REDOX_GATE.threshold and mid["sheet_resistance"] == pytest.approx(SHEET_RESISTANCE,
                                                                                                  rel=2e-3)
    assert "(chosen)" in fit.table()
    with pytest.raises(ValueError, match="sheet_resistance"):
        table1_fit(thresholds=(0.2,), sheet_resistance=1.0)


def test_ps_error_budget_adds_up_and_finds_the_negative_round_sneak_of_demo_iv():
    """The budget's terms add up to the frame's error pixel by pixel; a lone pixel has no network
    terms; Demo IV's largest term is the crosstalk of the negative round (the floating lines' sneak
    paths while the scan line sits at 5 V); Demo I's crosstalk is the positive round's."""
    from parmslab.circuit import ps_error_budget

    one = ps_error_budget([[0.6]], Crossbar(ArrayGeometry(rows=1, cols=1), sheet_resistance=0.0))
    # (the negative round drives the scan line at 5 V with the data line floating: only the 1 nS
    # isolation shunts see it, ~5e-5 V)
    assert abs(one.write[0, 0]) < 1e-6 and one.crosstalk_positive[0, 0] == 0
    assert abs(one.crosstalk_negative[0, 0]) < 1e-3
    assert np.allclose(one.achieved - one.target, one.isolated, atol=1e-3)
    pats = demo_patterns((4, 4))
    xb = Crossbar(ArrayGeometry(rows=4, cols=4))
    for name in ("I", "IV"):
        b = ps_error_budget(pats[name], xb)
        total = b.isolated + b.write + b.crosstalk_positive + b.crosstalk_negative
        assert np.allclose(b.achieved - b.target, total, atol=1e-12)
        s = b.summary()
        assert abs(s["total"] - voltage_error(b.achieved, b.target)) < 1e-9
        big = max(("isolated", "write", "crosstalk_positive", "crosstalk_negative"), key=s.get)
        if name == "IV":
            assert big == "crosstalk_negative", (name, s)
        else:       # Demo I: the lone pixel's own charge, then the positive round's cross (no negative round)
            assert s["crosstalk_positive"] > 5 * s["crosstalk_negative"], (name, s)
    with pytest.raises(ValueError, match="shape"):
        ps_error_budget(np.zeros((3, 3)), xb)


def test_gap_faces_drain_a_held_pixel_into_its_strips_and_blockers_cut_that_path():
    """A pixel written from rest (3 s at 1.6 V: past the dead bands of the loop) then held with every line floating shares charge, through
    the gap electrolyte, with the PPy of its own strips over the gaps (not behind its gates); the former
    direct links between electrolytes do not drain it, and the blockers' (fitted) factor nearly removes the path."""
    g = ArrayGeometry(rows=2, cols=2)
    v0 = np.zeros((2, 2))
    idle = Schedule([Step(rows=(0.0, None), cols=(1.6, None), dwell=3.0),
                     Step(rows=(None,) * 2, cols=(None,) * 2, dwell=30.0)], shape=(2, 2), hardware="ideal")
    out = {}
    for gf in (True, False):
        for blk in (False, True):
            out[(gf, blk)] = Crossbar(g, blockers=blk, gap_faces=gf).simulate(idle, record="steps").final[0, 0]
    assert out[(True, False)] < out[(False, False)] - 0.005
    assert out[(True, True)] > out[(True, False)] + 0.02                  # blockers (x 0.01) cut the path
    assert out[(True, True)] == pytest.approx(out[(False, True)], abs=2e-3)
    xb = Crossbar(g, blockers=False)
    assert xb.n_nodes == Crossbar(g, blockers=False, gap_faces=False).n_nodes + 4     # one node per gap
    assert Crossbar(g, blocker_factor=0.0).n_nodes == Crossbar(g, gap_faces=False).n_nodes   # nothing to build
    net = xb.to_spice(idle, v0=v0)
    assert all(f" n{int(m)} " in net or net.count(f"n{int(m)}\n") for m in xb._gap_m)


# ------------------------------------------------------------ planners on the network
def test_compensation_reduces_error_and_reports_unreachable():
    xb = Crossbar()
    c = compensate(demo_patterns()["III"], xb)
    assert c.error < 0.6 * c.uncompensated_error
    assert np.max(np.abs(c.inputs)) <= 1.25 + 1e-12
    c4 = compensate(demo_patterns()["IV"], xb, iterations=2)
    # Demo IV: the floating rows' gates leave what the iteration cannot fix; reported, never made worse
    assert c4.unreachable.any() and "pixel (" in c4.report
    assert c4.error <= c4.uncompensated_error + 1e-9
    c_ir = compensate(demo_patterns()["III"], xb, method="ir_map")
    assert c_ir.error < c_ir.uncompensated_error


def test_adaptive_is_shorter_than_ps_at_equal_or_lower_error_on_demo_sequences():
    """Against fixed PS with the same calibrated overdrive (a fair yardstick; the former test compared
    with PS at the bare levels). Measured 2026-12-19: wave 74.9 s at 3.1 % against 144 s at 13.5 %,
    grow 105 s at 10.6 % against 144 s at 12.7 %."""
    xb = Crossbar()
    off = xb.level_offset(3.0)
    for name in ("wave", "grow"):
        total = {}
        for planner in ("ps", "adaptive"):
            prev, dur, errs = None, 0.0, []
            for V in demo_sequence(name, (6, 6), 4):
                sch = progressive(V, offset=off) if planner == "ps" else adaptive(V, previous=prev, crossbar=xb)
                prev = xb.simulate(sch, v0=None if prev is None else prev.state, record="steps")
                dur += sch.duration
                errs.append(voltage_error(prev.final, V))
            total[planner] = (dur, float(np.mean(errs)))
        assert total["adaptive"][0] < 0.8 * total["ps"][0], (name, total)
        assert total["adaptive"][1] <= total["ps"][1] + 1e-9, (name, total)
    assert total["adaptive"][1] < 0.9 * total["ps"][1]


def test_adaptive_default_refinement_helps_without_an_explicit_crossbar():
    """previous = the last *target* (no state), default network refinement: still shorter and no worse
    than calibrated PS (wave 65 s at 5.3 %, grow 76 s at 11.7 %)."""
    xb = Crossbar()
    off = xb.level_offset(3.0)
    for name in ("wave", "grow"):
        total = {}
        for planner in ("ps", "adaptive"):
            prev_tr, prev_v, dur, errs = None, None, 0.0, []
            for V in demo_sequence(name, (6, 6), 4):
                sch = progressive(V, offset=off) if planner == "ps" else adaptive(V, previous=prev_v)
                prev_tr = xb.simulate(sch, v0=None if prev_tr is None else prev_tr.state, record="steps")
                prev_v, dur = V, dur + sch.duration
                errs.append(voltage_error(prev_tr.final, V))
            total[planner] = (dur, float(np.mean(errs)))
        assert total["adaptive"][0] < 0.6 * total["ps"][0], (name, total)
        assert total["adaptive"][1] <= total["ps"][1] + 1e-9, (name, total)


# ------------------------------------------------------------ validation
def test_bad_input_is_rejected_before_simulating():
    xb = Crossbar(ArrayGeometry(rows=2, cols=2))
    with pytest.raises(ValueError, match="shape"):
        xb.simulate(progressive(np.zeros((3, 3)) + 0.1))
    with pytest.raises(TypeError, match="Schedule"):
        xb.simulate([Step(rows=(0.0, None), cols=(0.1, None), dwell=1.0)])
    with pytest.raises(ValueError, match="v0"):
        xb.simulate(progressive(np.full((2, 2), 0.1)), v0=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="NaN"):
        xb.simulate(progressive(np.full((2, 2), 0.1)), v0=np.full((2, 2), np.nan))
    with pytest.raises(ValueError, match="sheet_resistance"):
        Crossbar(sheet_resistance=-1.0)
    with pytest.raises(ValueError, match="blocker_factor"):
        Crossbar(blocker_factor=2.0)
    with pytest.raises(TypeError, match="geometry"):
        Crossbar(geometry=(6, 6))
    with pytest.raises(ValueError, match="record"):
        xb.simulate(progressive(np.full((2, 2), 0.1)), record="some")


# ------------------------------------------------------------ ngspice cross-check
def test_ngspice_agrees_on_a_ps_frame_within_one_percent():
    assert shutil.which("ngspice"), "ngspice (Debian package) is required for this cross-check"
    for blk in (True, False):
        xb = Crossbar(blockers=blk)
        sch = progressive(demo_patterns()["IV"])
        tr = xb.simulate(sch)
        sp = xb.run_spice(sch)
        ends = np.cumsum([s.dwell for s in sch.steps])
        idx = [int(np.argmin(np.abs(sp.t - te))) for te in ends]
        assert np.max(np.abs(sp.pixel[idx] - tr.step_end)) < 0.01      # 1 % of 1 V full scale
        assert np.max(np.abs(sp.final - tr.final)) < 0.01


def test_ngspice_diode_in_series_blocks_the_sneak_paths():
    assert shutil.which("ngspice"), "ngspice (Debian package) is required for this cross-check"
    xb = Crossbar()
    V = demo_patterns()["I"]
    sch = progressive(V, offset=xb.level_offset())
    net = xb.to_spice(sch, diode=Diode())
    assert net == to_spice(xb, sch, diode=Diode())
    assert sum(ln.startswith("D") and ln.endswith(" dpix") for ln in net.splitlines()) == 36
    assert ".model dpix D(" in net
    plain, with_d = run_spice(xb, sch), run_spice(xb, sch, diode=Diode())
    off = V == 0
    # the default interfaces already block most sneak paths; what is left is mostly lateral (ionic)
    # coupling, which a diode in the electrode path cannot block
    assert np.abs(with_d.final[off]).mean() < 0.8 * np.abs(plain.final[off]).mean()
    assert np.max(np.abs(with_d.final[off])) < np.max(np.abs(plain.final[off]))
    assert voltage_error(with_d.final, V) < voltage_error(plain.final, V)
    # a state carried in through .ic
    v0 = np.full((6, 6), 0.3)
    idle = Schedule([Step(rows=(None,) * 6, cols=(None,) * 6, dwell=2.0)], shape=(6, 6))
    assert np.allclose(run_spice(xb, idle, v0=v0).final, xb.simulate(idle, v0=v0).final, atol=0.01)


# ------------------------------------------------------------ exploratory ionic dead band
def test_ion_threshold_single_pixel_stops_short_by_the_threshold():
    xb = Crossbar(ArrayGeometry(rows=1, cols=1, pin=1.0), sheet_resistance=0.0, lateral_conductance=0.0,
                  dac_resistance=1e-6, gpio_resistance=1e-6, isolation=1e-12, quantise=False,
                  ion_threshold=0.2)
    sch = Schedule([Step(rows=(0.0,), cols=(0.8,), dwell=40.0)], shape=(1, 1), hardware="ideal")
    tr = xb.simulate(sch)
    assert tr.final[0, 0] == pytest.approx(0.6, abs=0.01)
    assert tr.state.ion_state is not None
    # driven back to 0.7 V: inside the dead band (|0.7 - 0.6| < 0.2), nothing moves
    sch2 = Schedule([Step(rows=(0.0,), cols=(0.7,), dwell=5.0)], shape=(1, 1), hardware="ideal")
    assert xb.simulate(sch2, v0=tr).final[0, 0] == pytest.approx(tr.final[0, 0], abs=2e-3)


def test_ion_threshold_suppresses_sneak_paths():
    V = demo_patterns()["I"]
    off = V == 0
    lin = Crossbar(charge_transfer=None).simulate(progressive(V), record="steps").final
    thr = Crossbar(ion_threshold=0.35).simulate(progressive(V), record="steps").final
    assert np.max(np.abs(thr[off])) < 0.5 * np.max(np.abs(lin[off]))
    assert voltage_error(thr, V) < voltage_error(lin, V)
    with pytest.raises(ValueError, match="SPICE"):
        to_spice(Crossbar(ion_threshold=0.3), progressive(V))
    with pytest.raises(ValueError, match="ion_threshold"):
        Crossbar(ion_threshold=2.0)


def test_ion_threshold_pwl_solver_converges_in_the_time_step():
    g = ArrayGeometry(rows=3, cols=3)
    V = np.array([[1.0, 0, 0], [0, -0.5, 0], [0, 0, 0.3]])
    ends = [Crossbar(g, ion_threshold=0.3, dt=dt).simulate(progressive(V, offset=0.3)).step_end
            for dt in (0.2, 0.1, 0.05)]
    d1, d2 = np.max(np.abs(ends[0] - ends[2])), np.max(np.abs(ends[1] - ends[2]))
    assert d2 < 0.01 and d2 < d1


def test_chord_newton_with_island_solves_matches_the_former_newton():
    """The transient Newton's shortcuts (factors kept across sub-steps, no extrapolation across a switch,
    the 1-D solves of the pixel islands and floating lines, tol 1e-7 V) integrate the same BDF2 grid as the
    former full Newton (factors every sub-step, tol 1e-9 V): every pixel at every step within 1e-5 V, with
    far fewer factorisations; and a cluster shift zeroes its cluster's net current."""
    from parmslab import circuit as C

    g = ArrayGeometry(rows=8, cols=8)
    V = demo_patterns(g.shape)["IV"]
    new, old = Crossbar(g), Crossbar(g)
    for k, v in dict(_theta_t=0.1, _reuse=False, _tol=1e-9, _cluster=False, _predict=0, _preset=False).items():
        setattr(old, k, v)
    sch = progressive(V, dwell=3.0, offset=new.level_offset(3.0))
    a, b = new.simulate(sch), old.simulate(sch)
    assert np.max(np.abs(a.pixel - b.pixel)) < 1e-5
    assert np.max(np.abs(a.line_currents - b.line_currents)) < 1e-6
    sn, so = new._fast_stats, old._fast_stats
    assert sn["rows"] < 0.5 * so["rows"] and sn["iterations"] < 1.5 * so["iterations"]
    # one cluster shift: the net current of every island / floating line is ~0 afterwards
    fs = new._fast_setup()
    n = fs["n"]
    floating = np.ones(16, dtype=bool)
    floating[[0, 8]] = False                               # row 0 and column 0 driven
    cptr, cnodes, gptr, cgate, csign, cid, nlines = new._clusters(floating)
    assert nlines == 14 and cptr.size - 1 == 14 + 64
    gdrv = np.where(floating, 0.0, 1.0)
    A = fs["Gval"] + fs["Cval"] * 10.0
    A[fs["pad_pos"]] += gdrv
    cg = np.zeros(cptr.size - 1)
    C._cluster_g(n, fs["Ap"], fs["Ai"], A, cid, cg)
    rng = np.random.default_rng(5)
    x = rng.uniform(-0.5, 0.5, n)
    rhs = rng.uniform(-1e-3, 1e-3, n)
    gg, g0, hh, ww, kind, i0, aa, _ = new._gate_args()
    r = np.empty(n)
    before, after = [], []
    for c in range(cg.size):                               # one cluster at a time (neighbours are coupled)
        C._residual(n, fs["Ap"], fs["Ai"], A, rhs, x, fs["gp"], fs["gq"], gg, g0, hh, ww, kind, i0, aa, r)
        before.append(abs(r[cnodes[cptr[c]:cptr[c + 1]]].sum()))
        C._cluster_shift(x, r, c, c + 1, cptr, cnodes, gptr, cgate, csign, cg, fs["gp"], fs["gq"], gg, g0, hh, ww,
                         kind, i0, aa, 0.0)
        C._residual(n, fs["Ap"], fs["Ai"], A, rhs, x, fs["gp"], fs["gq"], gg, g0, hh, ww, kind, i0, aa, r)
        after.append(abs(r[cnodes[cptr[c]:cptr[c + 1]]].sum()))
    before, after = np.array(before), np.array(after)
    assert before.min() > 1e-6 and np.all(after < 1e-9 * before + 1e-13)


def test_a_schedule_without_the_overdrive_warns_once():
    """The contract's ``Crossbar(g).simulate(progressive(V))`` plans the bare levels: on the default pixel
    (redox gates, 2 h = 0.5 V) its pixels stop about 0.5 V short, which the simulation says once."""
    import warnings

    from parmslab.circuit import UncalibratedScheduleWarning

    g = ArrayGeometry(rows=2, cols=2)
    V = np.array([[0.8, 0.0], [0.0, -0.6]])
    xb = Crossbar(g)
    with pytest.warns(UncalibratedScheduleWarning, match="level_offset"):
        bare = xb.simulate(progressive(V)).final
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        xb.simulate(progressive(V))                                        # once per crossbar
        cal = Crossbar(g).simulate(progressive(V, offset=xb.level_offset())).final
        Crossbar(g, charge_transfer=None).simulate(progressive(V))        # the linear pixel needs none
    assert np.mean(np.abs(cal - V)) < 0.5 * np.mean(np.abs(bare - V))
