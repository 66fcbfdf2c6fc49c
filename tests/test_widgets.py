"""Widget logic of the interactive lab, driven from Python with the real components.

Real: the shipped forward MLP (``data/models/forward.pt``), the inverse
(:func:`parmslab.control.inverse`), the targets library, the virtual device (its
fast linear-plate shape stage, time scaling off) directly and through the firmware
protocol (``SerialDevice("parmssim://...")``). A dropped device is a real one whose
port is closed in the middle of a frame (the cable pulled).
"""

from __future__ import annotations

import io
import math

import numpy as np
import pytest

from parmslab import ArrayGeometry
from parmslab.control import check_constraints
from parmslab.device import SerialDevice, VirtualDevice
from parmslab.device.protocol import schedule_wire_steps
from parmslab.scan import progressive
from parmslab.plot.widgets import SurfaceView, heatmap_png, heatmap_rgb
from parmslab import targets as T
from parmslab.widgets import (PRESETS, DeviceLink, LabPanel, TargetSketch, VoltagePanel, default_predictor,
                              max_neighbour_step, preset_voltages)

G = ArrayGeometry()


def _plate_device(url: str = "virtual", electrical: str = "auto"):
    return VirtualDevice(unit=1, timescale=float("inf"), shape="plate", electrical=electrical)


def received(dev, V) -> bool:
    """True when the device's last frame switched its relays exactly as the PS frame of V does."""
    wires = schedule_wire_steps(progressive(V, dwell=3.0))
    got = [r for _, r in dev.history]
    # begin_step records each step's relays, float_all a 0 after the frame
    return got[-len(wires) - 1:] == [w.relays for w in wires] + [0]


class _Factory:
    """Opens real devices and remembers them (so the test can inspect what they received)."""

    def __init__(self, kind: str = "virtual", electrical: str = "auto") -> None:
        self.kind, self.electrical = kind, electrical
        self.opened: list = []

    def __call__(self, url: str):
        if self.kind == "virtual":
            dev = _plate_device(electrical=self.electrical)
        else:
            vd = _plate_device(electrical=self.electrical)
            dev = SerialDevice(vd.url)
            assert dev.virtual is vd
        self.opened.append(dev)
        return dev


@pytest.fixture(scope="module")
def models():
    """The shipped models (``data/models``), the real defaults of the widgets.

    Until the models are shipped, a small ForwardMLP / InverseMLP pair is trained
    here on the virtual device's own linear-plate shape stage (real components, a
    few seconds), and the inverse is given to the widgets explicitly.
    """
    try:
        fwd = default_predictor(G, 20)
        from parmslab.control import default_models
        if default_models()[1] is None:
            raise FileNotFoundError("no inverse model")
        return fwd, None
    except FileNotFoundError:
        import torch
        from parmslab.control import inverse
        from parmslab.device.virtual import PlateShape
        from parmslab.models import ForwardMLP, InverseMLP
        torch.set_num_threads(1)
        ps, (X, Y) = PlateShape(m=25), G.sampling_grid(20)
        rng = np.random.default_rng(0)
        V = np.stack([preset_voltages("random", seed=rng) for _ in range(500)])
        Z = np.stack([ps(v, G, None).z(X, Y) for v in V])
        fwd = ForwardMLP(hidden=(128,), max_epochs=40, seed=0).fit(V, Z, progress=False)
        inv = InverseMLP(hidden=(128,), max_epochs=40, seed=0).fit(Z, V, progress=False)
        return fwd, (lambda t, m: inverse(t, method=m, forward=fwd, inverse_model=inv))


@pytest.fixture(scope="module")
def forward(models):
    return models[0]


@pytest.fixture(scope="module")
def inv(models):
    return models[1]


@pytest.fixture
def panel(forward):
    f = _Factory()
    p = VoltagePanel(G, predictor=forward, device_factory=f, view="none")
    p.factory = f
    return p


# ------------------------------------------------------------------ presets
@pytest.mark.parametrize("name", PRESETS)
@pytest.mark.parametrize("window,limit,geom", [((-1.0, 1.0), 1.0, ArrayGeometry()),
                                               ((-0.5, 0.8), 0.6, ArrayGeometry(rows=4, cols=5)),
                                               ((0.0, 1.0), 0.3, ArrayGeometry(rows=7, cols=3))])
def test_presets_respect_window_and_neighbour_limit(name, window, limit, geom):
    for seed in range(25):
        V = preset_voltages(name, geom, vmin=window[0], vmax=window[1], neighbour_limit=limit, seed=seed)
        assert V.shape == geom.shape
        assert V.min() >= window[0] - 1e-12 and V.max() <= window[1] + 1e-12
        assert max_neighbour_step(V) < limit, (name, seed, V)
        assert np.allclose(V / 0.05, np.round(V / 0.05), atol=1e-9), "presets sit on the slider grid"


def test_random_preset_is_seeded_and_spread():
    a = preset_voltages("random", seed=3)
    assert np.array_equal(a, preset_voltages("random", seed=3))
    assert not np.array_equal(a, preset_voltages("random", seed=4))
    allv = np.concatenate([preset_voltages("random", seed=s).ravel() for s in range(200)])
    # the limit only binds locally: values fill the window
    assert allv.min() <= -0.9 and allv.max() >= 0.9 and allv.std() > 0.4
    steps = [max_neighbour_step(preset_voltages("random", seed=s)) for s in range(200)]
    assert max(steps) > 0.85                                   # the limit is used, not avoided


def test_shaped_presets():
    assert np.all(preset_voltages("zero") == 0)
    cb = preset_voltages("checkerboard")
    assert cb[0, 0] == -cb[0, 1] == -cb[1, 0] == cb[1, 1] > 0
    dome = preset_voltages("dome")
    assert np.all(dome == dome[0, 0]) and dome[0, 0] < 0       # concave down everywhere
    ridge = preset_voltages("ridge")
    assert np.all(ridge[:, 2:4] < 0) and np.all(ridge[:, [0, 1, 4, 5]] == 0)


@pytest.mark.parametrize("kw,field", [(dict(name="spiral"), "preset"), (dict(name="zero", vmin=1, vmax=0), "window"),
                                      (dict(name="zero", neighbour_limit=0), "neighbour_limit"),
                                      (dict(name="zero", step=-1), "step"),
                                      (dict(name="zero", amplitude=float("nan")), "amplitude")])
def test_preset_bad_input(kw, field):
    with pytest.raises(ValueError, match=field):
        preset_voltages(**kw)


# ------------------------------------------------------------- VoltagePanel
def test_slider_change_updates_surface_data(panel, forward):
    rev, z0 = panel.revision, panel.z.copy()
    png0 = panel.pred_map.image.value
    panel.sliders[2][3].value = 0.6                            # what a drag does
    assert panel.V[2, 3] == pytest.approx(0.6)
    assert panel.revision == rev + 1
    expected = forward.predict(panel.V)
    np.testing.assert_allclose(panel.z, expected, atol=1e-12)
    assert np.abs(panel.z - z0).max() > 0.1
    assert panel.pred_map.image.value != png0                  # the heat map was redrawn
    assert panel.surface_digest() in panel.readout.value and "V[2,3]=+0.60" in panel.readout.value
    assert panel.last_update_seconds > 0


def test_sliders_cannot_leave_the_window(forward):
    p = VoltagePanel(G, predictor=forward, view="none", vmin=-0.5, vmax=0.8, device_factory=_Factory())
    for line in p.sliders:
        for s in line:
            assert (s.min, s.max) == (-0.5, 0.8)
    p.sliders[0][0].value = 3.0                                # ipywidgets clamps to the slider range
    assert p.V[0, 0] == pytest.approx(0.8)
    with pytest.raises(ValueError, match=r"V\[1,1\].*\[-0.5, 0.8\]"):
        p.set_pixel(1, 1, -0.9)
    with pytest.raises(ValueError, match=r"\[-0.5, 0.8\] V"):
        p.set_voltages(np.full((6, 6), 0.9))
    with pytest.raises(ValueError, match="pixel"):
        p.set_pixel(6, 0, 0.1)
    V = p.preset("random", seed=2)
    assert V.min() >= -0.5 and V.max() <= 0.8 and max_neighbour_step(V) < 1.0
    np.testing.assert_allclose(p.z, forward.predict(V), atol=1e-12)


def test_fem_on_request():
    """The FEM button solves the current voltages with the real shell FEM (a 2 x 2 array, coarse mesh)."""
    from parmslab.fem import solve_sheet
    from parmslab.widgets import PlatePredictor, default_fem
    g = ArrayGeometry(rows=2, cols=2)
    p = VoltagePanel(g, predictor=PlatePredictor(g, n=8, m=15), fem=default_fem(g, 8, h=3.0), n=8,
                     view="none", device_factory=_Factory())
    p.set_voltages([[0.5, -0.3], [0.2, 0.4]])
    z = p.solve_fem()
    ref = solve_sheet(p.V, geometry=g, h=3.0).grid(8)[..., 2]
    np.testing.assert_allclose(z, ref, atol=1e-9)
    np.testing.assert_allclose(p.fem_map.data, ref, atol=1e-9)
    assert "FEM done" in p.status.value and p.fem_map.box.layout.display is None
    # small voltages: the linear plate and the nonlinear shell agree to within a fraction of the relief
    assert np.sqrt(np.mean((z - p.z) ** 2)) < 0.5 * np.ptp(ref)


def test_apply_reaches_the_virtual_device(panel):
    V = panel.preset("random", seed=5)
    res = panel.apply()
    dev = panel.factory.opened[-1]
    assert res.ok, res.message
    assert res.steps == res.steps_done == 12 and panel.progress.value == panel.progress.max == 12
    assert dev.state.steps == 12 and panel.link.frames == 1 and received(dev, V)
    assert res.measured.shape == (20, 20)
    np.testing.assert_allclose(panel.meas_map.data, res.measured)
    assert "frame done" in panel.status.value
    # the same device stays open: its mechanical state carries over to the next frame
    panel.preset("dome")
    assert panel.apply().ok and len(panel.factory.opened) == 1 and dev.state.steps == 24
    assert received(dev, panel.V)


def test_apply_charges_the_pixels(forward):
    """With independent pixels (the device's ideal electrical stage) the frame sets every pixel."""
    f = _Factory(electrical="ideal")
    p = VoltagePanel(G, predictor=forward, device_factory=f, view="none")
    V = p.preset("random", seed=7)
    assert p.apply().ok
    px = f.opened[-1].state.pixel
    big = np.abs(V) > 0.1
    assert np.all(np.sign(px[big]) == np.sign(V[big]))
    assert np.corrcoef(px.ravel(), V.ravel())[0, 1] > 0.95


def test_link_drives_the_crossbar_with_the_closed_loops_level_offset():
    """On the crossbar (charge transfer) the frame carries the device's level offset, as the
    closed loop's and the demos' scans do (``feedback.device_offset``): the pixels end
    where that scan puts them, not where a plain ``progressive(V, dwell)`` would."""
    from parmslab.feedback import device_offset, level_window
    f = _Factory(electrical="crossbar")
    link = DeviceLink(f, measure=lambda dev: None, geometry=G)
    probe = _plate_device(electrical="crossbar")               # levels the offset leaves in the 1 V window
    lo, hi = level_window(probe, device_offset(probe, link.dwell))
    a = min(0.5, -lo, hi)
    V = np.round(np.random.default_rng(11).uniform(-a, a, G.shape), 2)
    res = link.send(V)
    assert res.ok, res.message
    dev = f.opened[-1]
    off = device_offset(dev, link.dwell)
    assert off > 0.02 and res.offset == off and "level offset" in res.message
    ref = _plate_device(electrical="crossbar")                 # the closed loop's drive of the same V
    ref.apply(progressive(V, dwell=link.dwell, offset=device_offset(ref, link.dwell)))
    np.testing.assert_allclose(dev.state.pixel, ref.state.pixel, atol=1e-9)
    plain = _plate_device(electrical="crossbar")               # without the offset: visibly elsewhere
    plain.apply(progressive(V, dwell=link.dwell))
    assert np.abs(dev.state.pixel - plain.state.pixel).max() > 0.01
    # independent pixels have no level offset: the plain frame, unchanged
    f0 = _Factory(electrical="ideal")
    res0 = DeviceLink(f0, measure=lambda dev: None, geometry=G).send(V)
    assert res0.ok and res0.offset == 0.0 and received(f0.opened[-1], V)


def test_apply_through_the_firmware_protocol(forward):
    f = _Factory("serial")
    p = VoltagePanel(G, predictor=forward, device_factory=f, view="none")
    V = p.preset("checkerboard")
    res = p.apply()
    assert res.ok, res.message
    vd = f.opened[-1].virtual
    assert vd.state.steps == 12 and received(vd, V)
    assert res.measured is not None                           # measured through the port's virtual device
    p.link.close()


def test_device_dropping_mid_frame_leaves_panel_usable(forward):
    f = _Factory("serial")
    p = VoltagePanel(G, predictor=forward, device_factory=f, view="none")
    p.preset("random", seed=1)

    def pull_cable(change):                                    # the cable goes at step 4
        if change["new"] == 4 and f.opened and f.opened[-1].is_open():
            f.opened[-1]._port.close()

    p.progress.observe(pull_cable, names="value")
    res = p.apply()
    assert not res.ok
    assert 4 <= res.steps_done < 12
    assert "failed at step" in res.message and "/12" in res.message
    assert "failed at step" in p.status.value and "still usable" in p.status.value
    assert p.progress.bar_style == "danger" and not p.apply_button.disabled
    assert p.link.device is None                               # dropped, will reopen
    # still usable: sliders drive the surface, and Apply works again on a fresh connection
    rev = p.revision
    p.sliders[0][0].value = -0.4
    assert p.revision == rev + 1
    p.progress.unobserve(pull_cable, names="value")
    res2 = p.apply()
    assert res2.ok, res2.message
    assert len(f.opened) == 2
    p.link.close()


def test_unreachable_device_reports_and_recovers(forward):
    p = VoltagePanel(G, predictor=forward, view="none")
    res = p.apply("socket://127.0.0.1:9")                      # nothing listens there
    assert not res.ok and "while opening" in res.message and "DeviceError" in res.message
    assert "still usable" in p.status.value
    p.link.factory = _Factory()
    assert p.apply("virtual").ok


# ------------------------------------------------------------- TargetSketch
@pytest.fixture
def sketch(forward, inv):
    f = _Factory()
    s = TargetSketch(G, predictor=forward, inverse=inv, device_factory=f, view="none")
    s.factory = f
    return s


def test_paint_brush(sketch):
    sketch.paint(2, 7, height=5.0, radius=8.0)
    z = sketch.target
    x, y = sketch.cell_x[7], sketch.cell_y[2]
    k = np.unravel_index(np.argmax(z), z.shape)
    assert abs(sketch.X[k] - x) <= 3.0 and abs(sketch.Y[k] - y) <= 3.0     # peak under the cell
    d = np.hypot(sketch.X - x, sketch.Y - y)
    np.testing.assert_allclose(z, 5.0 * np.exp(-(d / 8.0) ** 2))
    sketch.paint(2, 7, height=5.0, radius=8.0)                   # add mode accumulates
    assert sketch.target.max() == pytest.approx(2 * z.max())
    sketch.paint(2, 7, height=-1.0, radius=8.0, mode="set")      # set mode blends to the height
    assert sketch.target[k] == pytest.approx(-1.0, abs=0.3)
    # the painted cell is coloured by the target's height (warmer than an untouched corner)
    assert sketch.canvas[2][7].style.button_color != sketch.canvas[9][0].style.button_color
    with pytest.raises(ValueError, match="cell"):
        sketch.paint(10, 0)
    with pytest.raises(ValueError, match="radius"):
        sketch.paint(0, 0, radius=0.0)
    with pytest.raises(ValueError, match="mode"):
        sketch.paint(0, 0, mode="smudge")


def test_stroke_brush_draws_a_polyline_ridge(sketch):
    sketch.paint(2, 2, height=4.0, radius=8.0)                 # something under the strokes
    before = sketch.target.copy()
    sketch.brush_mode.value = "stroke"
    for r, c in ((1, 1), (1, 8), (8, 8)):                      # an L across the sheet
        sketch.paint(r, c, height=6.0, radius=6.0)
    pts = [(sketch.cell_x[c], sketch.cell_y[r]) for r, c in ((1, 1), (1, 8), (8, 8))]
    ridge = T.strokes([pts], height=6.0, stroke=3.0)
    np.testing.assert_allclose(sketch.target, before + ridge.func(sketch.X, sketch.Y))
    # a point on the stroke's corner is 6 mm above what was there, one far from it unchanged
    k = np.unravel_index(np.argmin(np.hypot(sketch.X - pts[1][0], sketch.Y - pts[1][1])), sketch.X.shape)
    assert sketch.target[k] - before[k] > 4.0
    assert sketch.end_stroke() == 3 and sketch.end_stroke() == 0
    kept = sketch.target.copy()
    sketch.paint(5, 1, height=-3.0, radius=4.0)                # a new stroke (a groove) starts from the kept target
    sketch.paint(5, 4, height=-3.0, radius=4.0)
    groove = T.strokes([[(sketch.cell_x[1], sketch.cell_y[5]), (sketch.cell_x[4], sketch.cell_y[5])]],
                       height=-3.0, stroke=2.0)
    np.testing.assert_allclose(sketch.target, kept + groove.func(sketch.X, sketch.Y))
    assert "stroke" in sketch.status.value
    # choosing a shape mid-stroke ends the stroke: the next click starts a new one on the shape
    sketch.choose("dome")
    dome = sketch.target.copy()
    sketch.paint(5, 7, height=2.0, radius=4.0)
    dot = T.strokes([[(sketch.cell_x[7], sketch.cell_y[5])]], height=2.0, stroke=2.0)
    np.testing.assert_allclose(sketch.target, dome + dot.func(sketch.X, sketch.Y))
    sketch.clear()
    assert np.all(sketch.target == 0) and sketch.end_stroke() == 0


def test_shapes_and_stl(sketch):
    assert {"dome", "saddle", "ridge", "wave", "letter_P", "letter_U"} <= set(sketch.shapes)
    sketch.choose("saddle")
    np.testing.assert_allclose(sketch.target, T.static_targets(G)["saddle"].grid(G, 20))
    from parmslab.widgets import MODELS_DIR
    stl = MODELS_DIR.parent / "targets" / "dome.stl"
    sketch.load_stl(stl)
    dome = T.dome(8.0, G).grid(G, 20)
    assert np.abs(sketch.target - dome).max() < 0.3             # STL triangulation at 1.5 mm
    sketch.load_stl(stl.read_bytes())                           # as the upload widget delivers it
    assert np.abs(sketch.target - dome).max() < 0.3
    with pytest.raises(ValueError, match="shape"):
        sketch.choose("teapot")
    with pytest.raises(ValueError, match="NaN"):
        sketch.set_target(np.full((20, 20), np.nan))
    with pytest.raises(ValueError, match=r"\(20, 20\)"):
        sketch.set_target(np.zeros((6, 6)))


@pytest.mark.parametrize("method", ["optimise", "mlp"])
def test_solve_previews_reachable_surface(sketch, forward, method):
    sketch.choose("dome")
    oc = sketch.solve(method)
    assert check_constraints(oc.V).satisfied
    assert oc.V.min() >= -1 and oc.V.max() <= 1 and max_neighbour_step(oc.V) < 1.0
    np.testing.assert_allclose(oc.reachable, forward.predict(oc.V), atol=1e-9)
    np.testing.assert_allclose(oc.error, oc.reachable - oc.target)
    assert oc.rmse == pytest.approx(float(np.sqrt(np.mean(oc.error ** 2))))
    rms = np.sqrt(np.mean(oc.target ** 2))
    if method == "optimise":
        assert oc.rmse < 0.5 * rms                                  # the dome is within reach
    else:
        # the inverse MLP's own accuracy is the model's business (provisional: trained on a
        # partial FEM dataset, see data/models/metrics.json); the widget must still improve on flat
        assert oc.rmse < rms
    np.testing.assert_allclose(sketch.reach_map.data, oc.reachable)


def test_unreachable_target_gets_best_approximation(sketch):
    X, Y = sketch.X, sketch.Y
    step = np.where(X > 0, 40.0, -40.0) * (np.abs(Y) < 10)      # a 80 mm cliff: no voltage makes it
    sketch.set_target(step)
    oc = sketch.solve("optimise")
    assert not oc.reachable_ok and oc.relative > 0.25
    assert oc.residual > 5.0 and math.isfinite(oc.rmse)
    assert "best reachable approximation" in sketch.status.value
    assert oc.V.min() >= -1 and oc.V.max() <= 1 and max_neighbour_step(oc.V) < 1.0
    np.testing.assert_allclose(sketch.error_map.data, oc.reachable - step)


def test_actuate_overlays_measured_cloud(forward, inv):
    f = _Factory()
    sk = TargetSketch(G, predictor=forward, inverse=inv, device_factory=f, view="static")
    sk.choose("dome")
    fr = sk.actuate()                                           # solves first (target is new)
    assert fr.ok, fr.message
    dev = f.opened[-1]
    assert dev.state.steps == 12 and sk.link.frames == 1 and received(dev, sk.outcome.V)
    assert fr.cloud is not None and fr.cloud.shape[1] == 3 and len(fr.cloud) > 100
    assert sk.view3d.cloud is fr.cloud
    if not sk.view3d.error:                                     # a GL stack is present: the image exists
        assert sk.view3d.png[:4] == b"\x89PNG"
    assert "RMSE(measured - target)" in sk.status.value


def test_sequence_plays_as_dynamic_morph(sketch):
    n = sketch.load_sequence(2)
    assert n == 6
    played = sketch.play_sequence(sketch.sequence[:3])
    assert [fr.ok for _, _, fr in played] == [True, True, True]
    dev = sketch.factory.opened[-1]
    assert len(sketch.factory.opened) == 1 and dev.state.steps == 36 and sketch.link.frames == 3
    # each step's frame carries that step's inverse
    names = [nm for nm, _, _ in played]
    assert names == ["sequence2_step1", "sequence2_step2", "sequence2_step3"]
    np.testing.assert_allclose(played[-1][2].V, played[-1][1].V)
    assert received(dev, played[-1][1].V)
    with pytest.raises(ValueError, match="empty"):
        sketch.clear_sequence()
        sketch.play_sequence()


# ----------------------------------------------------------------- LabPanel
def test_lab_panel_shares_one_device(forward, inv):
    f = _Factory()
    lab = LabPanel(G, predictor=forward, inverse=inv, device_factory=f, view="none")
    assert lab.voltage.link is lab.sketch.link is lab.link
    lab.voltage.preset("dome")
    assert lab.voltage.apply().ok
    lab.sketch.choose("ridge")
    assert lab.sketch.actuate().ok
    assert len(f.opened) == 1 and f.opened[0].state.steps == 24
    lab.send_to_sliders()
    np.testing.assert_allclose(lab.voltage.V, lab.sketch.outcome.V, atol=1e-12)
    lab.device_box.value = "socket://127.0.0.1:9"
    assert lab.link.url == "socket://127.0.0.1:9" and lab.link.device is None
    lab.link.factory = SerialDevice
    assert lab.connect() is False and "cannot open" in lab.device_status.value
    res = lab.voltage.apply()
    assert not res.ok and "still usable" in lab.voltage.status.value


def test_plate_stand_in_matches_the_device_plate():
    """The stand-in used while no model is shipped is the device's plate, tabulated exactly."""
    from parmslab.device import PlateShape
    from parmslab.widgets import PlatePredictor
    g = ArrayGeometry(rows=4, cols=5)
    p = PlatePredictor(g, n=12, m=21)
    X, Y = g.sampling_grid(12)
    for seed in range(3):
        V = preset_voltages("random", g, seed=seed)
        np.testing.assert_allclose(p.predict(V), PlateShape(m=21)(V, g, None).z(X, Y), atol=1e-9)
    target = p.predict(preset_voltages("random", g, seed=9))          # reachable by construction
    v = p.inverse(target)
    assert v.min() >= -1 and v.max() <= 1 and max_neighbour_step(v) < 1.0
    assert np.sqrt(np.mean((p.predict(v) - target) ** 2)) < 0.05 * np.ptp(target)
    with pytest.raises(ValueError, match=r"\[-1.0, 1.0\] V"):
        p.predict(np.full(g.shape, 2.0))


# ----------------------------------------------------------------- drawing
def test_heatmap_orientation_and_nan():
    from PIL import Image
    z = np.zeros((4, 5))
    z[0, :] = 10.0                                                # row 0 = lowest y
    z[3, 4] = np.nan
    img = np.asarray(Image.open(io.BytesIO(heatmap_png(z, -10, 10, scale=2))))
    assert img.shape[:2] == (8, 10)
    hi = heatmap_rgb(np.array([[10.0]]), -10, 10)[0, 0]
    assert np.array_equal(img[-1, 0, :3], hi)                     # origin lower: row 0 at the bottom
    assert np.array_equal(img[0, -1, :3], [200, 200, 200])        # NaN in grey, top right
    with pytest.raises(ValueError, match="vmin"):
        heatmap_png(z, 1, 1)
    with pytest.raises(ValueError, match="scale"):
        heatmap_png(z, 0, 1, scale=0)


def test_surface_view_static_updates_image():
    X, Y = G.sampling_grid(20)
    v = SurfaceView(X, Y, backend="static")
    v.update(0.01 * X ** 2)
    assert not v.error, v.error
    png1 = v.png
    v.update(-0.01 * Y ** 2)
    assert v.png != png1 and v.renders == 2 and v.widget.value == v.png
    np.testing.assert_allclose(v.points[:, 2], (-0.01 * Y ** 2).ravel())
    with pytest.raises(ValueError, match="shape"):
        v.update(np.zeros((5, 5)))
    v.close()


def _sane_render(png: bytes) -> bool:
    """A rendered surface on the white background: mostly white, but not only."""
    from PIL import Image
    a = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    white = np.mean(np.all(a > 245, axis=-1))
    return a.shape == (320, 420, 3) and 0.3 < white < 0.98


def test_surface_view_renders_from_other_threads():
    """ipykernel 7 runs widget callbacks on subshell threads: renders must stay intact."""
    import threading
    X, Y = G.sampling_grid(20)
    views = [SurfaceView(X, Y, backend="static"), SurfaceView(X, Y, backend="static")]
    views[0].update(0.01 * X ** 2)
    views[1].update(0.01 * Y ** 2)
    ref = views[0].png
    out = {}

    def worker(k):
        views[k % 2].update((0.012 + 0.002 * k) * X ** 2 if k % 2 == 0 else -0.01 * Y ** 2)
        out[k] = views[k % 2].png

    ts = [threading.Thread(target=worker, args=(k,)) for k in range(6)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert all(_sane_render(p) for p in out.values()), "a render from a worker thread is corrupted"
    assert out[0] != ref
    for v in views:
        v.close()


def test_panels_work_on_another_geometry_and_keep_the_actuator_window():
    """A 2 x 3 array: the lab falls back to the plate (no shipped model for it) and opens a 2 x 3
    virtual device; the slider window cannot leave +-1 V, a NaN slider value is not taken, and a
    device of another shape is refused when the link opens it."""
    import warnings
    from parmslab.device import VirtualDevice
    from parmslab.widgets import VoltagePanel
    from parmslab.widgets.link import DeviceLink
    g = ArrayGeometry(rows=2, cols=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)          # "... uses the linear-plate stand-in"
        p = VoltagePanel(geometry=g, view="none")
    p.set_pixel(1, 2, 0.4)
    p.sliders[1][2].value = float("nan")
    assert p.V[1, 2] == pytest.approx(0.4) and p.sliders[1][2].value == pytest.approx(0.4)
    assert p.link.open().geometry.shape == (2, 3)
    for lo, hi in ((-3.0, 3.0), (-1.0, 1.5), (-2.0, 0.5)):
        with pytest.raises(ValueError, match=r"must lie within the actuator's window \[-1, 1\] V"):
            VoltagePanel(vmin=lo, vmax=hi, view="none", predictor=p.predictor)
    link = DeviceLink(lambda url: VirtualDevice(unit=None, timescale=float("inf"), shape="plate"), geometry=g)
    with pytest.raises(ValueError, match="is a 6 x 6 array, the panel's geometry is 2 x 3"):
        link.open()
    for kw, msg in ((dict(url=None), "device url"), (dict(n=-1), "n must be an int in 2..200")):
        with pytest.raises(ValueError, match=msg):
            DeviceLink(**kw)


def test_sketch_refuses_an_inverse_that_answers_outside_the_window(forward):
    """Round-off beyond +-1 V is clipped; an inverse answering 5 V is an error, not a clipped success."""
    from parmslab.widgets import TargetSketch
    for volts, ok in ((1.0 + 1e-9, True), (5.0, False)):
        s = TargetSketch(G, predictor=forward, inverse=lambda t, m, v=volts: np.full(G.shape, v), view="none")
        s.choose("dome")
        if ok:
            assert s.solve("optimise").V.max() == 1.0
        else:
            with pytest.raises(ValueError, match=r"outside the actuator window \[-1, 1\] V \(max \|V\| = 5 V\)"):
                s.solve("optimise")


def test_a_sequence_that_raises_mid_way_keeps_the_frames_it_sent(sketch):
    sketch.choose("dome")
    good = sketch.target.copy()
    bad = np.full_like(good, np.nan)
    before = len(sketch.history)
    with pytest.raises(ValueError):
        sketch.play_sequence([("one", good), ("two", bad)])
    assert len(sketch.history) == before + 1 and sketch.history[-1][0] == "one"
