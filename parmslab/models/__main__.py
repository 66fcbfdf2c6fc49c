"""Command line: train and ship the surrogates, run the training study.

    python -m parmslab.models train --data data/dataset --out data/models
    python -m parmslab.models study --data data/dataset --out docs/models_study.json
    python -m parmslab.models evaluate --models data/models --data data/dataset

``train`` holds out a seeded test set (``--n-test``, default min(1000, N/5)), trains
the forward and inverse MLPs (our architecture) on the rest with early stopping
and resumable checkpoints (``<out>/.checkpoints``), scores them on the test set and
writes ``forward.pt``, ``inverse.pt`` and ``metrics.json``. A model trained on fewer
than 5000 samples is marked provisional in its metadata.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

PROVISIONAL_BELOW = 5000


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", nargs="+", default=["data/dataset"], help="dataset files or directories (HDF5)")
    p.add_argument("--n-test", type=int, default=None, help="held-out test samples (default min(1000, N/5))")
    p.add_argument("--seed", type=int, default=0, help="split and training seed")
    p.add_argument("--max-epochs", type=int, default=None, help="epoch limit per model")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1: the CPU is shared)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def _load(args):
    import torch

    from .data import load_fem_data, split_indices

    torch.set_num_threads(max(1, args.threads))
    data = load_fem_data(args.data)
    N = len(data)
    n_test = args.n_test if args.n_test is not None else min(1000, max(1, N // 5))
    tr, te = split_indices(N, n_test, seed=args.seed)
    return data, tr, te


def cmd_train(args) -> int:
    from .mlp import ForwardMLP, InverseMLP
    from .study import evaluate

    data, tr, te = _load(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ck = out / ".checkpoints"
    Vtr, Utr = data.V[tr], data.U[tr]
    n = data.n
    prov = {**data.provenance, "train_indices_seed": args.seed, "n_test": int(len(te))}
    provisional = len(tr) < PROVISIONAL_BELOW
    note = (f"PROVISIONAL: trained on {len(tr)} FEM samples (< {PROVISIONAL_BELOW})" if provisional
            else f"trained on {len(tr)} FEM samples")
    kw = {} if args.max_epochs is None else {"max_epochs": args.max_epochs}
    suffix = "" if args.field == "z" else f"_{args.field}"
    results = {}
    t0 = time.perf_counter()
    fwd = ForwardMLP(n=n, field=args.field, seed=args.seed, **kw)
    fwd.fit(Vtr, data.surface(args.field)[tr], progress=not args.no_progress,
            checkpoint=ck / f"forward{suffix}.ckpt", dataset=prov)
    inv = InverseMLP(n=n, field=args.field, seed=args.seed, **kw)
    inv.fit(data.surface(args.field)[tr], Vtr, progress=not args.no_progress,
            checkpoint=ck / f"inverse{suffix}.ckpt", dataset=prov)
    ev = evaluate(fwd, data.V[te], data.U[te], inv)
    results = {"evaluation": ev.as_dict(), "n_train": int(len(tr)), "n_test": int(len(te)),
               "provisional": provisional, "note": note, "seconds": time.perf_counter() - t0,
               "command": "python -m parmslab.models " + " ".join(sys.argv[1:]),
               "dataset": prov}
    meta = {"provisional": provisional, "note": note, "test_metrics": ev.as_dict(),
            "command": results["command"]}
    fwd.save(out / f"forward{suffix}.pt", **meta)
    inv.save(out / f"inverse{suffix}.pt", **meta)
    (out / f"metrics{suffix}.json").write_text(json.dumps(results, indent=2, default=str) + "\n")
    print(json.dumps({k: v for k, v in results.items() if k != "dataset"}, indent=2, default=str))
    return 0


def cmd_study(args) -> int:
    from .study import learning_curve

    data, tr, te = _load(args)
    sizes = [int(s) for s in args.sizes]

    def show(p):
        print(f"{p.direction:8s} {p.field:6s} {p.arch:6s} n={p.n_train:5d} R2={p.r2:.4f} MSE={p.mse:.4g} "
              f"({p.epochs} epochs, {p.seconds:.0f} s)", flush=True)

    res = learning_curve(data.V[tr], data.U[tr], data.V[te], data.U[te], sizes=sizes,
                         directions=args.directions, fields=args.fields, archs=args.archs,
                         max_epochs=args.max_epochs, progress=not args.no_progress, on_point=show)
    res.info.update({"dataset": data.provenance, "seed": args.seed})
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res.as_dict(), indent=2, default=str) + "\n")
    print(res.to_markdown())
    return 0


def cmd_evaluate(args) -> int:
    from .mlp import load_model
    from .study import evaluate

    data, tr, te = _load(args)
    d = Path(args.models)
    fwd, inv = load_model(d / "forward.pt"), load_model(d / "inverse.pt")
    print(json.dumps(evaluate(fwd, data.V[te], data.U[te], inv).as_dict(), indent=2))
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m parmslab.models", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("train", help="train forward + inverse MLPs and save them")
    _common(p)
    p.add_argument("--out", default="data/models", help="output directory")
    p.add_argument("--field", default="z", choices=("z", "total", "displacement"))
    p.set_defaults(func=cmd_train)
    p = sub.add_parser("study", help="R2/MSE against training-set size")
    _common(p)
    p.add_argument("--out", default="docs/models_study.json")
    p.add_argument("--sizes", nargs="+", default=[250, 500, 1000, 2000, 5000])
    p.add_argument("--directions", nargs="+", default=["forward", "inverse"])
    p.add_argument("--fields", nargs="+", default=["z", "total"])
    p.add_argument("--archs", nargs="+", default=["ours", "paper"])
    p.set_defaults(func=cmd_study)
    p = sub.add_parser("evaluate", help="score shipped models on the held-out test split")
    _common(p)
    p.add_argument("--models", default="data/models")
    p.set_defaults(func=cmd_evaluate)
    args = ap.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
