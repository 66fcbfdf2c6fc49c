"""Models benchmark (Table S3 analogue): training time, latency, throughput, inverse speed.

Uses the shipped models in data/models when present (their training time and
held-out metrics come from their metadata); otherwise untrained networks of the
same architecture (latency does not depend on the weights) and says so. Torch runs
on one thread, as in the interactive lab on the shared CPU.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent


def _time(fn, repeat: int) -> tuple[float, float]:
    fn()
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), float(np.percentile(ts, 90))


def _by_kind(targets: dict, values) -> dict:
    """``values`` (one per target) grouped as library targets, reachable ones and FEM test surfaces."""
    out: dict = {}
    for name, v in zip(targets, values):
        kind = "reachable" if name.startswith("reachable") else "FEM test" if name.startswith("FEM") else "library"
        out.setdefault(kind, []).append(v)
    return out


def run() -> str:
    from parmslab import ArrayGeometry
    from parmslab.control import inverse, project_voltages
    from parmslab.models import ForwardMLP, InverseMLP, load_model
    from parmslab.targets import sample, static_targets

    torch.set_num_threads(1)
    g = ArrayGeometry()
    mdir = ROOT / "data" / "models"
    shipped = (mdir / "forward.pt").is_file() and (mdir / "inverse.pt").is_file()
    if shipped:
        fwd, inv = load_model(mdir / "forward.pt", device="cpu"), load_model(mdir / "inverse.pt", device="cpu")
        src = f"shipped models ({fwd.metadata.get('note', '')})"
    else:
        fwd, inv = ForwardMLP(device="cpu"), InverseMLP(device="cpu")
        src = "UNTRAINED networks of the default architecture (no shipped models yet)"
    pf, pi = ForwardMLP.paper(device="cpu"), InverseMLP.paper(device="cpu")
    rng = np.random.default_rng(0)
    V1 = project_voltages(rng.uniform(-1, 1, (6, 6)))
    VB = rng.uniform(-1, 1, (1000, 6, 6))
    Z1 = fwd.predict(V1)
    ZB = fwd.predict(VB)

    rows = []
    for name, m, x1, xb in (("forward MLP (ours)", fwd, V1, VB), ("inverse MLP (ours)", inv, Z1, ZB),
                            ("forward MLP (paper arch.)", pf, V1, VB), ("inverse MLP (paper arch.)", pi, Z1, ZB)):
        lat, lat90 = _time(lambda: m.predict(x1), 300)
        thr, _ = _time(lambda: m.predict(xb), 10)
        tt = ""
        mem = m.metadata.get("members") if getattr(m, "members", 1) > 1 else None
        if mem and all("seconds" in d for d in mem):
            tt = (f"{sum(d['seconds'] for d in mem):.0f} s ({len(mem)} members, "
                  f"{sum(d['epochs'] for d in mem)} epochs, {m.metadata.get('n_train', '?')} samples)")
        elif m.history is not None:
            tt = f"{m.history.seconds:.0f} s ({m.history.epochs} epochs, {m.metadata.get('n_train', '?')} samples)"
        if getattr(m, "members", 1) > 1:
            name = f"{name}, ensemble of {m.members}"
        rows.append(f"| {name} | {m.n_parameters / 1e6:.2f} M | {tt or 'n/a'} | {lat * 1e3:.3f} ms "
                    f"(p90 {lat90 * 1e3:.3f}) | {1000 / thr:,.0f} /s |")

    # optimisation inverse on the shipped targets and on reachable surfaces
    targets = {k: sample(t, g, 20) for k, t in static_targets(g).items()}
    for k in range(5):
        targets[f"reachable {k}"] = fwd.predict(project_voltages(rng.uniform(-1, 1, (6, 6))))
    # surfaces the sheet makes: held-out FEM samples (the surrogate's own error is left over)
    try:
        from parmslab.models.data import load_fem_data
        te = json.loads((mdir / "metrics.json").read_text())["test_indices"]
        zt = load_fem_data(ROOT / "data" / "dataset").surface("z")
        for k, i in enumerate(te[::200][:5]):
            targets[f"FEM test {k}"] = zt[i].reshape(20, 20)
    except Exception:  # noqa: BLE001 - no dataset or no shipped metrics
        pass
    from parmslab.control import _objective_group

    def timed(t, repeat=5, **kw):
        """The result and the median wall and CPU times of ``repeat`` calls (after one to warm caches):
        single calls on this shared VM vary by 20-30 %."""
        inverse(t, "optimise", forward=fwd, inverse_model=inv, **kw)        # warm caches
        walls, cpus = [], []
        for _ in range(repeat):
            t0, c0 = time.perf_counter(), time.process_time()
            r = inverse(t, "optimise", forward=fwd, inverse_model=inv, return_result=True, **kw)
            walls.append(time.perf_counter() - t0)
            cpus.append(time.process_time() - c0)
        return r, float(np.median(walls)), float(np.median(cpus))

    opt_rows, times, cpu = [], [], []
    for name, t in targets.items():
        r, dt, dc = timed(t)
        cpu.append(dc)
        rm = inverse(t, "mlp", forward=fwd, inverse_model=inv, return_result=True)
        times.append(dt)
        opt_rows.append(f"| {name} | {rm.residual_rmse:.3f} | {r.residual_rmse:.3f} | {r.iterations} | "
                        f"{dt * 1e3:.1f} ms ({dc * 1e3:.1f} ms CPU) | {'yes' if r.constraints.satisfied else 'NO'} |")
    # the variants: solver x the group the objective averages the forward model over
    default_group = _objective_group(fwd, None)
    var_rows = []
    import parmslab.control as _control
    variants = [(solver, group, True) for solver in ("gn", "slsqp")
                for group in dict.fromkeys((default_group, "none", "d4"))]
    variants = [(s, g, e, {}) for s, g, e in variants]
    variants.insert(1, ("gn", default_group, True, {"prior": 0.0}))               # the surrogate's own optimum
    variants.insert(2, ("gn", default_group, True, {"atol": 0.0, "prior": 0.0}))  # the solver before 2026-12-23
    variants.insert(1, ("gn", default_group, True, {"step_atol": 0.0}))          # without the one-step rule
    variants.insert(4, ("gn", default_group, False, {"atol": 0.0, "prior": 0.0}))  # the secant model (before 12-22)
    def run_variant(t, solver, group, exact, kw):
        _control._EXACT = exact
        call = {k: v for k, v in kw.items() if k != "step_atol"}
        if "step_atol" in kw:
            _control._STEP_ATOL = kw["step_atol"]
        try:
            return timed(t, solver=solver, symmetry=group, **call)
        finally:
            _control._EXACT = True
            _control._STEP_ATOL = 1.0
    # round-robin: each target through every variant in turn, so that the slow spells of this
    # shared VM (the same code measured 15 and 26 ms median in consecutive runs) fall on all of them
    by_variant = [[] for _ in variants]
    for t in targets.values():
        for j, v in enumerate(variants):
            by_variant[j].append(run_variant(t, *v))
    for (solver, group, exact, kw), res in zip(variants, by_variant):
        ct = np.array([c for _, _, c in res])
        lib = [r.residual_rmse for (r, _, _), k in zip(res, targets) if not k.startswith(("reachable", "FEM"))]
        rch = [r.residual_rmse for (r, _, _), k in zip(res, targets) if k.startswith("reachable")]
        tag = " (default)" if (solver, group, exact, kw) == ("gn", default_group, True, {}) else ""
        if kw == {"prior": 0.0}:
            tag = ", `prior=0` (the surrogate's own optimum)"
        elif "step_atol" in kw:
            tag = ", without the one-step stop (`_STEP_ATOL = 0`: the solver before 2026-12-24)"
        elif "atol" in kw:
            tag = ", `atol=0, prior=0` (the solver before 2026-12-23)"
        if not exact:
            tag = ", secant residual curvature, `atol=0, prior=0` (before 2026-12-22)"
        fem = [r.residual_rmse for (r, _, _), k in zip(res, targets) if k.startswith("FEM")]
        var_rows.append(f"| `solver=\"{solver}\"`, `symmetry=\"{group}\"`{tag} | {np.median(ct) * 1e3:.1f} ms | "
                        f"{ct.max() * 1e3:.1f} ms | {np.mean(lib):.3f} | {np.mean(rch):.3f} | "
                        f"{np.mean(fem) if fem else float('nan'):.3f} | "
                        f"{np.median([r.iterations for r, _, _ in res]):.0f} |")

    fem_line = "not measured (no dataset with solve times)"
    ds = ROOT / "data" / "dataset"
    src_ds = ds if (ds.is_dir() and any(ds.glob("*.h5"))) else mdir / "fem_samples.h5"
    if src_ds.exists():
        try:
            from parmslab.models.data import load_fem_data
            d = load_fem_data(src_ds)
            if d.seconds is not None:
                s = d.seconds[np.isfinite(d.seconds)]
                fem_line = (f"{np.median(s):.0f} s median per sample ({len(s)} samples of "
                            f"{src_ds.relative_to(ROOT)}, as recorded when they were solved: an older solver "
                            "and mesh, 2 workers under load)")
        except Exception as exc:  # pragma: no cover
            fem_line = f"dataset unreadable ({exc})"
    # today's solver: the per-sample times the FEM benchmark wrote (benchmarks/bench_fem.py)
    fj = ROOT / "docs" / "benchmarks" / "fem_samples.json"
    if fj.is_file():
        fs = json.loads(fj.read_text())
        fem_line = (f"{np.median(fs['seconds']):.1f} s median per sample today ({len(fs['seconds'])} samples, "
                    f"{fs['mesh']}, load steps {fs.get('load_steps', 'v1')!r}, {fs['threads']} threads; `fem.md`, "
                    f"{fs['date']}); " + fem_line)

    out = ["## Models", "",
           f"Surrogates: {src}. Torch {torch.__version__}, 1 thread, CPU. Latency = one `predict` call "
           "on a single sample, input checks and standardisation included (median of 300, p90).", "",
           "| model | parameters | training time | single-sample latency | batch throughput (B = 1000) |",
           "| --- | ---: | --- | ---: | ---: |", *rows,
           f"| FEM (`parmslab.fem.solve_sheet`) | | | {fem_line} | |", "",
           "Paper (Table S3): 0.010 s per ML prediction, about 30 min per Abaqus simulation.", "",
           "### Inverse control: `inverse(target, method=...)`", "",
           "Surface RMSE against the target through the forward surrogate, mm (the shipped targets are "
           "not all reachable: their residual is the best the 6 x 6 sheet can do under the constraints).", "",
           "| target | MLP RMSE [mm] | optimised RMSE [mm] | iterations | optimise time (median of 5) | constraints |",
           "| --- | ---: | ---: | ---: | ---: | --- |", *opt_rows, "",
           f"Optimise time per target (defaults): median {np.median(times) * 1e3:.1f} ms wall "
           f"({np.median(cpu) * 1e3:.1f} ms CPU), max {np.max(times) * 1e3:.1f} ms wall (goal <= 20 ms). "
           + "By kind, median / max CPU: " + "; ".join(
               f"{kind} {np.median(v) * 1e3:.1f} / {np.max(v) * 1e3:.1f} ms"
               for kind, v in _by_kind(targets, cpu).items()) + ". "
           f"Load average when measured: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores "
           "(wall time on a shared machine includes waiting for a core; this VM also has slow spells "
           "of tens of seconds in which the same code runs up to 1.6 x slower on CPU time: the "
           "variants below are measured in turn per target, and their default row is a second "
           "measurement of this table).", "",
           "Solvers and objective groups on the same targets (CPU time; mean surrogate RMSE, mm, of the "
           "library targets and of the reachable ones):", "",
           "| variant | median CPU | max CPU | library RMSE | reachable RMSE | FEM test RMSE | median iterations |",
           "| --- | ---: | ---: | ---: | ---: | ---: | ---: |", *var_rows, "",
           "`solver=\"gn\"` uses the exact residual curvature of the NumPy networks with NL2SOL's switch "
           "between it and Gauss-Newton's model since 2026-12-22 (the secant row: the solver before): "
           "fewer iterations and lower residuals on the large-residual targets (saddle, letters), more "
           "iterations on some reachable ones. Its FEM re-simulation: `resimulation.md`. Since 2026-12-23 it "
           "stops once the surface RMSE is at most `atol` (default min(0.01 mm, 5e-4 x the target's height "
           "range)) or when 3 steps lowered it by less than that, and it pulls the voltages towards the "
           "inverse MLP's answer (`prior=0.3` mm^2/V^2 from the MLP warm start): the surrogate's own optimum "
           "fits its errors, and the FEM re-simulation of the optimised voltages is better with the pull "
           "(`resimulation.md`; here the pull costs 0.03 mm on the reachable targets, which the surrogate "
           "itself made). Since 2026-12-24 it also stops after one step that the trust region did not "
           "shorten and that lowered the RMSE by at most `atol` (the row without it: the iterations it "
           "saves), its Jacobian and residual curvature over the symmetry group are one forward-mode pass "
           "(tangents in the voltages' own coordinates, the reversal's two images summed before the output "
           "layer, the residual's forward pass reused: 2.5 -> 1.9 ms per Jacobian), and the warm start is "
           "projected onto the constraints exactly (a least-distance problem by NNLS, 0.3 ms, instead of "
           "Dykstra's iteration, 3 ms). The FEM test surfaces are held-out samples of the dataset: made by "
           "the sheet, so what is left is the surrogate's own error.", ""]
    mfile = mdir / "metrics.json"
    if mfile.is_file():
        m = json.loads(mfile.read_text())
        ev = m["evaluation"]
        out += ["### Held-out test set of the shipped models' data", "",
                f"{m['note']}; test set {m['n_test']} samples of the same data (not FEM unless the note says so).", "",
                "| metric | value | target |", "| --- | ---: | ---: |",
                f"| forward R2 (z) | {ev['forward_r2']:.4f} | >= 0.995 |",
                f"| forward RMSE | {ev['forward_rmse']:.3f} mm | |",
                f"| inverse voltage R2 | {ev['inverse_r2']:.4f} | >= 0.98 |",
                f"| inverse voltage RMSE | {ev['inverse_rmse']:.3f} V | |",
                f"| surrogate surface RMSE of inverse voltages | {ev['inverse_surface_rmse']:.3f} mm | |", ""]
    ms = mdir / "multistability.json"
    if ms.is_file():
        d = json.loads(ms.read_text())
        out += ["### FEM sensitivity to tiny voltage changes (the multistability bound)", "",
                f"`{d['command']}`: random patterns of the paper's sampler, each pixel moved by "
                "+-0.01 V, FEM re-solved from flat; surface change against the unperturbed solve.", "",
                "| pattern | height range [mm] | RMSE change [mm] | max change [mm] |", "| --- | ---: | --- | --- |"]
        for k, r in enumerate(d["samples"]):
            out.append(f"| {k} | {r['height_range']:.1f} | {', '.join(f'{v:.3f}' for v in r['rmse'])} | "
                       f"{', '.join(f'{v:.2f}' for v in r['max_abs'])} |")
        rms = np.array([v for r in d["samples"] for v in r["rmse"]])
        mx = np.array([v for r in d["samples"] for v in r["max_abs"]])
        out += ["", f"Branch switches (max change > 1 mm): {int((mx > 1).sum())} of {mx.size} perturbations; "
                f"mean squared change {np.mean(rms**2):.3f} mm^2."]
        try:
            from parmslab.models.data import load_fem_data
            z = load_fem_data(ROOT / "data" / "dataset").surface("z").reshape(-1, 400)
            var = float(np.mean(np.var(z, axis=0)))
            out += [f"Against the dataset's mean per-point variance of z ({var:.2f} mm^2), the FEM's own "
                    f"answer under +-{d['samples'][0]['eps']} V per pixel has R2 = {1 - np.mean(rms**2) / var:.4f}: "
                    "the ceiling no model of V -> z can pass on data at that voltage resolution (an estimate "
                    f"from {mx.size} perturbations)."]
        except Exception:  # noqa: BLE001 - no dataset
            pass
        out.append("")
    return "\n".join(out)


if __name__ == "__main__":
    print(run())
