"""pyserial URL handler ``parmssim://``: the virtual device behind the firmware's protocol.

``serial.serial_for_url("parmssim://?unit=3&timescale=100")`` creates a fresh
:class:`~parmslab.device.VirtualDevice`; ``parmssim://dev1?...`` attaches to an
existing one (``dev.url``). Options: ``unit`` (int or ``none``; default 0),
``timescale`` (float or ``inf``; default 100), ``electrical``/``shape``/``camera`` (stage names),
``physics=0`` (protocol only), ``seed``.

:class:`VirtualController` implements the firmware's commands, queue, window,
watchdog (in wall time: the host is real) and events, byte for byte.
"""

from __future__ import annotations

import math
import threading
import time
import urllib.parse
from collections import deque
from typing import Optional

import numpy as np
from serial.serialutil import PortNotOpenError, SerialBase, SerialException

from .protocol import (DAC_FULL, PROTOCOL_VERSION, Deframer, DeviceError, Message, WireStep, encode,
                       frame_steps)

FW_VERSION = "0.1.0-virtual"
QCAP = 48
#: the virtual device takes longer frames than the firmware (FRAME of larger arrays)
VIRTUAL_LINE_MAX = 8192


class VirtualController:
    """The firmware's command interpreter around a :class:`VirtualDevice`.

    Examples
    --------
    >>> from parmslab.device.virtual import VirtualDevice
    >>> from parmslab.device.protocol import command, Deframer
    >>> c = VirtualController(VirtualDevice(timescale=float("inf"), physics=False))
    >>> c.feed(command(1, "PING"))
    >>> [m.name for m in Deframer().feed(c.take())]
    ['BOOT', 'PING']
    """

    def __init__(self, device, watchdog_ms: int = 500) -> None:
        self.device = device
        self.rows, self.cols = device.geometry.shape
        # a FRAME of a larger array needs 2 * rows queued steps (room for two, so that repeated
        # frames stream back to back) and about 6 characters a pixel
        self.qcap = max(QCAP, 4 * self.rows)
        self.line_max = max(VIRTUAL_LINE_MAX, 6 * self.rows * self.cols + 64)
        self.deframer = Deframer(self.line_max)
        self.out = bytearray()
        self.cond = threading.Condition()
        self.queue: deque[WireStep] = deque()
        # the queue and ``running`` change together under this lock: a FRAME or RUN that arrives
        # while the run loop drains either extends that run or starts the next one, never
        # leaves steps queued with no run (the firmware's loop is single-threaded)
        self._qlock = threading.RLock()
        self.wdog_ms = int(watchdog_ms)
        self.vmin_mv, self.vmax_mv = -1000, 1000
        self.relay_ms = 10        # accepted and reported; the virtual relays switch instantly
        self.counters = dict(crc=0, frame=0, cmd=0, window=0, wdog=0, i2c=0, ok=0)
        self.last_valid = time.monotonic()
        self.running = False
        self.step_count = 0
        self.relays = 0
        self.gpio = 0
        self._abort = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self._frame_started = 0.0
        self._closed = False
        self._emit_evt("BOOT", PROTOCOL_VERSION)
        self._wd = threading.Thread(target=self._watchdog_loop, daemon=True)
        self._wd.start()

    # ---------------------------------------------------------------- I/O
    def _emit(self, body: str) -> None:
        with self.cond:
            self.out += encode(body, self.line_max)
            self.cond.notify_all()

    def _emit_evt(self, name: str, *args: object) -> None:
        self._emit(" ".join(["0", "EVT", name, *(str(a) for a in args)]))

    def _err(self, seq: str, code: int, name: str, detail: str = "") -> None:
        self._emit(f"{seq} ERR {code} {name} {detail}".strip())

    def take(self, n: Optional[int] = None) -> bytes:
        with self.cond:
            k = len(self.out) if n is None else min(n, len(self.out))
            data = bytes(self.out[:k])
            del self.out[:k]
            return data

    def feed(self, data: bytes) -> None:
        if self.deframer.in_frame and time.monotonic() - self._frame_started > 0.25:
            if self.deframer.drop_partial():
                self.counters["frame"] += 1
                self._err("0", 2, "FRAME", "truncated frame (timeout)")
        for b in data:
            if b == 0x24:
                self._frame_started = time.monotonic()
            for item in self.deframer.feed(bytes([b])):
                if isinstance(item, DeviceError):
                    if item.code == 1:
                        self.counters["crc"] += 1
                        self._err("0", 1, "CRC", "checksum mismatch")
                    else:
                        self.counters["frame"] += 1
                        self._err("0", 2, "FRAME", str(item).split(":")[0])
                else:
                    self._handle(item)

    # ------------------------------------------------------------ commands
    def _handle(self, m: Message) -> None:
        if m.kind != "CMD" or not 0 <= m.seq <= 65535:
            self.counters["frame"] += 1
            self._err("0", 2, "FRAME", "body must be: seq CMD args")
            return
        self.last_valid = time.monotonic()
        seq, a = str(m.seq), m.args
        name = m.name
        if name == "HELLO":
            self._emit(f"{seq} OK HELLO PARMS proto={PROTOCOL_VERSION} fw={FW_VERSION} rows={self.rows} "
                       f"cols={self.cols} bits=12 vref_mv=5000 qcap={self.qcap} mux=0 line={self.line_max}")
        elif name == "PING":
            self._emit(f"{seq} OK PING ms={int(time.monotonic() * 1000) % 2**32}")
        elif name == "STATUS":
            c = self.counters
            self._emit(f"{seq} OK STATUS state={'RUN' if self.running else 'IDLE'} step={self.step_count} "
                       f"queued={len(self.queue)} relays={self.relays:x} gpio={self.gpio:x} crc={c['crc']} "
                       f"frame={c['frame']} cmd={c['cmd']} window={c['window']} wdog={c['wdog']} i2c={c['i2c']} "
                       f"ok={c['ok']} wdog_ms={self.wdog_ms} relay_ms={self.relay_ms} vmin_mv={self.vmin_mv} vmax_mv={self.vmax_mv}")
        elif name == "CFG":
            if not self._cfg(seq, a):
                return
        elif name == "STEP":
            try:
                w = WireStep.from_args(a, self.rows, self.cols)
            except ValueError as e:
                self._err(seq, 4, "ARG", str(e).replace("*", "x"))
                return
            if not w.in_window(self.vmin_mv, self.vmax_mv):
                self.counters["window"] += 1
                self._err(seq, 5, "WINDOW", "pixel voltage outside the window")
                return
            with self._qlock:
                if len(self.queue) >= self.qcap:
                    self._err(seq, 9, "FULL", "step queue full")
                    return
                self.queue.append(w)
                self._emit(f"{seq} OK STEP queued={len(self.queue)}")
        elif name == "FRAME":
            n = self.rows * self.cols
            if len(a) != 1 + n or not all(t.lstrip("-").isdigit() for t in a):
                self._err(seq, 4, "ARG", f"FRAME dwell_ms and {n} pixel mV")
                return
            dwell = int(a[0])
            mv = np.array([int(t) for t in a[1:]]).reshape(self.rows, self.cols)
            if not 1 <= dwell <= 3_600_000:
                self._err(seq, 4, "ARG", "dwell_ms: 1..3600000")
                return
            if mv.min() < self.vmin_mv or mv.max() > self.vmax_mv:
                self.counters["window"] += 1
                self._err(seq, 5, "WINDOW", "pixel voltage outside the window")
                return
            steps = frame_steps(mv, dwell)
            with self._qlock:
                if len(self.queue) + 2 * self.rows > self.qcap:
                    self._err(seq, 9, "FULL", "step queue full")
                    return
                self.queue.extend(steps)
                self._emit(f"{seq} OK FRAME queued={len(self.queue)}")
                self._start()
        elif name == "RUN":
            with self._qlock:
                if not self.running and not self.queue:
                    self._err(seq, 7, "STATE", "no steps queued")
                    return
                self._emit(f"{seq} OK RUN queued={len(self.queue)}")
                self._start()
        elif name in ("STOP", "CLEAR"):
            self._abort_run()
            self._emit(f"{seq} OK {name}")
        else:
            self.counters["cmd"] += 1
            self._err(seq, 3, "CMD", "unknown command")
            return
        self.counters["ok"] += 1

    def _cfg(self, seq: str, a: tuple) -> bool:
        if self.running:
            self._err(seq, 6, "BUSY", "CFG while running")
            return False
        ok = False
        try:
            if len(a) == 2 and a[0] == "WDOG" and 100 <= int(a[1]) <= 60000:
                self.wdog_ms, ok = int(a[1]), True
            elif len(a) == 3 and a[0] == "WINDOW" and -2000 <= int(a[1]) <= 0 <= int(a[2]) <= 2000:
                self.vmin_mv, self.vmax_mv, ok = int(a[1]), int(a[2]), True
            elif len(a) == 2 and a[0] == "MUX" and (int(a[1], 16) == 0 or 0x70 <= int(a[1], 16) <= 0x77):
                ok = True
            elif (len(a) == 4 and a[0] == "DAC" and 0 <= int(a[1]) < self.cols and 0x60 <= int(a[2], 16) <= 0x67
                  and -1 <= int(a[3]) <= 7):
                ok = True
            elif len(a) == 2 and a[0] == "SAFE" and 0 <= int(a[1]) <= DAC_FULL:
                ok = True
            elif len(a) == 2 and a[0] == "RELAY" and 0 <= int(a[1]) <= 100:
                self.relay_ms, ok = int(a[1]), True
        except ValueError:
            ok = False
        if not ok:
            self._err(seq, 4, "ARG", "CFG WDOG ms|WINDOW vmin vmax|MUX hex|DAC j hex ch|RELAY ms|SAFE code")
            return False
        self._emit(f"{seq} OK CFG {a[0]}")
        return True

    # ---------------------------------------------------------------- runs
    def _start(self) -> None:
        """Start a run unless one is running (called with ``_qlock`` held)."""
        if self.running:
            return
        self.running = True
        self.step_count = 0
        self._abort.clear()
        self._thread = threading.Thread(target=self._run_loop, daemon=True)
        self._thread.start()

    def _abort_run(self) -> None:
        self._abort.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout=5.0)
        with self._qlock:
            self.queue.clear()
            self._float()

    def _float(self) -> None:
        self.running = False
        self.relays = 0
        self.gpio = 0
        self.device.float_all()

    def _run_loop(self) -> None:
        dev = self.device
        while not self._abort.is_set():
            with self._qlock:
                if not self.queue:
                    self._float()
                    self._emit_evt("DONE", self.step_count)
                    return
                w = self.queue.popleft()
            dev.begin_step(w)
            self.relays, self.gpio = w.relays, w.gpio
            self.step_count += 1
            self._emit_evt("STEP", self.step_count, len(self.queue))
            dur = w.dwell_ms / 1000.0
            wall = dev.wall(dur)
            t0 = time.monotonic()
            aborted = self._abort.wait(wall) if wall > 0 else self._abort.is_set()
            elapsed = dur if not aborted else min(dur, (time.monotonic() - t0) * dev.timescale)
            dev.end_step(w, elapsed)
            if aborted:
                return

    def _watchdog_loop(self) -> None:
        while not self._closed:
            time.sleep(0.01)
            if (self.running or self.relays) and (time.monotonic() - self.last_valid) * 1000 > self.wdog_ms:
                self._abort.set()
                t = self._thread
                if t is not None:
                    t.join(timeout=5.0)
                with self._qlock:
                    self.queue.clear()
                    self._float()
                self.counters["wdog"] += 1
                self._emit_evt("WDOG", self.counters["wdog"])

    def close(self) -> None:
        self._abort.set()
        self._closed = True
        self._float()


def _parse_url(url: str) -> tuple[Optional[str], dict]:
    parts = urllib.parse.urlsplit(url)
    if parts.scheme != "parmssim":
        raise SerialException(f"expected a parmssim:// URL, got {url!r}")
    name = (parts.netloc or parts.path.strip("/")) or None
    opts = {k: v[-1] for k, v in urllib.parse.parse_qs(parts.query).items()}
    allowed = {"unit", "timescale", "electrical", "shape", "camera", "physics", "seed", "watchdog_ms"}
    bad = set(opts) - allowed
    if bad:
        raise SerialException(f"unknown parmssim:// option(s) {sorted(bad)}; allowed {sorted(allowed)}")
    return name, opts


def device_from_url(url: str):
    """The :class:`VirtualDevice` named by (or created from) a ``parmssim://`` URL."""
    from .virtual import VirtualDevice
    name, o = _parse_url(url)
    if name:
        dev = VirtualDevice.from_id(name)
        if "timescale" in o:
            dev.timescale = float(o["timescale"])
        return dev, o
    try:
        unit = None if o.get("unit", "0").lower() == "none" else int(o.get("unit", "0"))
        ts = float(o.get("timescale", "100"))
        seed = int(o.get("seed", "0"))
    except ValueError as e:
        raise SerialException(f"bad parmssim:// option in {url!r}: {e}") from None
    if not (ts > 0 and not math.isnan(ts)):
        raise SerialException(f"timescale must be > 0, got {ts}")
    dev = VirtualDevice(unit=unit, timescale=ts, electrical=o.get("electrical", "auto"),
                        shape=o.get("shape", "auto"), camera=o.get("camera", "auto"), seed=seed,
                        physics=o.get("physics", "1") not in ("0", "false", "no"))
    return dev, o


class Serial(SerialBase):
    """pyserial port object for ``parmssim://`` URLs (in-process, no OS port).

    Examples
    --------
    >>> import serial, parmslab.device
    >>> p = serial.serial_for_url("parmssim://?physics=0", timeout=0.5)
    >>> _ = p.write(parmslab.device.encode("1 PING"))
    >>> p.readline().startswith(b"$1 OK PING")
    True
    >>> p.close()
    """

    def open(self) -> None:
        if self._port is None:
            raise SerialException("port must be configured before it can be used")
        if self.is_open:
            raise SerialException("port already open")
        try:
            dev, o = device_from_url(self.portstr)
        except DeviceError as e:
            raise SerialException(str(e)) from None
        self.device = dev
        self.controller = VirtualController(dev, watchdog_ms=int(o.get("watchdog_ms", "500")))
        self.is_open = True
        self.reset_input_buffer()

    def from_url(self, url: str) -> str:  # pyserial hook
        _parse_url(url)
        return url

    def _reconfigure_port(self) -> None:
        pass

    def close(self) -> None:
        if self.is_open:
            self.controller.close()
            self.is_open = False

    @property
    def in_waiting(self) -> int:
        if not self.is_open:
            raise PortNotOpenError()
        return len(self.controller.out)

    def read(self, size: int = 1) -> bytes:
        """Up to ``size`` bytes: waits until ``size`` are there or the timeout passes (pyserial semantics)."""
        if not self.is_open:
            raise PortNotOpenError()
        c = self.controller
        deadline = None if self._timeout is None else time.monotonic() + self._timeout
        out = bytearray()
        with c.cond:
            while True:
                out += c.take(size - len(out))
                if len(out) >= size:
                    break
                if deadline is not None:
                    rem = deadline - time.monotonic()
                    if rem <= 0:
                        break
                    c.cond.wait(rem)
                else:
                    c.cond.wait(0.1)
        return bytes(out)

    def write(self, data) -> int:
        if not self.is_open:
            raise PortNotOpenError()
        b = bytes(data)
        self.controller.feed(b)
        return len(b)

    def flush(self) -> None:
        pass

    def reset_input_buffer(self) -> None:
        if self.is_open:
            self.controller.take()

    def reset_output_buffer(self) -> None:
        pass

    @property
    def cts(self) -> bool:
        return True

    @property
    def dsr(self) -> bool:
        return True

    @property
    def ri(self) -> bool:
        return False

    @property
    def cd(self) -> bool:
        return True

    def _update_rts_state(self) -> None:
        pass

    def _update_dtr_state(self) -> None:
        pass

    def _update_break_state(self) -> None:
        pass


__all__ = ["Serial", "VirtualController", "device_from_url"]
