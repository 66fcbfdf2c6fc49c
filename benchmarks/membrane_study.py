"""The triangle shell's two membranes side by side: the constant-strain triangle (``membrane="cst"``,
the default, which made the shipped dataset) and the quadratic patch gradient at the centroid
(``membrane="patch"``, the one-point EBST of Flores & Onate 2005).

The question: is the CST membrane what keeps the default mesh (h = 1.5 mm) from the issue's
"< 1 % change of the height range on halving h"? CPU-heavy (about 25 min on one core): not part of
``benchmarks/run.py``. Usage::

    PARMSLAB_SOLVER_THREADS=1 python benchmarks/membrane_study.py [n_samples]   # default 7

Writes ``docs/benchmarks/fem_membrane.md`` (then ``python benchmarks/run.py --assemble``):

* samples 0..n-1 of the paper sampler (seed 123, the FEM benchmark's samples) at full amplitude on
  h = 1.5 and 0.75 mm with both membranes: height range and its change on halving h, the grid
  error against the same membrane's 0.75 mm solution, branches, Newton iterations;
* the 2 x 2 sheet of ``tests/test_fem.py`` (margin 3 mm) on h = 1.5, 0.75 and 0.5 mm.
"""
import sys
import time
from pathlib import Path

import numpy as np

from parmslab import ArrayGeometry
from parmslab.dataset import sample_voltages
from parmslab.fem import solve_sheet

ROOT = Path(__file__).resolve().parents[1]
MEMBRANES = ("cst", "patch")


def _solve(V, g, h, ge, membrane):
    t = time.perf_counter()
    s = solve_sheet(V, geometry=g, h=h, gap_elements=ge, membrane=membrane, stability=False)
    return dict(z=s.grid(20)[..., 2], hr=s.height_range(), it=s.iterations, sec=time.perf_counter() - t,
                branch=s.branch)


def _sheet_rows(n: int) -> tuple[list[str], dict]:
    g = ArrayGeometry()
    V = sample_voltages(12, "paper", 123, g)[:n]
    rows, tally = [], {"hr_better": 0, "hr_worse": 0, "grid_better": 0, "grid_worse": 0,
                       "hr_pass": {m: 0 for m in MEMBRANES}}
    for k, v in enumerate(V):
        r = {(m, h): _solve(v, g, h, ge, m) for m in MEMBRANES for h, ge in ((1.5, 2), (0.75, 4))}
        cells, ch, gm = [], {}, {}
        for m in MEMBRANES:
            a, b = r[m, 1.5], r[m, 0.75]
            ch[m] = abs(a["hr"] - b["hr"]) / b["hr"]
            gm[m] = float(np.abs(a["z"] - b["z"]).max())
            tally["hr_pass"][m] += ch[m] < 0.01
            cells.append(f"{a['hr']:.2f} / {b['hr']:.2f} ({ch[m]:.2%})")
        for m in MEMBRANES:
            cells.append(f"{gm[m]:.3f}")
        fine = float(np.abs(r["cst", 0.75]["z"] - r["patch", 0.75]["z"]).max())
        br = ", ".join(f"{r[m, h]['branch']}" for m in MEMBRANES for h in (1.5, 0.75))
        its = ", ".join(str(r[m, 1.5]["it"]) for m in MEMBRANES)
        rows.append(f"| {k} | " + " | ".join(cells) + f" | {fine:.3f} | {br} | {its} |")
        # "better" / "worse" beyond a 10 % margin (smaller differences are a tie)
        for key, d in (("hr", ch), ("grid", gm)):
            if d["patch"] < 0.9 * d["cst"]:
                tally[f"{key}_better"] += 1
            elif d["patch"] > 1.1 * d["cst"]:
                tally[f"{key}_worse"] += 1
    return rows, tally


def _small_rows() -> list[str]:
    g = ArrayGeometry(rows=2, cols=2, margin=3.0)
    V = np.array([[1.0, -0.6], [0.3, 0.8]])
    levels = ((1.5, 2), (0.75, 4), (0.5, 6))
    out = []
    for m in MEMBRANES:
        r = [_solve(V, g, h, ge, m) for h, ge in levels]
        hr = [x["hr"] for x in r]
        err = [float(np.abs(x["z"] - r[-1]["z"]).max()) for x in r[:2]]
        out.append(f"| {m} | " + " / ".join(f"{x:.3f}" for x in hr) + f" | {abs(hr[0] - hr[1]) / hr[1]:.2%} | "
                   f"{err[0]:.3f} / {err[1]:.3f} |")
    return out


#: what the tables showed when measured (2026-12-24, AMD EPYC VM), beside them
FINDINGS = [
    "Reading (2026-12-24):",
    "* **Not the cause.** The patch membrane helps some samples' height range (sample 4: 1.25 % -> 0.09 %) "
    "and hurts others' (sample 5: 0.61 % -> 2.64 %; the 2 x 2 sheet: 0.19 % -> 1.35 %). On the grid it is "
    "closer to its own refined mesh on 3 samples and on the 2 x 2 sheet (0.34 -> 0.18 mm), further on 2. "
    "So the default mesh's error is not the membrane's: in both membranes the grid error grows "
    "steadily from the pin outwards (an integrated rotation error), and on sample 0 it falls about 5x "
    "from h = 1.5 to 1.0 mm with either (0.79 -> 0.17 and 0.62 -> 0.12 mm against h = 0.5). So `\"cst\"` stays the default, and the dataset it made stays consistent with "
    "the solver.",
    "* **One shell.** At 0.75 mm the two membranes agree to 0.05-0.48 mm on the grid on the samples that "
    "share a branch, and at small voltages (bending only) they give one plate (`tests/test_fem.py`).",
    "* **Branches.** On sample 6 (a snap sample) the patch membrane's 0.75 mm mesh ends at a height range "
    "of 25.5 mm, on the branch of both spline meshes (24.8 and 25.2 mm, `fem_elements.md`), where the cst "
    "membrane's meshes end at 15.0 and 19.1 mm. The membrane's interpolation, like the mesh, moves the "
    "ramp's choice at a bifurcation: another face of the label noise of `label_noise.md`.",
    "* **Cost.** The same Newton iterations within the run-to-run spread, except where the path changes "
    "branch (sample 1: 187 -> 269, a snap; sample 6: 279 -> 131, none); the per-iteration cost is equal "
    "(the compiled loop runs over the 6-node stencil in both; sample 0: 7.8 and 7.6 s on one thread).",
]


def main(argv: list[str]) -> None:
    n = int(argv[0]) if argv else 7
    rows, t = _sheet_rows(n)
    out = ["## FEM: the triangle shell's membrane, CST against the quadratic patch", "",
           "Script: `PARMSLAB_SOLVER_THREADS=1 python benchmarks/membrane_study.py` (about 25 min on one core). "
           "`solve_sheet(membrane=...)`: `\"cst\"` (the default, which made the shipped dataset) takes the "
           "membrane strain from the triangle's own linear interpolation; `\"patch\"` from the gradient at "
           "the centroid of the quadratic through the six stencil nodes, the quadratic the curvature already "
           "comes from (the one-point EBST of Flores & Onate 2005). The question: is the CST's membrane "
           "(locking on doubly curved shapes) what keeps the default mesh from the issue's < 1 % change of "
           "the height range on halving h?", "",
           f"### Samples 0-{n - 1} (paper sampler, seed 123) at full amplitude, h = 1.5 and 0.75 mm", "",
           "| sample | cst: height range 1.5 / 0.75 mm (change) | patch: height range 1.5 / 0.75 mm (change) | "
           "cst: grid max on halving h [mm] | patch: grid max on halving h [mm] | cst vs patch at 0.75: grid "
           "max [mm] | branches (cst 1.5, 0.75; patch 1.5, 0.75) | Newton iterations at 1.5 (cst, patch) |",
           "|---|---|---|---|---|---|---|---|"] + rows + [
           "",
           f"Height-range change < 1 % on halving: cst {t['hr_pass']['cst']} of {n}, patch {t['hr_pass']['patch']} "
           f"of {n}. Against cst (a tie within 10 %), patch's height-range change is smaller on "
           f"{t['hr_better']} and larger on {t['hr_worse']} samples; its grid error on halving is smaller on "
           f"{t['grid_better']} and larger on {t['grid_worse']}.", "",
           "### The 2 x 2 sheet of `tests/test_fem.py` (margin 3 mm, V = [[1, -0.6], [0.3, 0.8]])", "",
           "| membrane | height range at h = 1.5 / 0.75 / 0.5 mm | change on halving 1.5 | grid max vs own 0.5 mm at "
           "1.5 / 0.75 [mm] |",
           "|---|---|---|---|"] + _small_rows() + ["", *FINDINGS]
    text = "\n".join(out) + "\n"
    from run import write_section            # benchmarks/run.py: every page ends with its machine line
    write_section("fem_membrane", text)
    print(text)


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    main(sys.argv[1:])
