"""SerialDevice driver suite on every backend, plus the virtual device's physics.

Backends: ``virtual`` (the parmssim:// URL handler), ``simavr`` (the firmware on a
simulated ATmega2560) and ``board`` (a real controller, only when the environment
variable PARMSLAB_PORT names its port).
"""

from __future__ import annotations

import os
import socket
import threading
import time

import numpy as np
import pytest

from parmslab import ArrayGeometry
from parmslab.actuator import ActuatorParams, drive, float_, simulate
from parmslab.device import DeviceError, SerialDevice, VirtualDevice
from parmslab.device.protocol import command, frame_steps, volts_to_mv
from parmslab.device.virtual import IdealPixels, PlateShape, ShapeResult, SimpleCamera, Unit
from parmslab.scan import Schedule, Step

pytestmark = pytest.mark.timeout(120)

BACKENDS = ["virtual", "simavr"] + (["board"] if os.environ.get("PARMSLAB_PORT") else [])
VIRTUAL_URL = "parmssim://?unit=3&timescale=1&electrical=ideal&shape=plate&camera=simple"


@pytest.fixture(scope="module")
def simavr_mcu():
    from parmslab.device.simavr import SimulatedMCU
    m = SimulatedMCU()
    yield m
    m.stop()


@pytest.fixture(params=BACKENDS)
def url(request):
    if request.param == "virtual":
        return VIRTUAL_URL
    if request.param == "simavr":
        return request.getfixturevalue("simavr_mcu").url
    return os.environ["PARMSLAB_PORT"]


@pytest.fixture()
def dev(url):
    d = SerialDevice(url, timeout=3.0)
    yield d
    d.close()


def _one_pixel_step(i: int, j: int, v: float, dwell: float) -> Step:
    rows = [None] * 6
    cols = [None] * 6
    rows[i] = 0.0 if v >= 0 else 5.0
    cols[j] = v if v >= 0 else 5.0 + v
    return Step(rows=tuple(rows), cols=tuple(cols), dwell=dwell)


# ----------------------------------------------------------- the driver suite
def test_handshake(dev):
    assert dev.info.shape == (6, 6) and dev.info.proto == 1 and dev.info.vref == 5.0
    s = dev.status()
    assert s.floating and s.window == (-1.0, 1.0)
    assert 0 < dev.ping() < 5.0


def test_frame_with_progress(dev):
    V = np.array([[0.4, -0.4, 0, 0, 0, 0.9]] * 6)
    seen = []
    r = dev.frame(V, dwell=0.02, progress=lambda k, n, s: seen.append((k, n, s)))
    assert r.steps == 12 and [k for k, _, _ in seen] == list(range(1, 13))
    want = [w.to_step() for w in frame_steps(volts_to_mv(V), 20)]
    assert [s for _, _, s in seen] == want
    assert dev.status().floating


def test_schedule_with_progress(dev):
    steps = [_one_pixel_step(k % 6, (2 * k) % 6, 0.1 * (k % 10) - 0.45, 0.01) for k in range(15)]
    seen = []
    r = dev.apply(Schedule(steps, shape=(6, 6)), progress=lambda k, n, s: seen.append((k, n)))
    assert r.steps == 15 and seen == [(k, 15) for k in range(1, 16)]
    assert dev.status().floating


def test_window_refused_by_host_and_device(dev):
    n0 = dev.status().window_refusals
    with pytest.raises(ValueError, match="window"):
        dev.apply(Schedule([_one_pixel_step(0, 0, 0.5, 0.01), Step(rows=(0.0,) + (None,) * 5,
                                                                   cols=(1.5,) + (None,) * 5, dwell=0.01)],
                           shape=(6, 6)))
    with pytest.raises(ValueError, match="window"):
        dev.frame(np.full((6, 6), 1.01), dwell=0.01)
    assert dev.status().window_refusals == n0          # nothing reached the device
    with pytest.raises(DeviceError) as e:
        dev.request("STEP", "801", "0", "-", "-", "-", "-", "-", "1228", "10")     # +1.5 V on (0, 5)
    assert e.value.code == 5 and e.value.name == "WINDOW"
    assert dev.status().window_refusals == n0 + 1 and dev.status().queued == 0


def test_bad_commands(dev):
    for args, code in ((("WARP",), 3), (("STEP", "1"), 4), (("CFG", "WINDOW", "-6000", "0"), 4)):
        with pytest.raises(DeviceError) as e:
            dev.request(*args)
        assert e.value.code == code
    dev.request("CLEAR")
    with pytest.raises(DeviceError) as e:
        dev.request("RUN")
    assert e.value.code == 7


def test_crc_and_truncation_counted(dev):
    s0 = dev.status()
    dev.send_raw(command(77, "PING").replace(b"PING", b"PINH"))
    dev.send_raw(b"$78 STAT")
    dev.ping()
    dev.send_raw(b"$79 STEP 41 0")
    time.sleep(0.45)
    s = dev.status()
    assert s.crc == s0.crc + 1 and s.frame == s0.frame + 2


def test_watchdog_floats_when_the_host_goes_silent(url):
    d = SerialDevice(url, keepalive=0.0)
    try:
        n0 = d.status().wdog
        d.request("FRAME", 1000, *([300] * 36))
        t0 = time.monotonic()
        with pytest.raises(DeviceError, match="watchdog"):
            d._wait_run(12, [None] * 12, None, 5.0)
        assert time.monotonic() - t0 < 3.0          # (exactly < 1 s of simulated time: test_firmware)
        s = d.status()
        assert s.floating and s.wdog == n0 + 1
    finally:
        d.close()


def test_slow_progress_callback_does_not_trip_the_watchdog(dev):
    n0 = dev.status().wdog
    seen = []

    def slow(k, n, step):
        seen.append(k)
        if k == 2:
            time.sleep(0.9)                   # longer than the 0.5 s watchdog
    r = dev.frame(np.full((6, 6), 0.2), dwell=0.05, progress=slow)
    assert r.steps == 12 and seen == list(range(1, 13)) and dev.status().wdog == n0


def test_stop_mid_run_floats(dev):
    dev.request("FRAME", 1000, *([200] * 36))
    time.sleep(0.2)
    assert not dev.status().floating
    dev.stop()
    s = dev.status()
    assert s.floating and s.state == "IDLE" and s.queued == 0


def test_reconnect(dev):
    dev.reconnect()
    assert dev.info.shape == (6, 6) and dev.status().state == "IDLE"


# ---------------------------------------------------- faults of the link
def _server(handler):
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    srv.settimeout(10)

    def run():
        try:
            c, _ = srv.accept()
        except OSError:
            return
        with c:
            handler(c)
    t = threading.Thread(target=run, daemon=True)
    t.start()
    return srv, f"socket://127.0.0.1:{srv.getsockname()[1]}"


def test_not_a_parms_controller_is_reported():
    def chatter(c):
        t_end = time.monotonic() + 3
        c.settimeout(0.1)
        while time.monotonic() < t_end:
            try:
                if c.recv(100):
                    c.sendall(b"AT OK\r\nhello from a GPS\r\n")
            except socket.timeout:
                pass
            except OSError:
                return
    srv, url = _server(chatter)
    with pytest.raises(DeviceError, match="not a PARMS controller"):
        SerialDevice(url, retries=2)
    srv.close()


def test_silent_port_is_reported():
    srv, url = _server(lambda c: time.sleep(2))
    with pytest.raises(DeviceError, match="not answering"):
        SerialDevice(url, retries=2)
    srv.close()


def test_unopenable_port_and_bad_arguments():
    with pytest.raises(DeviceError, match="cannot open"):
        SerialDevice("/dev/does-not-exist-parms")
    with pytest.raises(DeviceError, match="cannot open"):
        SerialDevice("parmssim://?colour=blue")
    with pytest.raises(TypeError):
        SerialDevice(None)
    with pytest.raises(ValueError, match="timeout"):
        SerialDevice(VIRTUAL_URL, timeout=-1)
    with pytest.raises(ValueError, match="window"):
        SerialDevice(VIRTUAL_URL, window=(1, -1))


def test_serial_device_exposes_the_virtual_device():
    with SerialDevice("parmssim://?unit=4&timescale=inf&electrical=ideal&shape=plate") as d:
        d.frame(np.full((6, 6), 0.3), dwell=1.0)
        vd = d.virtual
        assert isinstance(vd, VirtualDevice) and vd.unit.seed == 4 and vd.t == pytest.approx(12.0)
        assert 0.05 < vd.state.pixel.min() <= vd.state.pixel.max() < 0.3     # 1 s rows: partly charged


def test_virtual_url_attaches_to_an_existing_device():
    vd = VirtualDevice(unit=None, timescale=float("inf"), electrical="ideal", shape=PlateShape(m=15))
    with SerialDevice(vd.url) as d:
        V = np.zeros((6, 6))
        V[2, 3] = 0.8
        V[4, 1] = -0.6
        d.frame(V, dwell=3.0)
    px = vd.state.pixel
    # one PS pass of 3 s charges a pixel to about 70 % (the paper's 85 % current drop in 3 s)
    assert 0.5 < px[2, 3] < 0.8 and -0.6 < px[4, 1] < -0.35
    assert np.all(np.abs(np.delete(px.ravel(), [2 * 6 + 3, 4 * 6 + 1])) < 1e-12)   # ideal: no crosstalk
    assert vd.t == pytest.approx(36.0)


# ---------------------------------------------------- virtual device physics
def test_ideal_pixels_match_the_single_actuator_model():
    """A pixel driven for 3 s then floating 60 s equals parmslab.actuator.simulate of one actuator."""
    g = ArrayGeometry()
    px = IdealPixels(g)
    st = _one_pixel_step(1, 4, 0.8, 3.0)
    px.step(st, 3.0)
    px.step(None, 60.0)
    ref = simulate(ActuatorParams(), [drive(0.8, 3.0), float_(60.0)], area=g.pixel ** 2, dt=0.01)
    assert px.pixel[1, 4] == pytest.approx(ref.u[-1], rel=2e-3)
    assert np.count_nonzero(px.pixel) == 1


def test_time_scaling_runs_a_36_s_frame_fast():
    vd = VirtualDevice(unit=0, timescale=100, electrical="ideal", shape=PlateShape(m=15))
    t = time.monotonic()
    vd.apply(np.full((6, 6), 0.5), dwell=3.0)
    wall = time.monotonic() - t
    # the scaled dwell is honoured (0.36 s), and it is not run in real time (36 s)
    assert vd.t == pytest.approx(36.0) and 0.35 < wall < 20.0


def test_floating_pixels_hold_and_relax_slowly():
    vd = VirtualDevice(unit=None, timescale=float("inf"), electrical="ideal", shape=PlateShape(m=15))
    vd.apply(np.full((6, 6), 0.8), dwell=3.0)
    u0 = vd.state.pixel.copy()
    vd.idle(180.0)
    u1 = vd.state.pixel
    loss = 1 - u1 / u0
    assert np.all(loss > 0.0) and np.all(loss < 0.2)         # holds while floating (paper: ~4 % in 3 min)


def test_unit_is_seeded_and_ideal_unit_is_identity():
    a, b, c = (Unit.from_seed(s, (6, 6)) for s in (3, 3, 4))
    assert np.array_equal(a.gain, b.gain) and not np.array_equal(a.gain, c.gain)
    u = np.random.default_rng(0).uniform(-1, 1, (6, 6))
    assert np.array_equal(Unit.ideal((6, 6)).effective(u), u)
    assert np.all(np.abs(a.offset) < 0.1) and 0.5 < a.leak < 2


def test_plate_shape_is_exact_for_uniform_curvature():
    """Uniform natural curvature k0 on a free plate: the paraboloid k0 (x^2 + y^2) / 2."""
    g = ArrayGeometry()
    ps = PlateShape(m=21)
    k0 = 0.01
    inner = np.full((ps.m - 2) ** 2, k0)
    r = ps.solve_curvature(g, inner)
    X, Y = np.meshgrid(r.x, r.y)
    assert np.allclose(r.displacement[..., 2], k0 * (X ** 2 + Y ** 2) / 2, atol=1e-6 * k0 * 33 ** 2)


def test_plate_shape_converges_and_has_the_right_sign():
    g = ArrayGeometry()
    V = np.zeros((6, 6))
    V[0, 0] = 1.0                                        # a corner pixel bends up (concave up, V > 0)
    X, Y = g.sampling_grid(20)
    zs = [PlateShape(m=m)(V, g, None).z(X, Y) for m in (23, 45, 89)]
    e1, e2 = np.abs(zs[0] - zs[2]).max(), np.abs(zs[1] - zs[2]).max()
    assert e2 < e1 / 2.5                                 # about second order
    x0, y0 = float(g.column_x()[0]), float(g.row_y()[0])
    r = PlateShape(m=45)(V, g, None)
    zx = r.z(np.array([x0 - 3, x0, x0 + 3]), np.array([y0, y0, y0]))
    zy = r.z(np.array([x0, x0, x0]), np.array([y0 - 3, y0, y0 + 3]))
    assert zx[0] + zx[2] - 2 * zx[1] > 0 and zy[0] + zy[2] - 2 * zy[1] > 0      # concave up
    far = r.z(np.array([-x0]), np.array([-y0]))                                 # opposite corner: rigid
    assert abs(far[0]) > 0                                                      # motion from the pin


def test_measurements_differ_between_units_like_real_devices():
    V = np.random.default_rng(5).uniform(-0.8, 0.8, (6, 6))
    zs = []
    for unit in (None, 1, 2):
        vd = VirtualDevice(unit=unit, timescale=float("inf"), electrical="ideal", shape=PlateShape(m=23),
                           camera=SimpleCamera(spacing=3.0))
        vd.apply(V, dwell=3.0)
        zs.append(vd.measure_grid(20, noise=0.0))
        cloud = vd.measure()
        assert cloud.ndim == 2 and cloud.shape[1] == 3 and np.all(np.isfinite(cloud))
    d12 = np.abs(zs[1] - zs[2]).max()
    d01 = np.abs(zs[0] - zs[1]).max()
    assert d12 > 0.05 and d01 > 0.05
    assert np.corrcoef(zs[0].ravel(), zs[1].ravel())[0, 1] > 0.8      # same shape, slightly off


def test_shape_stage_is_injectable_and_carries_state():
    calls = []

    def model(Veff, geometry, previous):
        calls.append(previous)
        x = np.linspace(-27, 27, 5)
        u = np.zeros((5, 5, 3))
        u[..., 2] = float(np.mean(Veff))
        return ShapeResult(x, x, u, state=len(calls))
    vd = VirtualDevice(unit=None, timescale=float("inf"), electrical="ideal", shape=model)
    vd.apply(np.full((6, 6), 0.5), dwell=3.0)
    z1 = vd.measure_grid(20, noise=0.0)
    vd.apply(np.full((6, 6), -0.5), dwell=3.0)
    z2 = vd.measure_grid(20, noise=0.0)
    assert calls == [None, 1] and z1.mean() > 0 > z2.mean()


def test_virtual_device_validates_input():
    with pytest.raises(ValueError, match="timescale"):
        VirtualDevice(timescale=0)
    with pytest.raises(TypeError, match="unit"):
        VirtualDevice(unit="three")
    with pytest.raises(ValueError, match="shape"):
        VirtualDevice(shape="clay")
    vd = VirtualDevice(timescale=float("inf"), electrical="ideal", shape=PlateShape(m=15))
    with pytest.raises(ValueError):
        vd.apply(np.full((6, 6), 2.0))
    with pytest.raises(ValueError, match="dwell"):
        vd.apply(np.zeros((6, 6)), dwell=-1)


def test_crossbar_stage_stepwise_equals_the_whole_schedule():
    """The virtual device steps the real crossbar one step at a time, carrying its state;
    that must equal simulating the whole PS schedule at once."""
    from parmslab.circuit import Crossbar
    from parmslab.scan import progressive
    from parmslab.feedback import device_offset, level_window
    g = ArrayGeometry()
    vd = VirtualDevice(g, unit=None, timescale=float("inf"), electrical="crossbar", shape=PlateShape(m=15))
    off = device_offset(vd)                  # the crossbar's own level offset (whatever its electrical model)
    lim = level_window(vd, off)[1]
    V = np.zeros((6, 6))
    V[1, 1] = lim
    V[4, 4] = -lim
    V[2, 5] = lim / 2
    vd.apply(progressive(V, dwell=3.0, offset=off))
    ref = Crossbar(g, blockers=True).simulate(progressive(V, dwell=3.0, offset=off)).final
    assert np.allclose(vd.state.pixel, ref, atol=1e-9)
    assert vd.state.pixel[1, 1] > 0.3 * lim and vd.state.pixel[4, 4] < -0.3 * lim


def test_pixel_voltage_plot_of_the_virtual_state():
    import matplotlib
    matplotlib.use("Agg")
    from parmslab.plot.device import plot_pixel_voltages, plot_relay_timeline
    vd = VirtualDevice(unit=2, timescale=float("inf"), electrical="ideal", shape=PlateShape(m=15))
    vd.apply(np.eye(6) * 0.7, dwell=1.0)
    ax = plot_pixel_voltages(vd.state.pixel)
    assert len(ax.texts) == 36
    t, m = zip(*vd.history)
    ax2 = plot_relay_timeline(t, m)
    assert ax2.get_xlim()[1] > 11.0
    with pytest.raises(ValueError):
        plot_pixel_voltages(np.zeros(6))


def test_forward_model_shape_stage():
    from parmslab.device.virtual import ForwardModelShape

    class Linear:                      # z = 2 mm per volt of the mean, a stand-in surrogate
        def predict(self, V):
            V = np.asarray(V)
            return np.broadcast_to(2.0 * V.mean(axis=(1, 2))[:, None, None], (len(V), 20, 20)).copy()
    vd = VirtualDevice(unit=None, timescale=float("inf"), electrical="ideal", shape=ForwardModelShape(Linear()))
    vd.apply(np.full((6, 6), 0.5), dwell=3.0)
    z = vd.measure_grid(20, noise=0.0)
    assert np.allclose(z, 2.0 * vd.state.effective.mean())
    with pytest.raises(TypeError):
        ForwardModelShape(object())


def test_shape_stage_failure_is_a_device_error_and_retries_from_flat():
    calls = []

    def flaky(Veff, geometry, previous):
        calls.append(previous)
        if previous is not None:
            raise RuntimeError("no convergence on this path")
        x = np.linspace(-27, 27, 3)
        return ShapeResult(x, x, np.zeros((3, 3, 3)), state="sol")
    vd = VirtualDevice(unit=None, timescale=float("inf"), electrical="ideal", shape=flaky)
    vd.apply(np.full((6, 6), 0.3), dwell=1.0)
    vd.measure_grid()
    vd.apply(np.full((6, 6), -0.3), dwell=1.0)
    vd.measure_grid()                               # failed from "sol", succeeded from flat
    assert calls == [None, "sol", None]

    def broken(Veff, geometry, previous):
        raise RuntimeError("boom")
    vd2 = VirtualDevice(unit=None, timescale=float("inf"), electrical="ideal", shape=broken)
    with pytest.raises(DeviceError, match="shape stage"):
        vd2.measure()


def test_window_can_be_widened_only_up_to_the_hard_limit(dev):
    with pytest.raises(DeviceError) as e:
        dev.configure(window=(-3.0, 3.0))
    assert e.value.code == 4
    dev.configure(window=(-1.25, 1.25))
    try:
        assert dev.status().window == (-1.25, 1.25)
        dev.frame(np.full((6, 6), 1.1), dwell=0.01)          # a mild IR-drop compensation overdrive
    finally:
        dev.configure(window=(-1.0, 1.0))
    with pytest.raises(ValueError, match="window"):
        dev.frame(np.full((6, 6), 1.1), dwell=0.01)


def test_larger_virtual_arrays_through_the_protocol():
    g = ArrayGeometry(rows=8, cols=8)
    vd = VirtualDevice(g, unit=None, timescale=float("inf"), electrical="ideal", shape=PlateShape(m=15))
    with SerialDevice(vd.url) as d:
        assert d.info.shape == (8, 8)
        V = np.random.default_rng(2).uniform(-1, 1, (8, 8)).round(2)
        assert d.frame(V, dwell=3.0).steps == 16
    assert np.all(np.sign(vd.state.pixel[np.abs(V) > 0.05]) == np.sign(V[np.abs(V) > 0.05]))


def test_camera_cloud_through_align_recovers_the_shape():
    """Virtual device -> simulated depth camera -> align.to_grid gives back the sheet's heights."""
    from parmslab.align import to_grid
    g = ArrayGeometry()
    vd = VirtualDevice(g, unit=2, timescale=float("inf"), electrical="ideal", shape=PlateShape(m=45),
                       camera="auto")
    vd.apply(np.random.default_rng(1).uniform(-0.6, 0.6, (6, 6)), dwell=3.0)
    z = to_grid(vd.measure(), geometry=g, n=20)
    truth = vd.measure_grid(20, noise=0.0)
    assert np.ptp(truth) > 2.0
    assert np.sqrt(np.mean((z - truth) ** 2)) < 0.1 * np.ptp(truth)


def test_protocol_version_mismatch_is_reported():
    from parmslab.device.protocol import decode, encode

    def old_firmware(c):
        c.settimeout(3)
        buf = b""
        try:
            while b"\n" not in buf:
                buf += c.recv(100)
            seq = decode(buf.split(b"\n")[0]).seq
            c.sendall(encode(f"{seq} OK HELLO PARMS proto=2 fw=9.9 rows=6 cols=6 bits=12 vref_mv=5000 qcap=8"))
            time.sleep(0.5)
        except OSError:
            pass
    srv, url = _server(old_firmware)
    with pytest.raises(DeviceError, match="protocol 2"):
        SerialDevice(url, retries=2)
    srv.close()


def test_repeated_frames_refresh_back_to_back(dev):
    seen = []
    r = dev.frame(np.full((6, 6), -0.25), dwell=0.01, repeat=5, progress=lambda k, n, s: seen.append((k, n)))
    assert r.steps == 60 and seen == [(k, 60) for k in range(1, 61)]
    assert dev.status().floating
    with pytest.raises(ValueError, match="repeat"):
        dev.frame(np.zeros((6, 6)), repeat=0)


def test_virtual_repeat_refreshes_the_pixels():
    a = VirtualDevice(unit=None, timescale=float("inf"), electrical="ideal", shape=PlateShape(m=15))
    b = VirtualDevice(unit=None, timescale=float("inf"), electrical="ideal", shape=PlateShape(m=15))
    a.apply(np.full((6, 6), 0.8), dwell=3.0)
    b.apply(np.full((6, 6), 0.8), dwell=3.0, repeat=3)
    assert a.t == pytest.approx(36.0) and b.t == pytest.approx(108.0)
    assert np.all(b.state.pixel > a.state.pixel)            # closer to the 0.8 V target
    assert np.all(b.state.pixel < 0.8 + 1e-9)


@pytest.mark.parametrize("electrical", ["ideal", "crossbar"])
def test_units_relax_at_their_own_rate(electrical):
    loss = {}
    for leak in (0.6, 1.6):
        vd = VirtualDevice(unit=None, timescale=float("inf"), electrical=electrical, shape=PlateShape(m=15))
        vd.unit = Unit(np.ones((6, 6)), np.zeros((6, 6)), leak)
        vd.reset()
        vd.apply(np.full((6, 6), 0.8), dwell=3.0)
        u0 = vd.state.pixel.mean()
        vd.idle(600.0)
        loss[leak] = 1 - vd.state.pixel.mean() / u0
    assert loss[0.6] > loss[1.6] > 0                          # a leakier unit relaxes faster


def test_virtual_relay_sequence_of_a_ps_frame():
    vd = VirtualDevice(unit=None, timescale=float("inf"), electrical="ideal", shape=PlateShape(m=15))
    V = np.random.default_rng(4).uniform(-1, 1, (6, 6)).round(2)
    with SerialDevice(vd.url) as d:
        d.frame(V, dwell=3.0)
    masks = [m for _, m in vd.history]
    want = []
    for rnd in (0, 1):
        for i in range(6):
            cols = V[i] > 0 if rnd == 0 else V[i] < 0
            want.append(1 << i | sum(1 << (6 + j) for j in range(6) if cols[j]))
    assert masks == want + [0]
    times = [t for t, _ in vd.history]
    assert np.allclose(np.diff(times), 3.0)


def test_parmssim_port_follows_pyserial_read_semantics():
    import serial
    from parmslab.device.protocol import encode
    p = serial.serial_for_url("parmssim://?physics=0", timeout=0.3)
    try:
        p.reset_input_buffer()
        assert p.read(5) == b"" and p.in_waiting == 0          # nothing: waits the timeout
        p.write(encode("1 PING"))
        line = p.readline()
        assert line.startswith(b"$1 OK PING") and line.endswith(b"\n")
        p.write(encode("2 PING"))
        t = time.monotonic()
        data = p.read(1000)                                    # fewer than asked: returns at the timeout
        assert data.startswith(b"$2 OK PING") and time.monotonic() - t >= 0.25
    finally:
        p.close()
    assert not p.is_open


@pytest.mark.parametrize("kind", ["crossbar", "deadband", "ideal"])
def test_reset_resets_an_injected_electrical_stage(kind):
    """reset() discharges every stage, an injected electrical stage included (kept as the same object)."""
    from parmslab.device.stages import CrossbarPixels
    g = ArrayGeometry()

    def stage():
        if kind == "ideal":
            return IdealPixels(g)
        el = CrossbarPixels(g)
        if kind == "deadband":
            from parmslab.circuit import Crossbar
            el.crossbar = Crossbar(g, blockers=True, ion_threshold=0.4, charge_transfer=None) \
                if "charge_transfer" in Crossbar.__init__.__code__.co_varnames else Crossbar(g, ion_threshold=0.4)
        return el
    V = np.where(np.indices((6, 6)).sum(0) % 2 == 0, 0.5, 0.2)
    el = stage()
    vd = VirtualDevice(g, unit=3, timescale=float("inf"), electrical=el, shape=PlateShape(m=15))
    vd.apply(V, dwell=3.0)
    z_first = vd.measure_grid(10, noise=0.0)
    assert np.abs(vd.state.pixel).max() > 0.01                # charged (by however much this circuit passes)
    vd.reset()
    assert vd.electrical is el
    assert np.abs(vd.state.pixel).max() == 0.0
    assert np.allclose(vd.measure_grid(10, noise=0.0), VirtualDevice(g, unit=3, timescale=float("inf"),
                       electrical=stage(), shape=PlateShape(m=15)).measure_grid(10, noise=0.0))
    vd.apply(V, dwell=3.0)                                   # from discharged again: the same as the first time
    assert np.allclose(vd.measure_grid(10, noise=0.0), z_first, atol=1e-9)


def test_reset_restores_an_injected_stage_without_reset_method():
    class Counter:
        """An electrical stage with state and no reset(): charges 0.1 V per step."""

        def __init__(self):
            self.pixel = np.zeros((6, 6))

        def step(self, step, duration):
            if step is not None:
                self.pixel = self.pixel + 0.1

    el = Counter()
    vd = VirtualDevice(unit=None, timescale=float("inf"), electrical=el, shape=PlateShape(m=15))
    vd.apply(np.full((6, 6), 0.5), dwell=1.0)
    assert vd.state.pixel.max() > 0.5
    vd.reset()
    assert vd.electrical is el and np.all(vd.state.pixel == 0.0)


def test_run_wire_refuses_a_step_outside_the_actuator_window_and_runs_nothing():
    """The Python wire API checks the window as the firmware does: 5 V across a pixel never reaches it."""
    from parmslab.device import DeviceError, VirtualDevice, WireStep
    dev = VirtualDevice(unit=None, timescale=float("inf"), electrical="ideal", shape="plate")
    ok = WireStep(relays=(1 << 0) | (1 << 6), gpio=0, codes=(819,) + (None,) * 5, dwell_ms=100, rows=6)
    hot = WireStep(relays=(1 << 0) | (1 << 6), gpio=0, codes=(4095,) + (None,) * 5, dwell_ms=3000, rows=6)
    rev = WireStep(relays=(1 << 0) | (1 << 6), gpio=1, codes=(0,) + (None,) * 5, dwell_ms=3000, rows=6)
    assert abs(ok.pixel_volts()[0, 0] - 1.0) < 1e-3
    for bad in (hot, rev):
        with pytest.raises(DeviceError, match=r"wires\[1\] would put 5 V across a pixel.*\[-1, 1\] V") as e:
            dev.run_wire([ok, bad])
        assert e.value.code == 5
    assert dev.state.pixel[0, 0] == 0.0 and dev.state.t == 0.0 and dev.state.steps == 0     # nothing ran, not even the legal step
    dev.run_wire([ok])
    assert 0.0 < dev.state.pixel[0, 0] <= 1.0
    with pytest.raises(TypeError, match=r"wires\[0\] must be a WireStep"):
        dev.run_wire(["STEP 41 0 4095 - - - - - 3000"])
