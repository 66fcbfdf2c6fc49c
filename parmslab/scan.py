"""Addressing schedules for a passive-matrix PARMS array.

A :class:`Schedule` is a sequence of :class:`Step` s. In each step every line is
either *floating* (its relay open, ``None``) or *driven* at an absolute potential
(volts). Rows are the scan lines (``i``, along y), columns the data lines (``j``,
along x). The pixel voltage is

    V[i, j] = phi_col[j] - phi_row[i]

(data line minus scan line). On the paper's rig the data lines have MCP4725 DACs
(12 bit, 0 .. vref = 5 V) and the scan lines are MCU GPIO pins (0 V or 5 V only),
each of the 12 lines behind a relay.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any, Iterable, Optional

import numpy as np

#: Full-scale of the rig's DACs and GPIO, V.
VREF: float = 5.0
#: DAC resolution, bits.
DAC_BITS: int = 12

Level = Optional[float]


def _levels(name: str, values: Iterable[Level]) -> tuple[Level, ...]:
    out: list[Level] = []
    for k, v in enumerate(values):
        if v is None:
            out.append(None)
            continue
        try:
            f = float(v)
        except (TypeError, ValueError):
            raise TypeError(f"{name}[{k}] must be a potential in volts or None (floating), got {v!r}") from None
        if not math.isfinite(f):
            raise ValueError(f"{name}[{k}] must be finite volts or None (floating), got {v!r}")
        out.append(f)
    return tuple(out)


@dataclass(frozen=True)
class Step:
    """One addressing step: line potentials held for ``dwell`` seconds.

    Parameters
    ----------
    rows : sequence of float or None
        Scan-line potentials, V; ``None`` = floating (relay open).
    cols : sequence of float or None
        Data-line potentials, V; ``None`` = floating.
    dwell : float
        Duration, s, > 0.
    label : str
        Free text (e.g. ``"row 2 +"``).

    Examples
    --------
    >>> s = Step(rows=(0.0, None), cols=(0.8, None), dwell=3.0)
    >>> s.dac_codes()
    (655, None)
    >>> s.gpio_levels()
    (0, None)
    """

    rows: tuple[Level, ...]
    cols: tuple[Level, ...]
    dwell: float
    label: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "rows", _levels("rows", self.rows))
        object.__setattr__(self, "cols", _levels("cols", self.cols))
        try:
            d = float(self.dwell)
        except (TypeError, ValueError):
            raise TypeError(f"dwell must be a number of seconds, got {self.dwell!r}") from None
        if not math.isfinite(d) or d <= 0:
            raise ValueError(f"dwell must be finite and > 0 s, got {self.dwell!r}")
        object.__setattr__(self, "dwell", d)

    @property
    def relays(self) -> tuple[bool, ...]:
        """Relay states, rows then columns: True = line connected."""
        return tuple(v is not None for v in self.rows + self.cols)

    def dac_codes(self, vref: float = VREF, bits: int = DAC_BITS) -> tuple[Optional[int], ...]:
        """Data-line DAC codes (``round(v / vref * (2**bits - 1))``), None where floating."""
        full = (1 << bits) - 1
        return tuple(None if v is None else int(round(v / vref * full)) for v in self.cols)

    def gpio_levels(self, vref: float = VREF) -> tuple[Optional[int], ...]:
        """Scan-line GPIO levels (0 or 1), None where floating; raises if a level is not 0 V or vref."""
        out: list[Optional[int]] = []
        for k, v in enumerate(self.rows):
            if v is None:
                out.append(None)
            elif abs(v) < 1e-9:
                out.append(0)
            elif abs(v - vref) < 1e-9:
                out.append(1)
            else:
                raise ValueError(f"rows[{k}] = {v} V: a GPIO scan line can only be 0 V or {vref} V")
        return tuple(out)

    def to_dict(self) -> dict[str, Any]:
        return {"rows": list(self.rows), "cols": list(self.cols), "dwell": self.dwell, "label": self.label}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Step":
        return cls(rows=tuple(d["rows"]), cols=tuple(d["cols"]), dwell=d["dwell"], label=d.get("label", ""))


@dataclass(frozen=True)
class Schedule:
    """A sequence of addressing steps for a ``shape = (rows, cols)`` array.

    Parameters
    ----------
    steps : sequence of Step
    shape : (int, int)
        Array shape (rows, cols); every step must match it.
    hardware : {"rig", "ideal"}
        ``"rig"``: data lines 0..vref (DAC), scan lines 0 V or vref (GPIO);
        ``"ideal"``: any finite potential on any line.
    vref : float
        Full scale of DAC and GPIO, V.
    meta : dict
        Free provenance (planner, target, ...).

    Examples
    --------
    >>> st = Step(rows=(0.0, None), cols=(0.5, 0.0), dwell=3.0)
    >>> sch = Schedule([st], shape=(2, 2))
    >>> sch.duration
    3.0
    """

    steps: tuple[Step, ...]
    shape: tuple[int, int]
    hardware: str = "rig"
    vref: float = VREF
    meta: dict = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        steps = tuple(self.steps)
        object.__setattr__(self, "steps", steps)
        shape = tuple(int(s) for s in self.shape)
        if len(shape) != 2 or min(shape) < 1:
            raise ValueError(f"shape must be (rows, cols) with both >= 1, got {self.shape!r}")
        object.__setattr__(self, "shape", shape)
        if self.hardware not in ("rig", "ideal"):
            raise ValueError(f"hardware must be 'rig' or 'ideal', got {self.hardware!r}")
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the step and line that the hardware cannot do."""
        nr, nc = self.shape
        for k, s in enumerate(self.steps):
            if not isinstance(s, Step):
                raise TypeError(f"steps[{k}] must be a Step, got {type(s).__name__}")
            if len(s.rows) != nr or len(s.cols) != nc:
                raise ValueError(
                    f"steps[{k}] has {len(s.rows)} rows and {len(s.cols)} cols; the array is {nr} x {nc}")
            if self.hardware == "rig":
                for j, v in enumerate(s.cols):
                    if v is not None and not (-1e-9 <= v <= self.vref + 1e-9):
                        raise ValueError(f"steps[{k}].cols[{j}] = {v} V is outside the DAC range [0, {self.vref}] V")
                try:
                    s.gpio_levels(self.vref)
                except ValueError as e:
                    raise ValueError(f"steps[{k}]: {e}") from None

    @property
    def duration(self) -> float:
        """Total duration, s."""
        return float(sum(s.dwell for s in self.steps))

    def __len__(self) -> int:
        return len(self.steps)

    def __iter__(self):
        return iter(self.steps)

    def to_json(self) -> str:
        return json.dumps({"shape": list(self.shape), "hardware": self.hardware, "vref": self.vref,
                           "steps": [s.to_dict() for s in self.steps], "meta": _jsonable(self.meta)})

    @classmethod
    def from_json(cls, text: str) -> "Schedule":
        d = json.loads(text)
        return cls(steps=tuple(Step.from_dict(s) for s in d["steps"]), shape=tuple(d["shape"]),
                   hardware=d.get("hardware", "rig"), vref=d.get("vref", VREF), meta=d.get("meta", {}))


def _jsonable(o: Any) -> Any:
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    return o


def pixel_voltages(step: Step) -> np.ndarray:
    """Ideal pixel voltages of one step, ``col - row``; NaN where either line floats."""
    r = np.array([np.nan if v is None else v for v in step.rows])
    c = np.array([np.nan if v is None else v for v in step.cols])
    return c[None, :] - r[:, None]


__all__ = ["Step", "Schedule", "pixel_voltages", "VREF", "DAC_BITS"]

