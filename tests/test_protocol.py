"""The PARMS line protocol: CRC, framing, wire steps, PS frame expansion, window rule."""

from __future__ import annotations

import numpy as np
import pytest

from parmslab.device.protocol import (DAC_FULL, LINE_MAX, Deframer, DeviceError, Message, WireStep, command,
                                      crc16, decode, encode, frame_args, frame_steps, mv_to_code,
                                      schedule_wire_steps, volts_to_mv)
from parmslab.scan import Schedule, Step


def test_crc16_standard_check_value():
    # CRC-16/CCITT-FALSE check value from the CRC catalogue
    assert crc16(b"123456789") == 0x29B1
    assert crc16(b"") == 0xFFFF


def test_crc16_against_bitwise_reference():
    # an independent formulation: polynomial division over GF(2), MSB first
    def ref(data: bytes) -> int:
        reg = 0xFFFF
        for byte in data:
            for bit in range(7, -1, -1):
                top = (reg >> 15) & 1
                reg = (reg << 1) & 0xFFFF
                if top ^ ((byte >> bit) & 1):
                    reg ^= 0x1021
        return reg
    rng = np.random.default_rng(1)
    for n in (1, 2, 7, 64, 250):
        b = bytes(rng.integers(0, 256, n, dtype=np.uint8))
        assert crc16(b) == ref(b)


def test_encode_decode_roundtrip():
    m = decode(encode("7 OK STATUS state=IDLE step=3 relays=1f"))
    assert (m.seq, m.kind, m.name) == (7, "OK", "STATUS")
    assert m.fields == {"state": "IDLE", "step": "3", "relays": "1f"}
    e = decode(encode("4 ERR 5 WINDOW pixel voltage outside"))
    assert (e.kind, e.code, e.name, e.seq) == ("ERR", 5, "WINDOW", 4)
    c = decode(command(12, "STEP", "41", "0", 10, "-", 3000))
    assert (c.kind, c.name, c.args) == ("CMD", "STEP", ("41", "0", "10", "-", "3000"))


def test_every_single_bit_error_is_detected():
    frame = encode("3 STEP 1041 0 819 - - - - - 3000")
    body_end = frame.index(b"*")
    for k in range(1, body_end):
        for bit in range(8):
            bad = bytearray(frame)
            bad[k] ^= 1 << bit
            if bad[k] in b"$*\r\n":
                continue
            with pytest.raises(DeviceError) as ei:
                decode(bytes(bad))
            assert ei.value.code in (1, 2)


def test_encode_rejects_unframeable_bodies():
    for body in ("1 PING*", "1 $PING", "1 PI\nNG", "x" * (LINE_MAX + 1)):
        with pytest.raises(ValueError):
            encode(body)
    with pytest.raises(TypeError):
        encode(b"1 PING")
    with pytest.raises(ValueError):
        command(0, "PING")


def test_deframer_counts_truncated_long_and_bad_crc():
    d = Deframer()
    good = encode("1 OK PING ms=1")
    bad_crc = good.replace(b"ms=1", b"ms=2")
    items = d.feed(b"noise" + good + b"$2 OK PI" + good + bad_crc + b"$" + b"a" * (LINE_MAX + 10) + b"\n" + good)
    msgs = [i for i in items if isinstance(i, Message)]
    errs = [i for i in items if isinstance(i, DeviceError)]
    assert len(msgs) == 3
    assert d.truncated == 1 and d.crc_errors == 1
    assert d.frame_errors == 2            # truncated + too long
    assert d.noise >= 5
    assert sorted(e.code for e in errs) == [1, 2, 2]


def test_deframer_handles_byte_by_byte_and_crlf():
    d = Deframer()
    out = []
    for b in encode("0 EVT STEP 3 9").replace(b"\n", b"\r\n"):
        out += d.feed(bytes([b]))
    assert [m.name for m in out] == ["STEP"] and out[0].args == ("3", "9")


# ------------------------------------------------------------- wire steps
def _random_step(rng, nr=6, nc=6):
    rows = [None] * nr
    cols: list = [None] * nc
    i = int(rng.integers(nr))
    level = float(rng.choice([0.0, 5.0]))
    rows[i] = level
    for j in range(nc):
        if rng.random() < 0.5:
            v = rng.uniform(-1, 1)
            cols[j] = float(np.clip(level + v, 0, 5))
    return Step(rows=tuple(rows), cols=tuple(cols), dwell=float(rng.uniform(0.01, 5)))


def test_wirestep_roundtrip_through_args_and_volts():
    rng = np.random.default_rng(2)
    for _ in range(50):
        st = _random_step(rng)
        w = WireStep.from_step(st)
        w2 = WireStep.from_args(w.args())
        assert w2 == w
        back = w.to_step()
        assert back.relays == st.relays
        for a, b in zip(back.cols, st.cols):
            assert (a is None) == (b is None)
            if a is not None:
                assert abs(a - b) <= 5 / DAC_FULL / 2 + 1e-12     # half an LSB
        assert WireStep.from_step(back) == w


def test_wirestep_from_args_names_bad_fields():
    good = ["41", "0", "819", "-", "-", "-", "-", "-", "3000"]
    WireStep.from_args(good)
    cases = {0: "zz", 1: "40", 2: "4096", 8: "0"}
    for k, v in cases.items():
        a = list(good)
        a[k] = v
        with pytest.raises(ValueError):
            WireStep.from_args(a)
    a = list(good)
    a[2] = "-"                                 # connected column without a code
    with pytest.raises(ValueError, match="column 0"):
        WireStep.from_args(a)
    with pytest.raises(ValueError, match="fields"):
        WireStep.from_args(good[:-1])


def test_window_rule_at_the_lsb_boundary():
    def w(code, gpio):
        return WireStep(relays=1 | 1 << 6, gpio=gpio, codes=(code,) + (None,) * 5, dwell_ms=10)
    assert w(819, 0).in_window()                       # exactly +1.000 V
    assert not w(820, 0).in_window()                   # +1.0012 V
    assert w(DAC_FULL - 819, 1).in_window()            # exactly -1.000 V
    assert not w(DAC_FULL - 820, 1).in_window()
    assert not w(0, 1).in_window()                     # -5 V
    assert w(410, 0).in_window(-500, 501) and not w(410, 0).in_window(-500, 500)


def test_schedule_check_refuses_out_of_window_and_names_the_step():
    ok = Step(rows=(0.0,) + (None,) * 5, cols=(0.9,) + (None,) * 5, dwell=1.0)
    bad = Step(rows=(None, 5.0) + (None,) * 4, cols=(None, 3.5) + (None,) * 4, dwell=1.0)
    with pytest.raises(ValueError, match=r"steps\[1\].*pixel \(1, 1\)"):
        schedule_wire_steps(Schedule([ok, bad], shape=(6, 6)))
    assert len(schedule_wire_steps(Schedule([ok], shape=(6, 6)))) == 1
    with pytest.raises(ValueError, match="hardware"):
        schedule_wire_steps(Schedule([ok], shape=(6, 6), hardware="ideal"))
    with pytest.raises(TypeError):
        schedule_wire_steps([ok])


# --------------------------------------------------------------- PS frame
def test_frame_steps_follow_the_papers_progressive_scan():
    rng = np.random.default_rng(3)
    V = np.round(rng.uniform(-1, 1, (6, 6)), 3)
    V[2, :] = 0.0
    steps = frame_steps(volts_to_mv(V), 3000)
    assert len(steps) == 12 and all(s.dwell_ms == 3000 for s in steps)
    for k, s in enumerate(steps):
        rnd, i = divmod(k, 6)
        # exactly one scan line, at 0 V (positive round) or 5 V (negative round)
        assert [s.row_on(r) for r in range(6)] == [r == i for r in range(6)]
        assert s.gpio == (1 << i if rnd else 0)
        want = V[i] > 0 if rnd == 0 else V[i] < 0
        assert [s.col_on(j) for j in range(6)] == list(want)
        pv = s.pixel_volts()[i]
        assert np.allclose(pv[want], V[i][want], atol=0.5 * 5 / DAC_FULL + 1e-9)
        assert s.in_window()


def test_mv_rounding_is_half_away_from_zero_and_close_to_volts():
    assert mv_to_code(500) == 410 and mv_to_code(1000) == 819 and mv_to_code(1) == 1 and mv_to_code(0) == 0
    mv = np.arange(0, 1001)
    codes = np.array([mv_to_code(m) for m in mv])
    assert np.max(np.abs(codes - mv * 0.819)) <= 0.5


def test_frame_args_validate():
    V = np.zeros((6, 6))
    a = frame_args(V, 3.0)
    assert a[0] == "3000" and len(a) == 37
    with pytest.raises(ValueError, match="window"):
        frame_args(np.full((6, 6), 1.2), 3.0)
    with pytest.raises(ValueError, match="dwell"):
        frame_args(V, 0.0)
    with pytest.raises(ValueError):
        frame_args(np.full((6, 6), np.nan), 3.0)


def test_frame_expansion_matches_the_scan_planner():
    """The firmware's FRAME (frame_steps) and parmslab.scan.progressive give the same steps."""
    import parmslab.scan as scan
    if not hasattr(scan, "progressive"):
        pytest.skip("parmslab.scan.progressive has not landed yet")
    progressive = scan.progressive
    rng = np.random.default_rng(8)
    for _ in range(20):
        V = np.round(rng.uniform(-1, 1, (6, 6)), 3)
        V[rng.random((6, 6)) < 0.2] = 0.0
        planned = [WireStep.from_step(s) for s in progressive(V, dwell=3.0).steps]
        fw = frame_steps(volts_to_mv(V), 3000)
        assert len(planned) == len(fw) == 12
        for a, b in zip(planned, fw):
            assert (a.relays, a.gpio, a.dwell_ms) == (b.relays, b.gpio, b.dwell_ms)
            for ca, cb in zip(a.codes, b.codes):
                assert (ca is None) == (cb is None)
                if ca is not None:
                    assert abs(ca - cb) <= 1          # rounding ties differ by at most one LSB
