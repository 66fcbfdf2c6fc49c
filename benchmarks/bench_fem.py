"""FEM benchmark: speed per random 6 x 6 sample, strip accuracy, CalculiX cross-check, calibration."""

from __future__ import annotations

import time

import numpy as np


def _rigid_residual(X, Y, d):
    A = np.column_stack([np.ones(d.size), X.ravel(), Y.ravel()])
    c = np.linalg.lstsq(A, d.ravel(), rcond=None)[0]
    return d.ravel() - A @ c


def run(n_samples: int = 2) -> str:
    from parmslab import ArrayGeometry
    from parmslab.dataset import sample_voltages
    from parmslab.fem import calibrate_beta, solve_sheet, solve_strip
    from parmslab.fem.linalg import HAVE_CHOLMOD
    from parmslab.fem.reference import solve_sheet_ccx, solve_strip_ccx
    from parmslab.fem.sheet import sheet_model

    g = ArrayGeometry()
    m = sheet_model(g, 1.5)
    out = ["## FEM", "",
           f"Default mesh: h = 1.5 mm, 2 elements per gap, {m.shell.mesh.n_nodes} nodes, "
           f"{m.shell.mesh.n_tris} triangles, {len(m.shell.free)} free DOFs; sparse factorisation: "
           f"{'CHOLMOD (scikit-sparse)' if HAVE_CHOLMOD else 'SuperLU'} with SuperLU fallback. "
           "The paper's Abaqus: about 30 min per sample. Target: 2 s per sample.", "",
           "### Random 6 x 6 samples (paper sampler, seed 123), ramped from flat", "",
           "| sample | wall time [s] | Newton iterations | factorisations | load steps | height range [mm] | "
           "smallest eigenvalue [N/mm] | branch |", "|---|---|---|---|---|---|---|---|"]
    V = sample_voltages(n_samples, "paper", 123, g)
    for k in range(n_samples):
        t = time.perf_counter()
        s = solve_sheet(V[k], geometry=g)
        out.append(f"| {k} | {time.perf_counter() - t:.1f} | {s.iterations} | {s.factorizations} | "
                   f"{len(s.load_path) - 1} | {s.height_range():.2f} | {s.stability:.3g} | {s.branch} |")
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
