"""Benchmarks of the crossbar circuit model (parmslab.circuit).

One full progressive-scan frame (2 N steps of 3 s, Demo IV pattern) simulated
by :meth:`Crossbar.simulate`; goals: 6 x 6 <= 50 ms, 24 x 24 <= 2 s. "cold" is the
first call on a new Crossbar (LU and Woodbury updates built), "warm" a repeat
(all cached). Also: ngspice on the same 6 x 6 frame and the largest pixel
difference between the two.
"""

from __future__ import annotations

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
    rows = ["| array | nodes | steps | cold (s) | warm, best of 3 (s) | goal (s) |", "|---|---|---|---|---|---|"]
    for n, goal in ((6, 0.05), (12, None), (24, 2.0)):
        g = ArrayGeometry(rows=n, cols=n)
        sch = progressive(demo_patterns(g.shape)["IV"], dwell=3.0)
        xb = Crossbar(g)
        t0 = time.perf_counter()
        xb.simulate(sch)
        cold = time.perf_counter() - t0
        warm = _time(lambda: xb.simulate(sch), 3)
        rows.append(f"| {n} x {n} | {xb.n_nodes} | {len(sch)} | {cold:.3f} | {warm:.3f} | "
                    f"{'-' if goal is None else goal} |")
    out = ["## Circuit", "",
           "One progressive-scan frame (Demo IV, 3 s per step, BDF2 with dt = 0.1 s) by "
           "`Crossbar(g).simulate(progressive(V))`.", ""] + rows
    if shutil.which("ngspice"):
        xb = Crossbar()
        sch = progressive(demo_patterns()["IV"])
        tr = xb.simulate(sch)
        t0 = time.perf_counter()
        sp = run_spice(xb, sch)
        ts = time.perf_counter() - t0
        out += ["", f"ngspice -b on the same 6 x 6 frame: {ts:.2f} s; largest pixel difference "
                f"{np.max(np.abs(sp.final - tr.final)) * 1e3:.3f} mV (test limit 10 mV = 1 % of 1 V)."]
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    print(run())
