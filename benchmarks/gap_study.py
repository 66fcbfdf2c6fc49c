"""The default mesh's elements across the gaps: one per half gap (the default since 2026-12-24)
against two (the default before, which made ``data/dataset``).

The question: does the coarser gap resolution lose accuracy? Each sample of the FEM benchmark
(paper sampler, seed 123) at full amplitude is solved on h = 1.5 mm with 1 and with 2 elements per
half gap, and on a reference mesh finer than both (h = 0.75 mm, 4 per half gap); the table gives
each coarse mesh's grid error against the reference, its height range, time, factorisations and
branch. CPU-heavy (about 12 min on 2 cores): not part of ``benchmarks/run.py``. Usage::

    python benchmarks/gap_study.py [n_samples]      # default 12

Writes ``docs/benchmarks/fem_gap.md`` (then ``python benchmarks/run.py --assemble``).
"""
import sys
import time
from pathlib import Path

import numpy as np

from parmslab import ArrayGeometry
from parmslab.dataset import sample_voltages
from parmslab.fem import solve_sheet
from parmslab.fem.linalg import solver_info, threads

ROOT = Path(__file__).resolve().parents[1]
MESHES = ((1.5, 2), (1.5, 1), (0.75, 4))     # (h mm, elements per half gap); the last is the reference


def _solve(V, g, h, ge):
    t = time.perf_counter()
    s = solve_sheet(V, geometry=g, h=h, gap_elements=ge, stability=False)
    return dict(z=s.grid(20)[..., 2], hr=s.height_range(), fac=s.factorizations, sec=time.perf_counter() - t,
                branch=s.branch, nodes=s.mesh.n_nodes)


def run(n: int = 12) -> str:
    g = ArrayGeometry()
    V = sample_voltages(12, "paper", 123, g)[:n]
    solve_sheet(np.zeros(g.shape), geometry=g, stability=False)       # compile / load the kernels
    rows, err, rms, sec, fac, same = [], {1: [], 2: []}, {1: [], 2: []}, {1: [], 2: []}, {1: [], 2: []}, 0
    nodes = {}
    for k, v in enumerate(V):
        r = {m: _solve(v, g, *m) for m in MESHES}
        ref = r[MESHES[-1]]
        for m in MESHES[:2]:
            ge = m[1]
            d = r[m]["z"] - ref["z"]
            err[ge].append(float(np.abs(d).max()))
            rms[ge].append(float(np.sqrt(np.mean(d ** 2))))
            sec[ge].append(r[m]["sec"])
            fac[ge].append(r[m]["fac"])
            nodes[ge] = r[m]["nodes"]
        nodes["ref"] = ref["nodes"]
        same += r[MESHES[0]]["branch"] == r[MESHES[1]]["branch"]
        d12 = float(np.abs(r[MESHES[0]]["z"] - r[MESHES[1]]["z"]).max())
        rows.append(f"| {k} | {sec[2][-1]:.1f} / {sec[1][-1]:.1f} | {fac[2][-1]} / {fac[1][-1]} | "
                    f"{err[2][-1]:.3f} / {err[1][-1]:.3f} | {rms[2][-1]:.3f} / {rms[1][-1]:.3f} | {d12:.3f} | "
                    f"{r[MESHES[0]]['hr']:.2f} / {r[MESHES[1]]['hr']:.2f} / {ref['hr']:.2f} | "
                    f"{r[MESHES[0]]['branch']}, {r[MESHES[1]]['branch']}, {ref['branch']} |")
        print(rows[-1], flush=True)
    med = {ge: (np.median(sec[ge]), np.median(err[ge]), np.median(rms[ge]), np.mean(sec[ge])) for ge in (1, 2)}
    closer = sum(a < b for a, b in zip(rms[1], rms[2]))
    out = ["## FEM: elements across the gaps (the default mesh)", "",
           f"Script: `python benchmarks/gap_study.py {n}`. Samples 0-{n - 1} of the FEM benchmark (paper sampler, "
           f"seed 123) at full amplitude, h = 1.5 mm with 2 elements per half gap ({nodes[2]} nodes, the default "
           f"before 2026-12-24, which made `data/dataset`) and with 1 ({nodes[1]} nodes, the default since), against "
           f"a reference mesh finer than both (h = 0.75 mm, 4 per half gap, {nodes['ref']} nodes). "
           f"Backend: {solver_info()}; {threads()} threads; no stability check.", "",
           "| sample | time [s] (2 / 1 per half gap) | factorisations (2 / 1) | grid z vs reference: max [mm] (2 / 1) | "
           "rms [mm] (2 / 1) | 2 vs 1: max [mm] | height range [mm] (2 / 1 / reference) | branches (2, 1, reference) |",
           "|---|---|---|---|---|---|---|---|"] + rows + ["",
           f"Median time per sample: {med[2][0]:.1f} s with 2 per half gap, {med[1][0]:.1f} s with 1 "
           f"({med[2][0] / med[1][0]:.2f}x; mean {med[2][3]:.1f} against {med[1][3]:.1f} s). "
           f"Median grid error against the reference: max {med[2][1]:.3f} against {med[1][1]:.3f} mm, "
           f"rms {med[2][2]:.3f} against {med[1][2]:.3f} mm; one per half gap is the closer of the two (rms) on "
           f"{closer} of {n} samples. Same branch label with 1 and 2 per half gap: {same} of {n}.", ""]
    return "\n".join(out)


if __name__ == "__main__":
    md = run(int(sys.argv[1]) if len(sys.argv) > 1 else 12)
    p = ROOT / "docs" / "benchmarks" / "fem_gap.md"
    p.write_text(md + "\n")
    print(md)
