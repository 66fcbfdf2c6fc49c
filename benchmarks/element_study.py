"""The two discretisations of the sheet's shell side by side: the triangle shell (the default, which
made the shipped dataset) and the quadratic B-spline shell (``solve_sheet(element="spline")``).

CPU-heavy (about 30 min on one core of the AVX2 machine, 6 min on two of the AVX-512 one): not part
of ``benchmarks/run.py``. Usage::

    python benchmarks/element_study.py [n_samples]   # default 12

Writes ``docs/benchmarks/fem_elements.md`` (then ``python benchmarks/run.py --assemble``):

* sample 0 of the paper sampler (seed 123, the FEM benchmark's sample 0) at full amplitude on a
  sequence of meshes of each element: height range, its change on halving h, the grid error
  against the element's own finest mesh and against the other element's finest;
* samples 0..n-1 on h = 1.5 and 0.75 mm of both: the height range's change on halving h (the issue's
  criterion: < 1 %), the grid error on halving h, and the two elements' 0.75 mm solutions against
  each other;
* the cost of one Newton iteration at the default h = 1.5 mm: DOFs, Hessian non-zeros, numeric
  factorisation (PARDISO when present), the element loop (compiled for both since 2026-12-23).
"""
import sys
import time
from pathlib import Path

import numpy as np

from parmslab import ArrayGeometry
from parmslab.dataset import sample_voltages
from parmslab.fem import solve_sheet
from parmslab.fem.linalg import Factoriser, default_backend, threads
from parmslab.fem.sheet import sheet_model
from parmslab.fem.spline import spline_model

ROOT = Path(__file__).resolve().parents[1]
# the triangle shell's default mesh has 1 element per half gap since 2026-12-24 (2 before)
LEVELS = {"triangle": ((1.5, 1), (1.0, 1), (0.75, 2), (0.5, 3)),
          "spline": ((3.0, 1), (1.5, 1), (1.0, 1), (0.75, 1))}


def _solve(V, g, el, h, ge):
    t = time.perf_counter()
    s = solve_sheet(V, geometry=g, h=h, gap_elements=ge, element=el, stability=False)
    dof = 3 * (len(s.state) if s.state is not None else s.mesh.n_nodes)
    return dict(z=s.grid(20)[..., 2], hr=s.height_range(), it=s.iterations, fac=s.factorizations,
                sec=time.perf_counter() - t, branch=s.branch, dof=dof)


def _cost(g, V):
    rows = []
    for el in ("triangle", "spline"):
        if el == "triangle":
            mdl = sheet_model(g, 1.5)
            b0 = mdl.natural_curvature(V, 0.0118)
        else:
            mdl = spline_model(g, 1.5)
            b0 = mdl.natural_curvature(V, 0.0118)
        sh = mdl.shell
        x = sh.reference()
        x[:, 2] += 0.01 * np.sin(x[:, 0] / 3.0) * (np.abs(x[:, 0]) > 1.2)
        sh.gradient_hessian(x, b0)
        t = time.perf_counter()
        for _ in range(3):
            _, _, K = sh.gradient_hessian(x, b0)
        ta = (time.perf_counter() - t) / 3
        f = Factoriser()
        f.factor(K)
        ts = []
        for _ in range(5):
            t = time.perf_counter()
            f.factor(K)
            ts.append(time.perf_counter() - t)
        from parmslab.fem.kernel import use_kernel
        loop = "numba kernel" if use_kernel() else "NumPy"
        rows.append(f"| {el} | {K.shape[0]} | {K.nnz} | {1e3 * min(ts):.1f} | {1e3 * ta:.1f} ({loop}) |")
    return rows


def main(argv):
    n = int(argv[0]) if argv else 12
    g = ArrayGeometry()
    Vs = sample_voltages(max(n, 1), "paper", 123, g)
    out = ["## FEM: the triangle shell against the spline shell (two discretisations of one model)", "",
           f"Script: `python benchmarks/element_study.py {n}` ({threads()} solver threads). "
           "Both minimise the same energy (St Venant-Kirchhoff membrane, Koiter bending with the natural "
           "curvature of the thermal analogy, geometrically exact) with the same Newton continuation "
           "ramped from flat. The triangle shell (`element=\"triangle\"`, the default, which made the "
           "shipped dataset) is rotation-free with a six-node curvature stencil; the spline shell "
           "(`element=\"spline\"`, `parmslab.fem.spline`) is a C1 quadratic B-spline surface with knot "
           "lines on every pixel edge, gap centre and pin edge, 2 x 2 Gauss points per knot cell and the "
           "pin patch clamped exactly.", ""]
    # ---- convergence of sample 0
    V0 = Vs[0]
    res = {el: [(h, ge, _solve(V0, g, el, h, ge)) for h, ge in LEVELS[el]] for el in ("triangle", "spline")}
    fin = {el: res[el][-1][2]["z"] for el in res}
    out += ["### Sample 0 at full amplitude on a sequence of meshes", "",
            "| element | h [mm] | DOFs | height range [mm] | change on halving h | grid z vs own finest: max [mm] "
            "| vs the other element's finest: max [mm] | Newton iterations | time [s] |",
            "|---|---|---|---|---|---|---|---|---|"]
    for el in ("triangle", "spline"):
        other = "spline" if el == "triangle" else "triangle"
        hr = {h: r["hr"] for h, _, r in res[el]}
        for h, ge, r in res[el]:
            ch = f"{abs(hr[h] - hr[h / 2]) / hr[h / 2]:.2%}" if h / 2 in hr else ""
            own = np.abs(r["z"] - fin[el]).max()
            oth = np.abs(r["z"] - fin[other]).max()
            out.append(f"| {el} | {h:g} | {r['dof']} | {r['hr']:.3f} | {ch} | {own:.3f} | {oth:.3f} | "
                       f"{r['it']} | {r['sec']:.1f} |")
    # ---- several samples
    out += ["", f"### Samples 0-{n - 1} (paper sampler, seed 123) on h = 1.5 and 0.75 mm", "",
            "| sample | triangle: grid max on halving h [mm] | spline: grid max on halving h [mm] | "
            "spline 0.75 vs triangle 0.75: max [mm] | height range tri 1.5 / 0.75, spline 1.5 / 0.75 [mm] | "
            "height-range change on halving h: triangle, spline | time at 1.5 mm: triangle, spline [s] | "
            "branches |", "|---|---|---|---|---|---|---|---|"]
    st, ss, sx, ct, cs, tt, ts = [], [], [], [], [], [], []
    for k in range(n):
        r = {(el, h): (res[el][[lv[0] for lv in LEVELS[el]].index(h)][2] if k == 0 else _solve(Vs[k], g, el, h, ge))
             for el, h, ge in (("triangle", 1.5, 1), ("triangle", 0.75, 2), ("spline", 1.5, 1), ("spline", 0.75, 1))}
        a = np.abs(r[("triangle", 1.5)]["z"] - r[("triangle", 0.75)]["z"]).max()
        b = np.abs(r[("spline", 1.5)]["z"] - r[("spline", 0.75)]["z"]).max()
        c = np.abs(r[("spline", 0.75)]["z"] - r[("triangle", 0.75)]["z"]).max()
        st.append(a), ss.append(b), sx.append(c)
        for el, acc in (("triangle", ct), ("spline", cs)):
            acc.append(abs(r[(el, 1.5)]["hr"] - r[(el, 0.75)]["hr"]) / r[(el, 0.75)]["hr"])
        tt.append(r[("triangle", 1.5)]["sec"]), ts.append(r[("spline", 1.5)]["sec"])
        br = "/".join(sorted({v["branch"] for v in r.values()}))
        out.append(f"| {k} | {a:.3f} | {b:.3f} | {c:.3f} | {r[('triangle', 1.5)]['hr']:.2f} / "
                   f"{r[('triangle', 0.75)]['hr']:.2f}, {r[('spline', 1.5)]['hr']:.2f} / {r[('spline', 0.75)]['hr']:.2f} | "
                   f"{ct[-1]:.2%}, {cs[-1]:.2%} | {tt[-1]:.1f}, {ts[-1]:.1f} | {br} |")
        print(out[-1], flush=True)
    out += ["", f"Median grid error on halving h from 1.5 mm: triangle {np.median(st):.3f} mm, spline "
            f"{np.median(ss):.3f} mm; the two elements at 0.75 mm differ by {np.median(sx):.3f} mm (median max). "
            f"Height-range change on halving h below 1 %: triangle {sum(c < 0.01 for c in ct)} of {n}, spline "
            f"{sum(c < 0.01 for c in cs)} of {n} (median {np.median(ct):.2%} and {np.median(cs):.2%}). Time per "
            f"sample at h = 1.5 mm without the stability check: median triangle {np.median(tt):.1f} s, spline "
            f"{np.median(ts):.1f} s."]
    # ---- cost
    out += ["", f"### Cost of one Newton iteration at h = 1.5 mm ({threads()} threads, {default_backend()})", "",
            "| element | free DOFs | Hessian non-zeros | numeric factorisation [ms] | energy + gradient + Hessian [ms] |",
            "|---|---|---|---|---|"] + _cost(g, V0)
    out += ["", "Findings (session 18, the branch and plate items; rerun 2026-12-24 on 12 samples, the rest):",
            "* **The height-range criterion is not the element's.** The issue's < 1 % change of the height range "
            "on halving h holds at h = 1.5 mm on 3 of 12 samples with either element (median change 1.45 % for the "
            "triangle shell, 1.70 % for the spline): the height range is the extreme of the surface at a free "
            "corner, and it moves by 1-4 % between h = 1.5 and 0.75 mm with both discretisations. Sample 0, on "
            "which the spline passes (0.87 %) and the triangle shell does not (1.73 %), is not typical; neither "
            "element meets the criterion at the default h.",
            "* **The grid converges 2x faster with the spline**: median max grid change on halving h 0.26 mm "
            "against 0.55 mm, and the spline's two meshes stay on one branch on every sample; the triangle "
            "shell's default mesh misses the snap of sample 6 (15.6 mm height range) that its 0.75 mm mesh "
            "takes (13.8 mm), and both spline meshes end on a third shape (24.8 and 25.2 mm). So the mesh "
            "decides the branch of some snap samples: a bound of what any model of the data can reach, beside "
            "the voltage multistability of `models.md`.",
            "* **Cost.** Since 2026-12-24 the spline's element loop sums each knot cell's Gauss points before "
            "the scatter (`parmslab.fem.kernel`), 1.65x faster: one Newton iteration costs 7.1 + 7.8 ms "
            "(factorisation + assembly) against the triangle shell's 6.0 + 3.8 ms (table above), and a sample "
            "1.5 s against 1.0 s at the median; the samples where the spline passes a limit point that the "
            "triangle shell's default mesh does not (6, 7) take 5-6 s.",
            "* **Large rotations**: a strip clamped across its width with a uniaxial natural curvature rolls "
            "into the exact arcs to within 0.001-0.02 mm at h = 0.5 mm up to a full turn of each half "
            "(`tests/test_fem_spline.py`). The quadratic spline **locks in membrane** on tight rolls at "
            "coarse h: a half turn of radius 5.7 mm is 0.62 mm off at h = 1.5 and 0.13 mm at h = 1.0 with "
            "2 x 2 Gauss points, 4.4 and 1.3 mm with the full 3 x 3 rule (hence 2 x 2). A cubic spline is "
            "the known cure.",
            "* **Branches on small arrays**: at coarse h the spline can follow another branch of the ramp "
            "than every finer mesh of both elements (2 x 2 sheet, 0.45-0.5 V: a cylinder along the other "
            "axis, 5.1 against 2.7 mm at h = 1.5; 1 x 2 strip, h = 1.0: 7.2 against 5.8 mm), where the "
            "triangle shell at the same h stays on the fine meshes' branch. Both are equilibria (the coarse "
            "one has the lower energy); the ramp's choice at a bifurcation is what the discretisation "
            "perturbs.",
            "* **Linear plate** (1e-4 V, against scikit-fem's Morley plate at h = 0.375 mm): the spline is "
            "1.4 % of max |z| off at h = 1.5 and 0.75 % at 0.75; the triangle shell 1.5 % at its default mesh.",
            "* So the spline is an independent cross-check of the large-deformation sheet and the better-"
            "converged surface at equal h, not the default: it costs 1.5x per sample, it does not meet the "
            "height-range criterion more often, and the shipped dataset and models are the triangle shell's."]
    text = "\n".join(out) + "\n"
    from run import write_section            # benchmarks/run.py: every page ends with its machine line
    write_section("fem_elements", text)
    print(text)


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    main(sys.argv[1:])
