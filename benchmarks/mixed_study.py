"""Mixed integration point Newton (``NewtonOptions(mixed=1 | 2)``) against the default full Newton.

The question: does carrying the geometric stresses as their own variables (Magisano, Leonetti
and Garcea, IJNME 2017) cut the Newton iterations of the sheet's ramp, and does it reach the
same equilibria? Each sample of the FEM benchmark (paper sampler, seed 123) plus the first
test samples of ``data/dataset`` (on the dataset's mesh, against its stored labels) is solved
from flat with the default solver and with each mixed variant; the table gives
factorisations, Newton iterations, load steps, time, branch and the grid difference to the
default. CPU-heavy (several minutes on 2 cores): not part of ``benchmarks/run.py``. Usage::

    python benchmarks/mixed_study.py [n_samples]      # default 12

Writes ``docs/benchmarks/fem_mixed.md`` (then ``python benchmarks/run.py --assemble``).
"""
import json
import sys
import time
from pathlib import Path

import numpy as np

from parmslab import ArrayGeometry
from parmslab.dataset import sample_voltages
from parmslab.fem import solve_sheet
from parmslab.fem.linalg import solver_info, threads
from parmslab.fem.solver import NewtonOptions

ROOT = Path(__file__).resolve().parents[1]
READING = ("Reading (2026-12-24): where the mixed Newton follows the default's path it reaches the same "
           "equilibria (max |dz| below 1e-6 mm) with 10-45 % fewer factorisations (benchmark samples 3, 7, 11; "
           "dataset samples 5, 29, 35), because the first Newton step of a load step no longer carries the "
           "predictor's spurious membrane stresses into the tangent. But its different load steps change "
           "which branch the ramp takes on 2 of the 18 samples (benchmark sample 1 and dataset sample 11 end "
           "on a snapped shape 3.3 and 8.6 mm away, at 3x the time), so it stays an option "
           "(`NewtonOptions(mixed=1)`), not the default: the ramp's branch is part of what the dataset is. "
           "Tried and dropped the same day: retrying a failed mixed increment with the full Newton (more "
           "snaps: 4 of 18), and handing over to the full Newton once an increment below 16 `min_step` "
           "failed (the same 2 branch changes). The time column is noisy on this shared VM.")
VARIANTS = (0, 1, 2)          # NewtonOptions.mixed: 0 the default (full Newton), 1 membrane, 2 + bending


def _solve(V, g, mixed, **kw):
    t = time.perf_counter()
    try:
        s = solve_sheet(V, geometry=g, stability=False, options=NewtonOptions(mixed=mixed), **kw)
    except Exception as exc:  # noqa: BLE001 - a failed solve is a result
        return dict(error=repr(exc), sec=time.perf_counter() - t)
    return dict(z=s.grid(20)[..., 2], fac=s.factorizations, it=s.iterations, steps=len(s.load_path) - 1,
                sec=time.perf_counter() - t, branch=s.branch)


def _rows(label, results, ref_z=None):
    rows = []
    base = results[0]
    for mx in VARIANTS:
        r = results[mx]
        if "error" in r:
            rows.append(f"| {label} | {mx} | failed: {r['error'][:60]} | | | {r['sec']:.1f} | | |")
            continue
        against = ref_z if ref_z is not None else base.get("z")
        dz = float(np.abs(r["z"] - against).max()) if against is not None else float("nan")
        rows.append(f"| {label} | {mx} | {r['fac']} | {r['it']} | {r['steps']} | {r['sec']:.1f} | {r['branch']} | "
                    f"{dz:.2e} |")
    return rows


def run(n: int = 12) -> str:
    g = ArrayGeometry()
    V = sample_voltages(12, "paper", 123, g)[:n]
    solve_sheet(np.zeros(g.shape), geometry=g, stability=False)       # compile / load the kernels
    rows, tot = [], {mx: dict(fac=0, it=0, sec=[], same=0, ok=0, dz=[]) for mx in VARIANTS}

    def count(res, ref_z, base_branch):
        for mx in VARIANTS:
            r = res[mx]
            if "error" in r:
                continue
            t = tot[mx]
            t["ok"] += 1
            t["fac"] += r["fac"]
            t["it"] += r["it"]
            t["sec"].append(r["sec"])
            t["same"] += int(r["branch"] == base_branch)
            t["dz"].append(float(np.abs(r["z"] - ref_z).max()))
    for k, v in enumerate(V):
        res = {mx: _solve(v, g, mx) for mx in VARIANTS}
        rows += _rows(f"benchmark sample {k}", res)
        if "z" in res[0]:
            count(res, res[0]["z"], res[0]["branch"])
    # the dataset's held-out samples on its own mesh, against its stored labels
    ds_rows = []
    man = ROOT / "data" / "dataset" / "manifest.json"
    if man.is_file():
        from parmslab.models.data import load_fem_data
        spec = json.loads(man.read_text())["spec"]
        te = json.loads((ROOT / "data" / "models" / "metrics.json").read_text())["test_indices"]
        d = load_fem_data(ROOT / "data" / "dataset")
        zt = d.surface("z")
        for i in te[:6]:
            res = {mx: _solve(d.V[i], g, mx, h=spec["h"], gap_elements=spec.get("gap_elements", 2))
                   for mx in VARIANTS}
            ds_rows += _rows(f"dataset sample {i}", res, ref_z=zt[i].reshape(20, 20))
    med = {mx: (float(np.median(t["sec"])) if t["sec"] else float("nan")) for mx, t in tot.items()}
    out = ["## FEM: mixed integration point Newton (`NewtonOptions(mixed=...)`)", "",
           "Script: `python benchmarks/mixed_study.py`. The default Newton (`mixed=0`: full steps on the "
           "exact Hessian) against the mixed integration point Newton of Magisano, Leonetti and Garcea "
           "(IJNME 2017): the stresses in the Hessian's geometric part are the strains linearised along "
           "each step (and along each load step's tangent predictor), `mixed=1` the membrane stresses, "
           "`mixed=2` also the bending moments; the residual is the exact gradient, so a converged solve "
           "is an equilibrium of the same energy. Same continuation (tangent predictor, step control) "
           f"otherwise. Default mesh (h = 1.5 mm, 1 per half gap); {solver_info()}, {threads()} threads, "
           "no stability check. Last column: max |dz| on the 20 x 20 grid against the default solver "
           "(benchmark samples) or against the dataset's stored labels (dataset samples, on the "
           "dataset's mesh).", "",
           "| sample | mixed | factorisations | Newton iterations | load steps | time [s] | branch | max dz [mm] |",
           "| --- | --- | ---: | ---: | ---: | ---: | --- | ---: |", *rows, *ds_rows, "",
           "Benchmark samples solved by every variant: " + "; ".join(
               f"`mixed={mx}`: {t['ok']} solved, {t['fac']} factorisations, {t['it']} iterations, median "
               f"{med[mx]:.2f} s, same branch as the default on {t['same']}, max dz median "
               f"{(np.median(t['dz']) if t['dz'] else float('nan')):.1e} mm" for mx, t in tot.items()) + ".", "",
           READING, ""]
    return "\n".join(out)


if __name__ == "__main__":
    text = run(int(sys.argv[1]) if len(sys.argv) > 1 else 12)
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from run import write_section
    write_section("fem_mixed", text)
    print(text)
