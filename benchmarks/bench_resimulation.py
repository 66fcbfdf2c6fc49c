"""The inverse through the FEM (issue 5, item 3): FEM re-simulation of the inverse's voltages.

For each target the shipped inverse MLP's voltages (``inverse(t, "mlp")``) and the
optimised voltages (``inverse(t, "optimise")``, through the forward surrogate under the
device constraints) are solved by the FEM (ramped from flat, as the dataset) and compared
with the target: RMSE in mm. The issue asks for MLP <= 1.10 x the optimised voltages'.
Targets: the shipped library surfaces (not all reachable: their floor is the sheet's) and
held-out FEM test samples of the dataset (reachable: their own voltages make them exactly,
on the FEM's ramp branch). Single-threaded; about 2 FEM solves per target.

    python benchmarks/run.py resimulation
    PARMSLAB_RESIM_TEST=6 python benchmarks/run.py resimulation   # test samples (default 6)
    PARMSLAB_RESIM_MODELS=/tmp/models python benchmarks/bench_resimulation.py   # another pair, printed
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def run() -> str:
    import torch

    from parmslab import ArrayGeometry
    from parmslab.control import inverse
    from parmslab.models import load_model
    from parmslab.models.study import fem_resimulation
    from parmslab.targets import sample, static_targets

    torch.set_num_threads(1)
    g = ArrayGeometry()
    mdir = Path(os.environ.get("PARMSLAB_RESIM_MODELS", ROOT / "data" / "models"))
    fwd, inv = load_model(mdir / "forward.pt", device="cpu"), load_model(mdir / "inverse.pt", device="cpu")
    targets = {k: sample(t, g, 20) for k, t in static_targets(g).items()}
    m = json.loads((mdir / "metrics.json").read_text())
    n_test = int(os.environ.get("PARMSLAB_RESIM_TEST", "6"))
    if n_test:
        from parmslab.models.data import load_fem_data
        files = [ROOT / f["file"] for f in m["dataset"]["files"]]
        if all(p.is_file() for p in files):
            d = load_fem_data(files)
            te = np.asarray(m["test_indices"], int)
            pick = te[np.linspace(0, len(te) - 1, n_test).astype(int)]
            for i in pick:
                targets[f"test sample {int(i)}"] = d.surface("z")[i]
    names = list(targets)
    T = np.stack([targets[k] for k in names])
    V_mlp = np.stack([inverse(t, "mlp", forward=fwd, inverse_model=inv) for t in T])
    V_opt = np.stack([inverse(t, "optimise", forward=fwd, inverse_model=inv) for t in T])
    sur = {"mlp": [inverse(t, "mlp", forward=fwd, inverse_model=inv, return_result=True).residual_rmse for t in T],
           "opt": [inverse(t, "optimise", forward=fwd, inverse_model=inv, return_result=True).residual_rmse for t in T]}
    # the FEM of the models' training data (its mesh from the dataset's manifest; the solver's
    # default mesh has been coarser in the gaps since 2026-12-24)
    import functools

    from parmslab.fem import solve_sheet
    man = ROOT / "data" / "dataset" / "manifest.json"
    spec = json.loads(man.read_text())["spec"] if man.is_file() else {}
    solver = functools.partial(solve_sheet, **{k: spec[k] for k in ("h", "gap_elements") if k in spec})
    t0 = time.perf_counter()
    fem = fem_resimulation(T, {"mlp": V_mlp, "opt": V_opt}, geometry=g, solver=solver)
    secs = time.perf_counter() - t0
    rows, ratios = [], []
    for k, name in enumerate(names):
        a, b = fem["mlp"][k], fem["opt"][k]
        r = a / b if np.isfinite(a) and np.isfinite(b) and b > 0 else float("nan")
        ratios.append(r)
        rows.append(f"| {name} | {sur['mlp'][k]:.3f} | {a:.3f} | {sur['opt'][k]:.3f} | {b:.3f} | {r:.2f} |")
    lib = [r for n, r in zip(names, ratios) if not n.startswith("test")]
    tst = [r for n, r in zip(names, ratios) if n.startswith("test")]
    la = os.getloadavg()[0]
    means = []
    for label, pick in (("library targets", [not n.startswith("test") for n in names]),
                        ("held-out test samples", [n.startswith("test") for n in names])):
        if any(pick):
            idx = np.flatnonzero(pick)
            means.append(f"{label}: MLP {np.nanmean(fem['mlp'][idx]):.2f} mm, optimised "
                         f"{np.nanmean(fem['opt'][idx]):.2f} mm")
    out = ["## Inverse through the FEM", "",
           f"Shipped models ({fwd.metadata.get('note', '')}; inverse symmetry `{inv.symmetry}`). Each method's "
           "voltages re-solved by the FEM from flat (the dataset's ramp and mesh); RMSE against the target in mm. "
           "'surrogate' = through the forward MLP, 'FEM' = the FEM re-simulation. Issue 5: the MLP's FEM RMSE "
           "<= 1.10 x the optimised voltages'.", "",
           "| target | MLP, surrogate | MLP, FEM | optimised, surrogate | optimised, FEM | ratio MLP / optimised (FEM) |",
           "| --- | ---: | ---: | ---: | ---: | ---: |", *rows, "",
           f"Median ratio: library targets {np.nanmedian(lib):.2f}, held-out test samples "
           f"{np.nanmedian(tst) if tst else float('nan'):.2f}; targets within 1.10: "
           f"{int(np.sum(np.asarray(ratios) <= 1.10))} of {len(ratios)}. {2 * len(names)} FEM solves in "
           f"{secs:.0f} s (load average {la:.1f} on {os.cpu_count()} cores when measured).", "",
           "Mean FEM RMSE: " + "; ".join(means) + ".", ""]
    return "\n".join(out)


if __name__ == "__main__":  # pragma: no cover
    print(run())
