"""The firmware on a simulated ATmega2560 (simavr): build, outputs of a PS frame, watchdog, faults.

Needs gcc-avr, avr-libc, arduino-core-avr, simavr, libsimavr-dev, libelf-dev: when
they are missing these tests fail (they do not skip).
"""

from __future__ import annotations

import subprocess
import time

import numpy as np
import pytest

from parmslab.device import DeviceError, SerialDevice
from parmslab.device.protocol import DAC_FULL, command, mv_to_code
from parmslab.device.simavr import FIRMWARE_DIR, SimulatedMCU, build_firmware
from parmslab.scan import Schedule, Step

pytestmark = pytest.mark.timeout(120)

ROWS = COLS = 6
DWELL = 0.03          # row time of the test frames, s


@pytest.fixture(scope="module")
def built():
    return build_firmware()


@pytest.fixture(scope="module")
def mcu(built):
    m = SimulatedMCU(*built)
    yield m
    m.stop()


@pytest.fixture()
def dev(mcu):
    d = SerialDevice(mcu.url, timeout=3.0)
    yield d
    d.close()


def replay(events):
    """Output state after each event: (event, rows relay mask, cols relay mask, gpio mask, dac codes)."""
    rr = rc = gp = 0
    dac = [None] * COLS
    out = []
    for e in events:
        if e.kind == "RELAY_ROWS":
            rr = e.value
        elif e.kind == "RELAY_COLS":
            rc = e.value
        elif e.kind == "GPIO_ROWS":
            gp = e.value
        elif e.kind == "DAC":
            dac[int(e.args[0])] = int(e.args[1])
        else:
            continue
        out.append((e, rr, rc, gp, list(dac)))
    return out


OUTPUTS = ("RELAY_ROWS", "RELAY_COLS", "GPIO_ROWS", "DAC")


# ------------------------------------------------------------------ build
def test_firmware_builds_for_the_mega(built):
    elf, harness = built
    assert elf.exists() and harness.exists() and (FIRMWARE_DIR / "build" / "parms.hex").exists()
    size = subprocess.run(["avr-size", str(elf)], capture_output=True, text=True, check=True).stdout.split("\n")[1]
    text, data, bss = (int(v) for v in size.split()[:3])
    assert text + data < 256 * 1024 - 8 * 1024        # flash minus the bootloader
    assert data + bss < 8 * 1024 - 1024                # RAM with 1 KB left for the stack
    # the pitfall flag is in the C++ flags
    assert "-DDECIMAL_DIG=__DECIMAL_DIG__" in (FIRMWARE_DIR / "Makefile").read_text()


def test_boot_leaves_every_line_floating(mcu):
    assert mcu.wait_for(lambda ev: sum(e.kind in OUTPUTS for e in ev) >= 9, 5.0)
    st = replay(mcu.events(OUTPUTS))
    # the first outputs after reset: relays open, DACs at the safe code 0
    first = {e.kind for e, *_ in st[:12]}
    assert {"RELAY_ROWS", "RELAY_COLS", "DAC"} <= first
    _, rr, rc, gp, dac = st[8]
    assert rr == 0 and rc == 0 and gp == 0


def test_handshake_and_status(dev):
    assert dev.info.shape == (6, 6) and dev.info.proto == 1 and dev.info.bits == 12
    s = dev.status()
    assert s.state == "IDLE" and s.floating and s.watchdog_ms == 500 and s.window == (-1.0, 1.0)


# ---------------------------------------------------------- a PS frame
def expected_events(intended, rr, rc, gp, dac, mux):
    """The output events the firmware must produce for a list of steps, written from its rules:
    break (lines that open or change level), set GPIO, write changed DAC codes of connected
    columns (selecting the TCA9548A channel when it changes), make; at the end every line
    floats and every DAC goes to the safe code 0. ``(kind, value...)`` tuples; unchanged
    port writes produce no event."""
    out = []
    dac = list(dac)

    def relays(nr, nc):
        nonlocal rr, rc
        if nr != rr:
            out.append(("RELAY_ROWS", nr))
            rr = nr
        if nc != rc:
            out.append(("RELAY_COLS", nc))
            rc = nc

    def write_dac(j, code):
        nonlocal mux
        if mux != j:
            out.append(("MUX", 1 << j))
            mux = j
        out.append(("DAC", j, code))
        dac[j] = code

    for wr, wc, wg, codes in intended:
        keep_r = rr & wr & ~(gp ^ wg)
        keep_c = rc & wc & ~sum(1 << j for j, c in codes.items() if dac[j] != c)
        relays(keep_r, keep_c)
        g = wg & wr
        if g != gp:
            out.append(("GPIO_ROWS", g))
            gp = g
        for j in range(COLS):
            if j in codes and dac[j] != codes[j]:
                write_dac(j, codes[j])
        relays(wr, wc)
    relays(0, 0)
    for j in range(COLS):
        write_dac(j, 0)
    if gp != 0:
        out.append(("GPIO_ROWS", 0))
    return out


def _as_tuples(events):
    out = []
    for e in events:
        if e.kind in ("RELAY_ROWS", "RELAY_COLS", "GPIO_ROWS", "MUX"):
            out.append((e.kind, e.value))
        elif e.kind == "DAC":
            out.append(("DAC", int(e.args[0]), int(e.args[1])))
    return out


def test_ps_frame_exact_output_sequence(mcu, dev):
    V = np.array([[0.5, -0.5, 0.0, 1.0, -1.0, 0.25],
                  [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                  [-0.3, 0.7, 0.7, -0.3, 0.1, -0.9],
                  [0.2, 0.2, 0.2, 0.2, 0.2, 0.2],
                  [-0.6, -0.6, 0.6, 0.6, -0.05, 0.05],
                  [1.0, -1.0, 1.0, -1.0, 1.0, -1.0]])
    since = mcu.mark()
    seen = []
    res = dev.frame(V, dwell=DWELL, progress=lambda k, n, s: seen.append((k, n)))
    assert res.steps == 12 and seen == [(k, 12) for k in range(1, 13)]
    assert mcu.wait_for(lambda ev: sum(e.kind == "DAC" and e.args[1] == "0" for e in ev) >= 6, 2.0, since)
    st = replay(mcu.events(OUTPUTS, since))

    # independent statement of the paper's PS: step (round, i) connects scan line i at 0 V
    # (round 0) or 5 V (round 1) and the data lines of the positive (negative) pixels of row i
    # at V (5 V + V); everything else floats
    mv = np.rint(V * 1000).astype(int)
    intended = []
    for rnd in (0, 1):
        for i in range(ROWS):
            cols = [j for j in range(COLS) if (mv[i, j] > 0 if rnd == 0 else mv[i, j] < 0)]
            codes = {j: (mv_to_code(mv[i, j]) if rnd == 0 else DAC_FULL - mv_to_code(-mv[i, j])) for j in cols}
            intended.append((1 << i, sum(1 << j for j in cols), (1 << i) if rnd else 0, codes))

    # 0. the exact event sequence, from the state before the frame
    before = mcu.events()[:since]
    _, rr0, rc0, gp0, dac0 = replay(before)[-1]
    mux_before = [e for e in before if e.kind == "MUX"]
    mux0 = mux_before[-1].value.bit_length() - 1 if mux_before else -1
    got = _as_tuples(mcu.events(OUTPUTS + ("MUX",), since))
    assert got == expected_events(intended, rr0, rc0, gp0, dac0, mux0)

    # 1. the closed-relay states, in order, are exactly the intended steps; each one's levels are right
    states = []
    for (e, rr, rc, gp, dac) in st:
        if e.kind in ("RELAY_ROWS", "RELAY_COLS") and rr:
            states.append((rr, rc, gp, dac))
    # collapse to the state that each step settles in (a row relay closes last: the stable state)
    settled = [s for s, nxt in zip(states, states[1:] + [None]) if nxt is None or nxt[0] != s[0]]
    assert len(settled) == 12
    for k, ((rr, rc, gp, dac), (wr, wc, wg, codes)) in enumerate(zip(settled, intended)):
        assert (rr, rc) == (wr, wc), f"step {k}: relays rows {rr:#x} cols {rc:#x}, want {wr:#x} {wc:#x}"
        assert gp & rr == wg, f"step {k}: gpio {gp:#x}"
        for j, c in codes.items():
            assert dac[j] == c, f"step {k}: DAC {j} = {dac[j]}, want {c}"

    # 2. safety at every single event: connected pixels stay inside [-1, 1] V
    for (e, rr, rc, gp, dac) in st:
        for i in range(ROWS):
            if not rr >> i & 1:
                continue
            for j in range(COLS):
                if rc >> j & 1:
                    pix = dac[j] - DAC_FULL * (gp >> i & 1)
                    assert abs(pix) <= 819, f"at t={e.t_us} us pixel ({i},{j}) saw {pix * 5 / DAC_FULL:.3f} V"

    # 3. break before make: a DAC or GPIO only changes while its line is disconnected
    prev = None
    for (e, rr, rc, gp, dac) in st:
        if prev is not None:
            if e.kind == "DAC":
                assert not prev[1] >> int(e.args[0]) & 1, f"DAC {e.args[0]} written while connected"
            if e.kind == "GPIO_ROWS":
                assert (prev[2] ^ gp) & prev[0] == 0, "a connected scan line changed level"
        prev = (rr, rc, gp)

    # 4. dwell: each scan line stays connected one row time; between steps every line has
    #    been open for at least the relay release time (10 ms) before anything closes
    closes = [e.t_us for (e, rr, *_) in st if e.kind == "RELAY_ROWS" and rr]
    opens = [e.t_us for (e, rr, *_) in st if e.kind == "RELAY_ROWS" and not rr]
    assert len(closes) == 12 and len(opens) == 12
    held = (np.array(opens) - np.array(closes)) / 1e6
    assert np.all(np.abs(held - DWELL) < 0.0025), held
    released = (np.array(closes[1:]) - np.array(opens[:-1])) / 1e6
    assert np.all(released >= 0.010) and np.all(released < 0.020), released

    # 5. the frame ends with every line floating and the DACs at the safe code
    _, rr, rc, gp, dac = st[-1]
    assert rr == 0 and rc == 0 and dac == [0] * COLS and gp == 0
    assert dev.status().floating


def test_schedule_streams_beyond_the_queue(mcu, dev):
    steps = []
    for k in range(60):
        i, j = k % ROWS, (k // ROWS) % COLS
        rows = [None] * ROWS
        cols = [None] * COLS
        rows[i] = 0.0
        cols[j] = round(0.01 * (k % 90), 3)
        steps.append(Step(rows=tuple(rows), cols=tuple(cols), dwell=0.015))
    seen = []
    res = dev.run(Schedule(steps, shape=(6, 6)), progress=lambda k, n, s: seen.append(k))
    assert res.steps == 60 and seen == list(range(1, 61))
    assert dev.status().floating


# ------------------------------------------------------------- watchdog
def _first_open_after_close(ev):
    """Index of the first all-open RELAY_ROWS event after a row relay closed, or None."""
    on = next((k for k, e in enumerate(ev) if e.kind == "RELAY_ROWS" and e.value), None)
    if on is None:
        return None
    return next((k for k in range(on + 1, len(ev)) if ev[k].kind == "RELAY_ROWS" and ev[k].value == 0), None)


def test_watchdog_floats_every_line_within_one_second_of_host_silence(mcu):
    d = SerialDevice(mcu.url, keepalive=0.0)
    try:
        n0 = d.status().wdog
        since = mcu.mark()
        d.request("FRAME", 2000, *([500] * 36))           # a 24 s frame, then silence
        with pytest.raises(DeviceError, match="watchdog"):
            d._wait_run(12, [None] * 12, None, 5.0)
        assert mcu.wait_for(lambda ev: _first_open_after_close(ev) is not None, 3.0, since)
        ev = mcu.events(since=since)
        k_off = _first_open_after_close(ev)
        t_off = ev[k_off].t_us
        last_rx = max(e.t_us for e in ev[:k_off] if e.kind == "RX")
        assert 0.4 < (t_off - last_rx) / 1e6 < 1.0, (t_off - last_rx) / 1e6
        cols_off = [e.t_us for e in ev[k_off - 2:] if e.kind == "RELAY_COLS" and e.value == 0]
        assert cols_off and (cols_off[0] - last_rx) / 1e6 < 1.0
        s = d.status()
        assert s.floating and s.wdog == n0 + 1 and s.state == "IDLE"
    finally:
        d.close()


def test_keepalive_holds_the_watchdog_off(mcu, dev):
    # 12 x 0.1 s = 1.2 s, longer than the 0.5 s watchdog: the driver's pings keep it running
    res = dev.frame(np.full((6, 6), 0.3), dwell=0.1)
    assert res.steps == 12
    n0 = dev.status().wdog
    res = dev.frame(np.full((6, 6), -0.3), dwell=0.1)
    assert res.steps == 12 and dev.status().wdog == n0
    assert not any(m.name == "WDOG" for m in res.events)


# --------------------------------------------------------------- faults
def test_crc_errors_are_rejected_and_counted(mcu, dev):
    n0 = dev.status().crc
    since = mcu.mark()
    good = command(900, "STEP", "41", "0", "819", "-", "-", "-", "-", "-", "1000")
    bad = good.replace(b"819", b"818")                 # payload changed, CRC not
    for _ in range(3):
        dev.send_raw(bad)
    time.sleep(0.2)
    s = dev.status()
    assert s.crc == n0 + 3 and s.queued == 0           # nothing was queued
    assert not mcu.events(("RELAY_ROWS",), since)


def test_truncated_frames_are_dropped_and_counted(dev):
    n0 = dev.status().frame
    dev.send_raw(b"$5 STA")                            # cut off, then a new frame starts
    dev.ping()
    dev.send_raw(b"$6 STEP 41 0 81")                   # cut off, then silence (frame timeout)
    time.sleep(0.5)
    s = dev.status()
    assert s.frame == n0 + 2 and s.queued == 0


def test_bad_commands_get_error_codes(dev):
    with pytest.raises(DeviceError) as e:
        dev.request("FLY")
    assert e.value.code == 3
    with pytest.raises(DeviceError) as e:
        dev.request("STEP", "41", "0", "819")
    assert e.value.code == 4
    with pytest.raises(DeviceError) as e:
        dev.request("STEP", "41", "0", "-", "-", "-", "-", "-", "-", "1000")   # connected column, no code
    assert e.value.code == 4
    with pytest.raises(DeviceError) as e:
        dev.request("CFG", "WDOG", "5")
    assert e.value.code == 4
    dev.request("CLEAR")
    with pytest.raises(DeviceError) as e:
        dev.request("RUN")
    assert e.value.code == 7
    assert dev.status().cmd >= 1


def test_out_of_window_is_refused_by_host_and_firmware(mcu, dev):
    n0 = dev.status().window_refusals
    since = mcu.mark()
    bad = Step(rows=(0.0,) + (None,) * 5, cols=(1.2,) + (None,) * 5, dwell=0.01)
    with pytest.raises(ValueError, match="window"):
        dev.run(Schedule([bad], shape=(6, 6)))
    with pytest.raises(ValueError, match="window"):
        dev.frame(np.full((6, 6), -1.5), dwell=0.01)
    # bypass the host check: the firmware refuses too
    with pytest.raises(DeviceError) as e:
        dev.request("STEP", "41", "0", "983", "-", "-", "-", "-", "-", "10")        # +1.2 V
    assert e.value.code == 5
    with pytest.raises(DeviceError) as e:
        dev.request("STEP", "41", "1", "0", "-", "-", "-", "-", "-", "10")          # -5 V
    assert e.value.code == 5
    with pytest.raises(DeviceError) as e:
        dev.request("FRAME", 10, *([0] * 35 + [1001]))
    assert e.value.code == 5
    time.sleep(0.1)
    s = dev.status()
    assert s.window_refusals == n0 + 3 and s.queued == 0
    assert not mcu.events(("RELAY_ROWS", "RELAY_COLS", "DAC"), since)   # nothing reached the outputs


def test_reconnect_keeps_the_controller(mcu, dev):
    n = dev.status().crc
    dev.reconnect()
    assert dev.status().crc == n
    dev.close()
    d2 = SerialDevice(mcu.url)
    assert d2.info.shape == (6, 6)
    d2.close()


# ------------------------------------------------------ DAC addressing
def test_mixed_address_dacs_without_a_multiplexer(built):
    with SimulatedMCU(*built, dacs="mixed") as m:
        d = SerialDevice(m.url)
        try:
            # default firmware wiring expects a TCA9548A: no device answers -> fault, lines float
            with pytest.raises(DeviceError) as e:
                d.frame(np.full((6, 6), 0.5), dwell=0.01)
            assert e.value.code == 8
            assert d.status().floating and d.status().i2c > 0
            d.configure(mux=0, dacs={j: (0x60 + j, -1) for j in range(6)})
            since = m.mark()
            V = np.tile(np.array([0.1, 0.2, 0.3, 0.4, 0.5, 0.6]), (6, 1))
            assert d.frame(V, dwell=0.01).steps == 12
            time.sleep(0.05)
            dac = [(int(e.args[0]), int(e.args[1])) for e in m.events(("DAC",), since)]
            for j in range(6):
                assert (j, mv_to_code(int(round(V[0, j] * 1000)))) in dac
        finally:
            d.close()


def test_missing_dac_on_the_mux_is_a_fault(built):
    with SimulatedMCU(*built, missing=3) as m:
        d = SerialDevice(m.url)
        try:
            V = np.zeros((6, 6))
            V[2, 3] = 0.4
            with pytest.raises(DeviceError, match="I2C"):
                d.frame(V, dwell=0.01)
            assert d.status().floating
            V[2, 3] = 0.0
            V[2, 2] = 0.4                                  # column 2 is fine
            assert d.frame(V, dwell=0.01).steps == 12
        finally:
            d.close()


def test_relay_timeline_and_its_plot(mcu, dev):
    import matplotlib
    matplotlib.use("Agg")
    from parmslab.device.simavr import relay_timeline
    from parmslab.plot.device import plot_relay_timeline
    since = mcu.mark()
    V = np.zeros((6, 6))
    V[1, 2] = 0.5
    V[4, 0] = -0.5
    dev.frame(V, dwell=0.02)
    assert mcu.wait_for(lambda ev: sum(e.kind == "DAC" and e.args[1] == "0" for e in ev) >= 6, 2.0, since)
    t, m = relay_timeline(mcu.events(since=since))
    closed = [x for x in m if x]
    # 12 steps: rows 0..5 alone, row 1 with column 2 in the positive round, row 4 with column 0 later
    assert (1 << 1 | 1 << (6 + 2)) in closed and (1 << 4 | 1 << 6) in closed
    assert sorted({x & 0x3F for x in closed}) == [1 << i for i in range(6)]
    ax = plot_relay_timeline(t, m)
    assert len(ax.get_yticklabels()) == 12


def test_lost_connection_is_a_device_error(built):
    m = SimulatedMCU(*built)
    d = SerialDevice(m.url, timeout=1.0)
    try:
        d.request("FRAME", 1000, *([100] * 36))
        m.stop()                                        # the board disappears mid-run
        t0 = time.monotonic()
        with pytest.raises(DeviceError) as e:
            d._wait_run(12, [None] * 12, None, 20.0)
        assert time.monotonic() - t0 < 10.0
        assert any(w in str(e.value) for w in ("gone", "no reply", "failed"))
    finally:
        d._close_port()
        m.stop()


def test_simavr_command_line(built, capsys):
    from parmslab.device.simavr import main
    assert main(["--seconds", "0.5"]) == 0
    out = capsys.readouterr().out
    assert "socket://127.0.0.1:" in out and "RELAY_ROWS 0x00" in out and "DAC" in out
