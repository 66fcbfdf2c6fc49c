"""Time against accuracy of the two shells on the FEM benchmark's 12 random samples.

CPU-heavy (about 15 min on the 2 cores): not part of ``benchmarks/run.py``. Usage::

    python benchmarks/element_cost.py [n_samples]        # default 12; the solver's default threads

Writes ``docs/benchmarks/fem_elements_cost.md`` (then ``python benchmarks/run.py --assemble``).
For each sample of the paper sampler (seed 123, the samples of ``bench_fem.py``) it solves the
triangle shell at h = 1.5 mm (the default) and 1.0 mm and the spline shell at h = 1.5 mm, each
ramped from flat with the stability check (as ``bench_fem.py`` times them), and compares their
20 x 20 grids with references of both elements at h = 0.75 mm. Both element loops are compiled
(``parmslab.fem.kernel``; the spline's since 2026-12-23).
"""
import sys
import time
from pathlib import Path

import numpy as np

from parmslab import ArrayGeometry
from parmslab.dataset import sample_voltages
from parmslab.fem import solve_sheet
from parmslab.fem.linalg import default_backend, threads

ROOT = Path(__file__).resolve().parents[1]
RUNS = (("triangle", 1.5, 2), ("triangle", 1.0, 2), ("spline", 1.5, 1))
REFS = (("triangle", 0.75, 4), ("spline", 0.75, 1))
#: what the run of 2026-12-23 showed (kept with the table; re-read them against a new run)
FINDINGS = """Findings (measured 2026-12-23 beside this table, AMD EPYC VM; the FEM section's figures were measured on
an Intel Xeon VM in an earlier session, about 1.5x faster: sample 0 at the default mesh took 2.4 s there and 3.6 s here):
* **Same cost at h = 1.5 mm.** With both loops compiled, the spline shell costs what the triangle shell does per
  sample (median 7.0 against 7.3 s; it is faster on the snap samples, 9.8-19.3 against 18.3-26.9 s), and
  neither meets the 2 s target on this machine. The triangle shell at h = 1.0 mm is about 3x slower.
* **Accuracy.** Against its own h = 0.75 mm solution the spline at 1.5 mm is 2x closer than the triangle shell
  at 1.5 mm is to its own (median max grid error 0.26 against 0.55 mm), and it stays on the refined meshes'
  branch on all 12 samples; the triangle shell's default mesh takes another branch on sample 6 (6.9 mm). Against
  the *other* element's reference both are about 0.5-0.8 mm off, because the two h = 0.75 mm references still
  differ by 0.28 mm (median): the continuum limit is known to about 0.3 mm on the grid.
* So the spline shell is the better-converged choice at equal cost; the default stays the triangle shell because
  it made the shipped dataset (6000 samples, 33 worker-hours), whose labels a change of element would move by
  about the figures above."""


def _solve(V, g, el, h, ge, stability=True):
    t = time.perf_counter()
    s = solve_sheet(V, geometry=g, h=h, gap_elements=ge, element=el, stability=stability)
    return dict(z=s.grid(20)[..., 2], sec=time.perf_counter() - t, it=s.iterations, branch=s.branch,
                hr=s.height_range())


def main(argv):
    n = int(argv[0]) if argv else 12
    g = ArrayGeometry()
    Vs = sample_voltages(n, "paper", 123, g)
    for el, h, ge in RUNS:                                   # compile / load the kernels, cache the models
        solve_sheet(np.zeros(g.shape), geometry=g, h=h, gap_elements=ge, element=el, stability=False)
    res = []
    for k in range(n):
        r = {(el, h): _solve(Vs[k], g, el, h, ge) for el, h, ge in RUNS}
        r.update({(el, h): _solve(Vs[k], g, el, h, ge, stability=False) for el, h, ge in REFS})
        res.append(r)
        print(k, {key: (round(v["sec"], 2), v["it"]) for key, v in r.items()}, flush=True)
    out = ["## FEM: time against accuracy of the two shells (12 random samples)", "",
           f"Script: `python benchmarks/element_cost.py` ({threads()} solver threads, {default_backend()}; "
           "both element loops compiled). Samples 0-{} of the paper sampler (seed 123, as `bench_fem.py`), "
           "ramped from flat, stability check included. Grid error = max |z| difference on the 20 x 20 grid "
           "against each element's h = 0.75 mm solution (the two references differ by the median in the "
           "last row: what neither element has converged).".format(n - 1), "",
           "| run | wall time per sample: median / mean / max [s] | Newton iterations (median) | "
           "grid error vs triangle 0.75: median / max [mm] | vs spline 0.75: median / max [mm] | "
           "samples on the references' branch |", "|---|---|---|---|---|---|"]
    tri_ref = [r[("triangle", 0.75)]["z"] for r in res]
    spl_ref = [r[("spline", 0.75)]["z"] for r in res]
    for el, h, _ in RUNS:
        sec = np.array([r[(el, h)]["sec"] for r in res])
        its = np.array([r[(el, h)]["it"] for r in res])
        et = np.array([np.abs(r[(el, h)]["z"] - zt).max() for r, zt in zip(res, tri_ref)])
        es = np.array([np.abs(r[(el, h)]["z"] - zs).max() for r, zs in zip(res, spl_ref)])
        same = int(np.sum(np.minimum(et, es) < 1.0))
        out.append(f"| {el}, h = {h:g} mm | {np.median(sec):.1f} / {sec.mean():.1f} / {sec.max():.1f} | "
                   f"{np.median(its):.0f} | {np.median(et):.3f} / {et.max():.3f} | {np.median(es):.3f} / "
                   f"{es.max():.3f} | {same} of {n} |")
    d = np.array([np.abs(a - b).max() for a, b in zip(tri_ref, spl_ref)])
    out.append(f"| the references against each other | | | | {np.median(d):.3f} / {d.max():.3f} (triangle 0.75 "
               "vs spline 0.75) | |")
    out += ["", "Per sample (wall time [s] / grid error vs the nearer reference [mm]):", "",
            "| sample | " + " | ".join(f"{el} {h:g}" for el, h, _ in RUNS) + " | branch (triangle 1.5) |",
            "|---|" + "---|" * (len(RUNS) + 1)]
    for k, r in enumerate(res):
        cells = []
        for el, h, _ in RUNS:
            e = min(np.abs(r[(el, h)]["z"] - tri_ref[k]).max(), np.abs(r[(el, h)]["z"] - spl_ref[k]).max())
            cells.append(f"{r[(el, h)]['sec']:.1f} / {e:.2f}")
        out.append(f"| {k} | " + " | ".join(cells) + f" | {r[('triangle', 1.5)]['branch']} |")
    out += ["", FINDINGS]
    from benchmarks.run import write_section
    text = "\n".join(out) + "\n"
    write_section("fem_elements_cost", text)
    print(text)


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    main(sys.argv[1:])
