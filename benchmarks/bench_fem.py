"""FEM benchmark: speed per random 6 x 6 sample, strip accuracy, CalculiX cross-check, calibration."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _rigid_residual(X, Y, d):
    A = np.column_stack([np.ones(d.size), X.ravel(), Y.ravel()])
    c = np.linalg.lstsq(A, d.ravel(), rcond=None)[0]
    return d.ravel() - A @ c


def _backends(m, V) -> list[str]:
    """Time one assembly and one numeric factorisation per available backend."""
    from parmslab.fem import linalg

    sh = m.shell
    b0 = m.natural_curvature(V, 0.0118)

    from parmslab.fem import kernel

    x = sh.reference()
    x[:, 2] += 0.5 * np.sin(x[:, 0] / 7.0) * np.cos(x[:, 1] / 5.0)   # a generic (bent) state

    def _time(fn, n=5):
        fn()                                            # warm-up (numba compiles or loads its cache)
        t = time.perf_counter()
        for _ in range(n):
            r = fn()
        return (time.perf_counter() - t) / n, r

    times = {}
    nt = linalg.threads()
    for name in (["numba"] if kernel.HAVE_NUMBA else []) + ["numpy"]:
        os.environ["PARMSLAB_FEM_KERNEL"] = name
        for t in ([1, nt] if name == "numba" and nt > 1 else [1]):
            linalg.set_threads(t)
            times[f"{name}, {t} thread{'s' if t > 1 else ''}"] = (
                _time(lambda: sh.gradient_hessian(x, b0))[0], _time(lambda: sh.gradient(x, b0))[0])
    linalg.set_threads(None)
    os.environ.pop("PARMSLAB_FEM_KERNEL", None)
    # factorisation: the flat sheet's Hessian (positive definite; the pattern, which sets the cost, is
    # the same at every state)
    _, g_, K = sh.gradient_hessian(sh.reference(), b0)
    rows = ["| element loop | energy + gradient + Hessian [ms] | gradient only [ms] |", "|---|---|---|"]
    rows += [f"| {k} ({'parmslab.fem.kernel' if k.startswith('numba') else 'element_derivatives'}) | "
             f"{v[0] * 1e3:.1f} | {v[1] * 1e3:.1f} |" for k, v in times.items()]
    rows += ["", f"Hessian: {K.shape[0]} free DOFs, {K.nnz} nonzeros.", "",
             "| backend | numeric factorisation [ms] | solve [ms] |", "|---|---|---|"]
    names = ["superlu"] + (["cholmod"] if linalg.HAVE_CHOLMOD else []) + (["pardiso"] if linalg.HAVE_PARDISO else [])
    for name in names:
        for t_ in ([1, nt] if name == "pardiso" and nt > 1 else [1]):
            linalg.set_threads(t_)
            f = linalg.Factoriser(backend=name)
            f.factor(K)
            t = time.perf_counter()
            for _ in range(5):
                solve = f.factor(K)
            tf = (time.perf_counter() - t) / 5
            t = time.perf_counter()
            for _ in range(5):
                solve(g_[sh.free])
            rows.append(f"| {name}, {t_} thread{'s' if t_ > 1 else ''} | {tf * 1e3:.0f} | "
                        f"{(time.perf_counter() - t) / 5 * 1e3:.1f} |")
    linalg.set_threads(None)
    return rows + _mkl_kernels_rows(nt)


_KERNEL_PROBE = r"""
import json, sys, time, numpy as np
from parmslab.fem import linalg, mkl_dispatch
from parmslab.fem.sheet import sheet_model
from parmslab.dataset import sample_voltages
from parmslab import ArrayGeometry
g = ArrayGeometry(); m = sheet_model(g, 1.5); sh = m.shell
_, _, K = sh.gradient_hessian(sh.reference(), m.natural_curvature(sample_voltages(1, "paper", 123, g)[0], 0.0118))
out = {}
for t in sorted({1, int(sys.argv[1])}):
    linalg.set_threads(t)
    f = linalg.Factoriser(backend="pardiso")
    f.factor(K)
    ts = []
    for _ in range(15):
        t0 = time.perf_counter(); f.factor(K); ts.append(time.perf_counter() - t0)
    out[t] = [float(np.median(ts)), float(min(ts))]
solves = []
if len(sys.argv) > 2:
    from parmslab.fem import solve_sheet
    linalg.set_threads(int(sys.argv[1]))
    V = sample_voltages(12, "paper", 123, g)
    solve_sheet(V[0] * 0, geometry=g, stability=False)
    for k in map(int, sys.argv[2].split(",")):
        t0 = time.perf_counter(); s = solve_sheet(V[k], geometry=g, stability=False)
        solves.append([time.perf_counter() - t0, s.factorizations])
print(json.dumps({"kernels": mkl_dispatch.kernels(), "status": mkl_dispatch.status()["reason"], "times": out,
                  "solves": solves}))
"""
_KERNEL_SAMPLES = "0,3,4,5"


def _mkl_kernels_rows(nt: int) -> list[str]:
    """PARDISO's factorisation with MKL's kernels for this CPU against its generic ones
    (``parmslab.fem.mkl_dispatch``), in alternating fresh processes (MKL picks its kernels once)."""
    import json
    import subprocess
    import sys

    from parmslab.fem import linalg, mkl_dispatch

    if not linalg.HAVE_PARDISO or mkl_dispatch.wanted() is not None or mkl_dispatch.library_path() is None:
        s = mkl_dispatch.status()
        return ["", f"MKL kernels: {s['kernels']} (dispatch library: {mkl_dispatch.wanted() or s['reason']})."]
    runs: dict[str, list] = {"1": [], "0": []}
    for _ in range(3):
        for flag in ("1", "0"):
            env = dict(os.environ, PARMSLAB_MKL_DISPATCH=flag)
            r = subprocess.run([sys.executable, "-c", _KERNEL_PROBE, str(nt), _KERNEL_SAMPLES], env=env,
                               capture_output=True, text=True, check=True)
            runs[flag].append(json.loads(r.stdout.strip().splitlines()[-1]))
    rows = ["", "PARDISO's numeric factorisation (the same Hessian) with MKL's kernels for this CPU "
            "(`parmslab.fem.mkl_dispatch`, the default) and with the generic ones MKL picks on a non-Intel CPU "
            "(`PARMSLAB_MKL_DISPATCH=0`); 3 alternating fresh processes x 15 factorisations each, "
            "median of the medians / best [ms]:", "",
            "| MKL kernels | " + " | ".join(f"{t} thread{'s' if int(t) > 1 else ''}" for t in runs["1"][0]["times"])
            + " |", "|---|" + "---|" * len(runs["1"][0]["times"])]
    for flag in ("1", "0"):
        k = runs[flag][0]["kernels"]
        cells = []
        for t in runs[flag][0]["times"]:
            med = np.median([r["times"][t][0] for r in runs[flag]]) * 1e3
            best = min(r["times"][t][1] for r in runs[flag]) * 1e3
            cells.append(f"{med:.0f} / {best:.0f}")
        rows.append(f"| {k} ({'dispatch library' if flag == '1' else 'MKL generic, PARMSLAB_MKL_DISPATCH=0'}) | "
                    + " | ".join(cells) + " |")
    tot = {f: [sum(x[0] for x in r["solves"]) for r in runs[f]] for f in runs}
    nfac = sum(x[1] for x in runs["1"][0]["solves"])
    rows += ["", f"Whole sheet solves, samples {_KERNEL_SAMPLES.replace(',', ', ')} of the table below ({nfac} "
             f"factorisations in all; {nt} threads, no stability check), in the same alternating processes: "
             f"{', '.join(f'{t:.1f}' for t in tot['1'])} s with MKL's kernels for this CPU against "
             f"{', '.join(f'{t:.1f}' for t in tot['0'])} s with the generic ones "
             f"({min(tot['0']) / min(tot['1']):.2f}x, best against best)."]
    return rows


def _reproduces_dataset(path: str = "data/dataset", n: int = 6) -> list[str]:
    """Re-solve the first n test samples of the shipped dataset with today's solver."""
    from pathlib import Path

    from parmslab.dataset import load
    from parmslab.fem import solve_sheet

    if not Path(path, "manifest.json").exists():
        return []
    from parmslab import ArrayGeometry

    ds = load(path)
    geom = ArrayGeometry(**ds.spec["geometry"])
    idx = np.flatnonzero(np.asarray(ds.test, bool))[:n]
    ge = int(ds.spec.get("gap_elements", 2))
    ls = ds.spec.get("load_steps", "v1")
    dz, same, tt, dzd, samed, ttd = [], 0, [], [], 0, []
    for i in idx:
        label = ds.branch[i].decode() if isinstance(ds.branch[i], bytes) else str(ds.branch[i])
        t = time.perf_counter()
        s = solve_sheet(ds.V[i], geometry=geom, beta=float(ds.spec["beta"]), h=float(ds.spec["h"]),
                        gap_elements=ge, load_steps=ls, stability=False)
        tt.append(time.perf_counter() - t)
        dz.append(float(np.abs(s.grid(20)[..., 2] - ds.z[i]).max()))
        same += s.branch == label
        t = time.perf_counter()
        s = solve_sheet(ds.V[i], geometry=geom, beta=float(ds.spec["beta"]), stability=False)
        ttd.append(time.perf_counter() - t)
        dzd.append(float(np.abs(s.grid(20)[..., 2] - ds.z[i]).max()))
        samed += s.branch == label
    from parmslab.fem.mesh import DEFAULT_GAP_ELEMENTS
    from parmslab.fem.solver import DEFAULT_LOAD_STEPS
    return ["", f"Re-solving the first {len(idx)} test samples of `{path}` (made by the serial one-thread "
            f"solver, h = {ds.spec['h']:g} mm, {ge} elements per half gap, load steps {ls!r}) with this solver on "
            f"the dataset's mesh and load steps: "
            f"max |dz| on the 20 x 20 grid {max(dz):.1e} mm, same branch label on "
            f"{same} of {len(idx)}, {np.median(tt):.1f} s median without the stability check "
            f"(the dataset recorded {np.median(np.asarray(ds.seconds)[idx]):.1f} s for them, under load). "
            f"On the default mesh ({DEFAULT_GAP_ELEMENTS} per half gap) and load steps ({DEFAULT_LOAD_STEPS!r}): "
            f"max |dz| against the dataset "
            f"{np.median(dzd):.2f} mm median, {max(dzd):.2f} mm largest, same branch label on {samed} of "
            f"{len(idx)}, {np.median(ttd):.1f} s median."]


def _dataset_stats(path: str = "data/dataset") -> list[str]:
    """Per-sample cost as recorded by the dataset generator (production conditions)."""
    from pathlib import Path

    from parmslab.dataset import load

    if not Path(path, "manifest.json").exists():
        return []
    try:
        ds = load(path)
    except Exception:  # pragma: no cover
        return []
    if len(ds) == 0:
        return []
    sec = np.asarray(ds.seconds, float)
    its = np.asarray(ds.iterations, float)
    br = [b.decode() if isinstance(b, bytes) else str(b) for b in ds.branch]
    snap = np.array(["snap" in b for b in br])
    conv = np.asarray(ds.converged, bool)
    stab = np.asarray(ds.stability, float)
    try:
        import json
        target = int(json.loads(Path(path, "manifest.json").read_text())["spec"]["n_samples"])
    except Exception:  # pragma: no cover
        target = None
    status = "complete" if target is not None and len(ds) >= target else "so far"
    test = int(np.asarray(ds.test, bool).sum()) if getattr(ds, "test", None) is not None else None
    split = f" ({len(ds) - test} train, {test} test)" if test is not None else ""
    return ["", f"### Dataset generation ({path}: {len(ds)} samples{split}, {status}; 2 worker processes, one thread "
            "each, sharing the 2 cores with other jobs)", "",
            "| quantity | median | mean | max |", "|---|---|---|---|",
            f"| wall time per sample [s] | {np.median(sec):.1f} | {sec.mean():.1f} | {sec.max():.1f} |",
            f"| Newton iterations | {np.median(its):.0f} | {its.mean():.0f} | {its.max():.0f} |",
            f"| iterations, samples without a snap | {np.median(its[~snap]) if (~snap).any() else float('nan'):.0f} | "
            f"{its[~snap].mean() if (~snap).any() else float('nan'):.0f} | - |",
            f"| iterations, samples with a snap | {np.median(its[snap]) if snap.any() else float('nan'):.0f} | "
            f"{its[snap].mean() if snap.any() else float('nan'):.0f} | - |", "",
            f"Converged: {int(conv.sum())} of {len(conv)}; passed a limit point (snap-through): {snap.mean():.1%}; "
            f"stable (smallest eigenvalue > 0): {int(np.sum(stab[conv] > 0))} of {int(conv.sum())}. "
            f"Summed over the samples, {sec.sum() / 3600:.1f} worker-hours (the 2 workers shared the machine with other jobs: an upper "
            "bound of the CPU time)."]


def _mesh_study(V0, default) -> list[str]:
    """Sample 0 at full amplitude on the default mesh and three finer ones (parmslab.fem.mesh_convergence)."""
    from parmslab.fem import mesh_convergence
    from parmslab.fem.convergence import DEFAULT_LEVELS
    st = mesh_convergence(V0, default.geometry, DEFAULT_LEVELS, solutions={DEFAULT_LEVELS[0]: default})
    e = st.grid_max
    return ["### Mesh convergence at full amplitude (sample 0)", "",
            "`parmslab.fem.mesh_convergence` (the issue asks for a height-range change < 1 % on halving h at the "
            "default mesh):", "", st.table(), "",
            f"The height range (an extreme node, at a free corner) converges slowly: observed order "
            f"p = {st.order:.2f} from h = 1.5, 0.75, 0.5; Richardson limit {st.limit:.3f} mm, so the default mesh's "
            f"height range is {(st.height_range[0] - st.limit) / st.limit:+.1%} off, and halving h changes it by "
            f"less than 1 % only from h = {st.halving_size():.2f} mm down. The surface on the sampling grid converges "
            f"fast: its max error against the finest mesh falls {e[0] / e[2]:.0f}x from h = 1.5 to 0.75 mm.",
            "",
            "Measured in session 15 beside this table (sample 0, one thread), to find the cause:",
            "* the 0.25 mm strip between the pin edge (1 mm) and the central gap's edge (0.75 mm) is not it: with a "
            "1.5 mm pin (no strip) the max grid error at h = 1.5 is 0.71 mm against 0.78 mm;",
            "* one element per half gap (h = 1.5, 2809 nodes) gave the same height range (22.735 mm) and grid error "
            "(0.80 mm) as two (4489 nodes); it is the default since 2026-12-24 (`fem_gap.md`: 12 samples);",
            "* extra node lines near the pin (on a tensor grid they run across the sheet as slivers) moved the height "
            "range away from the limit (23.15 and 23.45 mm).",
            "* (2026-12-24) the CST membrane is not it either: the quadratic patch membrane "
            "(`solve_sheet(membrane=\"patch\")`) moves the height range's change on halving h "
            "to 0.58 % here but not on every sample (`fem_membrane.md`);",
            "* (2026-12-24) nor is the element: the spline shell, whose grid converges 2x faster, meets the criterion "
            "on 3 of 12 samples at h = 1.5 mm, as the triangle shell does (median changes 1.70 % and 1.45 %; "
            "`fem_elements.md`);",
            "* (2026-12-24) nor the mesh size alone: at h = 1.0 mm against 0.5 mm (12 samples of seed 123) the change is below 1 % on 5 of 12 (median 1.03 %; 0.38-2.35 % on the samples whose two meshes share a branch, 46 % on sample 6, whose h = 0.5 mm mesh ends on another branch), for 3.0 s per sample at the median (the stability check included; 1.6 s at h = 1.5 mm).",
            "",
            f"So the default mesh trades grid accuracy for speed: h = {st.h[1]:g} mm is {e[0] / e[1]:.1f}x more "
            f"accurate on the grid (max error against the finest) and {st.seconds[1] / st.seconds[0]:.1f}x slower "
            "here (one sample; the default mesh's time from the table above)."]


def run(n_samples: int = 12, mesh_check: bool = True) -> str:
    from parmslab import ArrayGeometry
    from parmslab.dataset import sample_voltages
    from parmslab.fem import calibrate_beta, solve_sheet, solve_strip
    from parmslab.fem.linalg import solver_info
    from parmslab.fem.mesh import DEFAULT_GAP_ELEMENTS
    from parmslab.fem.reference import solve_sheet_ccx, solve_strip_ccx
    from parmslab.fem.solver import DEFAULT_LOAD_STEPS
    from parmslab.fem.sheet import sheet_model

    g = ArrayGeometry()
    m = sheet_model(g, 1.5)
    out = ["## FEM", "",
           f"Default mesh: h = 1.5 mm, {DEFAULT_GAP_ELEMENTS} element(s) per half gap (2 before 2026-12-24 and in "
           f"data/dataset; `fem_gap.md`), load steps {DEFAULT_LOAD_STEPS!r} ('v2' earlier on 2026-12-24, 'v1' "
           f"before and in data/dataset; `fem_load_steps.md`), {m.shell.mesh.n_nodes} nodes, "
           f"{m.shell.mesh.n_tris} triangles, {len(m.shell.free)} free DOFs; sparse factorisation backend: "
           f"{solver_info()}. The paper's Abaqus: about 30 min per sample. Target: 2 s per sample.", ""]
    V = sample_voltages(n_samples, "paper", 123, g)
    from parmslab.fem.linalg import threads
    out += ["### Cost of one Newton iteration (default mesh)", ""] + _backends(m, V[0])
    how = "PARMSLAB_SOLVER_THREADS" if os.environ.get("PARMSLAB_SOLVER_THREADS") else "the idle cores, the default"
    out += ["", f"### Random 6 x 6 samples (paper sampler, seed 123), ramped from flat, {threads()} threads "
            f"({how}), stability check included", "",
            "| sample | wall time [s] | Newton iterations | factorisations | load steps | height range [mm] | "
            "smallest eigenvalue [N/mm] | branch |", "|---|---|---|---|---|---|---|---|"]
    sols, secs = [], []
    solve_sheet(np.zeros(g.shape), geometry=g, stability=False)     # compile / load the kernels
    for k in range(n_samples):
        t = time.perf_counter()
        s = solve_sheet(V[k], geometry=g)
        secs.append(time.perf_counter() - t)
        sols.append(s)
        out.append(f"| {k} | {secs[-1]:.1f} | {s.iterations} | {s.factorizations} | "
                   f"{len(s.load_path) - 1} | {s.height_range():.2f} | {s.stability:.3g} | {s.branch} |")
    secs = np.asarray(secs)
    # the per-sample times for the models benchmark's Table S3 row (it cites them, not re-solves them)
    import json
    from datetime import datetime, timezone
    (ROOT / "docs" / "benchmarks" / "fem_samples.json").write_text(json.dumps(
        {"seconds": [round(float(t), 3) for t in secs], "threads": threads(), "samples": "paper sampler, seed 123",
         "mesh": f"the default mesh (h = 1.5 mm, {DEFAULT_GAP_ELEMENTS} element(s) per half gap)",
         "load_steps": DEFAULT_LOAD_STEPS,
         "date": datetime.now(timezone.utc).strftime("%Y-%m-%d")}, indent=1) + "\n")
    its = np.array([s.iterations for s in sols])
    nsnap = sum("snap" in s.branch for s in sols)
    out += ["", f"Wall time per sample over these {n_samples}: median {np.median(secs):.1f} s, mean "
            f"{secs.mean():.1f} s, max {secs.max():.1f} s ({int(np.sum(secs <= 2.0))} of {n_samples} within the "
            f"2 s target); Newton iterations median {np.median(its):.0f}; {nsnap} passed a limit point."]
    out += _reproduces_dataset()
    from parmslab.fem import sheet_sensitivity
    t = time.perf_counter()
    J = sheet_sensitivity(sols[0], 20)
    out += ["", f"Exact Jacobian dz/dV of sample 0's equilibrium on the 20 x 20 grid ({J.shape[0]} x {J.shape[1]}, "
            f"`parmslab.fem.sheet_sensitivity`: one factorisation, {J.shape[1]} solves): "
            f"{time.perf_counter() - t:.2f} s (a finite-difference Jacobian would need {2 * J.shape[1]} nonlinear solves)."]
    out += _dataset_stats()
    if mesh_check:
        out += [""] + _mesh_study(V[0], sols[0])
    out += ["", "### Strip with uniaxial natural curvature (L = 54 mm, W = 4.5 mm, h = 1 mm)", "",
            "| kL | tip error / L (shell) | CalculiX S8R eigenstrain tip error / L | shell time [s] |",
            "|---|---|---|---|"]
    L = 54.0
    for kl in (np.pi / 2, np.pi, 2 * np.pi):
        k = kl / L
        t = time.perf_counter()
        s = solve_strip(L, 4.5, curvature=k, h=1.0)
        ts = time.perf_counter() - t
        ex = np.array([np.sin(kl) / k, (1 - np.cos(kl)) / k])
        e = np.hypot(*(np.array(s.tip) - ex)) / L
        try:
            c = solve_strip_ccx(L, 4.5, k, h=2.0)
            ec = f"{np.hypot(*(np.array(c) - ex)) / L:.2e}"
        except Exception as err:  # noqa: BLE001
            ec = f"failed ({type(err).__name__}: no convergence)"
        out.append(f"| {kl:.3f} | {e:.2e} | {ec} | {ts:.1f} |")
    out += ["", "### Sheet vs CalculiX (S8R, eigenstrain, NLGEOM, h = 3 mm), moderate amplitude 0.03 V", "",
            "| pattern | height range [mm] | max abs diff after rigid fit [mm] | / max abs z | RMS [mm] | "
            "ccx time [s] |", "|---|---|---|---|---|---|"]
    rng = np.random.default_rng(10)
    X, Y = g.sampling_grid(20)
    for k in range(3):
        Vk = 0.03 * rng.uniform(-1, 1, g.shape)
        t = time.perf_counter()
        r = solve_sheet_ccx(Vk, g, h=3.0)
        tc = time.perf_counter() - t
        zc = r.z_at(X, Y)[..., 2]
        zf = solve_sheet(Vk, geometry=g, stability=False).grid(20)[..., 2]
        res = _rigid_residual(X, Y, zf - zc)
        out.append(f"| {k} | {np.ptp(zc):.3f} | {np.abs(res).max():.4f} | {np.abs(res).max() / np.abs(zc).max():.2%} | "
                   f"{np.sqrt(np.mean(res**2)):.4f} | {tc:.0f} |")
    cal = calibrate_beta()
    out += ["", "### Calibration of beta on data/strip/voltage_sweep.csv (trajectory length)", "",
            "| fit | beta [1/V] | R2 | RMSE [mm] |", "|---|---|---|---|",
            f"| FEM strip (shell, isotropic natural curvature) | {cal.beta:.5f} | {cal.r2:.4f} | {cal.rmse:.3f} |",
            f"| circular arc, cylindrical curvature (actuator.fit_strip_sweep) | {cal.analytic.params:.5f} | "
            f"{cal.analytic.r2:.5f} | {cal.analytic.rmse:.3f} |", ""]
    return "\n".join(out)


if __name__ == "__main__":  # pragma: no cover
    print(run())
