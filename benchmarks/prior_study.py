"""The optimiser's pull towards the inverse MLP (``inverse(..., prior=)``) judged by the FEM.

For held-out FEM samples of the dataset and random design targets, the voltages of the inverse
MLP and of ``inverse(t, "optimise", prior=lam)`` for each weight are re-solved by the FEM (ramped
from flat, as the dataset) and compared with the target (RMSE, mm). The default weight
(``parmslab.control.PRIOR``) was chosen with it (session 17 note, 2026-12-23).

CPU-heavy (one FEM solve per target and variant, about 10 s each on one thread): not part of
benchmarks/run.py. Usage::

    PARMSLAB_SOLVER_THREADS=1 python benchmarks/prior_study.py --lams 0,0.3,3 --n 15 [--offset 7]
        [--models data/models] [--out /tmp/prior.json]

``--offset`` shifts the held-out samples along the test split and the design targets' seeds
(``random_target(9000 + 1000 * offset + i)``), for a replication on other targets.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--models", default=str(ROOT / "data" / "models"))
    p.add_argument("--lams", default="0,0.3,3", help="comma list of prior weights, mm^2 per V^2")
    p.add_argument("--n", type=int, default=15, help="held-out samples and design targets, each")
    p.add_argument("--offset", type=int, default=0)
    p.add_argument("--out", default=None, help="JSON of the FEM RMSEs per variant")
    a = p.parse_args(argv)
    lams = [float(v) for v in a.lams.split(",")]
    if a.n < 1 or any(not np.isfinite(v) or v < 0 for v in lams):
        raise SystemExit("--n must be >= 1 and every --lams weight finite and >= 0")

    import torch

    from parmslab.control import inverse
    from parmslab.models import load_model
    from parmslab.models.data import load_fem_data
    from parmslab.models.study import fem_resimulation
    from parmslab.targets import random_target

    torch.set_num_threads(1)
    md = Path(a.models)
    fwd, inv = load_model(md / "forward.pt", device="cpu"), load_model(md / "inverse.pt", device="cpu")
    g = fwd.geometry
    m = json.loads((md / "metrics.json").read_text())
    d = load_fem_data([ROOT / f["file"] for f in m["dataset"]["files"]])
    te = np.asarray(m["test_indices"], int)
    pick = te[np.linspace(3 + a.offset, len(te) - 4, a.n).astype(int)]
    T = [d.surface("z")[i].reshape(20, 20) for i in pick]
    T += [random_target(9000 + 1000 * a.offset + i, g).grid(20) for i in range(a.n)]
    kind = np.array(["held-out"] * a.n + ["design"] * a.n)
    Vs = {"mlp": np.stack([inverse(t, "mlp", forward=fwd, inverse_model=inv) for t in T])}
    for lam in lams:
        Vs[f"prior {lam:g}"] = np.stack([inverse(t, "optimise", forward=fwd, inverse_model=inv, prior=lam)
                                         for t in T])
    sur = {k: np.array([np.sqrt(np.mean((fwd.predict(v) - t) ** 2)) for v, t in zip(V, T)]) for k, V in Vs.items()}
    t0 = time.perf_counter()
    fem = fem_resimulation(np.stack(T), Vs, geometry=g)
    print(f"{len(T) * len(Vs)} FEM solves in {time.perf_counter() - t0:.0f} s")
    ref = f"prior {lams[0]:g}"
    for name in Vs:
        for kd in ("held-out", "design"):
            s = kind == kd
            diff = fem[name][s] - fem[ref][s]
            print(f"{name:10s} {kd:8s} surrogate {sur[name][s].mean():.3f}  FEM mean {np.nanmean(fem[name][s]):.3f} "
                  f"median {np.nanmedian(fem[name][s]):.3f}  vs {ref}: better {int(np.sum(diff < -0.05))}, "
                  f"worse {int(np.sum(diff > 0.05))} (by > 0.05 mm)")
    if a.out:
        Path(a.out).write_text(json.dumps({"kind": kind.tolist(), "samples": pick.tolist(),
                                           **{k: v.tolist() for k, v in fem.items()}}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
