"""Closed loop on the FEM-shaped virtual device: old loop, the default (trust region + step back, bounded
unit gains), and reset-each, against each target's achievable floor (multi-start, exact FEM Jacobian).

CPU-heavy (minutes per run): not part of benchmarks/run.py. Usage::

    python benchmarks/closed_loop_fem_study.py dome,saddle,wave [variants] [electronics]

``variants`` is a comma list of names in VARIANTS (default old,new,each), ``electronics`` of
ideal,deadband (default both). The loops run first; each target's floor is then computed by
``feedback.achievable`` on the ideal-electronics unit-1 FEM device with the runs' applied voltages
among its starts (so the floor is at most what any run's voltages give on the device's own
response, ramped from flat). Results go to docs/benchmarks/closed_loop_fem_<targets>.json,
rewritten after every run (a partial study keeps what it measured).
"""
import json
import math
import sys
import time

import numpy as np

from parmslab.feedback import achievable, closed_loop, demo_device, demo_forward_model
from parmslab.targets import load_all

VARIANTS = {
    "old": dict(trust=None, step_back=False),                 # session-3 loop: no trust region, no step back
    "new": dict(),                                            # the closed_loop defaults
    "each": dict(reset="each", identify=False),               # every application from a reset (flat)
    "each_id": dict(reset="each"),                            # reset each, with the identification
}


def main(argv):
    names = argv[1].split(",")
    variants = argv[2].split(",") if len(argv) > 2 else ["old", "new", "each"]
    electronics = argv[3].split(",") if len(argv) > 3 else ["ideal", "deadband"]
    targets = load_all("data/targets")
    fwd, desc = demo_forward_model()
    path = "docs/benchmarks/closed_loop_fem_%s.json" % "_".join(names)
    out = {"conditions": dict(model=desc, unit=1, shape="fem", measure="grid", corrections=3,
                              variants={v: VARIANTS[v] for v in variants}, electronics=electronics),
           "runs": {}, "floors": {}}

    def save():
        with open(path, "w") as f:
            json.dump(out, f, indent=1)

    for name in names:
        t = targets[name]
        applied = {}
        for el in electronics:
            for vn in variants:
                t0 = time.time()
                dev = demo_device(el, unit=1, shape="fem", camera=None)
                try:
                    r = closed_loop(t, dev, fwd, 3, measure="grid", **VARIANTS[vn])
                except Exception as e:     # noqa: BLE001 - record and go on
                    print(name, el, vn, "ERROR", repr(e), flush=True)
                    out["runs"][f"{name} {el} {vn}"] = dict(error=repr(e))
                    save()
                    continue
                rm = [round(float(x), 3) for x in r.rmse]
                applied.setdefault(f"{el} open", r.V[0])      # the same open loop for every variant
                applied[f"{el} {vn} best"] = r.V[int(np.argmin(r.rmse))]
                out["runs"][f"{name} {el} {vn}"] = dict(
                    rmse=rm, step_backs=[list(map(float, s)) for s in r.info["step_backs"]],
                    gain_range=None if r.estimate is None else [float(r.estimate.gain.min()),
                                                                float(r.estimate.gain.max())],
                    memory=None if r.estimate is None else float(r.estimate.memory),
                    seconds=round(time.time() - t0, 1))
                print(name, el, vn, rm, "sb", r.info["step_backs"], "%.0fs" % (time.time() - t0), flush=True)
                save()
        t0 = time.time()
        a = achievable(t, demo_device("ideal", unit=1, shape="fem", camera=None), starts=applied, refine=2)
        out["floors"][name] = dict(rmse=round(a.rmse, 4), start=a.start,
                                   tried={k: round(v, 4) for k, v in a.tried.items()},
                                   seconds=round(time.time() - t0, 1))
        print(name, "floor", round(a.rmse, 3), a.start, "%.0fs" % (time.time() - t0), flush=True)
        fl = a.rmse
        for key, run in out["runs"].items():
            if key.startswith(name + " ") and "rmse" in run:
                e = [math.sqrt(max(x * x - fl * fl, 0.0)) for x in run["rmse"]]
                run["floor"] = round(fl, 4)
                run["fair"] = round(e[-1] / e[0], 3) if e[0] > 0 else None
                run["raw"] = round(run["rmse"][-1] / run["rmse"][0], 3)
        save()


if __name__ == "__main__":
    main(sys.argv)
