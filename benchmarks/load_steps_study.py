"""The continuation's load-stepping schedules (``solve_sheet(load_steps="v1" | "v2")``) against a
ramp of fine load steps.

The question: which schedule takes the fewest factorisations per random sample, and does it end
on the branch the quasi-static ramp reaches? Each random sample of the paper's sampler (seeds
given on the command line, 12 samples each) is solved from flat with a fine schedule (first
increment 0.01, at most 0.02: the reference ramp) and with each named schedule (the two run in
turn on each sample, twice each, best time kept: this VM has slow spells). A sample is "off the
fine ramp" when its grid heights differ from the reference's by more than 0.5 mm somewhere (a
different branch; on a branch the equilibria agree to the Newton tolerance). CPU-heavy (about
10 minutes on 2 cores for 48 samples): not part of ``benchmarks/run.py``. Usage::

    python benchmarks/load_steps_study.py [seed,seed,...]      # default 123,99,5,77

Writes ``docs/benchmarks/fem_load_steps.md`` (then ``python benchmarks/run.py --assemble``).
"""
import sys
import time
from pathlib import Path

import numpy as np

from parmslab import ArrayGeometry
from parmslab.dataset import sample_voltages
from parmslab.fem import solve_sheet
from parmslab.fem.linalg import solver_info
from parmslab.fem.solver import LOAD_STEPS, NewtonOptions

ROOT = Path(__file__).resolve().parents[1]
FINE = dict(first_step=0.01, max_step=0.02, min_step=1e-3)     # fixed: not the defaults' min_step
PER_SEED = 12
READING = ("Reading (2026-12-24): `v2` takes 13 % fewer factorisations per sample at the median ratio (72 against 92 at the median, 10 % fewer in all) and 18 % fewer Newton iterations, so 0.82 x the time at the median; it ends off the fine ramp on 4 samples against `v1`'s 5, and the two schedules end on different branches on 3 of 48. Where the gain comes from: the first increment 0.06 fails on some samples (one wasted attempt: samples 9 and 10 of seed 123 in the traces); load steps of 7-8 Newton iterations now let the increment grow; a chord step is kept only while the corrections shrink 5 x per step, so fewer chord steps stall. Samples that pass a limit point are not faster (their cost is the approach to the limit point and the damped Newton past it). The times of this run include slow spells of this VM (v1 median 3.2 s here, 2.2-2.3 s in quiet runs of seed 123); the factorisation counts are the machine-independent figure. Tried the same day and not adopted (24 samples, seeds 123 and 99): a quadratic predictor through the last two equilibria (6 % more factorisations, one branch change), reusing the last load step's factorisation for the first Newton step of the next (5x more), a looser or tighter path tolerance (1e-3: 4 % more; 1e-5: 3 % more), growing after at most 9-10 iterations (as few factorisations, one more branch change), the mixed integration point Newton on top (`mixed=1`: 13 % fewer factorisations but a slower iteration and one more branch change), and preconditioning the fresh Hessian by the stale factorisation (PCG: 30-100 iterations for 1e-2, the Hessian changes too much between Newton iterates for a Krylov correction to pay).")


READING_V3 = ("Reading (2026-12-24, session 27): `v3` is `v2` with `min_step` 0.005 instead of 0.001, the increment "
              "below which a failing load step counts as a limit point and the damped Newton takes over. Where "
              "the factorisations of a sample that snaps go (24 samples of seeds 123 and 99, traced): the damped "
              "Newton 15 % of all (25-74 per snap), the failed increments 16 % of the Newton iterations (most "
              "are 2-4 iteration blow-ups past the limit point; the bisection down to 0.001 halves the failing "
              "increment 7-8 times). Measured before adoption on the same 48 samples as this table: 0.003, "
              "0.005 and 0.008 took 6 %, 12 % and 14 % fewer factorisations than v2, only on the samples that "
              "snap, with the same branch as v2 on every sample; 0.008 also turned two hard load steps of "
              "samples that do not snap into damped-Newton passes (branch labels ramp -> ramp+snap, same "
              "equilibria, more factorisations), 0.005 changed no label. Under v3 the damped Newton aims at the "
              "load 4 min_step = 0.02 past the last equilibrium (v2: 0.004), and the ramp resumes from there "
              "with that increment. Tried and not adopted the same "
              "day: restarting v2's increment after a snap at 0.01 or 0.03 instead of 0.004 (0.3 % either "
              "way), a trust radius of 4 or 8 mm for the damped Newton (it does not bind: the same counts), "
              "and giving up a Newton attempt once its corrections grew 3 or 4 times (47 % and 20 % more "
              "factorisations: a converging load step's corrections also grow).")


def _solve(V, g, **kw):
    t = time.perf_counter()
    s = solve_sheet(V, geometry=g, stability=False, **kw)
    return s, time.perf_counter() - t


def run(seeds=(123, 99, 5, 77)) -> str:
    g = ArrayGeometry()
    V = np.concatenate([sample_voltages(PER_SEED, "paper", sd, g) for sd in seeds])
    solve_sheet(np.zeros(g.shape), geometry=g, stability=False)          # compile / load the kernels
    names = list(LOAD_STEPS)
    res = {nm: dict(fac=[], it=[], sec=[], off=[], snap=[]) for nm in names}
    ref_snaps = 0
    pairs = list(zip(names[:-1], names[1:]))             # each schedule against the one before it
    differ = {p: [] for p in pairs}
    for k in range(len(V)):
        ref, _ = _solve(V[k], g, options=NewtonOptions(**FINE))
        zr = ref.grid(20)[..., 2]
        ref_snaps += "snap" in ref.branch
        zs = {}
        order = names if k % 2 == 0 else names[::-1]
        best = {nm: np.inf for nm in names}
        last = {}
        for _rep in range(2):
            for nm in order:
                last[nm], sec = _solve(V[k], g, load_steps=nm)
                best[nm] = min(best[nm], sec)
        for nm in names:     # the counters of the last solve (deterministic but for round-off)
            s, r = last[nm], res[nm]
            r["fac"].append(s.factorizations)
            r["it"].append(s.iterations)
            r["sec"].append(best[nm])
            zs[nm] = s.grid(20)[..., 2]
            r["off"].append(float(np.abs(zs[nm] - zr).max()) > 0.5)
            r["snap"].append("snap" in s.branch)
        for a, b in pairs:
            differ[(a, b)].append(float(np.abs(zs[a] - zs[b]).max()) > 0.5)
        print(k, " | ".join(f"{nm} {res[nm]['sec'][-1]:.2f} s {res[nm]['fac'][-1]} fac off {res[nm]['off'][-1]}"
                            for nm in names), flush=True)
    n = len(V)
    out = ["## FEM: load-stepping schedules against a fine ramp", "",
           f"Script: `python benchmarks/load_steps_study.py {','.join(map(str, seeds))}`: {n} random samples of the "
           f"paper's sampler ({PER_SEED} per seed), default mesh, {solver_info()}, no stability check. Reference: "
           f"the ramp with increments of at most 0.02 (first 0.01), which passes limit points where a quasi-static "
           f"load passes them; {ref_snaps} of its {n} ramps passed one. Schedules (`parmslab.fem.solver.LOAD_STEPS`): "
           + "; ".join(f"`{nm}` {LOAD_STEPS[nm]}" for nm in names) + ". Times: the best of two solves, the "
           "schedules in turn per sample.", "",
           "| schedule | factorisations: median / mean / sum | Newton iterations: sum | time: median / mean [s] | "
           "within 2 s | passed a limit point | off the fine ramp |", "|---|---|---|---|---|---|---|"]
    for nm in names:
        r = res[nm]
        fac, sec = np.array(r["fac"]), np.array(r["sec"])
        off = [i for i in range(n) if r["off"][i]]
        out.append(f"| `{nm}` | {np.median(fac):.0f} / {fac.mean():.0f} / {fac.sum()} | {sum(r['it'])} | "
                   f"{np.median(sec):.2f} / {sec.mean():.2f} | {int(np.sum(sec <= 2.0))} of {n} | "
                   f"{sum(r['snap'])} | {len(off)} ({', '.join(map(str, off)) or 'none'}) |")
    out.append("")
    for a, b in pairs:
        f0, f1 = (np.array(res[nm]["fac"], float) for nm in (a, b))
        d = differ[(a, b)]
        out.append(f"`{b}` against `{a}`: median factorisation ratio {np.median(f1 / f0):.2f} (sum {f1.sum() / f0.sum():.2f}), "
                   f"median time ratio {np.median(np.array(res[b]['sec']) / np.array(res[a]['sec'])):.2f}; "
                   f"the two end more than 0.5 mm apart on {sum(d)} of {n} samples "
                   f"({', '.join(str(i) for i in range(n) if d[i]) or 'none'}).")
        out.append("")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    seeds = tuple(int(a) for a in sys.argv[1].split(",")) if len(sys.argv) > 1 else (123, 99, 5, 77)
    text = run(seeds)
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from run import write_section
    write_section("fem_load_steps", text + "\n" + READING + "\n\n" + READING_V3 + "\n")
    print(text)
