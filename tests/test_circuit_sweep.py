"""Regression tests from a sweep of parmslab.circuit / parmslab.scan over shapes, pixel sizes, patterns and bad input.

Each test below failed before the fix it names (see the sweep under /tmp/sweep_circuit in the audit note):

* DPA's best-effort schedule (a target DPA cannot make) drove pixels far outside the actuator window
  (2.5 V for a +-1 V target at 8 x 8, 3.8 V with the 0.5 V overdrive);
* ``Crossbar.level_offset`` (and so ``adaptive`` / ``compensate``) failed on a valid fine-pitch geometry
  (pitch < 1 mm: the calibration pixel got a 1 mm pin patch larger than itself);
* wrong types and out-of-range planner arguments were accepted silently (``dwell="3"``, ``dwell=True``,
  ``limit=nan`` which disabled the window check, complex / bool targets, ``tol=-1``, ``blockers="no"``) or
  failed with an error not naming the field (``AttributeError`` for ``adaptive(crossbar=5)``).
"""

import warnings

import numpy as np
import pytest

from parmslab import ArrayGeometry
from parmslab.circuit import Crossbar, UncalibratedScheduleWarning
from parmslab.scan import (VREF, Schedule, Step, adaptive, compensate, direct_passive, pixel_voltages,
                           progressive)


def _max_drive(schedule: Schedule) -> float:
    """Largest |data line - scan line| over the pixels whose two lines are both driven, V."""
    m = 0.0
    for st in schedule.steps:
        pv = pixel_voltages(st)
        if np.any(np.isfinite(pv)):
            m = max(m, float(np.nanmax(np.abs(pv))))
    return m


# ------------------------------------------------------------ DPA never drives beyond the window
@pytest.mark.parametrize("shape", [(3, 7), (8, 8)])
@pytest.mark.parametrize("offset", [0.0, 0.5])
def test_dpa_best_effort_keeps_every_driven_pixel_inside_the_window(shape, offset):
    """One row and one column at +1 V, the rest at -1 V: not additive, so DPA falls back to its
    least-squares fit, whose pixel voltages reached 2.5 V (8 x 8; 3.8 V with the overdrive)."""
    V = -np.ones(shape)
    V[0, :] = 1.0
    V[:, 0] = 1.0
    s = direct_passive(V, hardware="ideal", offset=offset)
    assert not s.meta["possible"]
    assert _max_drive(s) <= 1.0 + offset + 1e-9
    rng = np.random.default_rng(12)
    for _ in range(50):
        R = rng.choice([-1.0, 0.0, 1.0], shape)
        for hw in ("ideal", "rig"):
            assert _max_drive(direct_passive(R, hardware=hw, offset=offset)) <= 1.0 + offset + 1e-9


def test_dpa_best_effort_still_simulates_and_keeps_its_sign_pattern():
    """The shrunk fit is the same fit scaled: a column pattern that DPA can make exactly is untouched."""
    V = np.tile(np.linspace(0.2, 1.0, 5), (3, 1))
    s = direct_passive(V)
    assert s.meta["exact"] and np.allclose(pixel_voltages(s.steps[0]), V)
    W = -np.ones((4, 4))
    W[0, :] = W[:, 0] = 1.0
    xb = Crossbar(ArrayGeometry(4, 4))
    d = direct_passive(W, offset=xb.level_offset(24.0))
    fin = xb.simulate(d, record="steps").final
    assert fin.shape == (4, 4) and np.all(np.isfinite(fin)) and np.max(np.abs(fin)) <= 1.0 + 1e-6


# ------------------------------------------------------------ fine-pitch geometry
def test_level_offset_adaptive_and_compensate_on_a_fine_pitch_geometry():
    """0.5 mm pixels with 0.1 mm gaps (a valid ArrayGeometry, pitch 0.6 mm): the calibration pixel was
    built with a 1 mm pin patch, larger than its 0.6 mm sheet, and every planner on it raised."""
    g = ArrayGeometry(rows=3, cols=3, pixel=0.5, gap=0.1, pin=1.5)
    xb = Crossbar(g)
    off = xb.level_offset(3.0)
    assert 0.3 < off < 0.7
    V = np.full((3, 3), 0.4)
    V[1, 1] = -0.3
    ps = xb.simulate(progressive(V, offset=off), record="steps").final
    a = adaptive(V, crossbar=xb, refine=1)
    got = xb.simulate(a, record="steps").final
    assert np.mean(np.abs(got - V)) <= np.mean(np.abs(ps - V)) + 1e-9
    c = compensate(V, xb, iterations=2)
    assert c.achieved.shape == (3, 3) and c.error <= c.uncompensated_error + 1e-9


# ------------------------------------------------------------ bad input: one clear error naming the field
@pytest.mark.parametrize("dwell", ["3", True, [3.0]])
def test_dwell_of_a_wrong_type_is_a_type_error(dwell):
    with pytest.raises(TypeError, match="dwell"):
        progressive(np.full((2, 2), 0.3), dwell=dwell)
    with pytest.raises(TypeError, match="dwell"):
        direct_passive(np.full((2, 2), 0.3), dwell=dwell)
    with pytest.raises(TypeError, match="dwell"):
        Step(rows=(0.0, None), cols=(0.3, None), dwell=dwell)


def test_progressive_limit_and_vref_are_checked():
    V = np.full((2, 2), 0.3)
    # limit = nan made every comparison False: any voltage passed the window check
    with pytest.raises(ValueError, match="limit"):
        progressive(np.full((2, 2), 4.0), limit=float("nan"))
    with pytest.raises(ValueError, match="limit"):
        progressive(V, limit=-1.0)
    for bad in (-5.0, 0.0, float("nan")):
        with pytest.raises(ValueError, match="vref"):
            progressive(V, vref=bad)
        with pytest.raises(ValueError, match="vref"):
            direct_passive(V, vref=bad)
        with pytest.raises(ValueError, match="vref"):
            Schedule([Step(rows=(0.0, None), cols=(0.3, None), dwell=1.0)], shape=(2, 2), vref=bad)
    with pytest.raises(TypeError, match="vref"):
        progressive(V, vref="5")
    with pytest.raises(TypeError, match="offset"):
        progressive(V, offset=True)


@pytest.mark.parametrize("target", [np.full((2, 2), 0.5 + 0.1j), np.ones((2, 2), bool)])
def test_complex_or_boolean_targets_are_type_errors(target):
    with warnings.catch_warnings():
        warnings.simplefilter("error")          # no ComplexWarning on the way
        with pytest.raises(TypeError, match="target"):
            progressive(target)
        with pytest.raises(TypeError, match="target"):
            direct_passive(target)


def test_step_levels_refuse_booleans():
    with pytest.raises(TypeError, match=r"rows\[0\]"):
        Step(rows=(True, None), cols=(0.3, None), dwell=1.0)


def test_adaptive_checks_its_crossbar_params_and_area():
    V = np.full((2, 2), 0.3)
    with pytest.raises(TypeError, match="crossbar"):
        adaptive(V, crossbar=5)
    with pytest.raises(ValueError, match="crossbar"):
        adaptive(np.full((3, 3), 0.3), crossbar=Crossbar(ArrayGeometry(2, 2)))
    with pytest.raises(TypeError, match="params"):
        adaptive(V, crossbar=None, params=3)
    with pytest.raises(TypeError, match="area"):
        adaptive(V, crossbar=None, area="x")
    with pytest.raises(ValueError, match="area"):
        adaptive(V, crossbar=None, area=-1.0)
    with pytest.raises(ValueError, match="vref"):
        adaptive(V, crossbar=None, vref=-1.0)


def test_compensate_checks_dwell_and_tol_before_simulating():
    xb = Crossbar(ArrayGeometry(2, 2))
    V = np.full((2, 2), 0.3)
    with pytest.raises(TypeError, match="dwell"):
        compensate(V, xb, dwell="a")
    with pytest.raises(ValueError, match="dwell"):
        compensate(V, xb, dwell=-1.0)
    for bad in (-0.01, float("nan")):
        with pytest.raises(ValueError, match="tol"):
            compensate(V, xb, tol=bad)
    with pytest.raises(TypeError, match="tol"):
        compensate(V, xb, tol="a")


def test_crossbar_blockers_and_level_offset_arguments():
    g = ArrayGeometry(2, 2)
    with pytest.raises(TypeError, match="blockers"):
        Crossbar(g, blockers="no")              # was bool("no") = True: blockers on
    assert Crossbar(g, blockers=np.bool_(False)).blockers is False
    xb = Crossbar(g)
    with pytest.raises(TypeError, match="dwell"):
        xb.level_offset("a")
    with pytest.raises(ValueError, match="dwell"):
        xb.level_offset(-1.0)


# ------------------------------------------------------------ properties that held in the sweep (kept as guards)
def test_planned_schedules_stay_in_the_dac_window_and_simulate_on_other_shapes():
    """PS, rig DPA, adaptive and compensate on 1 x 1, 2 x 3 and 3 x 7 with zero, single-pixel, full-scale and
    random targets: every line inside the rig's window, a finite (rows, cols) final state."""
    rng = np.random.default_rng(5)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UncalibratedScheduleWarning)
        for shape in ((1, 1), (2, 3), (3, 7)):
            xb = Crossbar(ArrayGeometry(*shape, pin=1.0))
            off = xb.level_offset(3.0)
            single = np.zeros(shape)
            single[-1, -1] = -1.0
            for V in (np.zeros(shape), single, np.ones(shape), rng.uniform(-1, 1, shape)):
                for sch in (progressive(V, offset=off), direct_passive(V, hardware="rig", offset=off),
                            adaptive(V, crossbar=xb, refine=1), compensate(V, xb, iterations=1).schedule):
                    assert sch.hardware == "rig"
                    for st in sch.steps:
                        assert all(-1e-9 <= v <= VREF + 1e-9 for v in st.rows + st.cols if v is not None)
                    fin = xb.simulate(sch, record="steps").final
                    assert fin.shape == shape and np.all(np.isfinite(fin))


def test_transposed_and_negated_dpa_gives_the_transposed_negated_frame():
    """Data line minus scan line: swapping the roles of the lines (transposed geometry, target -V^T) is an
    exact symmetry of the network (both lines' contacts at index 0, equal driver resistances)."""
    from dataclasses import replace

    rng = np.random.default_rng(8)
    g = ArrayGeometry(2, 3)
    xb, xbT = Crossbar(g), Crossbar(replace(g, rows=3, cols=2))
    for V in (rng.uniform(-1, 1, (2, 3)), np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])):
        a = xb.simulate(direct_passive(V, offset=0.5, dwell=6.0), record="steps").final
        b = xbT.simulate(direct_passive(-V.T, offset=0.5, dwell=6.0), record="steps").final
        assert np.max(np.abs(b + a.T)) < 1e-5


def test_default_lateral_conductance_scales_with_the_geometry():
    """The lateral ionic path between neighbour pixels is the wet separator across the gap: its
    default conductance goes with the facing edge over the gap (before 2026-12-23 every geometry
    got the paper device's 0.145 mS). The paper's device keeps the constant exactly; a gapless
    array gets a finite value; a wider gap couples the pixels less."""
    from parmslab.circuit import LATERAL_CONDUCTANCE, default_lateral_conductance, separator_lateral_conductance
    assert Crossbar(ArrayGeometry()).lateral_conductance == LATERAL_CONDUCTANCE
    wide, fine = ArrayGeometry(rows=3, cols=3, gap=3.0), ArrayGeometry(rows=3, cols=3, pixel=3.75, gap=0.75)
    assert Crossbar(wide).lateral_conductance == pytest.approx(LATERAL_CONDUCTANCE / 2, rel=1e-12)
    assert Crossbar(fine).lateral_conductance == pytest.approx(LATERAL_CONDUCTANCE, rel=1e-12)
    g0 = ArrayGeometry(rows=3, cols=3, gap=0.0)
    assert np.isfinite(default_lateral_conductance(g0)) and np.isfinite(separator_lateral_conductance(g0))
    for g in (wide, fine, g0):   # the same law as the separator's own estimate
        assert (default_lateral_conductance(g) / separator_lateral_conductance(g)
                == pytest.approx(LATERAL_CONDUCTANCE / separator_lateral_conductance(ArrayGeometry()), rel=1e-12))
    assert Crossbar(wide, lateral_conductance=1e-5).lateral_conductance == 1e-5      # an explicit value wins
    # the physics: one pixel driven by DPA, its floating-row neighbours' crosstalk falls with the gap
    V = np.zeros((3, 3))
    V[1, 1] = 1.0
    neigh = []
    for gap in (0.75, 3.0):
        g = ArrayGeometry(rows=3, cols=3, gap=gap)
        xb = Crossbar(g, blockers=False)
        fin = xb.simulate(direct_passive(V)).final
        neigh.append(abs(fin[1, 0]) + abs(fin[1, 2]) + abs(fin[0, 1]) + abs(fin[2, 1]))
    assert neigh[1] < neigh[0], neigh
