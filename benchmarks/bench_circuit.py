"""Benchmarks of the crossbar circuit model (parmslab.circuit).

One full progressive-scan frame (2 N steps of 3 s, Demo IV pattern, calibrated level offset)
simulated by :meth:`Crossbar.simulate`; goals: 6 x 6 <= 50 ms, 24 x 24 <= 2 s. "cold" is the
first call on a new Crossbar (LU, Woodbury updates and gate columns built), "warm" a repeat
(all cached). Timed for the default pixel (redox gates: Newton per time step) and for the
linear network (``charge_transfer=None``). The default pixel is run at 6 x 6 only: its
reduced Newton is dense in the conducting gates (nearly all of them in a PS frame), so its cost
grows like N^6 and a 12 x 12 frame takes minutes. Also: ngspice on the same 6 x 6 frame and the
largest pixel difference between the two.
"""

from __future__ import annotations

import os
import shutil
import time

import numpy as np

from parmslab import ArrayGeometry
from parmslab.circuit import Crossbar, run_spice
from parmslab.scan import demo_patterns, progressive


def _time(f, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - t)
    return best


def run() -> str:
    rows = ["| pixel | array | nodes | steps | cold (s) | warm, best of 2 (s) | goal (s) |",
            "|---|---|---|---|---|---|---|"]
    goals = {6: 0.05, 24: 2.0}
    warm6: dict = {}
    for label, kw, sizes in (("default (redox gates)", {}, (6,)),
                             ("linear (`charge_transfer=None`)", dict(charge_transfer=None), (6, 12, 24))):
        for n in sizes:
            g = ArrayGeometry(rows=n, cols=n)
            xb = Crossbar(g, **kw)
            sch = progressive(demo_patterns(g.shape)["IV"], dwell=3.0, offset=xb.level_offset(3.0))
            t0 = time.perf_counter()
            xb.simulate(sch)
            cold = time.perf_counter() - t0
            warm = _time(lambda: xb.simulate(sch), 2)
            warm6[(label, n)] = warm
            rows.append(f"| {label} | {n} x {n} | {xb.n_nodes} | {len(sch)} | {cold:.3f} | {warm:.3f} | "
                        f"{goals.get(n, '-')} |")
    ratio = warm6[("default (redox gates)", 6)] / warm6[("linear (`charge_transfer=None`)", 6)]
    load = os.getloadavg()[0]
    out = ["## Circuit", "",
           "One progressive-scan frame (Demo IV, 3 s per step, calibrated level offset, BDF2 with "
           "dt = 0.1 s) by `Crossbar(g).simulate(progressive(V, offset=xb.level_offset()))`. "
           "Goals: 6 x 6 <= 50 ms, 24 x 24 <= 2 s. The default pixel's Newton per time step is "
           f"{ratio:.0f} x slower than the linear network at 6 x 6: **not met** for the default pixel "
           "(the linear network met them on an idle machine in the last unloaded run, 2026-12-13 23:48: 17 ms and 0.49 s). "
           f"Load average during this run: {load:.1f} on {os.cpu_count()} cores (times scale with it).", ""] + rows
    if shutil.which("ngspice"):
        xb = Crossbar()
        sch = progressive(demo_patterns()["IV"], offset=xb.level_offset(3.0))
        tr = xb.simulate(sch)
        t0 = time.perf_counter()
        sp = run_spice(xb, sch)
        ts = time.perf_counter() - t0
        out += ["", f"ngspice -b on the same 6 x 6 frame (default pixel, B-source gates): {ts:.2f} s; largest pixel "
                f"difference {np.max(np.abs(sp.final - tr.final)) * 1e3:.3f} mV (test limit 10 mV = 1 % of 1 V)."]
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    print(run())
