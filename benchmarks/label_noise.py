"""How far the shipped dataset's labels are from a second discretisation of the same shell.

About 7 min on the 2 cores: not part of ``benchmarks/run.py``. Usage::

    python benchmarks/label_noise.py [n_samples] [seed]      # default 40 test samples, seed 19

Writes ``docs/benchmarks/label_noise.md`` and ``docs/benchmarks/label_noise.json`` (then
``python benchmarks/run.py --assemble``). Random held-out samples of ``data/dataset`` (made by
the triangle shell at its default mesh) are re-solved by the spline shell at the same h
(``element="spline"``, which converges about 2x better on the grid: ``fem_elements_cost.md``).
The mean squared difference of the two on the 20 x 20 grid, against the test set's variance of z,
is the share of the labels that depends on the discretisation (mesh error and the ramp's branch
choice at bifurcations): a model that scores above ``1 - that share`` on the labels has learnt
the triangle mesh as well as the physics. The shipped forward model's error on the same samples
stands beside it.
"""
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def main(argv):
    from parmslab import dataset
    from parmslab.fem import solve_sheet
    from parmslab.models import load_model

    n = int(argv[0]) if argv else 40
    seed = int(argv[1]) if len(argv) > 1 else 19
    d = dataset.load(ROOT / "data" / "dataset")
    te = d.split("test")
    idx = np.sort(np.random.default_rng(seed).choice(len(te), n, replace=False))
    f = load_model(ROOT / "data" / "models" / "forward.pt")
    res = []
    for i in idx:
        t = time.perf_counter()
        s = solve_sheet(te.V[i], element="spline", stability=False)
        zs, zl = s.grid(20)[..., 2], te.z[i]
        zp = f.predict(te.V[i].reshape(1, -1)).reshape(zl.shape)
        res.append(dict(index=int(te.index[i]), snap="snap" in str(te.branch[i]),
                        label_vs_spline_ms=float(((zs - zl) ** 2).mean()), label_vs_spline_max=float(np.abs(zs - zl).max()),
                        mlp_vs_label_ms=float(((zp - zl) ** 2).mean()), mlp_vs_spline_ms=float(((zp - zs) ** 2).mean()),
                        seconds=time.perf_counter() - t))
        print(res[-1], flush=True)
    var = float(te.z.reshape(len(te), -1).var(axis=0).mean())
    out = ["## FEM: the labels against a second discretisation (the dataset's discretisation share)", "",
           f"Script: `python benchmarks/label_noise.py {n} {seed}`: {n} random held-out samples of `data/dataset` "
           "(triangle shell, h = 1.5 mm) re-solved by the spline shell at the same h (ramped from flat). "
           f"Mean squared differences on the 20 x 20 grid, mm^2; the test set's mean per-point variance of z is "
           f"{var:.2f} mm^2.", "",
           "| samples | count | labels vs spline: mean sq (median) | R2 of the spline against the labels | "
           "max abs > 1 mm | median max abs [mm] | forward MLP vs labels: mean sq | forward MLP vs spline: mean sq |",
           "|---|---|---|---|---|---|---|---|"]
    for name, sel in (("all", [True] * len(res)), ("with a snap", [r["snap"] for r in res]),
                      ("without", [not r["snap"] for r in res])):
        rs = [r for r, k in zip(res, sel) if k]
        if not rs:
            continue
        dl = np.array([r["label_vs_spline_ms"] for r in rs])
        dm = np.array([r["label_vs_spline_max"] for r in rs])
        el = np.array([r["mlp_vs_label_ms"] for r in rs])
        es = np.array([r["mlp_vs_spline_ms"] for r in rs])
        out.append(f"| {name} | {len(rs)} | {dl.mean():.3f} ({np.median(dl):.3f}) | {1 - dl.mean() / var:.4f} | "
                   f"{int((dm > 1).sum())} | {np.median(dm):.2f} | {el.mean():.3f} | {es.mean():.3f} |")
    out += ["", "Reading (2026-12-23, seed 19): the two discretisations of one shell at the default h differ by about "
            "3 % of the variance of z, on samples without a snap as well (their mesh error) as with one (mesh error "
            "and branch choice). So the labels are physics to about R2 0.97 at this mesh, and a forward R2 of 0.995 "
            "on them (the issue's target) asks a model to reproduce the triangle mesh's own error too. The shipped "
            "forward MLP's error (2.4-2.8 mm^2) is still 4x this share: most of it is the model's."]
    from benchmarks.run import write_section
    text = "\n".join(out) + "\n"
    write_section("label_noise", text)
    (ROOT / "docs" / "benchmarks" / "label_noise.json").write_text(json.dumps(dict(variance=var, samples=res), indent=1))
    print(text)


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    main(sys.argv[1:])
