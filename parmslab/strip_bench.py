"""The simulated strip test bench that makes the shipped ``data/strip`` files.

The paper's strip measurements (Fig. 1E, 1F, S2, S5) are not public, so the kit
ships data recorded by this *simulated instrument*: a strip actuator with known
ground-truth parameters (:class:`parmslab.actuator.ActuatorParams` defaults),
driven by a potentiostat with a current-measurement noise and offset, its tip
tracked by a camera with position noise and a slow drift. The ground truth is
written beside the data (``ground_truth.json``) so fits can be checked.

Remake the data with::

    python -m parmslab.strip_bench --out data/strip --seed 2024

Files written (CSV, units in the header, ``# key: value`` metadata):

* ``voltage_sweep.csv``: steady-state tip displacement and trajectory length of
  motion at 0.1 .. 1.0 V (Fig. S2 / S8 analogue, the calibration data),
* ``current_decay.csv``: current at a fixed 0.8 V from a discharged strip (Fig. S5),
* ``intermittent.csv``: 0.8 V pulses with floating pauses (Fig. 1E),
* ``float_hold.csv`` and ``ground_discharge.csv``: charging then floating or
  grounding (Fig. 1F).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .actuator import (ActuatorParams, Segment, Strip, drive, float_, ground, protocol_to_text,
                       simulate, write_csv)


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


def make_all(out: str | Path = "data/strip", seed: int = 2024, params: ActuatorParams | None = None,
             strip: Strip | None = None, noise: BenchNoise | None = None) -> Path:
    """Write every strip data file into ``out`` and return the folder."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    params = params or ActuatorParams()
    strip = strip or Strip()
    noise = noise or BenchNoise()
    rng = np.random.default_rng(seed)
    common = {
        "source": "SYNTHETIC: parmslab simulated strip bench (python -m parmslab.strip_bench), not a measurement",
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
    truth = {"params": asdict(params), "strip": {"length": strip.length, "width": strip.width,
                                                 "clamp": strip.clamp, "mode": strip.mode},
             "noise": asdict(noise), "seed": seed,
             "note": "ground truth of the simulated instrument that made these files"}
    truth["params"].pop("laminate", None)
    (out / "ground_truth.json").write_text(json.dumps(truth, indent=2, default=str))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m parmslab.strip_bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="data/strip", help="output folder (default data/strip)")
    ap.add_argument("--seed", type=int, default=2024, help="random seed (default 2024)")
    a = ap.parse_args(argv)
    p = make_all(a.out, a.seed)
    print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
