"""One ionic actuator: equivalent circuit, swelling, strip shape, and fits.

Equivalent circuit (per unit electrode area, scaled by the overlap area)::

    terminal --[ R_s ]--+-------------+-------------+
                        |             |             |
                      [C_1]        [R_2]          [R_p]
                        |             |             |
                        |           [C_2]           |
    terminal -----------+-------------+-------------+

* ``R_s`` ionic series resistance (separator electrolyte and PPy),
* ``C_1`` the fast double-layer / PPy capacitance,
* ``R_2 - C_2`` a slow reservoir (ions diffusing deeper into the PPy),
* ``R_p`` leakage (self-discharge through faradaic side reactions).

Swelling follows the charge of the fast layer: the *effective actuation voltage*
``u = (1 - rho) * V_1 + s`` where ``V_1`` is the voltage on ``C_1`` and ``s`` is a
slowly set residual (ions trapped in the PPy, which gives the paper's residual
deformation after grounding): ``s`` approaches ``rho * V_1`` with time constant
``tau_set`` while ``|rho V_1|`` exceeds it, and relaxes to zero with ``tau_recover``
otherwise. At steady state ``u`` equals the applied voltage. The strain in the
PPy layers is ``beta * u`` (the thermal analogy), the natural curvature follows
from :mod:`parmslab.laminate` and a strip of uniform curvature is a circular arc.

Observations from the paper that the defaults reproduce (tests check each):

* at a fixed voltage the current falls 85.3 % in 3 s (so the progressive-scan
  dwell is 3 s, Fig. S5);
* floating after charging, the deformation relaxes by about 4 % of its maximum
  in 3 minutes (Fig. 1F);
* grounded, it discharges in tens of seconds and about 2.4 mm of residual tip
  displacement remains (Fig. 1F, our 20 mm strip);
* intermittent charging at 0.8 V steps the deformation up and holds it between
  pulses with a small spring-back (Fig. 1E).

The paper gives no circuit values (Section S3 is not available): areal values are
our stated assumptions (PPy films: tens of mF/cm^2), fitted so that the time
constants above come out; all of them are recovered from measurements by
:func:`fit_actuator`.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import expm
from scipy.optimize import least_squares

from .laminate import DEFAULT_BETA, Laminate

Array = NDArray[np.float64]

#: Voltage window of the actuator (the paper drives -1..1 V), V.
V_MIN, V_MAX = -1.0, 1.0

DATA_DIR = Path(__file__).resolve().parent.parent / "data"


# --------------------------------------------------------------------- params
@dataclass(frozen=True)
class PixelCircuit:
    """Lumped elements of one actuator of a given area (ohm, farad).

    Examples
    --------
    >>> pc = ActuatorParams().circuit(56.25)          # one 7.5 x 7.5 mm pixel
    >>> round(pc.tau_charge, 2), round(pc.R_s, 1)
    (1.31, 58.4)
    """

    R_s: float
    C_1: float
    R_2: float
    C_2: float
    R_p: float

    @property
    def tau_charge(self) -> float:
        """R_s * C_1, s."""
        return self.R_s * self.C_1

    @property
    def tau_leak(self) -> float:
        """R_p * (C_1 + C_2), s."""
        return self.R_p * (self.C_1 + self.C_2)

    def state_matrices(self, driven: bool) -> tuple[Array, Array]:
        """``dx/dt = A x + b * V_applied`` for ``x = (V_1, V_2)``."""
        g_s = 1.0 / self.R_s if driven else 0.0
        g2, gp = 1.0 / self.R_2, 1.0 / self.R_p
        A = np.array([[-(g_s + g2 + gp) / self.C_1, g2 / self.C_1],
                      [g2 / self.C_2, -g2 / self.C_2]])
        b = np.array([g_s / self.C_1, 0.0])
        return A, b


@dataclass(frozen=True)
class ActuatorParams:
    """Areal parameters of the ionic actuator and its swelling.

    Parameters
    ----------
    c_1 : float
        Fast capacitance per electrode-overlap area, F/mm^2.
    c_2 : float
        Slow-reservoir capacitance per area, F/mm^2.
    r_s : float
        Series (ionic) resistance times area, ohm*mm^2.
    r_2 : float
        Reservoir access resistance times area, ohm*mm^2.
    r_p : float
        Leakage resistance times area, ohm*mm^2.
    rho : float
        Fraction of the swelling that sets as a slowly recovering residual, [0, 1).
    tau_set, tau_recover : float
        Time constants of setting and recovering the residual, s.
    beta : float
        Electrical expansion coefficient, 1/V.

    Examples
    --------
    >>> p = ActuatorParams()
    >>> p.circuit(125.0).R_s < p.circuit(56.25).R_s      # larger area, lower R
    True
    """

    c_1: float = 4.0e-4
    c_2: float = 1.2e-4
    r_s: float = 3284.4
    r_2: float = 33333.0
    r_p: float = 3.883e6
    rho: float = 0.0907
    tau_set: float = 10.0
    tau_recover: float = 1800.0
    beta: float = DEFAULT_BETA

    def __post_init__(self) -> None:
        for f in ("c_1", "c_2", "r_s", "r_2", "r_p", "tau_set", "tau_recover", "beta"):
            v = getattr(self, f)
            if not isinstance(v, (int, float, np.floating)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"ActuatorParams.{f} must be finite and > 0, got {v!r}")
        if not (0.0 <= self.rho < 1.0):
            raise ValueError(f"ActuatorParams.rho must be in [0, 1), got {self.rho!r}")

    def circuit(self, area: float) -> PixelCircuit:
        """Lumped elements for an electrode overlap of ``area`` mm^2."""
        if not math.isfinite(area) or area <= 0:
            raise ValueError(f"area must be finite and > 0 mm^2, got {area!r}")
        return PixelCircuit(R_s=self.r_s / area, C_1=self.c_1 * area, R_2=self.r_2 / area,
                            C_2=self.c_2 * area, R_p=self.r_p / area)

    def as_vector(self) -> Array:
        return np.array([getattr(self, f) for f in _FIT_FIELDS])


_FIT_FIELDS = ("c_1", "c_2", "r_s", "r_2", "r_p", "rho", "tau_set", "tau_recover")


# ----------------------------------------------------------------- protocols
@dataclass(frozen=True)
class Segment:
    """A protocol segment: ``mode`` "drive" (at ``voltage`` V), "float" or "ground", for ``duration`` s."""

    mode: str
    duration: float
    voltage: float = 0.0

    def __post_init__(self) -> None:
        if self.mode not in ("drive", "float", "ground"):
            raise ValueError(f"Segment.mode must be 'drive', 'float' or 'ground', got {self.mode!r}")
        if not math.isfinite(self.duration) or self.duration <= 0:
            raise ValueError(f"Segment.duration must be finite and > 0 s, got {self.duration!r}")
        if not math.isfinite(self.voltage) or not (V_MIN <= self.voltage <= V_MAX):
            raise ValueError(f"Segment.voltage must be in [{V_MIN}, {V_MAX}] V, got {self.voltage!r}")


def drive(v: float, t: float) -> Segment:
    return Segment("drive", t, v)


def float_(t: float) -> Segment:
    return Segment("float", t)


def ground(t: float) -> Segment:
    return Segment("ground", t)


@dataclass
class ActuatorResponse:
    """Time series of one actuator under a protocol.

    Attributes
    ----------
    t : s; current : A (into the positive terminal, 0 while floating);
    v1, v2 : V on the fast and slow capacitances; u : effective actuation voltage, V;
    curvature : 1/mm (of the strip if one was given); tip_displacement, trajectory : mm.
    """

    t: Array
    current: Array
    v1: Array
    v2: Array
    u: Array
    curvature: Array | None = None
    tip_displacement: Array | None = None
    trajectory: Array | None = None
    mode: list[str] = field(default_factory=list)


def simulate(params: ActuatorParams, protocol: Sequence[Segment], area: float,
             dt: float = 0.01, state: tuple[float, float, float] = (0.0, 0.0, 0.0),
             strip: "Strip | None" = None) -> ActuatorResponse:
    """Simulate one actuator through a protocol (exact for the circuit, per step of ``dt``).

    Parameters
    ----------
    params : ActuatorParams
    protocol : sequence of Segment
    area : float
        Electrode overlap area, mm^2.
    dt : float
        Output and integration step, s.
    state : (V_1, V_2, s)
        Initial state, V.
    strip : Strip, optional
        If given, the strip's curvature, tip displacement and trajectory length are added.
    """
    if not protocol:
        raise ValueError("protocol must contain at least one Segment")
    if not (0 < dt <= 1.0):
        raise ValueError(f"dt must be in (0, 1] s, got {dt!r}")
    pc = params.circuit(area)
    cache: dict[bool, tuple[Array, Array]] = {}

    def disc(driven: bool) -> tuple[Array, Array]:
        if driven not in cache:
            A, b = pc.state_matrices(driven)
            M = np.zeros((3, 3))
            M[:2, :2] = A * dt
            M[:2, 2] = b * dt
            E = expm(M)
            cache[driven] = (E[:2, :2], E[:2, 2])
        return cache[driven]

    v1, v2, s = state
    ts, cur, V1, V2, U, modes = [0.0], [0.0], [v1], [v2], [(1 - params.rho) * v1 + s], ["start"]
    t = 0.0
    a_set = 1 - math.exp(-dt / params.tau_set)
    a_rec = 1 - math.exp(-dt / params.tau_recover)
    for seg in protocol:
        driven = seg.mode != "float"
        vin = seg.voltage if seg.mode == "drive" else 0.0
        Phi, gam = disc(driven)
        n = max(1, int(round(seg.duration / dt)))
        for _ in range(n):
            x = Phi @ np.array([v1, v2]) + gam * vin
            v1, v2 = float(x[0]), float(x[1])
            target = params.rho * v1
            if target * s >= 0 and abs(target) > abs(s):
                s += (target - s) * a_set
            else:
                s -= s * a_rec
            t += dt
            ts.append(t)
            cur.append((vin - v1) / pc.R_s if driven else 0.0)
            V1.append(v1)
            V2.append(v2)
            U.append((1 - params.rho) * v1 + s)
            modes.append(seg.mode)
    # the current at t=0+ of the first driven segment is the instantaneous value
    cur[0] = (protocol[0].voltage - state[0]) / pc.R_s if protocol[0].mode == "drive" else 0.0
    res = ActuatorResponse(t=np.array(ts), current=np.array(cur), v1=np.array(V1), v2=np.array(V2),
                           u=np.array(U), mode=modes)
    if strip is not None:
        k = strip.curvature(res.u, params.beta)
        res.curvature = k
        res.tip_displacement = strip.tip_displacement(k)
        res.trajectory = strip.trajectory_length(k)
    return res


# ---------------------------------------------------------------------- strip
@dataclass(frozen=True)
class Strip:
    """A strip actuator clamped at one end, bending as a circular arc.

    Parameters
    ----------
    length : float
        Free length, mm.
    width : float
        Width, mm.
    clamp : float
        Clamped length that also carries electrodes (counts for the area), mm.
    laminate : Laminate
    mode : str
        Curvature mode of :meth:`Laminate.curvature_per_volt`; a wide thin strip
        (width^2 * curvature / thickness >> 1, Searle's parameter) bends cylindrically.

    Examples
    --------
    >>> s = Strip()
    >>> x, z = s.tip(np.pi / s.length)       # half a circle
    >>> round(float(x), 6), round(float(z), 3)
    (0.0, 12.732)
    """

    length: float = 20.0
    width: float = 5.0
    clamp: float = 5.0
    laminate: Laminate = Laminate()
    mode: str = "cylindrical"

    def __post_init__(self) -> None:
        for f in ("length", "width"):
            v = getattr(self, f)
            if not math.isfinite(v) or v <= 0:
                raise ValueError(f"Strip.{f} must be finite and > 0 mm, got {v!r}")
        if not math.isfinite(self.clamp) or self.clamp < 0:
            raise ValueError(f"Strip.clamp must be finite and >= 0 mm, got {self.clamp!r}")

    @property
    def area(self) -> float:
        """Electrode area, mm^2."""
        return (self.length + self.clamp) * self.width

    def curvature(self, u, beta: float = DEFAULT_BETA) -> Array:
        """Curvature (1/mm) for effective voltage(s) ``u`` (V)."""
        return np.asarray(u, dtype=float) * self.laminate.curvature_per_volt(beta, self.mode)

    def tip(self, kappa) -> tuple[Array, Array]:
        """Tip position (x along the strip, z up) of a circular arc of curvature ``kappa`` (1/mm)."""
        k = np.asarray(kappa, dtype=float)
        L = self.length
        kl = k * L
        small = np.abs(kl) < 1e-6
        ks = np.where(small, 1.0, k)
        x = np.where(small, L - k**2 * L**3 / 6, np.sin(kl) / ks)
        z = np.where(small, k * L**2 / 2, (1 - np.cos(kl)) / ks)
        return x, z

    def tip_displacement(self, kappa) -> Array:
        """Straight-line distance of the tip from its flat position, mm."""
        x, z = self.tip(kappa)
        return np.hypot(x - self.length, z)

    def trajectory_length(self, kappa) -> Array:
        """The paper's *trajectory length of motion*: the path length the tip travels
        while the curvature grows from 0 to ``kappa`` (mm); monotone where the
        tip displacement is not (a strip curling past a half circle)."""
        k = np.asarray(kappa, dtype=float)
        flat = np.abs(k).ravel()
        kmax = float(flat.max()) if flat.size else 0.0
        if kmax == 0:
            return np.zeros_like(k)
        grid = np.linspace(0.0, kmax, 4001)
        x, z = self.tip(grid)
        seg = np.hypot(np.diff(x), np.diff(z))
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        return np.interp(np.abs(k), grid, cum)


# --------------------------------------------------------------- data files
@dataclass
class StripSweep:
    """Steady-state voltage sweep of a strip: voltage (V), tip displacement and trajectory length (mm)."""

    voltage: Array
    tip_displacement: Array
    trajectory_length: Array
    length: float
    width: float
    clamp: float = 5.0

    @property
    def strip(self) -> Strip:
        return Strip(length=self.length, width=self.width, clamp=self.clamp)


def read_csv(path: str | Path, columns: dict[str, str]) -> tuple[dict[str, Array], dict[str, str]]:
    """Read a CSV whose header names carry units, e.g. ``voltage [V]``.

    Parameters
    ----------
    path : file path
    columns : dict
        Required column name -> required unit.

    Returns
    -------
    data : dict of name -> array; meta : dict of ``# key: value`` comment lines.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    meta: dict[str, str] = {}
    lines: list[str] = []
    for raw in path.read_text().splitlines():
        if raw.startswith("#"):
            if ":" in raw:
                k, v = raw[1:].split(":", 1)
                meta[k.strip()] = v.strip()
        elif raw.strip():
            lines.append(raw)
    if not lines:
        raise ValueError(f"{path}: no header row")
    reader = csv.reader(lines)
    header = [h.strip() for h in next(reader)]
    parsed: dict[str, tuple[int, str]] = {}
    for idx, h in enumerate(header):
        if "[" in h and h.endswith("]"):
            name, unit = h[:-1].split("[", 1)
            parsed[name.strip()] = (idx, unit.strip())
        else:
            parsed[h] = (idx, "")
    rows = [r for r in reader]
    out: dict[str, Array] = {}
    for name, unit in columns.items():
        if name not in parsed:
            raise ValueError(f"{path}: missing column '{name} [{unit}]' (have: {', '.join(header)})")
        idx, u = parsed[name]
        if u != unit:
            raise ValueError(f"{path}: column '{name}' must be in [{unit}], got [{u or 'no unit'}]")
        try:
            out[name] = np.array([float(r[idx]) for r in rows])
        except (ValueError, IndexError):
            raise ValueError(f"{path}: column '{name}' has a missing or non-numeric value") from None
    return out, meta


def write_csv(path: str | Path, columns: dict[str, tuple[str, Array]], meta: dict[str, str]) -> None:
    """Write columns ``name -> (unit, values)`` with ``# key: value`` metadata lines."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    names = list(columns)
    n = len(next(iter(columns.values()))[1])
    with path.open("w", newline="") as fh:
        for k, v in meta.items():
            fh.write(f"# {k}: {v}\n")
        w = csv.writer(fh)
        w.writerow([f"{nm} [{columns[nm][0]}]" for nm in names])
        for r in range(n):
            w.writerow([f"{columns[nm][1][r]:.6g}" for nm in names])


def load_strip_sweep(path: str | Path | None = None) -> StripSweep:
    """Load ``data/strip/voltage_sweep.csv`` (or ``path``)."""
    path = Path(path) if path else DATA_DIR / "strip" / "voltage_sweep.csv"
    d, meta = read_csv(path, {"voltage": "V", "tip_displacement": "mm", "trajectory_length": "mm"})
    try:
        L = float(meta["strip_length_mm"])
        W = float(meta["strip_width_mm"])
        C = float(meta.get("clamp_length_mm", 5.0))
    except KeyError as e:
        raise ValueError(f"{path}: missing metadata line '# {e.args[0]}: ...'") from None
    if not np.all(np.isfinite(d["voltage"])) or np.any(np.abs(d["voltage"]) > V_MAX):
        raise ValueError(f"{path}: voltage must be finite and in [{V_MIN}, {V_MAX}] V")
    return StripSweep(d["voltage"], d["tip_displacement"], d["trajectory_length"], L, W, C)


@dataclass
class Recording:
    """A time series recorded from a strip: t (s), current (A), tip displacement (mm), protocol."""

    t: Array
    current: Array
    tip_displacement: Array
    protocol: list[Segment]
    strip: Strip
    name: str = ""


def protocol_to_text(protocol: Iterable[Segment]) -> str:
    return ";".join(f"{s.mode}:{s.duration:g}:{s.voltage:g}" for s in protocol)


def protocol_from_text(text: str) -> list[Segment]:
    out = []
    for part in text.split(";"):
        try:
            mode, dur, v = part.split(":")
            out.append(Segment(mode, float(dur), float(v)))
        except ValueError as e:
            raise ValueError(f"protocol entry {part!r} must be 'mode:duration_s:voltage_V' ({e})") from None
    return out


def load_recording(path: str | Path) -> Recording:
    """Load one of ``data/strip/*.csv`` time-series recordings."""
    d, meta = read_csv(path, {"time": "s", "current": "A", "tip_displacement": "mm"})
    try:
        proto = protocol_from_text(meta["protocol"])
        strip = Strip(length=float(meta["strip_length_mm"]), width=float(meta["strip_width_mm"]),
                      clamp=float(meta.get("clamp_length_mm", 5.0)))
    except KeyError as e:
        raise ValueError(f"{path}: missing metadata line '# {e.args[0]}: ...'") from None
    return Recording(d["time"], d["current"], d["tip_displacement"], proto, strip, Path(path).stem)


# ---------------------------------------------------------------------- fits
@dataclass
class FitResult:
    """Fitted values with goodness of fit."""

    params: object
    r2: float
    rmse: float
    stderr: dict[str, float] = field(default_factory=dict)
    residuals: Array | None = None


def r2_score(y: Array, yhat: Array) -> float:
    y, yhat = np.asarray(y, float), np.asarray(yhat, float)
    ss = float(np.sum((y - y.mean()) ** 2))
    return 1.0 - float(np.sum((y - yhat) ** 2)) / ss if ss > 0 else float("nan")


def fit_strip_sweep(sweep: StripSweep, quantity: str = "trajectory_length") -> FitResult:
    """Fit beta (1/V) to a steady-state sweep with the analytic circular-arc strip.

    Parameters
    ----------
    quantity : {"trajectory_length", "tip_displacement"}
        Which measured quantity to fit (the paper calibrated on the trajectory length).

    Returns
    -------
    FitResult with ``params`` the fitted beta, R^2 and RMSE (mm).
    """
    if quantity not in ("trajectory_length", "tip_displacement"):
        raise ValueError(f"quantity must be 'trajectory_length' or 'tip_displacement', got {quantity!r}")
    strip = sweep.strip
    y = getattr(sweep, quantity)
    fun = strip.trajectory_length if quantity == "trajectory_length" else strip.tip_displacement

    def model(beta: float) -> Array:
        return fun(strip.curvature(sweep.voltage, beta))

    # coarse scan then local least squares (the tip displacement is not monotone in beta)
    grid = np.linspace(1e-4, 0.05, 200)
    best = grid[int(np.argmin([np.sum((model(b) - y) ** 2) for b in grid]))]
    sol = least_squares(lambda p: model(p[0]) - y, [best], bounds=([1e-6], [0.2]))
    beta = float(sol.x[0])
    res = model(beta) - y
    J = sol.jac
    dof = max(1, len(y) - 1)
    cov = np.linalg.pinv(J.T @ J) * float(res @ res) / dof
    return FitResult(params=beta, r2=r2_score(y, model(beta)), rmse=float(np.sqrt(np.mean(res**2))),
                     stderr={"beta": float(np.sqrt(cov[0, 0]))}, residuals=res)


def _scale_for_fit(p: ActuatorParams) -> Array:
    return np.log(p.as_vector())


def fit_actuator(recordings: Sequence[Recording], beta: float, initial: ActuatorParams | None = None,
                 current_noise: float = 2e-5, tip_noise: float = 0.1) -> FitResult:
    """Fit the circuit and residual parameters to time-series recordings.

    All recordings are simulated with the candidate parameters and the residuals of
    current (weighted by ``current_noise``, A) and tip displacement (``tip_noise``,
    mm) are minimised together in log-parameter space.

    Parameters
    ----------
    recordings : sequence of Recording
    beta : float
        Electrical expansion coefficient (1/V), from :func:`fit_strip_sweep`.
    initial : ActuatorParams, optional
        Starting point (default: the library defaults scaled by 1.5, so a test
        cannot pass by starting at the answer).
    """
    if not recordings:
        raise ValueError("recordings must not be empty")
    p0 = initial or ActuatorParams(**{f: getattr(ActuatorParams(), f) * 1.5 for f in _FIT_FIELDS
                                      if f != "rho"}, rho=0.1)
    p0 = replace(p0, beta=beta)

    def unpack(x: Array) -> ActuatorParams:
        vals = np.exp(x)
        kw = dict(zip(_FIT_FIELDS, vals))
        kw["rho"] = min(float(kw["rho"]), 0.95)
        return replace(p0, **kw)

    def residual(x: Array) -> Array:
        p = unpack(x)
        out = []
        for rec in recordings:
            dt = float(np.median(np.diff(rec.t)))
            sim = simulate(p, rec.protocol, rec.strip.area, dt=dt, strip=rec.strip)
            n = min(len(sim.t), len(rec.t))
            out.append((sim.current[:n] - rec.current[:n]) / current_noise)
            out.append((sim.tip_displacement[:n] - rec.tip_displacement[:n]) / tip_noise)
        return np.concatenate(out)

    sol = least_squares(residual, _scale_for_fit(p0), method="trf", x_scale=1.0, max_nfev=200)
    p = unpack(sol.x)
    res = sol.fun
    J = sol.jac
    dof = max(1, len(res) - len(sol.x))
    cov = np.linalg.pinv(J.T @ J) * float(res @ res) / dof
    stderr = {f: float(np.sqrt(max(cov[k, k], 0.0))) * getattr(p, f) for k, f in enumerate(_FIT_FIELDS)}
    tip_pred = np.concatenate([simulate(p, r.protocol, r.strip.area, dt=float(np.median(np.diff(r.t))),
                                        strip=r.strip).tip_displacement[:len(r.t)] for r in recordings])
    tip_meas = np.concatenate([r.tip_displacement for r in recordings])
    n = min(len(tip_pred), len(tip_meas))
    return FitResult(params=p, r2=r2_score(tip_meas[:n], tip_pred[:n]),
                     rmse=float(np.sqrt(np.mean((tip_meas[:n] - tip_pred[:n]) ** 2))), stderr=stderr,
                     residuals=res)


# ------------------------------------------------------------- derived facts
def current_decay_time(params: ActuatorParams, fraction: float = 0.853, area: float = 56.25,
                       voltage: float = 0.8) -> float:
    """Time (s) for the charging current at a fixed voltage to fall by ``fraction``
    (the paper's progressive-scan dwell: 85.3 % in 3 s)."""
    if not (0 < fraction < 1):
        raise ValueError(f"fraction must be in (0, 1), got {fraction!r}")
    r = simulate(params, [drive(voltage, 60.0)], area, dt=0.002)
    i = np.abs(r.current)
    below = np.nonzero(i <= (1 - fraction) * i[0])[0]
    if below.size == 0:
        raise ValueError("the current does not fall that far within 60 s")
    k = int(below[0])
    # linear interpolation between samples
    t0, t1, i0, i1 = r.t[k - 1], r.t[k], i[k - 1], i[k]
    target = (1 - fraction) * i[0]
    return float(t0 + (i0 - target) / (i0 - i1) * (t1 - t0))


def dwell_from_current(t: Array, current: Array, fraction: float = 0.853) -> float:
    """Dwell time (s) from a measured current decay: first time |i| <= (1-fraction) |i(0)|."""
    t = np.asarray(t, float)
    i = np.abs(np.asarray(current, float))
    if t.shape != i.shape or t.size < 3:
        raise ValueError("t and current must be 1-D arrays of the same length (>= 3)")
    i0 = float(np.max(i[:3]))
    target = (1 - fraction) * i0
    below = np.nonzero(i <= target)[0]
    below = below[below > 0]
    if below.size == 0:
        raise ValueError(f"the current never falls by {fraction:.1%} in the recording")
    k = int(below[0])
    return float(t[k - 1] + (i[k - 1] - target) / (i[k - 1] - i[k]) * (t[k] - t[k - 1]))


__all__ = [
    "ActuatorParams", "PixelCircuit", "Segment", "drive", "float_", "ground", "simulate",
    "ActuatorResponse", "Strip", "StripSweep", "Recording", "load_strip_sweep", "load_recording",
    "read_csv", "write_csv", "fit_strip_sweep", "fit_actuator", "FitResult", "r2_score",
    "current_decay_time", "dwell_from_current", "V_MIN", "V_MAX",
]
