"""Benchmarks of the crossbar circuit model (parmslab.circuit).

One full progressive-scan frame (2 N steps of 3 s, Demo IV pattern, calibrated level offset)
simulated by :meth:`Crossbar.simulate`; goals: default pixel 6 x 6 <= 50 ms, 12 x 12 <= 1 s and
24 x 24 <= 2 s (issue #4 "a 24 x 24 frame in <= 2 s"; also timed for the linear network). "cold" is the first call on a new Crossbar
(ordering and symbolic LDL^T of the fast path, or LU and Woodbury updates of the reference path),
"warm" a repeat. The default pixel (redox gates) is timed with the fast solver
(``method="fast"``, the default: compiled sparse Newton) and with the former one
(``method="reference"``) in the same run; the reference 12 x 12 frame runs in a subprocess with a
time limit. Both wall-clock and CPU time of the process are given: the machine is shared (a
dataset generator runs on both cores), so wall times are inflated by the load and CPU times are the
better estimate of an idle machine. Also: the largest pixel difference between the two solvers,
``ir_drop_map`` (Fig. S7 protocol) by both, and ngspice on the same 6 x 6 frame.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np

from parmslab import ArrayGeometry
from parmslab.circuit import Crossbar, _ir_drop_nonlinear, ir_drop_map, run_spice
from parmslab.scan import demo_patterns, progressive

ROOT = Path(__file__).resolve().parent.parent
#: The fast path's Newton before 2026-12-17 (session 7 of the circuit), for the same-run comparison.
FORMER_NEWTON = dict(_theta_t=0.1, _reuse=False, _tol=1e-9, _cluster=False, _predict=0, _preset=False)
REF_TIMEOUT = 900.0       # s wall for the reference 12 x 12 frame (it took ~210 s wall / 8 s CPU under load)


def _timed(f):
    w, c = time.perf_counter(), time.process_time()
    out = f()
    return out, time.perf_counter() - w, time.process_time() - c


def _best(f, repeat: int):
    best = None
    for _ in range(repeat):
        out, w, c = _timed(f)
        if best is None or c < best[2]:
            best = (out, w, c)
    return best


def _frame(n: int, **kw):
    g = ArrayGeometry(rows=n, cols=n)
    xb = Crossbar(g, **kw)
    sch = progressive(demo_patterns(g.shape)["IV"], dwell=3.0, offset=xb.level_offset(3.0))
    return xb, sch


_REF_SCRIPT = textwrap.dedent("""
    import json, sys, time
    import numpy as np
    from parmslab import ArrayGeometry
    from parmslab.circuit import Crossbar
    from parmslab.scan import demo_patterns, progressive
    n = int(sys.argv[1])
    g = ArrayGeometry(rows=n, cols=n)
    xb = Crossbar(g)
    sch = progressive(demo_patterns(g.shape)["IV"], dwell=3.0, offset=xb.level_offset(3.0))
    w, c = time.perf_counter(), time.process_time()
    tr = xb.simulate(sch, method="reference")
    w, c = time.perf_counter() - w, time.process_time() - c
    np.save(sys.argv[2], tr.pixel)
    print(json.dumps(dict(wall=w, cpu=c)))
""")


def _reference_in_subprocess(n: int, fast_pixel: np.ndarray):
    out = Path(f"/tmp/parmslab_bench_ref{n}.npy")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    try:
        p = subprocess.run([sys.executable, "-c", _REF_SCRIPT, str(n), str(out)], capture_output=True, text=True,
                           timeout=REF_TIMEOUT, env=env)
    except subprocess.TimeoutExpired:
        return None
    if p.returncode != 0:
        raise RuntimeError(p.stderr[-800:])
    r = json.loads(p.stdout.strip().splitlines()[-1])
    ref = np.load(out)
    out.unlink()
    return r["wall"], r["cpu"], float(np.max(np.abs(ref - fast_pixel)))


def run() -> str:
    load0 = os.getloadavg()[0]
    # kernel load (numba cache) or compile, once per process
    _, w_jit, c_jit = _timed(lambda: (Crossbar(ArrayGeometry(rows=1, cols=1)).level_offset(3.0),
                                      _ir_drop_nonlinear(Crossbar(ArrayGeometry(rows=2, cols=2)), method="fast")))
    rows = ["| pixel | solver | array | nodes | steps | cold wall (s) | warm wall (s) | warm CPU (s) | goal (s) | "
            "max \\|fast - reference\\| (V) |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    goals = {6: 0.05, 12: 1.0, 24: 2.0}
    summary = {}
    for n in (6, 12, 24):
        xb, sch = _frame(n)
        tr, cold, _ = _timed(lambda: xb.simulate(sch))
        tr, w, c = _best(lambda: xb.simulate(sch), 3 if n < 24 else 1)
        summary[("fast", n)] = c
        if n == 24:
            fst = xb._fast_stats
            summary["stats24"] = fst
            rows.append(f"| default (redox gates) | fast (default) | {n} x {n} | {xb.n_nodes} | {len(sch)} | {cold:.3f} | "
                        f"{w:.3f} | {c:.3f} | {goals[n]} | reference not run |")
            # the former Newton of the fast path (session 3: full factors every sub-step, tol 1e-9, no clusters,
            # linear predictor), same run: the speed-up and the deviation of the present one
            xo, scho = _frame(n)
            for k_, v_ in FORMER_NEWTON.items():
                setattr(xo, k_, v_)
            xo.simulate(scho)
            tro, wo, co = _best(lambda: xo.simulate(scho), 1)
            summary["former24"] = (co, xo._fast_stats, float(np.max(np.abs(tr.pixel - tro.pixel))),
                                   float(np.max(np.abs(tr.final - tro.final))), c)
            rows.append(f"| default, former Newton | fast | {n} x {n} | {xb.n_nodes} | {len(sch)} | | {wo:.3f} | {co:.3f} | "
                        f"{goals[n]} | every pixel, every step {summary['former24'][2]:.1e} from the present |")
            for dt in (0.2, 0.3):
                xb2 = Crossbar(ArrayGeometry(rows=n, cols=n), dt=dt)
                sch2 = progressive(demo_patterns(xb2.geometry.shape)["IV"], dwell=3.0, offset=xb2.level_offset(3.0))
                xb2.simulate(sch2)
                tr2, w2, c2 = _timed(lambda: xb2.simulate(sch2))
                d2 = float(np.max(np.abs(tr2.step_end - tr.step_end)))
                rows.append(f"| default, `dt={dt}` | fast | {n} x {n} | {xb2.n_nodes} | {len(sch2)} | | {w2:.3f} | "
                            f"{c2:.3f} | {goals[n]} | step ends {d2:.1e} from dt = 0.1 |")
            continue
        if n == 6:
            ref, rcold, _ = _timed(lambda: xb.simulate(sch, method="reference"))
            ref, rw, rc = _best(lambda: xb.simulate(sch, method="reference"), 2)
            dmax = float(np.max(np.abs(ref.pixel - tr.pixel)))
            rref = f"{rcold:.3f}", f"{rw:.3f}", f"{rc:.3f}"
        else:
            got = _reference_in_subprocess(n, tr.pixel)
            if got is None:
                rref, dmax = ("-", f"> {REF_TIMEOUT:.0f} (stopped)", "-"), float("nan")
            else:
                rw, rc, dmax = got
                rref = "-", f"{rw:.1f}", f"{rc:.2f}"
        summary[("reference", n)] = rc if rref[2] != "-" else float("nan")
        rows.append(f"| default (redox gates) | fast (default) | {n} x {n} | {xb.n_nodes} | {len(sch)} | {cold:.3f} | "
                    f"{w:.3f} | {c:.3f} | {goals[n]} | {dmax:.1e} |")
        rows.append(f"| default (redox gates) | reference | {n} x {n} | {xb.n_nodes} | {len(sch)} | {rref[0]} | "
                    f"{rref[1]} | {rref[2]} | {goals[n]} | |")
    for n in (6, 12, 24):
        xb, sch = _frame(n, charge_transfer=None)
        _, cold, _ = _timed(lambda: xb.simulate(sch))
        _, w, c = _best(lambda: xb.simulate(sch), 2)
        rows.append(f"| linear (`charge_transfer=None`) | direct | {n} x {n} | {xb.n_nodes} | {len(sch)} | {cold:.3f} | "
                    f"{w:.3f} | {c:.3f} | {dict({6: 0.05, 24: 2.0}).get(n, '-')} | |")
    # ir_drop_map (Fig. S7 protocol): one nonlinear DC solve per pixel
    ir_rows = ["| array | fast wall (s) | fast CPU (s) | reference wall (s) | reference CPU (s) | max \\|difference\\| |",
               "|---|---|---|---|---|---|"]
    for n in (6, 8, 12):
        xb = Crossbar(ArrayGeometry(rows=n, cols=n))
        a, w, c = _timed(lambda: _ir_drop_nonlinear(xb, method="fast"))
        if n <= 8:
            b, rw, rc = _timed(lambda: _ir_drop_nonlinear(xb, method="reference"))
            ir_rows.append(f"| {n} x {n} | {w:.3f} | {c:.3f} | {rw:.3f} | {rc:.3f} | "
                           f"{np.max(np.abs(a.fraction - b.fraction)):.1e} |")
        else:
            ir_rows.append(f"| {n} x {n} | {w:.3f} | {c:.3f} | not run | not run | |")
    # the default protocol ("array": every pixel at 1 V at once): one DC solve
    arr_rows = ["| array | fast wall (s) | fast CPU (s) | far-pixel share |", "|---|---|---|---|"]
    for n in (6, 12, 24):
        xb = Crossbar(ArrayGeometry(rows=n, cols=n))
        xb._fast_setup()
        a, w, c = _timed(lambda: ir_drop_map(xb))
        arr_rows.append(f"| {n} x {n} | {w:.3f} | {c:.3f} | {100 * a.far_fraction:.1f} % |")
    load1 = os.getloadavg()[0]
    s6 = summary[("reference", 6)] / summary[("fast", 6)]
    s12 = summary[("reference", 12)] / summary[("fast", 12)]
    out = ["## Circuit", "",
           "Default pixel since 2026-12-19: redox gates h = 0.25 V, sheet resistance 0.734 ohm/sq (the "
           "constrained Table 1 fit; the runs before that date are of h = 0.15 V, 1.447 ohm/sq). "
           "One progressive-scan frame (Demo IV, 3 s per step, calibrated level offset, BDF2 with "
           "dt = 0.1 s) by `Crossbar(g).simulate(progressive(V, offset=xb.level_offset()))`. "
           "Goals: default pixel 6 x 6 <= 50 ms, 12 x 12 <= 1 s, 24 x 24 <= 2 s (also timed for the linear "
           "network). The default network has the gap faces (one node per gap; 2026-12-17); the fast solver "
           "orders it by minimum degree or a geometric nested dissection, whichever needs fewer flops (at "
           "24 x 24 nested dissection: 1.3 M flops per factorisation against 18 M; the 24 x 24 frame took "
           "36 s CPU with minimum degree, same run conditions). "
           "The default pixel now uses the fast solver (Newton on the whole sparse network, a compiled "
           "sparse LDL^T refactorised on one fixed ordering; same time grid as before); `method=\"reference\"` is "
           "the former dense-Newton solver. Since 2026-12-17 (session 3 of the circuit) the numeric LDL^T follows "
           "precomputed row patterns of L and, after the first Newton iteration of a time step, refactorises only "
           "the rows above the gates that changed (identical results, 3e-13 V; about 15 % less CPU at 24 x 24 in "
           "the same run as the former code: 4.4-4.5 s against 5.1-5.3 s). Since 2026-12-17 (session 7) the "
           "transient Newton (1) keeps its factors across the sub-steps of a schedule step (a chord Newton: "
           "refactorised, partially, only when an update shrinks less than 3 x), (2) starts from the previous "
           "state at the two sub-steps after a switch (the driven lines moved to their sources; the linear "
           "extrapolation doubled the lines' jump) and from the linear, quadratic, then cubic extrapolation of the "
           "last states inside a step, (3) shifts every pixel island "
           "(the stack between its two gates) and every floating line by the 1-D solve of its own net current "
           "while the update exceeds 10 mV (nodes hung from the rest only through dead-band gates, w = 0.01 V, "
           "which the full Newton approached by ~w per iteration: the ~30 iterations after each switch), (4) "
           "stops at 1e-7 V (was 1e-9; 1e-6 drifts 2e-4 V over a 36 s DPA frame) and accepts a first chord "
           "update from the last contraction rate (CVODE's crate). 24 x 24 counts: "
           f"{summary['stats24']['iterations']} Newton iterations, {summary['stats24']['factorisations']} full and "
           f"{summary['stats24']['partial']} partial factorisations, {summary['stats24']['rows'] / 1e6:.2f} M rows of L "
           f"recomputed; the former Newton in the same run: {summary['former24'][1]['iterations']}, {summary['former24'][1]['factorisations']} full, "
           f"{summary['former24'][1]['partial']} partial, {summary['former24'][1]['rows'] / 1e6:.2f} M rows, {summary['former24'][0]:.2f} s CPU against {summary['former24'][4]:.2f} s "
           f"({summary['former24'][0] / summary['former24'][4]:.1f} x); largest pixel difference {summary['former24'][2]:.1e} V over every time step ({summary['former24'][3]:.1e} V at the end). "
           f"CPU time, fast vs reference: {s6:.0f} x less at 6 x 6, "
           f"{s12:.0f} x less at 12 x 12. Load average {load0:.1f} at the start and {load1:.1f} at the end "
           f"on {os.cpu_count()} cores (this process ran at nice {os.nice(0)} beside the dataset generator): wall times are "
           "several times the CPU times, which are the estimate for an idle machine. The goals are judged on CPU "
           "time here; an idle-machine wall-clock run is still to be done. "
           f"Kernel load (numba cache) or compile at the first call in a process: {w_jit:.2f} s wall, "
           f"{c_jit:.2f} s CPU (a fresh compile takes a few seconds more).", ""] + rows
    out += ["", "`ir_drop_map(xb, protocol=\"pixel\")` with the default pixel (one nonlinear DC solve per pixel, by "
            "the compiled Newton with the transient's cluster shifts since 2026-12-19; the reference is the former "
            "dense Newton, at 12 x 12 not run):", ""] + ir_rows
    out += ["", "`ir_drop_map(xb)`, the default protocol since 2026-12-19 (every pixel at 1 V at once: one DC solve; "
            "the ordering and symbolic factorisation done before timing):", ""] + arr_rows
    # does the time grid take more steps than the accuracy needs? (step ends against dt = 0.0125 s)
    xb6, sch6 = _frame(6)
    ends, cpu = {}, {}
    for dt in (0.4, 0.2, 0.1, 0.05, 0.0125):
        xb = Crossbar(dt=dt)
        tr, _, cpu[dt] = _best(lambda: xb.simulate(sch6, record="steps"), 2)
        ends[dt] = tr.step_end
    dt_rows = ["| dt (s) | CPU (s) | max \\|step ends - dt = 0.0125 s\\| (V) | max \\|step ends - dt = 0.1 s\\| (V) |",
               "|---|---|---|---|"]
    for dt in (0.4, 0.2, 0.1, 0.05):
        dt_rows.append(f"| {dt} | {cpu[dt]:.3f} | {np.max(np.abs(ends[dt] - ends[0.0125])):.1e} | "
                       f"{np.max(np.abs(ends[dt] - ends[0.1])):.1e} |")
    out += ["", "Time grid (6 x 6 frame above, fast solver): the default dt = 0.1 s is ~1e-4 V from the converged "
            "step ends; dt = 0.2 s would stay within 1e-3 V of the present results but saves only ~25 % CPU (Newton "
            "needs more iterations per step), so the grid is unchanged:", ""] + dt_rows
    if shutil.which("ngspice"):
        xb, sch = xb6, sch6
        tr = xb.simulate(sch)
        ref = xb.simulate(sch, method="reference")
        sp, ts, _ = _timed(lambda: run_spice(xb, sch))
        out += ["", f"ngspice -b on the same 6 x 6 frame (default pixel, B-source gates): {ts:.2f} s wall; largest pixel "
                f"difference {np.max(np.abs(sp.final - tr.final)) * 1e3:.3f} mV with the fast solver, "
                f"{np.max(np.abs(sp.final - ref.final)) * 1e3:.3f} mV with the reference one (test limit 10 mV = 1 % "
                "of 1 V; the 0.14 mV of the 2026-12-14 run predate the Gear / itl4 options of the SPICE deck)."]
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    print(run())
