"""Host driver for the PARMS controller over pyserial.

The same driver opens a real board (``/dev/ttyACM0``, ``COM3``), the firmware on
a simulated ATmega2560 (``socket://127.0.0.1:PORT``, see ``firmware/sim``) and
the virtual device (``parmssim://?unit=3&timescale=100``).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Optional, Union

import numpy as np
import serial

from ..scan import Schedule, Step
from .protocol import (PROTOCOL_VERSION, Deframer, DeviceError, Message, as_volts, command, frame_args,
                       frame_steps, schedule_wire_steps, volts_to_mv)

#: The firmware's hard limit of the pixel window (``CFG WINDOW``), V.
WINDOW_HARD: float = 2.0

#: ``progress(k, n, step)``: step ``k`` of ``n`` (1-based) has started.
Progress = Callable[[int, int, Optional[Step]], None]


@dataclass(frozen=True)
class DeviceInfo:
    """What the controller said in its ``HELLO`` reply.

    Examples
    --------
    >>> DeviceInfo(proto=1, firmware="0.1.0", rows=6, cols=6, bits=12, vref=5.0, queue=48).shape
    (6, 6)
    """

    proto: int
    firmware: str
    rows: int
    cols: int
    bits: int
    vref: float
    queue: int
    mux: int = 0
    line_max: int = 250

    @property
    def shape(self) -> tuple[int, int]:
        return (self.rows, self.cols)


@dataclass(frozen=True)
class DeviceStatus:
    """The controller's ``STATUS``: state, progress, outputs and error counters.

    Attributes
    ----------
    state : str  ("IDLE" or "RUN"); step : steps started in this run; queued : steps waiting;
    relays, gpio : int masks of the outputs now; crc, frame, cmd, window, wdog, i2c : counters of
    rejected CRCs, bad/truncated frames, unknown commands, refused windows, watchdog trips and
    I2C faults; watchdog_ms : host timeout, ms; window : (vmin, vmax), V.

    Examples
    --------
    >>> with SerialDevice("parmssim://?physics=0") as dev:
    ...     s = dev.status()
    >>> s.state, s.floating, s.watchdog_ms
    ('IDLE', True, 500)
    """

    state: str
    step: int
    queued: int
    relays: int
    gpio: int
    crc: int
    frame: int
    cmd: int
    window_refusals: int
    wdog: int
    i2c: int
    watchdog_ms: int
    window: tuple[float, float]
    raw: dict = field(default_factory=dict, compare=False)

    @property
    def floating(self) -> bool:
        """True when every relay is open."""
        return self.relays == 0


@dataclass
class RunResult:
    """Outcome of a schedule or frame: steps run and wall time, s.

    Examples
    --------
    >>> with SerialDevice("parmssim://?timescale=inf&physics=0") as dev:
    ...     dev.frame(np.zeros((6, 6)), dwell=3.0).steps
    12
    """

    steps: int
    seconds: float
    events: list = field(default_factory=list)
    #: times the controller drained between repeated frames and the next ones started a new run
    #: (every line floats in the gap, as between the rows of a scan; ``frame(repeat=...)`` only)
    gaps: int = 0


class SerialDevice:
    """Drive a PARMS controller through any pyserial URL.

    Parameters
    ----------
    url : str
        Port or pyserial URL: ``/dev/ttyACM0``, ``socket://127.0.0.1:5555``,
        ``parmssim://?unit=3&timescale=100``.
    baudrate : int
        Serial speed, baud (the firmware uses 115200).
    timeout : float
        Reply timeout per command, s.
    retries : int
        Handshake attempts (pyserial flushes input on open, and a board resets when
        the port opens, so the driver asks ``HELLO`` repeatedly instead of waiting
        for a banner).
    keepalive : float
        While a schedule runs, a ``PING`` is sent every ``keepalive`` s so that the
        firmware's watchdog (default 0.5 s) stays quiet; 0 disables it (the lines
        then float when the watchdog expires).
    window : (float, float)
        Pixel voltage window checked on the host before sending, V: finite, within the
        firmware's hard limit ``[-2, 2]`` V (the firmware checks its own window too).
    open : bool
        Open and handshake immediately.

    Examples
    --------
    >>> with SerialDevice("parmssim://?timescale=1000&physics=0") as dev:
    ...     dev.info.shape
    (6, 6)
    """

    def __init__(self, url: str, baudrate: int = 115200, timeout: float = 2.0, retries: int = 6,
                 keepalive: float = 0.15, window: tuple[float, float] = (-1.0, 1.0), open: bool = True) -> None:
        if not isinstance(url, str) or not url:
            raise TypeError(f"url must be a non-empty port name or pyserial URL, got {url!r}")
        if not (isinstance(timeout, (int, float)) and 0 < timeout <= 600):
            raise ValueError(f"timeout must be in (0, 600] s, got {timeout!r}")
        if not (isinstance(retries, int) and 1 <= retries <= 100):
            raise ValueError(f"retries must be an int in 1..100, got {retries!r}")
        if not (isinstance(keepalive, (int, float)) and 0 <= keepalive <= 60):
            raise ValueError(f"keepalive must be in [0, 60] s, got {keepalive!r}")
        self.window = self._check_window(window)
        self.url = url
        self.baudrate = int(baudrate)
        self.timeout = float(timeout)
        self.retries = retries
        self.keepalive = float(keepalive)
        self.info: Optional[DeviceInfo] = None
        self._port: Optional[serial.SerialBase] = None
        self._deframer = Deframer()
        self._seq = 0
        self._events: list[Message] = []
        self._inbox: list[Message] = []
        self._last_tx = 0.0
        self._wlock = threading.Lock()
        self._slock = threading.Lock()
        if open:
            self.open()

    @staticmethod
    def _check_window(window, hard: float = WINDOW_HARD) -> tuple[float, float]:
        """``(vmin, vmax)`` as floats: finite, ``vmin < vmax``, within the firmware's +-2 V hard limit."""
        msg = f"window must be (vmin, vmax) V with -{hard:g} <= vmin < vmax <= {hard:g}, got {window!r}"
        try:
            lo, hi = (float(v) for v in window)
        except (TypeError, ValueError):
            raise ValueError(msg) from None
        if isinstance(window, (str, bytes)) or any(isinstance(v, (bool, np.bool_)) for v in window):
            raise ValueError(msg)
        if not (math.isfinite(lo) and math.isfinite(hi) and -hard <= lo < hi <= hard):
            raise ValueError(msg)
        return (lo, hi)

    # ------------------------------------------------------------ lifecycle
    def open(self) -> "SerialDevice":
        """Open the port and handshake (``HELLO`` with retries, version check)."""
        if self._port is not None:
            return self
        try:
            self._port = serial.serial_for_url(self.url, baudrate=self.baudrate, timeout=0.02,
                                               write_timeout=self.timeout)
        except (serial.SerialException, OSError, ValueError) as e:
            raise DeviceError(f"cannot open {self.url}: {e}") from None
        try:
            self._handshake()
        except BaseException:
            self._close_port()
            raise
        return self

    def _handshake(self) -> None:
        got_bytes = bytearray()
        frames = 0
        self._deframer = Deframer()
        for attempt in range(self.retries):
            try:
                self._port.reset_input_buffer()
            except (serial.SerialException, OSError):
                pass
            seq = self._next_seq()
            self._write(command(seq, "HELLO"))
            deadline = time.monotonic() + min(0.25 * (attempt + 1), self.timeout)
            while time.monotonic() < deadline:
                data = self._read_raw()
                if not data:
                    continue
                got_bytes += data
                for m in self._deframer.feed(data):
                    frames += isinstance(m, Message)
                    if isinstance(m, Message) and m.kind == "OK" and m.name == "HELLO" and m.seq == seq:
                        self.info = self._parse_hello(m)
                        # replies as long as the device's own line limit are read whole
                        self._deframer.line_max = max(self._deframer.line_max, self.info.line_max)
                        return
        if frames:
            raise DeviceError(f"{self.url} sends PARMS frames but never answered HELLO in {self.retries} "
                              f"attempts (firmware busy or too old?)")
        if got_bytes:
            raise DeviceError(f"{self.url} is not a PARMS controller: no HELLO reply in {self.retries} attempts "
                              f"(got {bytes(got_bytes[:40])!r})")
        raise DeviceError(f"{self.url} is not a PARMS controller, or it is not answering: no reply to HELLO in "
                          f"{self.retries} attempts (check port, baud {self.baudrate}, firmware)")

    def _parse_hello(self, m: Message) -> DeviceInfo:
        if not m.args or m.args[0] != "PARMS":
            raise DeviceError(f"{self.url} is not a PARMS controller (HELLO reply {m.body!r})")
        f = m.fields
        try:
            proto = int(f["proto"])
            info = DeviceInfo(proto=proto, firmware=f.get("fw", "?"), rows=int(f["rows"]), cols=int(f["cols"]),
                              bits=int(f["bits"]), vref=int(f["vref_mv"]) / 1000.0, queue=int(f["qcap"]),
                              mux=int(f.get("mux", "0"), 16), line_max=int(f.get("line", "250")))
        except (KeyError, ValueError):
            raise DeviceError(f"{self.url}: malformed HELLO reply {m.body!r}") from None
        if not (1 <= info.rows <= 256 and 1 <= info.cols <= 256 and info.queue >= 1 and info.vref > 0
                and info.line_max >= 1):
            raise DeviceError(f"{self.url}: malformed HELLO reply {m.body!r} (rows, cols 1..256, qcap >= 1, "
                              f"vref_mv > 0)")
        if proto != PROTOCOL_VERSION:
            raise DeviceError(f"{self.url}: firmware speaks protocol {proto}, this host speaks "
                              f"{PROTOCOL_VERSION}; flash the matching firmware (firmware/)")
        return info

    def close(self) -> None:
        """Stop any run (every line floats) and close the port."""
        if self._port is None:
            return
        self._abort()
        self._close_port()

    def _close_port(self) -> None:
        try:
            if self._port is not None:
                self._port.close()
        finally:
            self._port = None

    def reconnect(self) -> None:
        """Close and reopen the port, handshaking again (e.g. after a cable was pulled)."""
        self._close_port()
        self.open()

    @property
    def is_open(self) -> bool:
        return self._port is not None

    def __enter__(self) -> "SerialDevice":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    # -------------------------------------------------------------- low level
    def _next_seq(self) -> int:
        with self._slock:
            self._seq = self._seq % 65535 + 1
            return self._seq

    def _write(self, data: bytes) -> None:
        if self._port is None:
            raise DeviceError(f"{self.url} is not open")
        try:
            with self._wlock:
                self._port.write(data)
                self._port.flush()
        except (serial.SerialException, OSError) as e:
            raise DeviceError(f"write to {self.url} failed ({e}): cable pulled or device gone") from None
        self._last_tx = time.monotonic()

    def _read_raw(self) -> bytes:
        if self._port is None:
            raise DeviceError(f"{self.url} is not open")
        try:
            n = self._port.in_waiting
            return self._port.read(max(1, n))
        except (serial.SerialException, OSError) as e:
            raise DeviceError(f"read from {self.url} failed ({e}): cable pulled or device gone") from None

    def _pump(self) -> list[Message]:
        """Messages received so far (read once more from the port)."""
        for m in self._deframer.feed(self._read_raw()):
            if isinstance(m, Message):
                self._inbox.append(m)
        out, self._inbox = self._inbox, []
        return out

    def send_raw(self, data: bytes) -> None:
        """Write raw bytes (tests: corrupted or truncated frames)."""
        self._write(data)

    def request(self, name: str, *args: object, timeout: Optional[float] = None) -> Message:
        """Send one command and wait for its ``OK`` reply; events meanwhile are queued.

        Raises
        ------
        DeviceError
            On an ``ERR`` reply (with its code), a timeout, or an I/O fault.
        """
        seq = self._next_seq()
        self._write(command(seq, name, *args, line_max=self.info.line_max if self.info else 250))
        wait = self.timeout if timeout is None else timeout
        deadline = time.monotonic() + wait
        garbled = 0
        while time.monotonic() < deadline:
            msgs = self._pump()
            for k, m in enumerate(msgs):
                if m.kind == "EVT":
                    self._events.append(m)
                elif m.seq == seq and m.kind in ("OK", "ERR"):      # (not an echo of the command)
                    self._inbox = msgs[k + 1:] + self._inbox      # keep what came after the reply
                    if m.kind == "ERR":
                        raise DeviceError(f"device refused {name}: ERR {m.code} {m.name} {' '.join(m.args)}".strip(),
                                          code=m.code)
                    return m
                elif m.kind == "ERR" and m.seq == 0:
                    garbled += 1      # a frame the device could not read (ours or an earlier one)
        extra = f" (the device reported {garbled} unreadable frame(s): line noise?)" if garbled else ""
        raise DeviceError(f"no reply to {name} from {self.url} within {wait:.2f} s{extra}")

    def events(self) -> list[Message]:
        """Events received so far (and clear them)."""
        ev, self._events = self._events, []
        return ev

    # -------------------------------------------------------------- commands
    def ping(self) -> float:
        """Round-trip time of a ``PING``, s."""
        t = time.monotonic()
        self.request("PING")
        return time.monotonic() - t

    def status(self) -> DeviceStatus:
        """The controller's state and error counters."""
        m = self.request("STATUS")
        f = m.fields
        try:
            return DeviceStatus(state=f["state"], step=int(f["step"]), queued=int(f["queued"]),
                                relays=int(f["relays"], 16), gpio=int(f["gpio"], 16), crc=int(f["crc"]),
                                frame=int(f["frame"]), cmd=int(f["cmd"]), window_refusals=int(f["window"]),
                                wdog=int(f["wdog"]), i2c=int(f["i2c"]), watchdog_ms=int(f["wdog_ms"]),
                                window=(int(f["vmin_mv"]) / 1000.0, int(f["vmax_mv"]) / 1000.0), raw=dict(f))
        except (KeyError, ValueError):
            raise DeviceError(f"malformed STATUS reply {m.body!r}") from None

    def configure(self, watchdog_ms: Optional[int] = None, window: Optional[tuple[float, float]] = None,
                  mux: Optional[int] = None, dacs: Optional[dict[int, tuple[int, int]]] = None,
                  safe_code: Optional[int] = None, relay_ms: Optional[int] = None) -> None:
        """Set the firmware's watchdog (ms), window (V), TCA9548A address (0: none),
        DAC wiring ``{column: (i2c_address, mux_channel or -1)}``, safe DAC code and
        relay release time (ms, waited after lines are disconnected)."""
        if watchdog_ms is not None:
            self.request("CFG", "WDOG", int(watchdog_ms))
        if window is not None:
            try:
                lo, hi = (float(v) for v in window)
            except (TypeError, ValueError):
                raise ValueError(f"window must be (vmin, vmax) V, got {window!r}") from None
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise ValueError(f"window must be finite (vmin, vmax) V, got {window!r}")
            self.request("CFG", "WINDOW", int(round(lo * 1000)), int(round(hi * 1000)))
            self.window = (float(lo), float(hi))
        if mux is not None:
            self.request("CFG", "MUX", f"{int(mux):x}")
        for j, (addr, ch) in (dacs or {}).items():
            self.request("CFG", "DAC", int(j), f"{int(addr):x}", int(ch))
        if safe_code is not None:
            self.request("CFG", "SAFE", int(safe_code))
        if relay_ms is not None:
            self.request("CFG", "RELAY", int(relay_ms))

    def stop(self) -> None:
        """Abort the run: every line floats."""
        self.request("STOP")

    # ------------------------------------------------------------------ runs
    def run(self, schedule: Schedule, progress: Optional[Progress] = None,
            timeout: Optional[float] = None) -> RunResult:
        """Execute a schedule (streamed into the firmware's queue), step by step.

        Parameters
        ----------
        schedule : Schedule
            ``hardware="rig"`` schedule of the controller's shape.
        progress : callable, optional
            ``progress(k, n, step)`` as each step starts.
        timeout : float, optional
            Overall limit, s (default: the schedule's duration + 5 s + 1 s per step).

        Raises
        ------
        ValueError
            A step leaves the window or the rig's ranges (nothing is sent).
        DeviceError
            NAK, watchdog trip, I2C fault, lost connection or timeout (the lines float).
        """
        if not isinstance(schedule, Schedule):
            raise TypeError(f"schedule must be a parmslab.scan.Schedule, got {type(schedule).__name__}")
        self._check_shape(schedule.shape)
        wires = schedule_wire_steps(schedule, *self.window, device_vref=self.info.vref)
        if not wires:
            return RunResult(0, 0.0)
        try:
            self.request("CLEAR")
            self.events()
            cap = self.info.queue if self.info else 16
            sent = 0
            while sent < min(cap, len(wires)):
                self.request("STEP", *wires[sent].args())
                sent += 1
            self.request("RUN")
            t_limit = timeout if timeout is not None else schedule.duration + 5.0 + len(wires)
            state = {"sent": sent}

            def feed(done: int) -> None:
                # queue length now = steps sent - steps started (the events' own counts can be stale)
                while state["sent"] < len(wires) and state["sent"] - done < cap - 1:
                    self.request("STEP", *wires[state["sent"]].args())
                    state["sent"] += 1
            return self._wait_run(len(wires), list(schedule.steps), progress, t_limit, feed)
        except BaseException:
            self._abort()
            raise

    def frame(self, V, dwell: float = 3.0, progress: Optional[Progress] = None,
              timeout: Optional[float] = None, repeat: int = 1) -> RunResult:
        """Run a progressive-scan frame of pixel voltages ``V`` (V) with row time ``dwell`` (s).

        The firmware expands it: a positive round (scan line at 0 V, data lines at
        ``V`` for ``V > 0``) then a negative round (scan line at 5 V, data lines at
        ``5 + V`` for ``V < 0``), all other lines floating: ``2 * rows`` steps.
        ``repeat`` frames run back to back (the paper's PS loops to refresh the
        pixels); further frames are queued while the first ones run.
        """
        V = as_volts(V, *self.window)
        self._check_shape(V.shape)
        if not (isinstance(repeat, (int, np.integer)) and 1 <= repeat <= 100000):
            raise ValueError(f"repeat must be an int in 1..100000 frames, got {repeat!r}")
        args = frame_args(V, dwell, *self.window)
        one = [w.to_step() for w in frame_steps(volts_to_mv(V, *self.window), int(args[0]))]
        per = len(one)
        cap = self.info.queue if self.info else 16
        self.events()
        try:
            self.request("FRAME", *args)
            state = {"sent": 1, "queued": per, "gaps": 0}
            while state["sent"] < repeat and state["queued"] + per <= cap:
                self.request("FRAME", *args)
                state["sent"] += 1
                state["queued"] += per

            def feed(done: int) -> None:
                while state["sent"] < repeat and state["sent"] * per - done + per <= cap:
                    self.request("FRAME", *args)
                    state["sent"] += 1

            def restart(done: int) -> bool:
                # the controller drained between frames (a fast device or a slow host): every
                # line floats there, as between two rows of a scan, and the next frames start a
                # new run (frames already sent start it themselves; otherwise feed sends them).
                # FRAME queues whole frames, so a drain inside a frame is a real error.
                if done % per or done >= n:
                    return False
                state["gaps"] += 1
                if done == state["sent"] * per:
                    feed(done)
                return True
            n = per * repeat
            t_limit = timeout if timeout is not None else n * dwell + 5.0 + n
            res = self._wait_run(n, one * repeat, progress, t_limit, feed, restart)
            res.gaps = state["gaps"]
            return res
        except BaseException:
            self._abort()
            raise

    def apply(self, V_or_schedule: Union[Schedule, np.ndarray], progress: Optional[Progress] = None,
              dwell: float = 3.0, repeat: int = 1) -> RunResult:
        """Apply pixel voltages (as ``repeat`` PS frames) or a schedule; see :meth:`frame`, :meth:`run`."""
        if isinstance(V_or_schedule, Schedule):
            return self.run(V_or_schedule, progress=progress)
        return self.frame(V_or_schedule, dwell=dwell, progress=progress, repeat=repeat)

    def _abort(self) -> None:
        """Best effort after a failed or interrupted run: ``STOP`` (every line floats, the queue
        is emptied), so that nothing of it keeps running or mixes into the next run."""
        if self._port is None:
            return
        try:
            self.request("STOP", timeout=min(self.timeout, 1.0))
        except Exception:
            pass

    def _check_shape(self, shape) -> None:
        if self.info is None:
            raise DeviceError(f"{self.url} is not open")
        if tuple(shape) != self.info.shape:
            raise ValueError(f"shape {tuple(shape)} does not match the controller's {self.info.shape} array")

    def _keepalive_loop(self, stop: threading.Event) -> None:
        """Ping every ``keepalive`` s from a thread, so slow progress callbacks cannot trip the watchdog."""
        while not stop.wait(self.keepalive / 2):
            if time.monotonic() - self._last_tx >= self.keepalive:
                try:
                    self._write(command(self._next_seq(), "PING"))
                except DeviceError:
                    return

    @property
    def virtual(self):
        """The :class:`~parmslab.device.VirtualDevice` behind a ``parmssim://`` port, else None."""
        return getattr(self._port, "device", None)

    def _wait_run(self, n: int, steps: list, progress: Optional[Progress], t_limit: float,
                  feed: Optional[Callable[[int], None]] = None,
                  restart: Optional[Callable[[int], bool]] = None) -> RunResult:
        stop = threading.Event()
        ka = None
        if self.keepalive:
            ka = threading.Thread(target=self._keepalive_loop, args=(stop,), daemon=True)
            ka.start()
        try:
            return self._wait_run_inner(n, steps, progress, t_limit, feed, restart)
        finally:
            stop.set()
            if ka is not None:
                ka.join(timeout=2.0)

    def _wait_run_inner(self, n: int, steps: list, progress: Optional[Progress], t_limit: float,
                        feed: Optional[Callable[[int], None]],
                        restart: Optional[Callable[[int], bool]] = None) -> RunResult:
        """Follow a run's events to its DONE. ``restart(k)``, if given, is asked when the controller
        drained its queue after ``k`` of ``n`` steps: True means the caller queued more (a new run,
        whose step numbers start again at 1), False that the run really ran out."""
        t0 = time.monotonic()
        done = 0
        offset = 0                # steps of earlier runs (restarted at a frame boundary)
        events: list[Message] = []
        pending = list(self.events())
        while True:
            now = time.monotonic()
            if now - t0 > t_limit:
                try:
                    self.request("STOP", timeout=1.0)
                except DeviceError:
                    pass
                raise DeviceError(f"run of {n} steps did not finish within {t_limit:.1f} s ({done} started)")
            for m in pending + self._pump() + self.events():
                if m.kind != "EVT":
                    continue          # replies to keepalive pings
                events.append(m)
                if m.name in ("STEP", "DONE") and m.args and not m.args[0].isdigit():
                    raise DeviceError(f"malformed event from {self.url}: {m.body!r}", code=2)
                if m.name == "STEP":
                    if not m.args:
                        raise DeviceError(f"malformed event from {self.url}: {m.body!r}", code=2)
                    done = offset + int(m.args[0])
                    if progress is not None:
                        progress(done, n, steps[done - 1] if 0 < done <= len(steps) else None)
                    if feed is not None:
                        feed(done)
                elif m.name == "DONE":
                    k = offset + int(m.args[0]) if m.args else done
                    if k < n and restart is not None and restart(k):
                        offset = done = k
                        continue
                    if k < n:
                        raise DeviceError(f"the controller ran out of steps after {k} of {n} "
                                          f"(host too slow to stream?)")
                    return RunResult(k, time.monotonic() - t0, events)
                elif m.name == "BOOT":
                    raise DeviceError(f"the controller restarted (BOOT) after {done} of {n} steps: a reset or "
                                      "a brown-out; every line floats and its queue is empty")
                elif m.name == "WDOG":
                    raise DeviceError(f"the controller's watchdog expired after {done} of {n} steps: "
                                      "host silent too long, every line floats")
                elif m.name == "FAULT":
                    raise DeviceError(f"the controller stopped after {done} of {n} steps: an I2C DAC did not "
                                      "answer (check wiring / addresses); every line floats", code=8)
            pending = []

    def __repr__(self) -> str:
        return f"SerialDevice({self.url!r}, open={self.is_open}, info={self.info})"


__all__ = ["SerialDevice", "DeviceInfo", "DeviceStatus", "RunResult", "Progress"]
