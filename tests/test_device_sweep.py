"""Edge cases of the device layer found by sweeping inputs, geometries and link faults.

Each test pins one fix: nothing out of the window (or out of the controller's ranges)
reaches the port, interrupted runs stop, larger virtual arrays work through the
protocol, and garbled replies are DeviceErrors.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import serial

from parmslab import ArrayGeometry
from parmslab.device import DeviceError, SerialDevice, VirtualDevice
from parmslab.device.protocol import Deframer, Message, encode, schedule_wire_steps
from parmslab.device.virtual import PlateShape
from parmslab.scan import Schedule, Step

pytestmark = pytest.mark.timeout(60)

URL = "parmssim://?unit=none&timescale=inf&electrical=ideal&shape=plate&camera=simple"


def _step(v: float = 0.5, dwell: float = 0.01, n: int = 6) -> Step:
    return Step(rows=(0.0,) + (None,) * (n - 1), cols=(v,) + (None,) * (n - 1), dwell=dwell)


def _recording(dev: SerialDevice) -> list:
    """Record every write to the device's port from now on."""
    log: list = []
    write = dev._port.write

    def w(data):
        log.append(bytes(data))
        return write(data)
    dev._port.write = w
    return log


@pytest.fixture()
def dev():
    d = SerialDevice(URL, timeout=2.0)
    yield d
    d.close()


def _virtual(geometry=None, **kw) -> VirtualDevice:
    kw.setdefault("timescale", float("inf"))
    return VirtualDevice(geometry, unit=None, electrical="ideal", shape=PlateShape(m=15), camera="simple", **kw)


# ------------------------------------------------------------ the window
def test_schedule_planned_for_another_full_scale_never_reaches_the_pixels(dev):
    """A hand-built schedule with vref=2.5: its DAC codes are fractions of 2.5 V, the rig's
    DACs are 5 V, so a '1.0 V' column would put 2 V on the pixel."""
    sch = Schedule([_step(1.0, 3.0)] * 3, shape=(6, 6), vref=2.5)
    with pytest.raises(ValueError, match="vref"):
        schedule_wire_steps(sch)
    vd = _virtual()
    with pytest.raises(ValueError, match="vref"):
        vd.apply(sch)
    assert vd.state.steps == 0 and np.all(vd.state.pixel == 0.0)
    n0 = dev.status().window_refusals
    log = _recording(dev)
    with pytest.raises(ValueError, match="vref"):
        dev.apply(sch)
    assert log == [] and dev.status().window_refusals == n0


def test_complex_and_non_numeric_voltages_are_refused_before_sending(dev):
    log = _recording(dev)
    for V in (np.full((6, 6), 0.5 + 0.5j), np.full((6, 6), 0.5 + 0j), [["a"] * 6] * 6):
        with pytest.raises(TypeError, match=r"V must be real .*\[-1.0, 1.0\] V"):
            dev.frame(V, dwell=0.01)
    assert log == []
    vd = _virtual()
    with pytest.raises(TypeError, match="V must be real"):
        vd.apply(np.full((6, 6), 0.5 + 0.5j), dwell=0.5)
    assert vd.state.steps == 0


def test_window_errors_are_one_line_naming_the_range_and_the_value(dev):
    log = _recording(dev)
    with pytest.raises(ValueError) as e:
        dev.frame(np.full((6, 6), 1 + 1e-6), dwell=0.01)
    msg = str(e.value)
    assert "\n" not in msg and "[-1.0, 1.0] V" in msg and "1.000001" in msg
    with pytest.raises(ValueError, match=r"finite .*\[-1.0, 1.0\] V"):
        dev.frame(np.where(np.eye(6) > 0, np.nan, 0.0), dwell=0.01)
    assert log == []


def test_host_window_must_be_finite_and_within_the_firmware_limit():
    for w in ((-np.inf, 1.0), (-1.0, np.inf), (-5.0, 5.0), ("a", "b"), None):
        with pytest.raises(ValueError, match="window"):
            SerialDevice(URL, window=w, open=False)
    with SerialDevice(URL, window=(np.float32(-0.5), np.float32(0.5))) as d:
        assert d.window == (-0.5, 0.5)
        log = _recording(d)
        with pytest.raises(ValueError, match="window"):
            d.configure(window=(np.nan, 1.0))
        assert log == [] and d.window == (-0.5, 0.5)


# ------------------------------------------------------- the controller's ranges
def test_step_longer_than_the_controller_takes_is_refused_before_sending(dev):
    """The firmware takes dwell_ms 1..3600000; a longer step deep in a streamed schedule was
    refused only after the first 55 steps had run."""
    sch = Schedule([_step()] * 55 + [_step(dwell=4000.0)] + [_step()] * 3, shape=(6, 6))
    log = _recording(dev)
    with pytest.raises(ValueError, match=r"steps\[55\]\.dwell"):
        dev.apply(sch)
    assert log == [] and dev.status().step == 0


# ------------------------------------------------------------ interrupted runs
def test_a_run_interrupted_by_its_progress_callback_is_stopped():
    with SerialDevice("parmssim://?unit=none&timescale=1&electrical=ideal&shape=plate&physics=0") as d:
        def boom(k, n, step):
            if k == 3:
                raise KeyboardInterrupt("user")
        with pytest.raises(KeyboardInterrupt):
            d.frame(np.full((6, 6), 0.5), dwell=0.2, progress=boom)
        s = d.status()
        assert s.state == "IDLE" and s.floating and s.queued == 0
        seen = []
        r = d.frame(np.full((6, 6), 0.5), dwell=0.01, progress=lambda k, n, st: seen.append((k, n)))
        assert r.steps == 12 and seen == [(k, 12) for k in range(1, 13)]


def test_a_schedule_refused_mid_stream_is_stopped():
    """The host allows 1.2 V, the firmware (+-1 V) refuses step 50 while the first ones run."""
    with SerialDevice("parmssim://?unit=none&timescale=1&physics=0", window=(-1.25, 1.25)) as d:
        steps = [_step(0.5, 0.05)] * 49 + [_step(1.2, 0.05)]
        with pytest.raises(DeviceError) as e:
            d.apply(Schedule(steps, shape=(6, 6)))
        assert e.value.code == 5
        s = d.status()
        assert s.state == "IDLE" and s.floating and s.queued == 0


def test_virtual_lines_float_when_a_progress_callback_raises():
    vd = _virtual()

    def boom(k, n, step):
        if k == 2:
            raise RuntimeError("callback failed")
    with pytest.raises(RuntimeError):
        vd.apply(np.full((6, 6), 0.5), dwell=1.0, progress=boom)
    assert vd.state.relays == 0 and vd.history[-1][1] == 0


def test_virtual_idle_and_noise_are_validated():
    vd = _virtual()
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="seconds"):
            vd.idle(bad)
    assert vd.t == 0.0
    with pytest.raises(ValueError, match="noise"):
        vd.measure_grid(10, noise=float("nan"))
    with pytest.raises(ValueError, match="noise"):
        vd.measure_grid(10, noise=-0.1)


# ------------------------------------------------------------ other geometries
@pytest.mark.parametrize("rows, cols", [(25, 2), (30, 3), (40, 40)])
def test_larger_virtual_arrays_frame_and_repeat_through_the_protocol(rows, cols):
    """A FRAME needs 2 * rows queued steps (more than 48 beyond 24 rows) and ~6 characters a
    pixel (more than 8192 for 40 x 40)."""
    g = ArrayGeometry(rows=rows, cols=cols)
    vd = _virtual(g)
    V = np.random.default_rng(rows * cols).uniform(-1, 1, (rows, cols)).round(3)
    with SerialDevice(vd.url) as d:
        assert d.frame(V, dwell=1.0, repeat=2).steps == 4 * rows
        assert d.status().floating
    ref = _virtual(g)
    ref.apply(V, dwell=1.0)
    ref.apply(V, dwell=1.0)
    assert np.allclose(vd.state.pixel, ref.state.pixel, atol=1e-12)


# ------------------------------------------------------------ repeated frames on a fast device
def test_repeated_frames_survive_a_controller_that_drains_between_them(monkeypatch):
    """A device faster than the host (the virtual one at timescale=inf): each FRAME's run ends
    (DONE) before the next FRAME arrives, and the next starts a new run numbered from 1. Every
    line floats in such a gap, as between two rows of a scan, so ``frame(repeat=)`` goes on and
    counts the gaps; a run that ends inside a frame is still an error."""
    per = 12

    def reply(m):
        if m.name == "FRAME":
            evts = b"".join(encode(f"0 EVT STEP {k} {per - k}") for k in range(1, per + 1))
            return encode(f"{m.seq} OK FRAME queued={per}") + evts + encode(f"0 EVT DONE {per}")
        return encode(f"{m.seq} OK {m.name}")
    d = _fake(monkeypatch, reply)
    seen = []
    r = d.frame(np.zeros((6, 6)), dwell=0.01, repeat=5, timeout=5.0, progress=lambda k, n, s: seen.append(k))
    assert r.steps == 5 * per and r.gaps == 4
    assert seen == list(range(1, 5 * per + 1))                 # one count across the runs

    def short(m):                                              # a run that stops inside a frame
        if m.name == "FRAME":
            return encode(f"{m.seq} OK FRAME queued={per}") + encode("0 EVT STEP 1 11") + encode("0 EVT DONE 1")
        return encode(f"{m.seq} OK {m.name}")
    d = _fake(monkeypatch, short)
    with pytest.raises(DeviceError, match="ran out of steps after 1 of 24"):
        d.frame(np.zeros((6, 6)), dwell=0.01, repeat=2, timeout=5.0)


def test_a_controller_reset_during_a_run_is_reported_at_once(monkeypatch):
    """A brown-out or reset mid-run: the firmware boots again (EVT BOOT) with an empty queue and
    every line floating; the host says so at once instead of waiting for the run's time limit."""
    def reply(m):
        if m.name == "FRAME":
            return (encode(f"{m.seq} OK FRAME queued=12") + encode("0 EVT STEP 1 11") + encode("0 EVT STEP 2 10")
                    + encode("0 EVT BOOT 1"))
        return encode(f"{m.seq} OK {m.name}")
    d = _fake(monkeypatch, reply)
    t = time.monotonic()
    with pytest.raises(DeviceError, match=r"restarted \(BOOT\) after 2 of 12 steps"):
        d.frame(np.zeros((6, 6)), dwell=1.0, timeout=30.0)
    assert time.monotonic() - t < 10.0


@pytest.mark.parametrize("rows, cols", [(25, 2), (6, 6)])
def test_repeated_frames_at_timescale_inf_on_the_virtual_controller(rows, cols):
    """The race seen in CI (2026-12-23): back-to-back frames on the instant virtual device either
    join the running run or start the next one (the controller changes its queue and run state
    under one lock; the host continues across a drain at a frame boundary)."""
    g = ArrayGeometry(rows=rows, cols=cols)
    V = np.random.default_rng(rows).uniform(-1, 1, (rows, cols)).round(3)
    for trial in range(8):
        vd = _virtual(g)
        with SerialDevice(vd.url) as d:
            r = d.frame(V, dwell=1.0, repeat=3, timeout=20.0)
        assert r.steps == 3 * 2 * rows and 0 <= r.gaps <= 2
        assert vd.state.relays == 0


# ------------------------------------------------------------ garbled replies
class _FakePort:
    """A scripted device on the pyserial API: ``reply(msg) -> bytes`` per host command."""

    def __init__(self, reply):
        self.reply = reply
        self.out = bytearray()
        self.deframer = Deframer()

    def write(self, data):
        for m in self.deframer.feed(bytes(data)):
            if isinstance(m, Message):
                self.out += self.reply(m)
        return len(data)

    def flush(self):
        pass

    @property
    def in_waiting(self):
        return len(self.out)

    def read(self, n=1):
        if not self.out:
            time.sleep(0.002)
            return b""
        data = bytes(self.out[:n])
        del self.out[:n]
        return data

    def reset_input_buffer(self):
        self.out.clear()

    def close(self):
        pass


HELLO = "OK HELLO PARMS proto=1 fw=t rows=6 cols=6 bits=12 vref_mv=5000 qcap=48"


def _fake(monkeypatch, reply, hello=HELLO, **kw) -> SerialDevice:
    def answer(m):
        return encode(f"{m.seq} {hello}") if m.name == "HELLO" else reply(m)
    port = _FakePort(answer)
    monkeypatch.setattr(serial, "serial_for_url", lambda *a, **k: port)
    return SerialDevice("fake://", timeout=0.3, retries=2, **kw)


def test_an_echo_of_the_command_is_not_its_reply(monkeypatch):
    d = _fake(monkeypatch, lambda m: encode(m.body))          # a line with local echo
    with pytest.raises(DeviceError, match="no reply to PING"):
        d.ping()
    with pytest.raises(DeviceError, match="no reply to STOP"):
        d.stop()


@pytest.mark.parametrize("hello", [HELLO.replace("rows=6", "rows=0"), HELLO.replace("qcap=48", "qcap=0"),
                                   HELLO.replace("vref_mv=5000", "vref_mv=0")])
def test_an_impossible_hello_is_reported(monkeypatch, hello):
    with pytest.raises(DeviceError, match="malformed HELLO"):
        _fake(monkeypatch, lambda m: encode(f"{m.seq} OK {m.name}"), hello=hello)


def test_malformed_run_events_are_device_errors(monkeypatch):
    def reply(m):
        if m.name == "FRAME":
            return encode(f"{m.seq} OK FRAME queued=12") + encode("0 EVT STEP")
        return encode(f"{m.seq} OK {m.name}")
    d = _fake(monkeypatch, reply)
    with pytest.raises(DeviceError, match="malformed event"):
        d.frame(np.zeros((6, 6)), dwell=0.01, timeout=1.0)


def test_replies_as_long_as_the_devices_line_limit_are_read(monkeypatch):
    status = ("OK STATUS state=RUN step=1 queued=0 relays=" + "f" * 200 + " gpio=1 crc=0 frame=0 cmd=0 window=0 "
              "wdog=0 i2c=0 wdog_ms=500 vmin_mv=-1000 vmax_mv=1000")
    d = _fake(monkeypatch, lambda m: encode(f"{m.seq} {status}", 1000), hello=HELLO + " line=1000")
    assert d.status().relays == int("f" * 200, 16)
