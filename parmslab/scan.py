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

from .checks import real

#: Full-scale of the rig's DACs and GPIO, V.
VREF: float = 5.0
#: DAC resolution, bits.
DAC_BITS: int = 12

Level = Optional[float]


def _is_real(v: Any) -> bool:
    """A real number (Python or NumPy scalar, or a 0-d real array); not a bool, a string or a sequence."""
    if isinstance(v, (bool, np.bool_)):
        return False
    if isinstance(v, (int, float, np.integer, np.floating)):
        return True
    return isinstance(v, np.ndarray) and v.ndim == 0 and v.dtype.kind in "iuf"


def _levels(name: str, values: Iterable[Level]) -> tuple[Level, ...]:
    out: list[Level] = []
    for k, v in enumerate(values):
        if v is None:
            out.append(None)
            continue
        if not _is_real(v):
            raise TypeError(f"{name}[{k}] must be a potential in volts or None (floating), got {v!r}")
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
        if not _is_real(self.dwell):
            raise TypeError(f"dwell must be a number of seconds (> 0), got {self.dwell!r}")
        d = float(self.dwell)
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
        object.__setattr__(self, "vref", _check_vref(self.vref))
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



# ====================================================================== planners
#
# Three schedule families for the same target pixel voltages ``V`` (rows, cols), V:
#
# * ``direct_passive`` (DPA, Fig. 2A): every needed line at once, potentials
#   solving ``phi_col[j] - phi_row[i] = V[i, j]`` (the issue writes
#   ``r_i - c_j`` with the names the other way round; we keep data line minus
#   scan line);
# * ``progressive`` (PS, Fig. 2B-D, the paper's control system): a positive
#   round then a negative round, one scan line at a time;
# * ``adaptive`` (beyond the paper): PS that skips what has nothing to do and
#   sets each dwell from the predicted charge.
#
# A Step holds one level per line, so a line cannot be driven from two sources at
# once by construction; DAC range and GPIO levels are checked by Schedule.validate.

#: Targets smaller than half a DAC LSB count as zero (not driven by PS), V.
ZERO_TOL: float = 0.5 * VREF / ((1 << DAC_BITS) - 1)
#: The paper's PS dwell per scan line (current falls 85.3 % in 3 s), s.
PS_DWELL: float = 3.0


def check_target(target: Any, limit: float = 1.0, name: str = "target",
                 shape: Optional[tuple[int, int]] = None) -> np.ndarray:
    """Validate pixel voltages: a finite 2-D (rows, cols) array within [-limit, limit] V.

    Parameters
    ----------
    target : array_like
        Pixel voltages, V.
    limit : float
        Allowed magnitude, V (the actuator window is 1 V).
    name : str
        Name used in the error message.
    shape : (int, int), optional
        Required shape.
    """
    try:
        dtype = np.asarray(target).dtype
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a 2-D array of pixel voltages (V)") from None
    if dtype.kind not in "iufO":      # bool masks, complex numbers, strings, dates: not voltages
        raise TypeError(f"{name} must be a 2-D array of real pixel voltages (V), got dtype {dtype}")
    try:
        a = np.array(target, dtype=float)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a 2-D array of pixel voltages (V)") from None
    if a.ndim != 2 or min(a.shape) < 1:
        raise ValueError(f"{name} must be a 2-D (rows, cols) array of pixel voltages, got shape {a.shape}")
    if shape is not None and a.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)} (rows, cols), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or inf; allowed range [{-limit}, {limit}] V")
    lo, hi = float(a.min()), float(a.max())
    if lo < -limit - 1e-12 or hi > limit + 1e-12:
        raise ValueError(f"{name} must lie in the actuator window [{-limit}, {limit}] V, "
                         f"got values in [{lo:.4g}, {hi:.4g}] V")
    return a


def _check_dwell(dwell: Any, name: str = "dwell") -> float:
    if not _is_real(dwell):
        raise TypeError(f"{name} must be a number of seconds (> 0), got {dwell!r}")
    d = float(dwell)
    if not math.isfinite(d) or d <= 0:
        raise ValueError(f"{name} must be finite and > 0 s, got {dwell!r}")
    return d


def _check_vref(vref: Any) -> float:
    if not _is_real(vref):
        raise TypeError(f"vref must be a number of volts (> 0 V), got {vref!r}")
    v = float(vref)
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"vref must be finite and > 0 V, got {vref!r}")
    return v


def _check_offset(offset: Any) -> float:
    if not _is_real(offset):
        raise TypeError(f"offset must be a number of volts in [0, 2] V, got {offset!r}")
    o = float(offset)
    if not (math.isfinite(o) and 0.0 <= o <= 2.0):
        raise ValueError(f"offset must be in [0, 2] V, got {offset!r}")
    return o


def voltage_error(achieved: Any, target: Any, full_scale: float = 1.0) -> float:
    """Average absolute pixel-voltage error in % of full scale (the paper's Table 1 metric).

    Parameters
    ----------
    achieved, target : array_like
        Pixel voltages, V, same shape.
    full_scale : float
        Full scale, V (the actuator window's 1 V).
    """
    a = np.asarray(achieved, float)
    t = np.asarray(target, float)
    if a.shape != t.shape:
        raise ValueError(f"achieved and target must have the same shape, got {a.shape} and {t.shape}")
    return float(100.0 * np.mean(np.abs(a - t)) / full_scale)


# ------------------------------------------------------------------ PS
def progressive(target: Any, dwell: float = PS_DWELL, *, vref: float = VREF, limit: float = 1.0,
                skip_empty: bool = False, offset: float = 0.0) -> Schedule:
    """Progressive scan (PS) exactly as the paper's control system does it.

    Positive round: for each scan line ``i`` in turn, that line at 0 V (GPIO low),
    the data lines of its positive pixels at their DAC voltage ``V[i, j]``, every
    other line floating. Negative round: each scan line at ``vref`` (GPIO high),
    the data lines of its negative pixels at ``vref + V[i, j]``. Zero pixels
    (|V| below half an LSB) are never connected. Every line gets its ``dwell``,
    even when nothing is connected on it (set ``skip_empty`` to drop those).

    Parameters
    ----------
    target : (rows, cols) array_like
        Pixel voltages, V, within [-limit, limit].
    dwell : float
        Time per scan line and round, s (paper: 3 s).
    vref : float
        DAC / GPIO full scale, V.
    limit : float
        Largest |V| accepted, V (1 V actuator window; :func:`compensate` may overdrive).
    skip_empty : bool
        Leave out steps in which no data line is connected.
    offset : float
        Added to the magnitude of every connected pixel's level, V, in [0, 2]
        (calibrates out a pixel threshold, see ``Crossbar(ion_threshold=...)``).

    Returns
    -------
    Schedule
        ``2 * rows`` steps (``hardware="rig"``), ``meta["planner"] = "progressive"``.

    Examples
    --------
    >>> s = progressive([[0.5, -0.2], [0.0, 1.0]])
    >>> len(s), s.steps[0].cols, s.steps[2].rows
    (4, (0.5, None), (5.0, None))
    """
    vref = _check_vref(vref)
    limit = real("limit", limit, "V", 0.0, lo_open=True)
    V = check_target(target, limit=limit)
    d = _check_dwell(dwell)
    off = _check_offset(offset)
    nr, nc = V.shape
    steps = []
    for sign, level in ((1, 0.0), (-1, vref)):
        for i in range(nr):
            cols = tuple(level + float(V[i, j]) + sign * off if sign * V[i, j] > ZERO_TOL else None
                         for j in range(nc))
            if skip_empty and all(c is None for c in cols):
                continue
            rows = tuple(level if k == i else None for k in range(nr))
            steps.append(Step(rows=rows, cols=cols, dwell=d, label=f"row {i} {'+' if sign > 0 else '-'}"))
    if not steps:   # an all-zero target with skip_empty: one idle step
        steps.append(Step(rows=(None,) * nr, cols=(None,) * nc, dwell=d, label="idle"))
    return Schedule(steps, shape=(nr, nc), hardware="rig", vref=vref,
                    meta={"planner": "progressive", "dwell": d, "offset": off, "target": V.tolist()})


# ------------------------------------------------------------------ DPA
def _additive(S: np.ndarray, atol: float = 1e-6) -> bool:
    R = S - S[:, :1] - S[:1, :] + S[0, 0]
    return bool(np.all(np.abs(R) <= atol))


def direct_passive(target: Any, hardware: str = "ideal", dwell: Optional[float] = None, *,
                   vref: float = VREF, strict: bool = False, offset: float = 0.0) -> Schedule:
    """Direct passive addressing (DPA, Fig. 2A): all needed lines at once.

    Line potentials solve ``phi_col[j] - phi_row[i] = V[i, j]`` (data line minus
    scan line):

    * if the whole target has that additive form (and, on the rig, the hardware
      can make it) every line is driven and the target is **exact**
      (``meta["exact"] = True``, Demo III);
    * otherwise only the lines that carry a non-zero pixel are driven, the others
      float (as the paper does for Demo II); this is **possible** if the non-zero
      block is additive: the non-zero pixels are then set exactly and the others
      are left to the network (``meta["exact"] = False``, Demos I, II);
    * else DPA cannot make the target (``meta["possible"] = False``, Demo IV):
      a best-effort least-squares schedule is returned (shrunk so that no pixel is driven
      beyond the largest level asked for), or ValueError if ``strict``.

    Parameters
    ----------
    target : (rows, cols) array_like
        Pixel voltages, V, in [-1, 1].
    hardware : {"ideal", "rig"}
        ``"ideal"``: any potential on any line (Fig. 2A). ``"rig"``: scan lines
        only 0 V or ``vref`` (GPIO), data lines 0..vref (DAC), so the driven scan
        lines must share one level and the driven block must have identical rows
        of one sign: far fewer patterns.
    dwell : float, optional
        Hold time, s; default one PS frame (``2 * rows * 3 s``), long enough to
        reach steady state (> 10 pixel time constants).
    vref : float
        DAC / GPIO full scale, V.
    strict : bool
        Raise ValueError when DPA cannot make the target.
    offset : float
        Added to the magnitude of every non-zero pixel before solving, V, in [0, 2]
        (calibrates out a pixel threshold, see ``Crossbar(ion_threshold=...)``).

    Returns
    -------
    Schedule
        One step; ``meta`` has ``exact``, ``possible``, ``floating_rows``,
        ``floating_cols`` and ``reason``.

    Examples
    --------
    >>> s = direct_passive([[1.0, 0.0], [0.0, -1.0]])
    >>> s.meta["possible"], s.meta["exact"], s.steps[0].rows, s.steps[0].cols
    (True, True, (-0.5, 0.5), (0.5, -0.5))
    """
    V0 = check_target(target)
    if hardware not in ("ideal", "rig"):
        raise ValueError(f"hardware must be 'ideal' or 'rig', got {hardware!r}")
    vref = _check_vref(vref)
    off = _check_offset(offset)
    V = np.where(np.abs(V0) > ZERO_TOL, V0 + off * np.sign(V0), 0.0)
    nr, nc = V.shape
    d = _check_dwell(2 * nr * PS_DWELL if dwell is None else dwell)
    nz = np.abs(V) > ZERO_TOL

    def potentials(rows_on: np.ndarray, cols_on: np.ndarray) -> Optional[tuple[np.ndarray, np.ndarray]]:
        S = V[np.ix_(rows_on, cols_on)]
        if S.size == 0 or not _additive(S):
            return None
        r = S[0, 0] - S[:, 0]          # phi_row relative to the first driven row
        c = S[0, :] + 0.0              # so that c_j - r_i = S_ij
        if hardware == "ideal":
            off = -(max(r.max(), c.max()) + min(r.min(), c.min())) / 2
            return r + off, c + off
        if np.ptp(r) > 1e-9:           # GPIO scan lines must share one level
            return None
        if S.min() >= -1e-12:
            return np.zeros_like(r), c - r[0]
        if S.max() <= 1e-12:
            return np.full_like(r, vref), vref + c - r[0]
        return None

    all_r, all_c = np.arange(nr), np.arange(nc)
    req_r, req_c = all_r[nz.any(axis=1)], all_c[nz.any(axis=0)]
    exact, possible, reason = False, False, ""
    sol = potentials(all_r, all_c)
    if sol is not None:
        rows_on, cols_on, exact, possible = all_r, all_c, True, True
        reason = "additive target: every line driven, no floating line"
    elif req_r.size == 0:
        rows_on, cols_on, possible = req_r, req_c, True
        reason = "all-zero target: every line floating"
        sol = (np.zeros(0), np.zeros(0))
    else:
        sol = potentials(req_r, req_c)
        if sol is not None:
            rows_on, cols_on, possible = req_r, req_c, True
            reason = "non-zero pixels exact; lines with only zero pixels floating"
        else:
            reason = ("the non-zero block is not of the form phi_col - phi_row"
                      + (" with one GPIO level" if hardware == "rig" else ""))
            if strict:
                raise ValueError(f"direct_passive: target not reachable by DPA on '{hardware}' hardware: {reason}")
            # best effort: least-squares additive fit on every line
            rows_on, cols_on = all_r, all_c
            c = V.mean(axis=0)
            r = -(V - c[None, :]).mean(axis=1)
            # the fit's pixel voltages c_j - r_i can reach about twice the largest target (e.g. one row and
            # one column at +1 V, the rest at -1 V: 2.5 V at 8 x 8): shrink it so that no pixel is driven
            # beyond the largest level asked for (the actuator window plus the overdrive)
            fit_max = float(np.max(np.abs(c[None, :] - r[:, None])))
            v_max = float(np.max(np.abs(V)))
            if fit_max > v_max:
                r, c = r * (v_max / fit_max), c * (v_max / fit_max)
            if hardware == "ideal":
                sol = (r, c)
            else:
                sol = (np.zeros(nr), np.clip(np.maximum(V, 0).mean(axis=0), 0.0, vref))
    rows: list[Level] = [None] * nr
    cols: list[Level] = [None] * nc
    for k, i in enumerate(rows_on):
        rows[int(i)] = float(sol[0][k])
    for k, j in enumerate(cols_on):
        cols[int(j)] = float(sol[1][k])
    meta = {"planner": "direct_passive", "hardware": hardware, "exact": exact, "possible": possible,
            "reason": reason, "target": V0.tolist(), "offset": off,
            "floating_rows": [i for i in range(nr) if rows[i] is None],
            "floating_cols": [j for j in range(nc) if cols[j] is None]}
    step = Step(rows=tuple(rows), cols=tuple(cols), dwell=d, label="DPA")
    return Schedule([step], shape=(nr, nc), hardware=hardware, vref=vref, meta=meta)


# ------------------------------------------------------------------ adaptive
def _residual_curve(params: Any, area: float, tmax: float, n: int = 400) -> tuple[np.ndarray, np.ndarray]:
    """Fraction of a voltage change still missing in the pixel's *charge* after driving for t.

    The relaxed voltage after floating is ``(C_1 V_1 + C_2 V_2) / (C_1 + C_2)``;
    the curve is for a pixel at rest (V_1 = V_2) driven at a new level (leakage neglected).
    """
    from scipy.linalg import expm

    pc = params.circuit(area)
    A, _ = pc.state_matrices(True)
    t = np.linspace(0.0, tmax, n)
    E1 = expm(A * (t[1] - t[0]))
    x = np.array([1.0, 1.0])
    out = np.empty(n)
    for k in range(n):
        out[k] = (pc.C_1 * x[0] + pc.C_2 * x[1]) / (pc.C_1 + pc.C_2)
        x = E1 @ x
    return t, out


_CROSSBARS: dict = {}


def _default_crossbar(nr: int, nc: int) -> Any:
    """A cached default :class:`parmslab.circuit.Crossbar` of the given shape (LUs kept between calls)."""
    key = (nr, nc)
    if key not in _CROSSBARS:
        from .circuit import Crossbar
        from .geometry import ArrayGeometry

        if len(_CROSSBARS) > 8:
            _CROSSBARS.clear()
        _CROSSBARS[key] = Crossbar(ArrayGeometry(rows=nr, cols=nc, pin=min(2.0, 9.0 * min(nr, nc))))
    return _CROSSBARS[key]


def adaptive(target: Any, previous: Any = None, *, crossbar: Any = "default", refine: int = 2,
             dwell_max: float = PS_DWELL, dwell_min: float = 0.2, change_tol: float = 0.02,
             v_limit: float = 1.25, params: Any = None, area: float = 56.25, vref: float = VREF,
             offset: Optional[float] = None, disturb_tol: float = 0.05, goal: float = 0.8) -> Schedule:
    """Adaptive progressive scan: only what changed, each dwell from the predicted charge.

    Beyond the paper. Compared with :func:`progressive`:

    * a pixel is connected only if its target differs from ``previous`` (the
      present pixel voltages, e.g. the last frame's ``Trace``) by more than
      ``change_tol``; scan lines and rounds with nothing to do are skipped;
    * the level offset (the overdrive of the crossbar's redox gates) follows the
      **direction of the change**, ``level = target + sign(target - previous) * offset``
      (a pixel held by its gates moves only when driven past its present voltage:
      lowering a positive pixel needs a drive below its target), and the round is the
      sign of that level (positive: scan line 0 V, data line at the level; negative:
      scan line ``vref``, data line ``vref`` + level);
    * the charge a pixel takes is predicted with the single-pixel circuit
      ``params.circuit(area)`` (fast and reservoir capacitances, from rest): the
      missing fraction ``m(d)`` of a change after a dwell ``d``. Each step's
      dwell is the shortest at which the worst pixel of the step misses no more
      charge, in volts, than fixed PS leaves for a full-scale (1 V) change:
      ``max |T - P| * m(d) <= m(dwell_max)``, clipped to [dwell_min, dwell_max];
    * with a ``crossbar``, the levels are then refined ``refine`` times on the
      network itself (``u <- u + (T - achieved)`` on the connected pixels,
      clipped to ``[-v_limit, v_limit]``, the drive to its round's side of 0 V), which corrects the
      electrode drop, the sneak paths and the incomplete charge; held pixels that the
      network moved by more than ``disturb_tol`` are connected (at their target) from
      the next try on, and a step whose pixels are still off by more than that gets
      twice its dwell (up to ``dwell_max``). The yardstick is fixed PS
      (:func:`progressive` at ``dwell_max``, the same overdrive) of the same target from
      the same state, simulated once: the tries stop at the first whose mean error is at
      most ``goal`` times PS's, which is returned (else the most accurate of the tries and
      that PS frame itself, so a frame is never less accurate than fixed PS from the same
      state);
      ``meta["error"]`` / ``meta["ps_error"]`` (% of 1 V) say how it went.

    Parameters
    ----------
    target : (rows, cols) array_like
        Pixel voltages, V, in [-1, 1].
    previous : Trace, (rows, cols) array_like or None
        Present state: a Trace (its ``final`` and, for the refinement, its
        ``state``), pixel voltages (V), or None (discharged).
    crossbar : parmslab.circuit.Crossbar, "default" or None
        Network for the level refinement: "default" builds
        ``Crossbar(ArrayGeometry(rows, cols))`` (the paper's pixel and gap), None
        skips the refinement (single-pixel prediction only).
    refine : int
        Refinement iterations (>= 0; only with ``crossbar``).
    dwell_max, dwell_min : float
        Dwell bounds, s.
    change_tol : float
        Changes at or below this are skipped, V.
    v_limit : float
        Largest |level| applied to a pixel by the refinement, V, in [1, 5].
    params : ActuatorParams, optional
        Actuator used for the charge prediction (default library values).
    area : float
        Pixel overlap area, mm^2 (default 7.5 x 7.5 mm).
    vref : float
        DAC / GPIO full scale, V.
    offset : float, optional
        Overdrive in the direction of each change, V, in [0, 2] (see :func:`progressive`);
        default the crossbar's calibrated ``level_offset(dwell_max)``, 0 without a crossbar.
    disturb_tol : float
        A held pixel the refinement finds moved by more than this (V) is connected too (>= 0).
    goal : float
        The refinement stops at a mean error of at most ``goal`` times fixed PS's, in (0, 1].

    Returns
    -------
    Schedule
        ``meta["planner"] = "adaptive"``; a single idle step if nothing changed.

    Examples
    --------
    >>> s = adaptive([[0.5, 0.0], [0.0, 0.0]], crossbar=None)
    >>> len(s), s.steps[0].cols, s.steps[0].dwell < 3.0
    (1, (0.5, None), True)
    """
    from .actuator import ActuatorParams

    V = check_target(target)
    nr, nc = V.shape
    vref = _check_vref(vref)
    area = real("area", area, "mm^2", 0.0, lo_open=True)
    v0 = None
    if previous is None:
        P = np.zeros_like(V)
    else:
        prev = getattr(previous, "final", previous)
        P = check_target(prev, limit=vref, name="previous", shape=V.shape)
        v0 = getattr(previous, "state", P)
    dmax = _check_dwell(dwell_max, "dwell_max")
    dmin = _check_dwell(dwell_min, "dwell_min")
    if dmin > dmax:
        raise ValueError(f"dwell_min must be <= dwell_max = {dmax} s, got {dwell_min!r}")
    change_tol = real("change_tol", change_tol, "V", 0.0)
    v_limit = real("v_limit", v_limit, "V", 1.0, float(vref))
    if isinstance(refine, bool) or not isinstance(refine, (int, np.integer)) or refine < 0:
        raise ValueError(f"refine must be an integer >= 0, got {refine!r}")
    if isinstance(goal, bool) or not isinstance(goal, (int, float)) or not 0.0 < goal <= 1.0:
        raise ValueError(f"goal must be in (0, 1], got {goal!r}")
    if isinstance(disturb_tol, bool) or not isinstance(disturb_tol, (int, float)) or not (
            math.isfinite(disturb_tol) and disturb_tol >= 0):
        raise ValueError(f"disturb_tol must be a finite voltage >= 0 V, got {disturb_tol!r}")
    params = ActuatorParams() if params is None else params
    if not isinstance(params, ActuatorParams):
        raise TypeError(f"params must be an ActuatorParams, got {type(params).__name__}")
    if isinstance(crossbar, str):
        if crossbar != "default":
            raise ValueError(f"crossbar must be a Crossbar, 'default' or None, got {crossbar!r}")
        crossbar = _default_crossbar(nr, nc)
    elif crossbar is not None:
        if not (callable(getattr(crossbar, "simulate", None)) and hasattr(crossbar, "geometry")):
            raise TypeError(f"crossbar must be a Crossbar, 'default' or None, got {type(crossbar).__name__}")
        if tuple(crossbar.geometry.shape) != (nr, nc):
            raise ValueError(f"crossbar has shape {tuple(crossbar.geometry.shape)}; the target is {nr} x {nc}")
    if offset is None:
        offset = crossbar.level_offset(dmax) if hasattr(crossbar, "level_offset") else 0.0
    off = _check_offset(offset)
    t_grid, miss = _residual_curve(params, float(area), dmax)
    eps = float(miss[-1])
    delta = V - P
    upd = np.abs(delta) > change_tol
    # the overdrive follows the direction of the change (a pixel held by its gates moves only when driven
    # past its present voltage), the round the sign of the drive (data line minus scan line)
    dirn = np.where(delta >= 0, 1.0, -1.0)
    lim_u = np.full(V.shape, float(v_limit))

    def drive_of(U: np.ndarray) -> np.ndarray:
        return U + dirn * off

    D0 = drive_of(V)
    # a level of 0 V (a pixel discharged without overdrive) keeps the round of the sign it comes from
    sign = np.where(D0 > ZERO_TOL, 1, np.where(D0 < -ZERO_TOL, -1, np.where(P < 0, -1, 1)))
    groups: dict = {}            # (round sign, row) -> [cols], dwell

    def add(i: int, j: int, need: float) -> None:
        s = int(sign[i, j])
        ok = np.nonzero(need * miss <= eps + 1e-12)[0]
        d = min(dmax, max(dmin, float(t_grid[ok[0]]) if ok.size else dmax))
        js, d0 = groups.get((s, i), ([], 0.0))
        if j not in js:
            js = sorted(js + [j])
        groups[(s, i)] = (js, max(d0, d))

    for i, j in zip(*np.nonzero(upd)):
        add(int(i), int(j), abs(float(delta[i, j])))
    U = V.copy()       # levels aimed at (V, relative to the scan line), before the overdrive

    def build(U: np.ndarray) -> Schedule:
        steps = []
        D = drive_of(U)
        for (s, i) in sorted(groups, key=lambda k: (-k[0], k[1])):
            js, d = groups[(s, i)]
            level = 0.0 if s > 0 else vref
            dr = np.clip(D[i], 0.0, vref) if s > 0 else np.clip(D[i], -vref, 0.0)
            cols = tuple(level + float(dr[j]) if j in js else None for j in range(nc))
            rows = tuple(level if k == i else None for k in range(nr))
            steps.append(Step(rows=rows, cols=cols, dwell=d, label=f"row {i} {'+' if s > 0 else '-'}"))
        if not steps:
            steps.append(Step(rows=(None,) * nr, cols=(None,) * nc, dwell=dmin, label="idle"))
        return Schedule(steps, shape=(nr, nc), hardware="rig", vref=vref,
                        meta={"planner": "adaptive", "target": V.tolist(), "updated": int(upd.sum()),
                              "offset": off})

    sch = build(U)
    if crossbar is not None and groups:
        conn = upd.copy()
        # the yardstick: fixed PS of the same target from the same state (same overdrive)
        ps = progressive(V, dmax, offset=off, vref=vref)
        e_ps = float(np.mean(np.abs(crossbar.simulate(ps, v0=v0, record="steps").final - V)))
        ps.meta["planner"] = "adaptive (fixed PS)"
        tries = []
        for it in range(refine + 1):
            ach = crossbar.simulate(sch, v0=v0, record="steps").final
            e = float(np.mean(np.abs(ach - V)))
            tries.append((e, sch.duration, sch))
            if e <= goal * e_ps or it == refine:
                break
            # the connected pixels: level corrected by what the network did; the held ones that the
            # network disturbed by more than disturb_tol: connected from the next try on
            U = np.where(conn, np.clip(U + (V - ach), -lim_u, lim_u), U)
            # a step whose pixels are still off by more than disturb_tol: twice the dwell (up to dwell_max)
            for key, (js, d) in list(groups.items()):
                if np.max(np.abs(ach[key[1], js] - V[key[1], js])) > max(change_tol, disturb_tol):
                    groups[key] = (js, min(dmax, 2.0 * d))
            dist = ~conn & (np.abs(ach - V) > max(change_tol, disturb_tol))
            for i, j in zip(*np.nonzero(dist)):
                dirn[i, j] = 1.0 if V[i, j] >= ach[i, j] else -1.0
                dd = V[i, j] + dirn[i, j] * off
                sign[i, j] = 1 if dd > ZERO_TOL else (-1 if dd < -ZERO_TOL else (-1 if ach[i, j] < 0 else 1))
                add(int(i), int(j), abs(float(V[i, j] - ach[i, j])))
            conn |= dist
            sch = build(U)
        ok = [t for t in tries if t[0] <= goal * e_ps]
        chosen = min(ok, key=lambda t: t[1]) if ok else min(tries + [(e_ps, ps.duration, ps)], key=lambda t: t[0])
        sch = chosen[2]
        sch.meta.update(error=100.0 * chosen[0], ps_error=100.0 * e_ps, tries=len(tries))
    return sch


# ------------------------------------------------------------------ compensation
@dataclass
class Compensation:
    """Result of :func:`compensate`.

    Attributes
    ----------
    inputs : (rows, cols) array, V
        Corrected pixel inputs given to the planner.
    schedule : Schedule
        The schedule of the corrected inputs.
    achieved : (rows, cols) array, V
        Pixel voltages the crossbar reaches with them.
    error : float
        Average error, % of full scale (1 V).
    uncompensated_error : float
        Same without compensation, %.
    unreachable : (rows, cols) bool array
        Pixels still off by more than ``tol`` (at the input limit, or where the iteration did not get there).
    iterations : int
    report : str
        One line per unreachable pixel, or "all pixels within tolerance".
    """

    inputs: np.ndarray
    schedule: Schedule
    achieved: np.ndarray
    error: float
    uncompensated_error: float
    unreachable: np.ndarray
    iterations: int
    report: str


def compensate(target: Any, crossbar: Any, *, dwell: float = PS_DWELL, method: str = "network",
               v_limit: float = 1.25, iterations: int = 6, tol: float = 0.01, v0: Any = None) -> Compensation:
    """Progressive-scan inputs corrected for the electrode drop (and crosstalk) of the network.

    ``method="network"``: fixed-point iteration on the network itself,
    ``u <- clip(u + (target - achieved(u)))`` with ``achieved`` from
    ``crossbar.simulate(progressive(u, dwell, offset), v0).final`` (``offset`` the
    crossbar's calibrated :meth:`~parmslab.circuit.Crossbar.level_offset`); it corrects the IR
    drop, the incomplete charging in one dwell and the sneak-path crosstalk.
    ``method="ir_map"``: the paper's static correction, ``u = target / f`` with
    ``f`` the Fig. S7 fraction of each pixel (:func:`parmslab.circuit.ir_drop_map`).
    Inputs are clipped to ``[-v_limit, v_limit]`` (the rig's DAC range allows more;
    the limit protects the electrolyte: an assumption, the paper overdrove by
    1 / 0.796 = 1.26x).

    Parameters
    ----------
    target : (rows, cols) array_like
        Wanted pixel voltages, V, in [-1, 1].
    crossbar : parmslab.circuit.Crossbar
        The network.
    dwell : float
        PS dwell, s.
    method : {"network", "ir_map"}
    v_limit : float
        Largest |input|, V, in [1, 5].
    iterations : int
        Maximum fixed-point iterations (network method), >= 1.
    tol : float
        Stop when every pixel is within tol, V; also the unreachable threshold.
    v0 : optional
        Initial crossbar state (see :meth:`Crossbar.simulate`).

    Returns
    -------
    Compensation
    """
    if not (callable(getattr(crossbar, "simulate", None)) and hasattr(crossbar, "geometry")):
        raise TypeError(f"crossbar must be a parmslab.circuit.Crossbar (simulate, geometry), got "
                        f"{type(crossbar).__name__}")
    V = check_target(target, shape=tuple(crossbar.geometry.shape))
    if method not in ("network", "ir_map"):
        raise ValueError(f"method must be 'network' or 'ir_map', got {method!r}")
    v_limit = real("v_limit", v_limit, "V", 1.0, float(VREF))
    if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) or iterations < 1:
        raise ValueError(f"iterations must be an integer >= 1, got {iterations!r}")
    dwell = _check_dwell(dwell)
    tol = real("tol", tol, "V", 0.0)

    off = float(crossbar.level_offset(dwell)) if hasattr(crossbar, "level_offset") else 0.0
    # the scan adds the level offset to every drive: an input above VREF - offset would leave the DAC
    # range, so inputs are clipped there as well (the pixel is then reported as unreachable)
    v_limit = min(v_limit, float(VREF) - off)

    def run(u: np.ndarray) -> np.ndarray:
        return crossbar.simulate(progressive(u, dwell, limit=v_limit, offset=off), v0=v0, record="steps").final

    base = run(V)
    if method == "ir_map":
        from .circuit import ir_drop_map

        u = np.clip(V / ir_drop_map(crossbar).fraction, -v_limit, v_limit)
        ach = run(u)
        it = 1
    else:
        u, ach, it = V.copy(), base, 0
        best = (np.abs(ach - V).mean(), u, ach)
        for it in range(1, iterations + 1):
            u = np.clip(u + (V - ach), -v_limit, v_limit)
            ach = run(u)
            e = np.abs(ach - V).mean()
            if e < best[0]:
                best = (e, u.copy(), ach)
            if np.max(np.abs(ach - V)) <= tol:
                break
        _, u, ach = best
    err = np.abs(ach - V)
    unreach = err > tol
    at_lim = np.abs(u) >= v_limit - 1e-9
    lines = [f"pixel ({i}, {j}): target {V[i, j]:+.3f} V, reached {ach[i, j]:+.3f} V "
             + (f"at the input limit {u[i, j]:+.3f} V" if at_lim[i, j] else
                f"with input {u[i, j]:+.3f} V (the iteration did not bring it within {tol} V)")
             for i, j in zip(*np.nonzero(unreach))]
    return Compensation(inputs=u, schedule=progressive(u, dwell, limit=v_limit, offset=off), achieved=ach,
                        error=voltage_error(ach, V), uncompensated_error=voltage_error(base, V),
                        unreachable=unreach, iterations=it,
                        report="\n".join(lines) if lines else "all pixels within tolerance")


# ------------------------------------------------------------------ demos
def demo_patterns(shape: tuple[int, int] = (6, 6)) -> dict[str, np.ndarray]:
    """The four demonstration distributions of Fig. 2E / Table 1, for any array size.

    * ``"I"``: one pixel at +1 V (row ``rows // 2 - 1``, column ``cols // 2``), all others 0;
    * ``"II"``: two pixels of opposite polarity, (0, 0) = +1 V and (1, 1) = -1 V;
    * ``"III"``: column stripes 0.2 .. 1.0 V, identical rows: DPA reaches it with
      no floating line (even on the rig: every scan line at 0 V);
    * ``"IV"``: a saddle ``x_j * y_i`` (x, y from -1 to 1): every pixel non-zero
      and not of the form ``phi_col - phi_row``, so DPA cannot make it.

    The paper does not print its patterns; these follow its descriptions.
    """
    nr, nc = (int(shape[0]), int(shape[1]))
    if nr < 2 or nc < 2:
        raise ValueError(f"shape must be at least (2, 2), got {shape!r}")
    I_ = np.zeros((nr, nc))
    I_[max(nr // 2 - 1, 0), nc // 2] = 1.0
    II = np.zeros((nr, nc))
    II[0, 0], II[1, 1] = 1.0, -1.0
    III = np.tile(np.linspace(0.2, 1.0, nc), (nr, 1))
    x = np.linspace(-1, 1, nc) if nc % 2 == 0 else np.linspace(-1, 1, nc + 1)[np.r_[0:nc // 2, nc // 2 + 1:nc + 1]]
    y = np.linspace(-1, 1, nr) if nr % 2 == 0 else np.linspace(-1, 1, nr + 1)[np.r_[0:nr // 2, nr // 2 + 1:nr + 1]]
    IV = np.outer(y, x)
    return {"I": I_, "II": II, "III": III, "IV": IV}


def demo_sequence(name: str = "wave", shape: tuple[int, int] = (6, 6), frames: int = 6) -> np.ndarray:
    """Demo target sequences (frames, rows, cols), V, for dynamic morphing.

    ``"wave"``: a cosine bump travelling across the columns; ``"grow"``: the
    saddle of Demo IV growing from 0.2 to 1 of its amplitude, then one letter-like
    ``"L"`` frame.
    """
    nr, nc = (int(shape[0]), int(shape[1]))
    if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 1:
        raise ValueError(f"frames must be an integer >= 1, got {frames!r}")
    if name == "wave":
        out = []
        jj, ii = np.meshgrid(np.arange(nc), np.arange(nr))
        for k in range(frames):
            c = k * (nc - 1) / max(frames - 1, 1)
            out.append(np.round(0.8 * np.exp(-((jj - c) ** 2) / 2.0) * np.cos(np.pi * (ii - (nr - 1) / 2) / nr), 3))
        return np.array(out)
    if name == "grow":
        IV = demo_patterns((nr, nc))["IV"]
        out = [np.round(a * IV, 3) for a in np.linspace(0.2, 1.0, max(frames - 1, 1))]
        L = np.full((nr, nc), -0.3)
        L[:, 0] = 0.8
        L[-1, :] = 0.8
        out.append(L)
        return np.array(out[:frames])
    raise ValueError(f"name must be 'wave' or 'grow', got {name!r}")


__all__ = ["Step", "Schedule", "pixel_voltages", "VREF", "DAC_BITS", "ZERO_TOL", "PS_DWELL",
           "check_target", "voltage_error", "progressive", "direct_passive", "adaptive", "compensate",
           "Compensation", "demo_patterns", "demo_sequence"]
