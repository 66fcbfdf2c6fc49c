"""Run the PARMS firmware on a simulated ATmega2560 (simavr harness in ``firmware/sim``).

:func:`build_firmware` builds ``firmware/build/parms.elf`` and the harness with
``make``; :class:`SimulatedMCU` starts the harness on a free TCP port and
collects its pin, DAC and UART events, so ``SerialDevice(mcu.url)`` talks to the
real firmware. Needs Debian's gcc-avr, avr-libc, arduino-core-avr, simavr,
libsimavr-dev and libelf-dev.
"""

from __future__ import annotations

import shutil
import subprocess
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional

from ..checks import cli

FIRMWARE_DIR = Path(__file__).resolve().parents[2] / "firmware"
TOOLS = ("make", "avr-gcc", "avr-g++", "avr-objcopy", "cc")


@dataclass(frozen=True)
class SimEvent:
    """One harness event: simulated time (us), kind (``RELAY_ROWS``, ``DAC``, ...) and arguments.

    Examples
    --------
    >>> SimEvent(10, "DAC", ("2", "819")).value
    2
    """

    t_us: int
    kind: str
    args: tuple[str, ...]

    @property
    def value(self) -> int:
        """First argument as an int (hex masks understood)."""
        return int(self.args[0], 0)


def relay_timeline(events: list[SimEvent], rows: int = 6) -> tuple[list[float], list[int]]:
    """Relay masks over simulated time from harness events: ``(t in s, masks)``.

    Mask bit ``i`` is row ``i``, bit ``rows + j`` column ``j`` (as in the protocol);
    feed it to :func:`parmslab.plot.device.plot_relay_timeline`.
    """
    rr = rc = 0
    t: list[float] = []
    m: list[int] = []
    for e in events:
        if e.kind == "RELAY_ROWS":
            rr = e.value
        elif e.kind == "RELAY_COLS":
            rc = e.value
        else:
            continue
        mask = rr | rc << rows
        if t and abs(t[-1] - e.t_us * 1e-6) < 1e-4:
            m[-1] = mask
        else:
            t.append(e.t_us * 1e-6)
            m.append(mask)
    return t, m


def build_firmware(build: Optional[Path] = None, timeout: float = 300.0) -> tuple[Path, Path]:
    """Build the firmware and the harness; returns ``(elf, harness)`` paths.

    Raises RuntimeError naming the missing tool or showing the compiler's error.
    """
    missing = [t for t in TOOLS if shutil.which(t) is None]
    if missing:
        raise RuntimeError(f"cannot build the firmware: {', '.join(missing)} not found (apt-get install "
                           "gcc-avr avr-libc arduino-core-avr simavr libsimavr-dev libelf-dev)")
    if not Path("/usr/share/arduino/hardware/arduino/avr/cores/arduino/Arduino.h").exists():
        raise RuntimeError("cannot build the firmware: arduino-core-avr is not installed (/usr/share/arduino)")
    if not Path("/usr/include/simavr/sim_avr.h").exists():
        raise RuntimeError("cannot build the harness: libsimavr-dev is not installed (/usr/include/simavr)")
    for args in (["make", "-s", "-C", str(FIRMWARE_DIR)], ["make", "-s", "-C", str(FIRMWARE_DIR / "sim")]):
        p = subprocess.run(args, capture_output=True, text=True, timeout=timeout)
        if p.returncode != 0:
            raise RuntimeError(f"{' '.join(args)} failed:\n{p.stdout[-2000:]}\n{p.stderr[-2000:]}")
    b = FIRMWARE_DIR / "build"
    return b / "parms.elf", b / "parms_sim"


class SimulatedMCU:
    """The firmware running in simavr, its UART0 on ``socket://127.0.0.1:PORT``.

    Parameters
    ----------
    elf, harness : Path, optional
        Built files (default: build them with :func:`build_firmware`).
    dacs : {"mux", "mixed"}
        Emulated I2C wiring (TCA9548A + six MCP4725 at 0x60, or MCP4725 at 0x60..0x65).
    missing : int, optional
        Column whose DAC is absent (I2C fault tests).
    speed : float
        Simulated seconds per wall second (1 = real time).
    max_seconds : float
        The harness exits by itself after this long, s.

    Examples
    --------
    >>> from parmslab.device import SerialDevice
    >>> with SimulatedMCU() as mcu, SerialDevice(mcu.url) as dev:   # builds the firmware if needed
    ...     dev.info.shape
    (6, 6)
    """

    def __init__(self, elf: Optional[Path] = None, harness: Optional[Path] = None, dacs: str = "mux",
                 missing: Optional[int] = None, speed: float = 1.0, max_seconds: float = 300.0,
                 start_timeout: float = 20.0) -> None:
        if dacs not in ("mux", "mixed"):
            raise ValueError(f"dacs must be 'mux' or 'mixed', got {dacs!r}")
        if elf is None or harness is None:
            elf, harness = build_firmware()
        self.elf, self.harness = Path(elf), Path(harness)
        args = [str(self.harness), "--port", "0", "--speed", str(speed), "--dacs", dacs,
                "--max-seconds", str(max_seconds)]
        if missing is not None:
            args += ["--missing", str(int(missing))]
        args.append(str(self.elf))
        self._events: list[SimEvent] = []
        self._lock = threading.Lock()
        self._port_line = threading.Event()
        self.port: Optional[int] = None
        self._proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        if not self._port_line.wait(start_timeout) or self.port is None:
            self.stop()
            raise RuntimeError(f"the simavr harness did not start within {start_timeout} s: "
                               f"{self._proc.stderr.read()[-500:] if self._proc.stderr else ''}")

    def _read(self) -> None:
        assert self._proc.stdout is not None
        for line in self._proc.stdout:
            parts = line.split()
            if not parts:
                continue
            if parts[0] == "PORT" and len(parts) == 2:
                self.port = int(parts[1])
                self._port_line.set()
            elif parts[0] == "EV" and len(parts) >= 3:
                ev = SimEvent(int(parts[1]), parts[2], tuple(parts[3:]))
                with self._lock:
                    self._events.append(ev)
        self._port_line.set()

    @property
    def url(self) -> str:
        return f"socket://127.0.0.1:{self.port}"

    def events(self, kinds: Optional[tuple[str, ...]] = None, since: int = 0) -> list[SimEvent]:
        """Events so far (optionally of some kinds, from index ``since``)."""
        with self._lock:
            ev = list(self._events[since:])
        return [e for e in ev if kinds is None or e.kind in kinds]

    def mark(self) -> int:
        """Index to pass as ``since`` for events after now."""
        with self._lock:
            return len(self._events)

    def wait_for(self, pred: Callable[[list[SimEvent]], bool], timeout: float = 5.0, since: int = 0) -> bool:
        """Poll until ``pred(events since)`` is true or ``timeout`` s pass."""
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if pred(self.events(since=since)):
                return True
            time.sleep(0.01)
        return pred(self.events(since=since))

    @property
    def alive(self) -> bool:
        return self._proc.poll() is None

    def stop(self) -> None:
        """Terminate the harness (kill after 2 s)."""
        if self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(2.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(2.0)
        for f in (self._proc.stdout, self._proc.stderr):
            try:
                if f:
                    f.close()
            except Exception:
                pass

    def __enter__(self) -> "SimulatedMCU":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


__all__ = ["SimulatedMCU", "SimEvent", "build_firmware", "relay_timeline", "FIRMWARE_DIR"]


@cli("python -m parmslab.device.simavr")
def main(argv: Optional[list[str]] = None) -> int:
    """``python -m parmslab.device.simavr [--dacs mixed] [--seconds S]``: run the firmware in
    simavr, print its URL and the pin/DAC events until Ctrl-C (or S seconds)."""
    import argparse
    ap = argparse.ArgumentParser(prog="python -m parmslab.device.simavr",
                                 description="Run the firmware in simavr; print its URL and its pin/DAC events.")
    ap.add_argument("--dacs", choices=("mux", "mixed"), default="mux")
    ap.add_argument("--seconds", type=float, default=3600.0, help="stop after this long, s")
    a = ap.parse_args(argv)
    if not a.seconds > 0:           # NaN too; inf runs until Ctrl-C
        raise ValueError(f"--seconds must be a time > 0 s, got {a.seconds}")
    with SimulatedMCU(dacs=a.dacs, max_seconds=a.seconds + 5) as mcu:
        print(f"PARMS firmware on a simulated ATmega2560: SerialDevice({mcu.url!r})", flush=True)
        k = 0
        t_end = time.monotonic() + a.seconds
        try:
            while mcu.alive and time.monotonic() < t_end:
                for e in mcu.events(since=k):
                    if e.kind != "RX":
                        print(f"{e.t_us / 1e6:10.6f} s  {e.kind:10s} {' '.join(e.args)}", flush=True)
                    k += 1
                time.sleep(0.05)
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
