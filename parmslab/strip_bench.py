"""The simulated strip test bench that makes the shipped ``data/strip`` files.

The paper's strip measurements (Fig. 1E, 1F, S2, S5) are not public, so the kit
ships data recorded by this *simulated instrument*: a strip actuator with known
ground-truth parameters (:class:`parmslab.actuator.ActuatorParams` defaults),
driven by a potentiostat with a current-measurement noise and offset, its tip
tracked by a camera with position noise and a slow drift. The ground truth is
written beside the data (``ground_truth.json``) so fits can be checked.

**Strip physics.** The bench stands in for the real world, and the real strip is
a thin shell: its tip is made by the nonlinear shell FEM (:mod:`parmslab.fem`),
not by the analytic circular arc. The swelling strain ``beta * u`` (``u`` the
effective actuation voltage of the circuit model) gives the laminate's
*isotropic* natural curvature ``k = Laminate.curvature_per_volt(beta, "plate") * u``;
the 20 x 5 mm strip, clamped flat at one end, is solved with large rotations
and finds its own mix of anticlastic (plate-like, near the clamp and at small
``k``) and cylindrical bending. The FEM is solved once per strip geometry by
continuation in ``k`` from flat to ``k(1 V) * 1.05`` on a fine mesh
(:data:`BENCH_H` = 0.25 mm, half the calibration's default element size), the
tip recorded at every converged load step (about 110 steps); a cubic
spline through those points gives the tip position and trajectory length for
every time sample of every recording (:class:`FEMStrip`). The spline's
interpolation error is estimated by leaving out every other FEM point and is
stored with the table (:attr:`StripTable.interp_error`); it is far below the
camera noise (0.05 mm), see ``data/strip/README.md`` for the numbers.

The analytic circular-arc model (:meth:`parmslab.actuator.Strip.tip` with the
cylindrical curvature) fitted to these data is therefore *biased*: it assumes the
whole strip bends cylindrically, (1 + nu) times the plate curvature, while the
FEM strip near the clamp and at small curvature bends anticlastically, closer
to the plate curvature; the arc model underestimates beta (about -9 %, see the
README). The FEM calibration (:func:`parmslab.fem.calibrate_beta`) recovers it.

Remake the data with::

    python -m parmslab.strip_bench --out data/strip --seed 2024

(about a minute on two cores: the FEM table dominates; ``--response`` reuses a
table written by an earlier run). Files written (CSV, units in the header,
``# key: value`` metadata):

* ``voltage_sweep.csv``: steady-state tip displacement and trajectory length of
  motion at 0.1 .. 1.0 V (Fig. S2 / S8 analogue, the calibration data),
* ``current_decay.csv``: current at a fixed 0.8 V from a discharged strip (Fig. S5),
* ``intermittent.csv``: 0.8 V pulses with floating pauses (Fig. 1E),
* ``float_hold.csv`` and ``ground_discharge.csv``: charging then floating or
  grounding (Fig. 1F),
* ``fem_strip_response.csv``: the FEM table the bench used (natural curvature ->
  tip position, tip displacement, trajectory length), noise free,
* ``ground_truth.json``: the instrument's parameters.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .actuator import (ActuatorParams, Segment, Strip, drive, float_, ground, protocol_to_text,
                       simulate, write_csv)
from .fem.calibrate import FEMStrip, StripTable, fem_strip_table
from .checks import cli, integer
from .laminate import Laminate

#: Element size of the bench's FEM strip, mm (the calibration's default is 0.5 mm).
BENCH_H: float = 0.25
#: Largest continuation step of the bench's FEM table, as a fraction of its curvature range.
BENCH_MAX_STEP: float = 0.01

__all__ = ["BenchNoise", "FEMStrip", "StripTable", "bench_strip", "fem_strip_table", "make_all", "record",
           "sweep", "BENCH_H", "BENCH_MAX_STEP", "TABLE_VOLTAGE"]
#: Largest |effective voltage| the bench's FEM table covers (V_MAX plus a margin), V.
TABLE_VOLTAGE: float = 1.05


@dataclass(frozen=True)
class BenchNoise:
    """Noise of the simulated instruments.

    Parameters
    ----------
    tip_sigma : float
        Camera tip-position noise per coordinate, mm.
    tip_drift : float
        Slow camera drift over a recording (random walk end-to-end scale), mm.
    current_rel : float
        Relative current noise (fraction of reading).
    current_abs : float
        Absolute current noise, A.
    trajectory_rel : float
        Relative noise of the tracked trajectory length.

    Examples
    --------
    >>> BenchNoise().tip_sigma
    0.05
    """

    tip_sigma: float = 0.05
    tip_drift: float = 0.05
    current_rel: float = 0.005
    current_abs: float = 5e-6
    trajectory_rel: float = 0.004


def _tip_noisy(strip: Strip, kappa: np.ndarray, noise: BenchNoise, rng: np.random.Generator) -> np.ndarray:
    x, z = strip.tip(kappa)
    n = x.shape
    drift = 0.0
    if x.size > 1:   # a slow random walk over a recording, ~tip_drift end to end
        drift = np.cumsum(rng.normal(0, 1, n)) / np.sqrt(x.size) * noise.tip_drift
    xn = x + rng.normal(0, noise.tip_sigma, n) + drift
    zn = z + rng.normal(0, noise.tip_sigma, n)
    return np.hypot(xn - strip.length, zn)


def record(params: ActuatorParams, strip: Strip, protocol: list[Segment], dt: float,
           noise: BenchNoise, rng: np.random.Generator):
    """Run one protocol on the simulated bench: returns (t, current, tip displacement)."""
    r = simulate(params, protocol, strip.area, dt=dt, strip=strip)
    cur = r.current * (1 + rng.normal(0, noise.current_rel, r.current.shape)) \
        + rng.normal(0, noise.current_abs, r.current.shape)
    tip = _tip_noisy(strip, r.curvature, noise, rng)
    return r.t, cur, tip


def sweep(params: ActuatorParams, strip: Strip, voltages: np.ndarray, noise: BenchNoise,
          rng: np.random.Generator, settle: float = 60.0):
    """Steady-state sweep: each voltage held ``settle`` s from a discharged strip."""
    tips, trajs = [], []
    for v in voltages:
        r = simulate(params, [drive(float(v), settle)], strip.area, dt=0.05, strip=strip)
        k = r.curvature[-1:]
        tips.append(float(_tip_noisy(strip, k, noise, rng)[0]))
        trajs.append(float(strip.trajectory_length(k)[0] * (1 + rng.normal(0, noise.trajectory_rel))))
    return np.array(tips), np.array(trajs)


PROTOCOLS: dict[str, tuple[list[Segment], float]] = {
    "current_decay": ([drive(0.8, 20.0)], 0.02),
    "intermittent": ([drive(0.8, 1.0), float_(4.0)] * 6 + [float_(20.0)], 0.05),
    "float_hold": ([drive(0.8, 30.0), float_(180.0)], 0.1),
    "ground_discharge": ([drive(0.8, 30.0), ground(180.0)], 0.1),
}


def bench_strip(params: ActuatorParams | None = None, length: float = 20.0, width: float = 5.0,
                clamp: float = 5.0, laminate: Laminate = Laminate(), response: str | Path | None = None) -> FEMStrip:
    """The bench's strip: the FEM table for ``params.beta`` up to ``TABLE_VOLTAGE`` V (or read from ``response``)."""
    params = params or ActuatorParams()
    if response is not None:
        table = StripTable.from_csv(response)
    else:
        kmax = laminate.curvature_per_volt(params.beta, "plate") * TABLE_VOLTAGE
        table = fem_strip_table(float(length), float(width), float(kmax), laminate, BENCH_H, BENCH_MAX_STEP)
    return FEMStrip(length=length, width=width, clamp=clamp, laminate=laminate, table=table)


def make_all(out: str | Path = "data/strip", seed: int = 2024, params: ActuatorParams | None = None,
             strip: FEMStrip | None = None, noise: BenchNoise | None = None,
             response: str | Path | None = None) -> Path:
    """Write every strip data file into ``out`` and return the folder.

    ``strip`` defaults to :func:`bench_strip` (one FEM continuation, about a minute;
    ``response`` reads a ``fem_strip_response.csv`` written by an earlier run instead).
    """
    integer("seed", seed, 0)
    if response is not None and not Path(response).is_file():
        raise FileNotFoundError(f"response: no file {response}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"out: {out} is a file, not a folder")
    out.mkdir(parents=True, exist_ok=True)
    params = params or ActuatorParams()
    strip = strip or bench_strip(params, response=response)
    if not isinstance(strip, FEMStrip):
        raise TypeError(f"strip must be a FEMStrip (the bench's strip is the FEM shell), got {type(strip).__name__}")
    noise = noise or BenchNoise()
    rng = np.random.default_rng(seed)
    tab = strip.table
    physics = (f"nonlinear shell FEM strip (parmslab.fem, isotropic natural curvature beta*u, clamped, "
               f"large rotations, h = {tab.h:g} mm), tip interpolated from fem_strip_response.csv")
    common = {
        "source": "SYNTHETIC: parmslab simulated strip bench (python -m parmslab.strip_bench), not a measurement",
        "strip_physics": physics,
        "remake": "python -m parmslab.strip_bench --out data/strip --seed 2024",
        "seed": str(seed),
        "strip_length_mm": f"{strip.length:g}",
        "strip_width_mm": f"{strip.width:g}",
        "clamp_length_mm": f"{strip.clamp:g}",
    }
    volts = np.round(np.arange(0.1, 1.0001, 0.05), 3)
    tips, trajs = sweep(params, strip, volts, noise, rng)
    write_csv(out / "voltage_sweep.csv",
              {"voltage": ("V", volts), "tip_displacement": ("mm", tips), "trajectory_length": ("mm", trajs)},
              {**common, "experiment": "steady-state voltage sweep, 60 s per voltage from discharged"})
    for name, (proto, dt) in PROTOCOLS.items():
        t, cur, tip = record(params, strip, proto, dt, noise, rng)
        write_csv(out / f"{name}.csv",
                  {"time": ("s", t), "current": ("A", cur), "tip_displacement": ("mm", tip)},
                  {**common, "experiment": name, "protocol": protocol_to_text(proto)})
    tab.to_csv(out / "fem_strip_response.csv",
               {"source": "SYNTHETIC: FEM table of the simulated strip bench (parmslab.strip_bench.fem_strip_table), "
                          "noise free",
                "strip_physics": "nonlinear shell FEM strip, isotropic natural curvature, clamped flat at x <= 0",
                "remake": common["remake"]})
    truth = {"params": asdict(params),
             "strip": {"length": strip.length, "width": strip.width, "clamp": strip.clamp,
                       "physics": "fem_shell", "natural_curvature": "isotropic (plate)",
                       "curvature_per_volt_plate": float(f"{strip.laminate.curvature_per_volt(params.beta, 'plate'):.10g}"),
                       "fem_element_size": tab.h, "fem_points": int(tab.curvature.size),
                       "table_kappa_max": float(f"{tab.kappa_max:.10g}"),
                       "interp_error_bound_mm": float(f"{tab.interp_error:.3g}")},
             "noise": asdict(noise), "seed": seed,
             "note": "ground truth of the simulated instrument that made these files"}
    truth["params"].pop("laminate", None)
    (out / "ground_truth.json").write_text(json.dumps(truth, indent=2, default=str))
    return out


@cli("python -m parmslab.strip_bench")
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m parmslab.strip_bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="data/strip", help="output folder (default data/strip)")
    ap.add_argument("--seed", type=int, default=2024, help="random seed (default 2024)")
    ap.add_argument("--response", default=None,
                    help="reuse a fem_strip_response.csv instead of solving the FEM strip (default: solve)")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()
    p = make_all(a.out, a.seed, response=a.response)
    print(f"wrote {p} in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
