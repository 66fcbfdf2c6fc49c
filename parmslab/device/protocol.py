"""The PARMS controller line protocol: framing, CRC, commands, wire steps.

Shared by the host driver (:class:`~parmslab.device.SerialDevice`), the virtual
device and the tests; the firmware (``firmware/parms/parms.ino``) implements the
same rules in C.

Framing
-------
Every message is one ASCII line ``$<body>*<CRC>\\n``: ``<CRC>`` is four upper-case
hex digits of CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection) over
the bytes of ``<body>``. A ``$`` restarts a frame (the unfinished one is counted
as truncated), a frame longer than :data:`LINE_MAX` or unfinished after 250 ms is
dropped and counted, a bad CRC is answered ``ERR 1 CRC`` and counted.

Bodies
------
Host to device: ``<seq> <CMD> <args...>`` with ``seq`` in 1..65535.
Device to host: ``<seq> OK <CMD> <k=v ...>``, ``<seq> ERR <code> <NAME> <detail>``
and unsolicited events ``0 EVT <NAME> <args>``.

Commands (reply after the arrow):

* ``HELLO`` -> ``OK HELLO PARMS proto= fw= rows= cols= bits= vref_mv= qcap= line= mux=``
* ``PING`` -> ``OK PING ms=<uptime>``
* ``STATUS`` -> ``OK STATUS state= step= queued= relays= gpio= crc= frame= cmd= window= wdog=
  i2c= ok= wdog_ms= relay_ms= vmin_mv= vmax_mv=`` (outputs now and error counters)
* ``CFG WDOG ms`` | ``CFG WINDOW vmin_mv vmax_mv`` (at most +-2000 mV) | ``CFG MUX hex``
  (0: none) | ``CFG DAC j hex ch`` (ch -1: no mux) | ``CFG RELAY ms`` | ``CFG SAFE code``
  -> ``OK CFG <what>``; refused while running
* ``STEP relays gpio c0 .. c5 dwell_ms`` -> ``OK STEP queued=n`` (window checked first)
* ``FRAME dwell_ms v00 .. v55`` (pixel mV, row-major) -> ``OK FRAME queued=n``; a PS frame
  (:func:`frame_steps`) is queued and the run starts
* ``RUN`` -> ``OK RUN queued=n``; events ``STEP k queued`` as each step starts, ``DONE k``
* ``STOP``, ``CLEAR`` -> every line floats, the queue is emptied

``relays`` is a hex mask, bit ``i`` = scan line (row) ``i``, bit ``6 + j`` = data
line (column) ``j`` (for a 6 x 6 array); ``gpio`` a hex mask of rows at 5 V; a
code is ``0..4095`` or ``-`` for a floating column. Events: ``BOOT proto``,
``STEP k queued``, ``DONE k``, ``WDOG n`` (host silent: every line floats),
``FAULT code`` (an I2C DAC did not answer: every line floats).

Error codes: see :data:`ERRORS`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

from ..scan import DAC_BITS, VREF, Schedule, Step

#: Protocol version spoken by this host and the firmware.
PROTOCOL_VERSION: int = 1
#: Longest frame body, characters (the firmware's buffer).
LINE_MAX: int = 250
#: DAC full-scale code and codes per volt (4095 / 5 V = 819 exactly).
DAC_FULL: int = (1 << DAC_BITS) - 1
CODES_PER_VOLT: float = DAC_FULL / VREF
#: Error codes of ``ERR`` replies.
ERRORS: dict[int, str] = {1: "CRC", 2: "FRAME", 3: "CMD", 4: "ARG", 5: "WINDOW", 6: "BUSY",
                          7: "STATE", 8: "I2C", 9: "FULL"}


class DeviceError(RuntimeError):
    """A device fault: no answer, not a PARMS controller, NAK, watchdog, I/O error.

    Parameters
    ----------
    message : str
        What happened, in words.
    code : int, optional
        The device's error code (see :data:`ERRORS`), if it sent one.

    Examples
    --------
    >>> e = DeviceError("device refused STEP: WINDOW", code=5)
    >>> e.code, e.name
    (5, 'WINDOW')
    """

    def __init__(self, message: str, code: Optional[int] = None) -> None:
        super().__init__(message)
        self.code = code

    @property
    def name(self) -> Optional[str]:
        return ERRORS.get(self.code) if self.code is not None else None


# ----------------------------------------------------------------- framing
def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (poly 0x1021, init 0xFFFF); ``crc16(b"123456789") == 0x29B1``."""
    crc = 0xFFFF
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def encode(body: str, line_max: int = LINE_MAX) -> bytes:
    """Frame a body: ``$body*CRC\\n``. Raises ValueError for bodies the device cannot take.

    ``line_max`` is the receiver's longest body (the firmware's 250; the virtual device
    says its own in ``HELLO line=``).
    """
    if not isinstance(body, str):
        raise TypeError(f"body must be str, got {type(body).__name__}")
    raw = body.encode("ascii")
    if any(c in raw for c in b"$*\r\n") or len(raw) > line_max:
        raise ValueError(f"body must be <= {line_max} ASCII characters without $ * CR LF, got {body[:40]!r}")
    return b"$" + raw + b"*%04X\n" % crc16(raw)


@dataclass(frozen=True)
class Message:
    """A decoded device message.

    Attributes
    ----------
    seq : int
        Sequence number (0 for events and for errors about unreadable frames).
    kind : str
        ``"OK"``, ``"ERR"`` or ``"EVT"`` (``"CMD"`` for a host command).
    name : str
        Command or event name (``"WINDOW"`` etc. for ``ERR``).
    args : tuple of str
        Remaining tokens; ``fields`` holds the ``k=v`` ones.
    code : int or None
        Error code of an ``ERR``.

    Examples
    --------
    >>> m = decode(b"$3 OK STEP queued=2*" + b"%04X" % crc16(b"3 OK STEP queued=2"))
    >>> m.kind, m.name, m.fields["queued"]
    ('OK', 'STEP', '2')
    """

    seq: int
    kind: str
    name: str
    args: tuple[str, ...] = ()
    fields: dict = field(default_factory=dict, compare=False)
    code: Optional[int] = None
    body: str = ""


def parse_body(body: str) -> Message:
    """Split a CRC-checked body into a :class:`Message`; raises DeviceError when malformed."""
    tok = body.split()
    if len(tok) < 2 or not tok[0].isdigit():
        raise DeviceError(f"malformed message body {body[:60]!r}", code=2)
    seq = int(tok[0])
    if tok[1] in ("OK", "EVT"):
        if len(tok) < 3:
            raise DeviceError(f"malformed {tok[1]} message {body[:60]!r}", code=2)
        args = tuple(tok[3:])
        fields = dict(a.split("=", 1) for a in args if "=" in a)
        return Message(seq, tok[1], tok[2], args, fields, None, body)
    if tok[1] == "ERR":
        if len(tok) < 4 or not tok[2].isdigit():
            raise DeviceError(f"malformed ERR message {body[:60]!r}", code=2)
        return Message(seq, "ERR", tok[3], tuple(tok[4:]), {}, int(tok[2]), body)
    return Message(seq, "CMD", tok[1], tuple(tok[2:]), {}, None, body)


def decode(line: bytes) -> Message:
    """Decode one framed line (with or without the trailing newline).

    Raises
    ------
    DeviceError
        code 2 (FRAME) for a line that is not a frame, code 1 (CRC) for a bad checksum.
    """
    s = line.strip(b"\r\n")
    if not s.startswith(b"$") or len(s) < 6 or s[-5:-4] != b"*":
        raise DeviceError(f"not a PARMS frame: {s[:60]!r}", code=2)
    body, crc_txt = s[1:-5], s[-4:]
    try:
        want = int(crc_txt, 16)
    except ValueError:
        raise DeviceError(f"bad CRC digits in {s[:60]!r}", code=2) from None
    if crc16(body) != want:
        raise DeviceError(f"CRC mismatch in {s[:60]!r}", code=1)
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError:
        raise DeviceError(f"non-ASCII frame {s[:60]!r}", code=2) from None
    return parse_body(text)


class Deframer:
    """Incremental frame splitter with the firmware's rules (restart on ``$``, length limit).

    ``feed(data)`` returns a list of items, each a decoded :class:`Message` or a
    :class:`DeviceError` (bad CRC, truncated, too long, malformed); bytes outside
    frames are counted in ``noise``.

    Examples
    --------
    >>> d = Deframer()
    >>> items = d.feed(encode("1 OK PING ms=5") + b"$12 OK HE" + encode("0 EVT DONE 3"))
    >>> [type(m).__name__ + ":" + str(m.name) for m in items]
    ['Message:PING', 'DeviceError:FRAME', 'Message:DONE']
    >>> d.truncated, d.crc_errors
    (1, 0)
    """

    def __init__(self, line_max: int = LINE_MAX) -> None:
        self.line_max = line_max
        self._buf = bytearray()
        self._in = False
        self.crc_errors = 0
        self.frame_errors = 0
        self.truncated = 0
        self.noise = 0

    def reset(self) -> None:
        self._buf.clear()
        self._in = False

    @property
    def in_frame(self) -> bool:
        return self._in

    def drop_partial(self) -> bool:
        """Drop an unfinished frame (e.g. after a timeout); True if there was one."""
        if self._in:
            self._in = False
            self._buf.clear()
            self.truncated += 1
            self.frame_errors += 1
            return True
        return False

    def feed(self, data: bytes) -> list:
        out: list = []
        for b in data:
            if b == 0x24:  # '$'
                if self._in:
                    self.truncated += 1
                    self.frame_errors += 1
                    out.append(DeviceError("truncated frame", code=2))
                self._in = True
                self._buf.clear()
            elif b in (0x0A, 0x0D):
                if self._in:
                    self._in = False
                    try:
                        out.append(decode(b"$" + bytes(self._buf)))
                    except DeviceError as e:
                        if e.code == 1:
                            self.crc_errors += 1
                        else:
                            self.frame_errors += 1
                        out.append(e)
            elif self._in:
                if len(self._buf) >= self.line_max + 5:
                    self._in = False
                    self.frame_errors += 1
                    out.append(DeviceError("frame too long", code=2))
                else:
                    self._buf.append(b)
            else:
                self.noise += 1
        return out


# -------------------------------------------------------------- wire steps
@dataclass(frozen=True)
class WireStep:
    """One step as the firmware holds it: relay mask, GPIO mask, DAC codes, dwell.

    Parameters
    ----------
    relays : int
        Bit ``i`` = row ``i`` connected, bit ``rows + j`` = column ``j`` connected.
    gpio : int
        Bit ``i`` = row ``i`` at vref (5 V); only connected rows count.
    codes : tuple of (int or None)
        DAC code 0..4095 per column, None where the column floats.
    dwell_ms : int
        Duration, ms, >= 1.
    rows : int
        Number of scan lines (bit offset of the columns in ``relays``).

    Examples
    --------
    >>> w = WireStep.from_step(Step(rows=(0.0, None), cols=(0.5, None), dwell=3.0))
    >>> w.relays, w.codes, w.dwell_ms
    (5, (410, None), 3000)
    >>> round(float(w.pixel_volts()[0, 0]), 4)
    0.5006
    """

    relays: int
    gpio: int
    codes: tuple[Optional[int], ...]
    dwell_ms: int
    rows: int = 6

    @property
    def cols(self) -> int:
        return len(self.codes)

    def row_on(self, i: int) -> bool:
        return bool(self.relays >> i & 1)

    def col_on(self, j: int) -> bool:
        return bool(self.relays >> (self.rows + j) & 1)

    @classmethod
    def from_step(cls, step: Step, vref: float = VREF) -> "WireStep":
        """The firmware's representation of a :class:`~parmslab.scan.Step` (rig hardware)."""
        levels = step.gpio_levels(vref)
        codes = step.dac_codes(vref)
        for j, c in enumerate(codes):
            if c is not None and not 0 <= c <= DAC_FULL:
                raise ValueError(f"cols[{j}] = {step.cols[j]} V gives DAC code {c}, outside 0..{DAC_FULL}")
        nr = len(step.rows)
        relays = sum(1 << i for i, r in enumerate(step.rows) if r is not None)
        relays |= sum(1 << (nr + j) for j, c in enumerate(step.cols) if c is not None)
        gpio = sum(1 << i for i, g in enumerate(levels) if g)
        return cls(relays, gpio, tuple(codes), max(1, int(round(step.dwell * 1000))), nr)

    def to_step(self, vref: float = VREF, label: str = "") -> Step:
        """Back to line potentials, V (codes converted with ``code / 4095 * vref``)."""
        rows = tuple((vref if self.gpio >> i & 1 else 0.0) if self.row_on(i) else None for i in range(self.rows))
        cols = tuple(self.codes[j] * vref / DAC_FULL if self.col_on(j) and self.codes[j] is not None else None
                     for j in range(self.cols))
        return Step(rows=rows, cols=cols, dwell=self.dwell_ms / 1000.0, label=label)

    def pixel_codes(self) -> np.ndarray:
        """``code_col - 4095 * gpio_row`` where both lines are connected, NaN elsewhere."""
        out = np.full((self.rows, self.cols), np.nan)
        for i in range(self.rows):
            if not self.row_on(i):
                continue
            r = DAC_FULL if self.gpio >> i & 1 else 0
            for j in range(self.cols):
                if self.col_on(j) and self.codes[j] is not None:
                    out[i, j] = self.codes[j] - r
        return out

    def pixel_volts(self, vref: float = VREF) -> np.ndarray:
        """Pixel voltages (col - row), V, NaN where a line floats."""
        return self.pixel_codes() * vref / DAC_FULL

    def in_window(self, vmin_mv: int = -1000, vmax_mv: int = 1000, vref_mv: int = 5000) -> bool:
        """The firmware's integer window rule: ``vmin*4095 <= pix*vref <= vmax*4095`` (mV)."""
        p = self.pixel_codes()
        p = p[np.isfinite(p)].astype(np.int64) * vref_mv
        return bool(np.all((p >= vmin_mv * DAC_FULL) & (p <= vmax_mv * DAC_FULL)))

    def args(self) -> list[str]:
        """Arguments of the ``STEP`` command."""
        codes = [str(c) if self.col_on(j) and c is not None else "-" for j, c in enumerate(self.codes)]
        return [f"{self.relays:x}", f"{self.gpio:x}", *codes, str(self.dwell_ms)]

    @classmethod
    def from_args(cls, args: Sequence[str], rows: int = 6, cols: int = 6) -> "WireStep":
        """Parse ``STEP`` arguments; raises ValueError naming the bad field."""
        if len(args) != 3 + cols:
            raise ValueError(f"STEP needs relays gpio c0..c{cols - 1} dwell_ms ({3 + cols} fields), got {len(args)}")
        try:
            relays = int(args[0], 16)
            gpio = int(args[1], 16)
        except ValueError:
            raise ValueError(f"relays/gpio must be hex masks, got {args[0]!r} {args[1]!r}") from None
        if not 0 <= relays < 1 << (rows + cols):
            raise ValueError(f"relays must be in 0..{(1 << (rows + cols)) - 1:x} (hex), got {args[0]}")
        if not 0 <= gpio < 1 << rows:
            raise ValueError(f"gpio must be in 0..{(1 << rows) - 1:x} (hex), got {args[1]}")
        codes: list[Optional[int]] = []
        for j, t in enumerate(args[2:2 + cols]):
            on = bool(relays >> (rows + j) & 1)
            if t == "-":
                if on:
                    raise ValueError(f"column {j} is connected and needs a code 0..{DAC_FULL}")
                codes.append(None)
                continue
            if not t.isdigit() or int(t) > DAC_FULL:
                raise ValueError(f"code of column {j} must be 0..{DAC_FULL} or -, got {t!r}")
            codes.append(int(t) if on else None)
        t = args[2 + cols]
        if not t.isdigit() or not 1 <= int(t) <= 3_600_000:
            raise ValueError(f"dwell_ms must be 1..3600000, got {t!r}")
        return cls(relays, gpio, tuple(codes), int(t), rows)


def mv_to_code(mv: int) -> int:
    """The firmware's rounding of a positive mV level to a DAC code (half away from zero)."""
    return (int(mv) * 819 + 500) // 1000


def frame_steps(mv: np.ndarray, dwell_ms: int) -> list[WireStep]:
    """The firmware's expansion of ``FRAME``: a progressive scan of integer mV pixel voltages.

    Positive round: row ``i`` at 0 V, columns with ``V > 0`` at ``V``; negative round:
    row ``i`` at 5 V, columns with ``V < 0`` at ``5 V + V``; every other line floats.
    One step per row and round (``2 * rows`` steps, constant frame time).
    """
    mv = np.asarray(mv)
    nr, nc = mv.shape
    out: list[WireStep] = []
    for rnd in (0, 1):
        for i in range(nr):
            relays, codes = 1 << i, []
            for j in range(nc):
                x = int(mv[i, j])
                if rnd == 0 and x > 0:
                    relays |= 1 << (nr + j)
                    codes.append(mv_to_code(x))
                elif rnd == 1 and x < 0:
                    relays |= 1 << (nr + j)
                    codes.append(DAC_FULL - mv_to_code(-x))
                else:
                    codes.append(None)
            out.append(WireStep(relays, (1 << i) if rnd else 0, tuple(codes), int(dwell_ms), nr))
    return out


def as_volts(V, vmin: float = -1.0, vmax: float = 1.0, name: str = "V") -> np.ndarray:
    """``V`` as a float array of volts; TypeError (naming the field and the window) for
    anything that is not real numbers: strings, None, complex values (whose imaginary
    part NumPy would silently drop)."""
    what = f"{name} must be real pixel voltages in [{vmin}, {vmax}] V"
    try:
        a0 = np.asarray(V)
    except Exception:
        raise TypeError(f"{what}, got {type(V).__name__}") from None
    if a0.dtype.kind == "c":
        raise TypeError(f"{what}, got complex values")
    try:
        return np.asarray(a0, dtype=float)
    except (TypeError, ValueError):
        raise TypeError(f"{what}, got {type(V).__name__} of {a0.dtype}") from None


def volts_to_mv(V: np.ndarray, vmin: float = -1.0, vmax: float = 1.0) -> np.ndarray:
    """Pixel voltages (V) to the integer mV of a ``FRAME``; raises ValueError outside the window."""
    a = as_volts(V, vmin, vmax)
    if a.ndim != 2:
        raise ValueError(f"V must be a (rows, cols) array of volts in [{vmin}, {vmax}] V, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"V must be finite volts in the window [{vmin}, {vmax}] V, got NaN or inf")
    lo, hi = float(a.min()), float(a.max())
    if lo < vmin - 1e-9 or hi > vmax + 1e-9:
        raise ValueError(f"V must lie in the window [{vmin}, {vmax}] V, got values in [{lo:.10g}, {hi:.10g}]")
    return np.rint(np.clip(a, vmin, vmax) * 1000.0).astype(int)


def frame_args(V: np.ndarray, dwell: float, vmin: float = -1.0, vmax: float = 1.0) -> list[str]:
    """Arguments of ``FRAME`` for pixel voltages ``V`` (V) and a row time ``dwell`` (s)."""
    if isinstance(dwell, bool) or not (isinstance(dwell, (int, float, np.integer, np.floating)) and math.isfinite(dwell)
                                       and 0.001 <= dwell <= 3600):
        raise ValueError(f"dwell must be a row time in [0.001, 3600] s, got {dwell!r}")
    mv = volts_to_mv(V, vmin, vmax)
    return [str(int(round(dwell * 1000)))] + [str(int(x)) for x in mv.ravel()]


#: Longest dwell of one step the controller takes, ms (the firmware's limit).
DWELL_MS_MAX: int = 3_600_000


def schedule_wire_steps(schedule: Schedule, vmin: float = -1.0, vmax: float = 1.0, *,
                        device_vref: float = VREF) -> list[WireStep]:
    """Convert and check a schedule for the rig: every driven pixel inside the window.

    ``device_vref`` is the controller's DAC and GPIO full scale, V: the schedule must
    have been planned for it (its codes are fractions of ``schedule.vref``).

    Raises ValueError naming the step and pixel that leaves ``[vmin, vmax]`` V, a
    schedule planned for another full scale, or a step longer than the controller takes.
    """
    if not isinstance(schedule, Schedule):
        raise TypeError(f"schedule must be a parmslab.scan.Schedule, got {type(schedule).__name__}")
    if schedule.hardware != "rig":
        raise ValueError(f"schedule.hardware must be 'rig' for the controller, got {schedule.hardware!r}")
    if not (math.isfinite(schedule.vref) and abs(schedule.vref - device_vref) < 1e-9):
        raise ValueError(f"schedule.vref must be {device_vref} V (the controller's DAC/GPIO full scale), "
                         f"got {schedule.vref!r}")
    vref_mv = int(round(device_vref * 1000))
    out = []
    for k, st in enumerate(schedule.steps):
        w = WireStep.from_step(st, device_vref)
        if w.dwell_ms > DWELL_MS_MAX:
            raise ValueError(f"steps[{k}].dwell must be in [0.001, {DWELL_MS_MAX // 1000}] s, got {st.dwell!r}")
        pv = w.pixel_volts(device_vref)
        bad = np.argwhere(np.isfinite(pv) & ((pv < vmin - 1e-9) | (pv > vmax + 1e-9)))
        lo_mv, hi_mv = int(round(vmin * 1000)), int(round(vmax * 1000))
        if not len(bad) and not w.in_window(lo_mv, hi_mv, vref_mv):
            pc = w.pixel_codes() * vref_mv
            bad = np.argwhere(np.isfinite(pc) & ((pc < lo_mv * DAC_FULL) | (pc > hi_mv * DAC_FULL)))
        if len(bad):
            i, j = bad[0]
            raise ValueError(f"steps[{k}]: pixel ({i}, {j}) would get {pv[i, j]:.4f} V, outside the window "
                             f"[{vmin}, {vmax}] V")
        out.append(w)
    return out


def command(seq: int, name: str, *args: object, line_max: int = LINE_MAX) -> bytes:
    """A framed host command ``<seq> <NAME> <args>``."""
    if not (isinstance(seq, int) and 0 < seq <= 65535):
        raise ValueError(f"seq must be an int in 1..65535, got {seq!r}")
    return encode(" ".join([str(seq), name, *(str(a) for a in args)]), line_max)


def parse_fields(msg: Message, types: dict[str, type]) -> dict:
    """Typed ``k=v`` fields of a reply; missing ones are left out."""
    out = {}
    for k, t in types.items():
        if k in msg.fields:
            v = msg.fields[k]
            out[k] = int(v, 16) if t is hex else t(v)
    return out


__all__ = ["PROTOCOL_VERSION", "LINE_MAX", "DAC_FULL", "CODES_PER_VOLT", "ERRORS", "DeviceError", "crc16",
           "encode", "decode", "parse_body", "Message", "Deframer", "WireStep", "mv_to_code", "frame_steps",
           "as_volts", "volts_to_mv", "frame_args", "DWELL_MS_MAX",
           "schedule_wire_steps", "command", "parse_fields"]
