"""Command line: train and ship the surrogates, run the training study.

    python -m parmslab.models train --data data/dataset --out data/models
    python -m parmslab.models study --data data/dataset --out docs/models_study.json
    python -m parmslab.models evaluate --models data/models --data data/dataset

``train`` holds out the dataset's own test split (``parmslab.dataset`` marks one sample in
six), or a seeded random test set of ``--n-test`` samples (default min(1000, N/5)), trains
the forward and inverse MLPs (our architecture) on the rest with early stopping
and resumable checkpoints (``<out>/.checkpoints``), scores them on the test set and
writes ``forward.pt``, ``inverse.pt`` and ``metrics.json``. A model trained on fewer
than 5000 samples is marked provisional in its metadata.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from ..checks import arg_int, cli
from .mlp import SYMMETRIES

PROVISIONAL_BELOW = 5000


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", nargs="+", default=["data/dataset"], help="dataset files or directories (HDF5)")
    p.add_argument("--n-test", type=int, default=None, help="held-out test samples (default min(1000, N/5))")
    p.add_argument("--seed", type=int, default=0, help="split and training seed")
    p.add_argument("--max-epochs", type=int, default=None, help="epoch limit per model")
    p.add_argument("--threads", type=arg_int(1), default=1, help="torch CPU threads (default 1: the CPU is shared)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--max-files", type=int, default=None,
                   help="use only the first K dataset files (chunks in name order): a fixed training set "
                        "while a generation is still adding chunks")


def _load(args):
    import torch

    from .data import load_fem_data, split_indices

    torch.set_num_threads(args.threads)
    src = args.data
    if getattr(args, "max_files", None) is not None:
        from .data import fem_files
        if args.max_files < 1:
            raise SystemExit(f"--max-files must be >= 1, got {args.max_files}")
        src = fem_files(args.data)[:args.max_files]
    data = load_fem_data(src, jacobians=bool(getattr(args, "taylor", 0) or getattr(args, "sobolev", 0)))
    N = len(data)
    if args.n_test is None and data.test is not None and data.test.sum() >= 2 and (~data.test).sum() >= 4:
        tr, te = np.flatnonzero(~data.test), np.flatnonzero(data.test)
        data.provenance["split"] = "the dataset's own test flag"
        return data, tr, te
    if N < 6:
        raise ValueError(f"{', '.join(map(str, args.data))}: only {N} samples; training needs at least 6 "
                         f"(4 to train, 2 to test)")
    n_test = args.n_test if args.n_test is not None else min(1000, max(2, N // 5))
    if n_test < 2 or n_test > N - 4:
        raise SystemExit(f"--n-test must be in [2, {N - 4}] for {N} samples (R2 needs 2 test samples, "
                         f"training at least 4), got {n_test}")
    tr, te = split_indices(N, n_test, seed=args.seed)
    data.provenance["split"] = f"seeded random split (seed {args.seed})"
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
    prov = {**data.provenance, "n_test": int(len(te))}
    provisional = len(tr) < PROVISIONAL_BELOW
    src = args.source
    if src == "FEM" and any("STAND-IN" in str(f.get("attrs", {}).get("solver", "")).upper()
                            for f in data.provenance.get("files", [])):
        src = "stand-in (NOT FEM)"         # the files say what made them, whatever --source says
    note = (f"PROVISIONAL: trained on {len(tr)} {src} samples" + (f" (< {PROVISIONAL_BELOW})" if src == "FEM" else "")
            if provisional or src != "FEM" else f"trained on {len(tr)} FEM samples")
    provisional = provisional or src != "FEM"
    kw = {} if args.max_epochs is None else {"max_epochs": args.max_epochs}
    suffix = "" if args.field == "z" else f"_{args.field}"
    results = {}
    t0 = time.perf_counter()
    # early-stopping validation: 10 % of the training *originals* (their mirror images stay
    # with them), then the exact symmetry augmentation of both parts
    from .data import augmented_split

    S = data.surface(args.field)
    if (args.taylor or args.sobolev) and args.field != "z":
        raise SystemExit(f"--taylor / --sobolev need --field z (the stored Jacobians are dz/dV), got --field {args.field}")
    if (args.taylor or args.sobolev) and data.J is None:
        raise SystemExit("--taylor / --sobolev: no sample of the dataset carries its Jacobian (dzdV)")
    Jf = None
    if args.sobolev:
        Vf, Sf, Jf, Vv, Sv = augmented_split(data.V[tr], S[tr], 0.1, args.seed, args.augment, J=data.J[tr],
                                             taylor=args.taylor, radius=args.taylor_radius, return_jacobians=True,
                                             field=args.field)
        prov["sobolev"] = {"weight": args.sobolev,
                           "samples_with_jacobian": int(np.isfinite(data.J[tr]).all(axis=(1, 2)).sum())}
    else:
        Vf, Sf, Vv, Sv = augmented_split(data.V[tr], S[tr], 0.1, args.seed, args.augment,
                                         J=None if data.J is None else data.J[tr], taylor=args.taylor,
                                         radius=args.taylor_radius, field=args.field)
    prov["augment"] = args.augment
    if args.taylor:
        prov["taylor"] = {"k": args.taylor, "radius_V": args.taylor_radius,
                          "samples_with_jacobian": int(np.isfinite(data.J[tr]).all(axis=(1, 2)).sum())}
    kw["members"] = args.members
    use = {"forward": args.sobolev_models in ("forward", "both"), "inverse": args.sobolev_models in ("inverse", "both")}
    if args.sobolev:
        prov["sobolev"]["models"] = [k for k, v in use.items() if v]
    fkw = {**kw, "sobolev": args.sobolev} if args.sobolev and use["forward"] else kw
    if args.forward_members is not None:
        fkw = {**fkw, "members": args.forward_members}
    ikw = {**kw, "sobolev": args.sobolev} if args.sobolev and use["inverse"] else kw
    Sfi, Vfi, Jfi, Svi, Vvi = Sf, Vf, Jf, Sv, Vv
    if args.inverse_data == "jacobian":      # the inverse learns from the samples that carry their slopes
        if data.J is None:
            raise SystemExit("--inverse-data jacobian: no sample of the dataset carries its Jacobian (dzdV)")
        trj = tr[np.isfinite(data.J[tr]).all(axis=(1, 2))]
        if len(trj) < 10:
            raise SystemExit(f"--inverse-data jacobian: only {len(trj)} training samples carry a Jacobian (need >= 10)")
        if use["inverse"] and args.sobolev:
            Vfi, Sfi, Jfi, Vvi, Svi = augmented_split(data.V[trj], S[trj], 0.1, args.seed, args.augment,
                                                      J=data.J[trj], return_jacobians=True, field=args.field)
        else:
            Vfi, Sfi, Vvi, Svi = augmented_split(data.V[trj], S[trj], 0.1, args.seed, args.augment, field=args.field)
        prov["inverse_training_samples"] = int(len(trj))
    if args.forward_arch == "conv":       # the convolutional teacher (distil it into an MLP afterwards)
        from .mlp import CONV_HEAD, CONV_TRUNK
        fkw = {"trunk": CONV_TRUNK, "hidden": CONV_HEAD, "batch_size": 256, "patience": 15, "max_epochs": 150,
               **fkw}
        prov["forward_arch"] = "conv"
    if getattr(args, "finish", False):
        if args.fresh:
            raise SystemExit("--finish keeps the interrupted networks' best weights; it cannot go with --fresh")
        _finish(ck, suffix)
    if args.only == "inverse":
        return _train_inverse_only(args, out, ck, suffix, data, tr, te, prov, ikw, Sfi, Vfi, Jfi, Svi, Vvi, use)
    fwd = ForwardMLP(n=n, field=args.field, seed=args.seed, **fkw)
    fwd.fit(Vf, Sf, X_val=Vv, Y_val=Sv, progress=not args.no_progress,
            checkpoint=ck / f"forward{suffix}.ckpt", resume=not args.fresh, dataset=prov,
            jacobians=Jf if use["forward"] else None)
    inv = InverseMLP(n=n, field=args.field, seed=args.seed, **ikw)
    inv.fit(Sfi, Vfi, X_val=Svi, Y_val=Vvi, progress=not args.no_progress,
            checkpoint=ck / f"inverse{suffix}.ckpt", resume=not args.fresh, dataset=prov,
            jacobians=Jfi if use["inverse"] else None)
    # training is unaffected; predictions are group averages over the mirror images
    sym = args.augment if args.symmetry == "auto" else args.symmetry
    fsym = args.augment if args.forward_symmetry == "auto" else args.forward_symmetry
    fwd.symmetry, inv.symmetry = fsym, sym
    prov["symmetry"] = {"forward": fsym, "inverse": sym}
    ev = evaluate(fwd, data.V[te], data.U[te], inv)
    results = {"evaluation": ev.as_dict(), "n_train": int(len(tr)), "n_test": int(len(te)),
               "augment": args.augment, "symmetry": prov["symmetry"], "n_train_augmented": int(len(Vf) + len(Vv)),
               "provisional": provisional, "note": note, "seconds": time.perf_counter() - t0,
               "command": _command(args),
               "test_indices": [int(i) for i in te], "dataset": prov}
    meta = {"provisional": provisional, "note": note, "test_metrics": ev.as_dict(),
            "command": results["command"], "augment": args.augment}
    for mdl, k in ((fwd, len(tr)), (inv, prov.get("inverse_training_samples", len(tr)))):
        mdl.metadata["n_train_augmented"] = mdl.metadata.get("n_train")   # count FEM samples, not mirror images
        mdl.metadata["n_train"] = int(k)
    fwd.save(out / f"forward{suffix}.pt", **meta)
    inv.save(out / f"inverse{suffix}.pt", **meta)
    # a distillation teacher kept from the former forward model belongs to it, not to this one
    (out / f"forward_teacher{suffix}.pt").unlink(missing_ok=True)
    (out / f"inverse_base{suffix}.pt").unlink(missing_ok=True)      # likewise a design fine-tune's start
    (out / f"metrics{suffix}.json").write_text(json.dumps(results, indent=2, default=str) + "\n")
    if args.readme:
        _write_readme(out, results, fwd, inv, suffix)
    _drop_checkpoints(ck, f"forward{suffix}.ckpt", f"inverse{suffix}.ckpt")   # done: the models are saved
    print(json.dumps({k: v for k, v in results.items() if k not in ("dataset", "test_indices")}, indent=2,
                     default=str))
    return 0


def _finish(ck: Path, suffix: str) -> None:
    """``train --finish``: every interrupted network of this run ends at its best epoch so far."""
    from .training import finish_checkpoint

    paths = []
    for base in ("forward", "inverse"):
        p = ck / f"{base}{suffix}.ckpt"
        paths += [p] if p.is_file() else []
        paths += sorted(q for q in ck.glob(f"{base}{suffix}.ckpt.m*") if q.suffix not in (".done", ".tmp"))
    if not paths:
        print(f"--finish: no interrupted network in {ck}; training as usual")
    for p in paths:
        r = finish_checkpoint(p)
        print(f"--finish: {p.name} " + ("was already finished" if r["was_finished"] else
              f"ends at epoch {r['epoch']} with its best epoch {r['best_epoch']} "
              f"(validation loss {r['best_val_loss']:.4g})"), flush=True)


def _drop_checkpoints(ck: Path, *names: str) -> None:
    """Delete these checkpoints of a finished run (and their ensemble members' ``.m*``), then the
    checkpoint directory if that left it empty."""
    for name in names:
        (ck / name).unlink(missing_ok=True)
        for f in ck.glob(name + ".m*"):
            f.unlink(missing_ok=True)
    if ck.is_dir() and not any(ck.iterdir()):
        ck.rmdir()


def _train_inverse_only(args, out, ck, suffix, data, tr, te, prov, ikw, Sfi, Vfi, Jfi, Svi, Vvi, use) -> int:
    """``train --only inverse``: retrain the inverse of a shipped pair, keeping its forward model
    (and any distillation teacher); the run joins the pair's remake chain in metrics.json."""
    from .mlp import InverseMLP, load_model
    from .study import evaluate

    mpath, fpath = out / f"metrics{suffix}.json", out / f"forward{suffix}.pt"
    if not mpath.is_file() or not fpath.is_file():
        raise SystemExit(f"--only inverse: {out} has no trained pair ({fpath.name} and {mpath.name}); "
                         "train both first")
    res = json.loads(mpath.read_text())
    if [int(i) for i in te] != [int(i) for i in res.get("test_indices", [])]:
        raise SystemExit(f"--only inverse: the held-out split of these data ({len(te)} samples) is not the one "
                         f"{mpath} was scored on ({len(res.get('test_indices', []))}): pass the same --data, "
                         "--max-files, --n-test and --seed")
    fwd = load_model(fpath)
    t0 = time.perf_counter()
    inv = InverseMLP(n=data.n, field=args.field, seed=args.seed, **ikw)
    inv.fit(Sfi, Vfi, X_val=Svi, Y_val=Vvi, progress=not args.no_progress,
            checkpoint=ck / f"inverse{suffix}.ckpt", resume=not args.fresh, dataset=prov,
            jacobians=Jfi if use["inverse"] else None)
    inv.symmetry = args.augment if args.symmetry == "auto" else args.symmetry
    before = res["evaluation"]
    ev = evaluate(fwd, data.V[te], data.U[te], inv).as_dict()
    cmd = _command(args)
    inv.metadata["n_train_augmented"] = inv.metadata.get("n_train")
    inv.metadata["n_train"] = int(prov.get("inverse_training_samples", len(tr)))
    inv.save(out / f"inverse{suffix}.pt", provisional=res.get("provisional"), note=res.get("note"),
             test_metrics=ev, command=cmd, augment=args.augment)
    fwd.metadata["test_metrics"] = ev
    fwd.save(fpath)
    res["evaluation"] = ev
    res["symmetry"] = {**(res.get("symmetry") or {}), "inverse": inv.symmetry}
    for k in ("inverse_training_samples", "sobolev"):
        if k in prov:
            res["dataset"][k] = prov[k]
    # a new inverse-only run replaces the former one in the remake chain, and the members merged into it
    old = [r for r in res.get("rescored", []) if " --only inverse" in f" {r['command']}"
           or r.get("merged_inverse")]
    res["rescored"] = [r for r in res.get("rescored", []) if r not in old]
    res.setdefault("superseded", []).extend(old)
    res["rescored"].append({"command": cmd, "before": before, "after": ev,
                            "seconds": time.perf_counter() - t0})
    mpath.write_text(json.dumps(res, indent=2, default=str) + "\n")
    _drop_checkpoints(ck, f"inverse{suffix}.ckpt")
    if args.readme:
        _write_readme(out, res, fwd, inv, suffix)
    print(json.dumps({"before": before, "after": ev}, indent=2))
    return 0


def _ens(m) -> str:
    return f", ensemble of {m.members}" if getattr(m, "members", 1) > 1 else ""


def _epochs(m) -> str:
    mem = m.metadata.get("members")
    if getattr(m, "members", 1) > 1 and mem:
        return ", ".join(f"{d['epochs']} ({d['best_epoch'] + 1})" + (", stopped by hand" if d.get("stopped_by_user")
                                                                       else "") for d in mem)
    return f"{m.history.epochs} ({m.history.best_epoch + 1})" + (", stopped by hand" if m.history.stopped_by_user
                                                                else "")


def _seconds(m) -> float:
    mem = m.metadata.get("members")
    if getattr(m, "members", 1) > 1 and mem and all("seconds" in d for d in mem):
        return float(sum(d["seconds"] for d in mem))
    return float(m.history.seconds)


def _trunk(m) -> str:
    t = getattr(m, "trunk", ())
    return f"conv 3 x 3 {t} on the pixel grid, then " if t else ""


def _write_readme(out: Path, res: dict, fwd, inv, suffix: str) -> None:
    ev = res["evaluation"]
    fl = res["dataset"].get("files", [])
    if len(fl) > 8:         # the generator's chunks: one line, the digests stay in metrics.json
        files = (f"{len(fl)} files, `{Path(fl[0]['file']).name}` ... `{Path(fl[-1]['file']).name}` "
                 f"({sum(int(f['samples']) for f in fl)} samples; each file's sha1 in `metrics{suffix}.json`)")
    else:
        files = ", ".join(f"`{Path(f['file']).name}` ({f['samples']} samples, sha1 {f['sha1']})" for f in fl)
    status = (f"**{res['note']}**: a provisional model; the issue asks for at least {PROVISIONAL_BELOW} training "
              "samples and 1000 test samples." if res["provisional"] else res["note"] + ".")
    src = "stand-in (NOT FEM)" if "STAND-IN" in str(res.get("note", "")).upper() else "FEM"
    ds = res["dataset"]
    extra = ""
    if "inverse_training_samples" in ds:
        extra += (f" The inverse was trained on the {ds['inverse_training_samples']} training samples that carry their "
                  "exact Jacobian dz/dV (`--inverse-data jacobian`).")
    if "sobolev" in ds:
        extra += (f" Sobolev training (weight {ds['sobolev']['weight']}, models: {', '.join(ds['sobolev'].get('models', []))}): "
                  "the network's directional derivatives are fitted to the FEM's exact ones as well as its values "
                  "(see notebook 05).")
    dz = res.get("design")
    if isinstance(dz, dict):
        extra += (f" The inverse was then fine-tuned (`design`, {dz.get('epochs', '?')} epochs, "
                  f"{float(dz.get('seconds', 0)):.0f} s: the table's figures for it) from `inverse_base.pt` on all the "
                  f"FEM training samples (those with a Jacobian under the Sobolev loss"
                  + (f"; each FEM row {int(dz['fem_weight'])} times per epoch" if int(dz.get("fem_weight", 1)) > 1 else "")
                  + f") and on {dz['targets']} random "
                  "design targets (`parmslab.targets.random_target`: strokes, "
                  "domes, saddles, ridges, waves; not the library targets) labelled with the optimiser's voltages "
                  f"(median residual {float(dz.get('label_rmse_median_mm', float('nan'))):.2f} mm through the "
                  "forward model): it answers unreachable targets as the optimiser would (notebook 05).")
    sy = res.get("symmetry")
    if isinstance(sy, dict):
        extra += (f" Predictions are averaged over the sheet's symmetry group (`SymmetrisedModule`; mirrors, and "
                  f"with `+sign` or `sign` the reversal V -> -V, which reflects the sheet through its plane): forward "
                  f"`{sy.get('forward')}`, inverse `{sy.get('inverse')}`.")
    bound = ""
    idf = out / "identifiability.json"
    if idf.is_file():
        try:
            b = json.loads(idf.read_text())
            need = b["sigma_for_r2"]
            bound = ("\n\nThe conditioning bound (`identifiability.json`, from the dataset's exact Jacobians; "
                     "`" + b["command"] + "`): an ideal inverse needs the surface to within "
                     + ", ".join(f"{float(need[k]):.3f} mm for voltage R2 {k}" for k in ("0.9", "0.95", "0.98"))
                     + " (per grid point); the median singular values of dz/dV run from "
                     f"{b['singular_values_mm_per_V'][0]:.1f} to {b['singular_values_mm_per_V'][-1]:.2f} mm/V. "
                     "See notebook 05.")
        except (KeyError, TypeError, ValueError, IndexError):
            bound = ""
    if " --finish" in f" {res['command']} ":
        bound += ("\n\n`--finish` in the command below: a network's fit was interrupted once its validation loss "
                  "had flattened out and ended at its best epoch so far (\"stopped by hand\" in the table). On a "
                  "fresh machine the same command has no checkpoint to finish and trains that network until its "
                  "early-stopping patience runs out: a few more epochs at the smallest learning rate, a marginally "
                  "different network.")
    remake = "nice .venv/bin/" + res["command"] if res["command"].startswith("python ") else res["command"]
    nfiles = len(res["dataset"].get("files", []))
    if nfiles and "--max-files" not in remake:
        remake += f" --max-files {nfiles}"
    for r in res.get("rescored", []):
        if r.get("note"):
            remake += "\n# " + r["note"]
        remake += "\n" + ("nice .venv/bin/" + r["command"] if r["command"].startswith("python ") else r["command"])
    text = f"""# data/models/

Trained surrogates of the sheet (issue 5; meant to be trained on the FEM), loaded by `parmslab.control.inverse`, the
virtual device and the interactive notebooks:

```python
from parmslab.models import load_model
fwd = load_model("data/models/forward{suffix}.pt")   # (B, 6, 6) V -> (B, 20, 20) z, mm
inv = load_model("data/models/inverse{suffix}.pt")   # (B, 20, 20) z, mm -> (B, 6, 6) V
```

{status}

| file | model | field | hidden layers | parameters | epochs (best) per member | training time |
| --- | --- | --- | --- | ---: | --- | ---: |
| `forward{suffix}.pt` | `ForwardMLP` | {fwd.field} | {_trunk(fwd)}{fwd.hidden} {fwd.activation}{_ens(fwd)} | {fwd.n_parameters:,} | {_epochs(fwd)} | {_seconds(fwd):.0f} s |
| `inverse{suffix}.pt` | `InverseMLP` | {inv.field} | {inv.hidden} {inv.activation}{_ens(inv)} | {inv.n_parameters:,} | {_epochs(inv)} | {_seconds(inv):.0f} s |

Held-out {src} test set: {res['n_test']} samples never used for training or early stopping
({res['dataset'].get('split')}); training set {res['n_train']} samples
(of which 10 % are the early-stopping validation split).{extra}

| metric (held-out {src} test set) | value | issue-5 target |
| --- | ---: | ---: |
| forward R2 (z, uniform average over the 400 outputs) | {ev['forward_r2']:.4f} | >= 0.995 |
| forward RMSE | {ev['forward_rmse']:.3f} mm | |
| inverse voltage R2 | {ev['inverse_r2']:.4f} | >= 0.98 |
| inverse voltage RMSE | {ev['inverse_rmse']:.3f} V | |
| forward-model surface RMSE of the inverse's voltages | {ev['inverse_surface_rmse']:.3f} mm | |{bound}

Dataset: {files or 'see metrics.json'}.

Remake (CPU, about the training time above; single-threaded torch, `nice` on a shared machine;
`--max-files` keeps the training set to the files above while the dataset grows; a `rescore` line
sets the prediction symmetry after training, which `train` itself now does by default; a `distill`
line replaces the forward ensemble by one network trained on the FEM samples and on the
symmetrised ensemble's labels, keeping the ensemble as `forward_teacher.pt`; a `design` line
fine-tunes the inverse on the FEM samples and on the optimiser's voltages for random design
targets, keeping the network it started from as `inverse_base.pt`):

```sh
{remake}
```

`metrics{suffix}.json` holds the same numbers, the dataset provenance and the exact command of this
run (`{res['command']}`). Each `.pt` file carries its geometry, sampling grid, field,
normalisation, training history, dataset provenance and format version; `load_model` refuses a
file made for another geometry or a newer format.
"""
    (out / "README.md").write_text(text)


def cmd_study(args) -> int:
    from .study import learning_curve

    data, tr, te = _load(args)
    sizes = [int(s) for s in args.sizes]

    def show(p):
        print(f"{p.direction:8s} {p.field:6s} {p.arch:6s} n={p.n_train:5d} R2={p.r2:.4f} MSE={p.mse:.4g} "
              f"({p.epochs} epochs, {p.seconds:.0f} s)", flush=True)

    if args.patience is not None and args.patience < 1:
        raise SystemExit(f"--patience must be >= 1, got {args.patience}")
    if args.snapshot and args.fresh:
        raise SystemExit("--snapshot reads the checkpoint of a run: it cannot be combined with --fresh")
    ck = Path(args.checkpoint) if args.checkpoint else Path(args.out).with_suffix(".checkpoints")
    try:
        res = learning_curve(data.V[tr], data.U[tr], data.V[te], data.U[te], sizes=sizes,
                             directions=args.directions, fields=args.fields, archs=args.archs,
                             max_epochs=args.max_epochs, progress=not args.no_progress, on_point=show,
                             overrides=None if args.patience is None else {"patience": args.patience},
                             checkpoint=ck, resume=not args.fresh, augment=args.augment,
                             train=not args.snapshot)
    except ValueError as e:
        raise SystemExit(str(e))
    res.info.update({"dataset": data.provenance, "seed": args.seed, "command": _command(args)})
    if "partial" in res.info:        # the run's own command (without --snapshot) finishes it
        res.info["command"] = res.info["command"].replace(" --snapshot", "")
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res.as_dict(), indent=2, default=str) + "\n")
    _study_markdown(res, Path(args.out).with_suffix(".md"))
    if "partial" in res.info:
        pa = res.info["partial"]
        print(f"{args.out}: snapshot of {pa['points']} of {pa['of']} points (the run resumes from {ck})")
    else:
        shutil.rmtree(ck, ignore_errors=True)       # done: every point is in --out
    print(res.to_markdown())
    return 0


def _study_markdown(res, path: Path) -> None:
    """The study's table as Markdown next to its JSON record (what notebook 05 plots)."""
    info = res.info
    head = ["## Models: training study (Fig. 3B/C analogue)", "",
            f"Written by `{info.get('command', 'python -m parmslab.models study')}` from the FEM dataset "
            f"({info.get('n_available', '?')} training samples available, {info.get('n_test', '?')} held-out test "
            f"samples, augment {info.get('augment', 'none')}). R2 is the uniform average over outputs (scikit-learn's "
            "`r2_score`); the inverse's is over the 36 voltages. The paper (5000 samples): forward 0.880 / 0.873, "
            "inverse 0.822 / 0.855 (z / total).", ""]
    if "partial" in info:
        pa = info["partial"]
        head += [f"**Partial record**: {pa['points']} of {pa['of']} points; not yet trained: "
                 f"{', '.join(pa['missing'])}.", ""]
    if info.get("note"):
        head += [str(info["note"]), ""]
    has_total_inverse = any(p.direction == "inverse" and p.field == "total" for p in res.points)
    tail = [] if not has_total_inverse else ["", "The inverse from the total displacement `sqrt(ux^2 + uy^2 + uz^2)` cannot recover the voltages for "
            "any model: reversing every voltage mirrors the sheet in z exactly, so V and -V give the same total "
            "(`tests/test_fem.py::test_reversed_voltages_mirror_the_sheet_in_z_at_large_deformation`), and with the "
            "paper's symmetric sampler the best estimate is 0 (R2 <= 0)."]
    path.write_text("\n".join(head) + "\n" + res.to_markdown() + "\n" + "".join(t + "\n" for t in tail))


def cmd_spread(args) -> int:
    """FEM surface change under tiny voltage perturbations (the multistability bound)."""
    import torch

    from ..geometry import ArrayGeometry
    from .study import perturbation_spread

    for k, v in (("--samples", args.samples), ("--count", args.count)):
        if v < 1:
            raise ValueError(f"{k} must be >= 1, got {v}")
    if not (np.isfinite(args.eps) and args.eps > 0):
        raise ValueError(f"--eps must be a finite voltage step > 0 V, got {args.eps}")
    torch.set_num_threads(args.threads)
    g = ArrayGeometry()
    rng = np.random.default_rng(args.seed)
    levels = np.round(np.arange(-20, 21) / 20, 2)          # the paper's sampler: -1, -0.95, ..., 1
    rows = []
    for k in range(args.samples):
        V = rng.choice(levels, size=g.shape)
        t0 = time.perf_counter()
        r = perturbation_spread(V, eps=args.eps, count=args.count, seed=args.seed + k, geometry=g)
        rows.append({"V": V.tolist(), "eps": args.eps, "rmse": r["rmse"].tolist(),
                     "max_abs": [float(np.nanmax(np.abs(z - r["z0"]))) for z in r["z"]],
                     "height_range": float(np.ptp(r["z0"])), "seconds": time.perf_counter() - t0,
                     "solves": args.count + 1})
        print(json.dumps(rows[-1]["rmse"]), f"range {rows[-1]['height_range']:.1f} mm", flush=True)
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps({"command": _command(args),
                                              "samples": rows}, indent=1) + "\n")
    return 0


def cmd_identify(args) -> int:
    """The conditioning bound on the inverse: voltage R2 against surface precision."""
    from .data import load_fem_data
    from .study import identifiability_bound

    if any(x <= 0 for x in args.sigma):
        raise SystemExit(f"--sigma must be > 0 mm, got {args.sigma}")
    data = load_fem_data(args.data, jacobians=True)
    if data.J is None:
        raise SystemExit(f"{args.data}: no sample carries its Jacobian (dzdV); regenerate with jacobians")
    test = data.test if data.test is not None else np.zeros(len(data), bool)
    prior = data.V[~test] if (~test).sum() >= 2 else data.V
    J = data.J[test] if test.sum() and np.isfinite(data.J[test]).all(axis=(1, 2)).any() else data.J
    b = identifiability_bound(J, prior, sigma=sorted(args.sigma))
    res = {"command": _command(args), "jacobians_from": "test split" if J is not data.J else "all samples",
           **b.as_dict(), "sigma_for_r2": {str(r): b.sigma_for(r) for r in (0.9, 0.95, 0.98)}}
    if args.models:
        from .mlp import load_model
        inv = load_model(Path(args.models) / "inverse.pt")
        te = np.flatnonzero(test) if test.any() else np.arange(len(data))
        r2 = inv.score(data.surface(inv.field)[te], data.V[te])
        res["shipped_inverse"] = {"path": str(Path(args.models) / "inverse.pt"), "voltage_r2": r2,
                                  "equivalent_sigma_mm": b.sigma_for(r2)}
    for s_, r in zip(b.sigma, b.r2):
        print(f"sigma {s_:7.3f} mm per grid point: voltage R2 <= {r:.4f}")
    for r, s_ in res["sigma_for_r2"].items():
        print(f"voltage R2 {r} needs the surface to within {s_:.3f} mm per grid point")
    if "shipped_inverse" in res:
        si = res["shipped_inverse"]
        print(f"shipped inverse: voltage R2 {si['voltage_r2']:.4f}, as an ideal inverse at "
              f"{si['equivalent_sigma_mm']:.3f} mm")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(res, indent=1) + "\n")
        md = Path(args.out).parent
        if args.models and md.resolve() == Path(args.models).resolve() and (md / "metrics.json").is_file() \
                and (md / "README.md").is_file():          # the models' README quotes the bound
            from .mlp import load_model
            _write_readme(md, json.loads((md / "metrics.json").read_text()), load_model(md / "forward.pt"),
                          inv, "")
    return 0


def cmd_standin(args) -> int:
    """Stand-in training data from the virtual device's LINEAR plate (not the FEM)."""
    import h5py

    from ..device import PlateShape
    from ..geometry import ArrayGeometry

    if args.n < 1:
        raise ValueError(f"--n must be >= 1 samples, got {args.n}")
    g = ArrayGeometry()
    X, Y = g.sampling_grid(20)
    ps = PlateShape(m=args.m)
    rng = np.random.default_rng(args.seed)
    V = rng.choice(np.round(np.arange(-20, 21) / 20, 2), size=(args.n,) + g.shape)
    z = np.stack([ps(v, g, None).z(X, Y) for v in V])
    U = np.stack([np.zeros_like(z), np.zeros_like(z), z], axis=-1)
    with h5py.File(args.out, "w") as h:
        h["V"] = V
        h["disp"] = U
        h["test"] = (np.arange(args.n) % 6) == 5
        h.attrs["solver"] = f"STAND-IN, NOT FEM: parmslab.device.PlateShape(m={args.m}) small-deflection linear plate"
        h.attrs["sampler"] = f"paper (-1, -0.95, ..., 1), seed {args.seed}"
    print(f"{args.n} stand-in samples -> {args.out}")
    return 0


def _shipped(args, what: str):
    """``(models dir, metrics.json path, its content, the FEM data it was made from)`` of a trained
    pair, after checking every dataset file against its recorded digest."""
    import torch

    from .data import _digest, load_fem_data

    torch.set_num_threads(args.threads)
    d = Path(args.models)
    mpath = d / "metrics.json"
    res = json.loads(mpath.read_text())
    files = [Path(args.root) / f["file"] for f in res["dataset"]["files"]]
    for p, f in zip(files, res["dataset"]["files"]):
        if not p.is_file() or _digest(p) != f["sha1"]:
            raise SystemExit(f"{p}: missing or changed since the models were trained (sha1 {f['sha1']}): cannot {what}")
    return d, mpath, res, load_fem_data(files)


def cmd_rescore(args) -> int:
    """Set the shipped pair's prediction symmetry and re-score it on its own stated split."""
    from .mlp import load_model
    from .study import evaluate

    d, mpath, res, data = _shipped(args, "re-score")
    te = np.asarray(res["test_indices"], dtype=int)
    fwd, inv = load_model(d / "forward.pt"), load_model(d / "inverse.pt")
    before = res["evaluation"]
    fwd.symmetry, inv.symmetry = args.forward, args.inverse
    ev = evaluate(fwd, data.V[te], data.U[te], inv).as_dict()
    cmd = _command(args)
    res["evaluation"] = ev
    res["symmetry"] = {"forward": args.forward, "inverse": args.inverse}
    res.setdefault("rescored", []).append({"command": cmd, "before": before, "after": ev,
                                           "symmetry": res["symmetry"]})
    for mdl, name in ((fwd, "forward.pt"), (inv, "inverse.pt")):
        mdl.metadata["test_metrics"] = ev
        mdl.save(d / name)
    mpath.write_text(json.dumps(res, indent=2, default=str) + "\n")
    if args.readme:
        _write_readme(d, res, fwd, inv, "")
    print(json.dumps({"before": before, "after": ev}, indent=2))
    return 0


def _keep_original(d: Path, what: str, keep: str, marker: str, made: str) -> Path:
    """``d / keep``: the shipped ``what`` model a run starts from, copied there on the first run
    (a later run starts from it again, not from its own earlier result)."""
    from .mlp import load_model
    path = d / keep
    if not path.is_file():
        if marker in load_model(d / f"{what}.pt").metadata:
            raise SystemExit(f"{d / f'{what}.pt'} is already {made} and {path} is missing")
        shutil.copyfile(d / f"{what}.pt", path)
    return path


def _inherit(dst, src) -> None:
    """Copy the shipped-pair metadata (provisional flag, note, training command, augmentation)
    from the model ``dst`` replaces."""
    for k in ("provisional", "note", "command", "augment"):
        if k in src.metadata:
            dst.metadata[k] = src.metadata[k]


def _chain_replace(res: dict, word: str, cmd: str, before: dict, ev: dict) -> None:
    """Append this run to the remake chain; earlier lines of the same subcommand ``word`` (which
    this run supersedes) move to ``superseded``."""
    old = [r for r in res.get("rescored", []) if f" {word} " in f" {r['command']} "]
    res["rescored"] = [r for r in res.get("rescored", []) if r not in old]
    res.setdefault("superseded", []).extend(old)
    res["rescored"].append({"command": cmd, "before": before, "after": ev})


def cmd_distill(args) -> int:
    """Replace the shipped forward model by one network trained on its (symmetrised) labels."""
    from .data import augmented_split
    from .distill import distill_forward
    from .mlp import load_model
    from .study import evaluate

    d, mpath, res, data = _shipped(args, "distill")
    teacher_path = _keep_original(d, "forward", "forward_teacher.pt", "distilled", "a distilled student")
    teacher = load_model(teacher_path, device="cpu")
    teacher.symmetry = args.teacher_symmetry
    te = np.asarray(res["test_indices"], dtype=int)
    tr = np.setdiff1d(np.arange(len(data)), te)
    S = data.surface(teacher.field)
    Vf, Sf, Vv, Sv = augmented_split(data.V[tr], S[tr], 0.1, args.split_seed, res.get("augment", "d4"),
                                     field=teacher.field)
    for k, v in (("--patience", args.patience), ("--max-epochs", args.max_epochs)):
        if v is not None and v < 1:
            raise SystemExit(f"{k} must be >= 1, got {v}")
    fit_kw = {k: v for k, v in (("patience", args.patience), ("max_epochs", args.max_epochs)) if v is not None}
    student = distill_forward(teacher, Vf, Sf, Vv, Sv, n_synthetic=args.synthetic, seed=args.seed,
                              sobolev=args.sobolev, n_jacobian=args.jacobian_samples if args.sobolev else 0,
                              per_epoch=args.per_epoch,
                              progress=not args.no_progress, dataset=teacher.metadata.get("dataset"),
                              checkpoint=d / ".checkpoints" / "forward_student.ckpt", **fit_kw)
    inv = load_model(d / "inverse.pt")
    before = res["evaluation"]
    ev = evaluate(student, data.V[te], data.U[te], inv).as_dict()
    cmd = _command(args)
    _inherit(student, teacher)
    student.metadata["n_train"] = teacher.metadata.get("n_train")
    student.metadata["test_metrics"] = ev
    student.save(d / "forward.pt")
    res["evaluation"] = ev
    res["distilled"] = {**student.metadata["distilled"], "teacher_file": str(teacher_path)}
    # a new distillation replaces the former student: its line leaves the remake chain
    _chain_replace(res, "distill", cmd, before, ev)
    res["symmetry"] = {**(res.get("symmetry") or {}), "forward": student.symmetry}
    mpath.write_text(json.dumps(res, indent=2, default=str) + "\n")
    _drop_checkpoints(d / ".checkpoints", "forward_student.ckpt")
    if args.readme:
        _write_readme(d, res, student, inv, "")
    print(json.dumps({"before": before, "after": ev}, indent=2))
    return 0


def cmd_design(args) -> int:
    """Fine-tune the shipped inverse on the FEM samples and on the optimiser's answers to random
    design targets (:mod:`.design`); the network it starts from is kept as ``inverse_base.pt``."""
    from .data import load_fem_data
    from .design import design_labels, finetune_inverse
    from .mlp import load_model
    from .study import evaluate

    d, mpath, res, data = _shipped(args, "fine-tune the inverse")
    for k, v in (("--targets", args.targets), ("--workers", args.workers), ("--max-epochs", args.max_epochs),
                 ("--patience", args.patience), ("--fem-weight", args.fem_weight)):
        if v < 1:
            raise SystemExit(f"{k} must be >= 1, got {v}")
    base_path = _keep_original(d, "inverse", "inverse_base.pt", "design", "fine-tuned on design targets")
    ck = d / ".checkpoints"
    Z, V, R = design_labels(d / "forward.pt", base_path, args.targets, args.seed, workers=args.workers,
                            checkpoint_dir=ck / "design", progress=not args.no_progress)
    te = np.asarray(res["test_indices"], dtype=int)
    tr = np.setdiff1d(np.arange(len(data)), te)
    base = load_model(base_path, device="cpu")
    n_fem = base.metadata.get("n_train")
    J = None
    if args.sobolev > 0:
        files = [Path(args.root) / f["file"] for f in res["dataset"]["files"]]
        J = load_fem_data(files, jacobians=True).J
        J = None if J is None else J[tr]
    S = data.surface(base.field)
    prov = {**(base.metadata.get("dataset") or {}),
            "design": {"targets": int(args.targets), "seed": int(args.seed), "generator": "parmslab.targets.random_target",
                       "labels": "inverse(target, 'optimise') through forward.pt, warm start inverse_base.pt",
                       "label_rmse_median_mm": float(np.median(R)), "fem_weight": int(args.fem_weight)}}
    inv = finetune_inverse(base, data.V[tr], S[tr], V, Z, fem_J=J, augment=res.get("augment", "d4"),
                           sobolev=args.sobolev, max_epochs=args.max_epochs, lr=args.lr, patience=args.patience,
                           seed=args.split_seed, fem_weight=args.fem_weight, progress=not args.no_progress,
                           checkpoint=ck / "inverse_design.ckpt", dataset=prov)
    fwd = load_model(d / "forward.pt")
    before = res["evaluation"]
    ev = evaluate(fwd, data.V[te], data.U[te], inv).as_dict()
    cmd = _command(args)
    _inherit(inv, base)
    inv.metadata["n_train_augmented"] = inv.metadata.get("n_train")   # rows fitted (mirror images, design)
    inv.metadata["n_train"] = n_fem                                    # FEM samples, as ``train`` counts them
    inv.metadata["design"] = prov["design"]
    inv.metadata["test_metrics"] = ev
    inv.save(d / "inverse.pt")
    fwd.metadata["test_metrics"] = ev
    fwd.save(d / "forward.pt")
    res["evaluation"] = ev
    res["design"] = {**prov["design"], "base_file": str(base_path), "epochs": int(inv.history.epochs),
                     "seconds": float(inv.history.seconds)}
    _chain_replace(res, "design", cmd, before, ev)
    mpath.write_text(json.dumps(res, indent=2, default=str) + "\n")
    _drop_checkpoints(ck, "inverse_design.ckpt")
    if args.readme:
        _write_readme(d, res, fwd, inv, "")
    print(json.dumps({"before": before, "after": ev}, indent=2))
    return 0


def cmd_merge(args) -> int:
    """Grow the shipped inverse (or forward) into an ensemble with separately trained networks, or
    (``--replace``) put such networks in its place; either way re-scored on the pair's test split."""
    from .mlp import load_model, merge_models
    from .study import evaluate

    d, mpath, res, data = _shipped(args, "merge")
    te = np.asarray(res["test_indices"], dtype=int)
    name = f"{args.what}.pt"
    base = load_model(d / name)
    added = [load_model(p) for p in args.add]
    want = [f["sha1"] for f in res["dataset"]["files"]]
    for p, m in zip(args.add, added):
        ds = m.metadata.get("dataset") or {}
        got = [f.get("sha1") for f in ds.get("files", [])]
        if got != want or ds.get("split") != res["dataset"].get("split") or \
                int(ds.get("n_test", -1)) != int(res["dataset"].get("n_test", -2)):
            raise SystemExit(f"{p}: not trained on this pair's dataset and split (its files, split and n_test must "
                             f"match {mpath}): its training set could hold the held-out samples")
    if args.replace:          # the added networks take the shipped one's place
        merged = added[0] if len(added) == 1 else merge_models(added)
    else:
        merged = merge_models([base, *added])
    merged.symmetry = base.symmetry
    other_name = "inverse.pt" if args.what == "forward" else "forward.pt"
    other = load_model(d / other_name)
    fwd, inv = (merged, other) if args.what == "forward" else (other, merged)
    before = res["evaluation"]
    ev = evaluate(fwd, data.V[te], data.U[te], inv).as_dict()
    cmd = _command(args)
    merged.metadata["test_metrics"] = ev
    if not args.replace:
        merged.metadata["command"] = base.metadata.get("command")
    merged.metadata.pop("file", None)
    merged.save(d / name)
    other.metadata["test_metrics"] = ev
    other.save(d / other_name)
    res["evaluation"] = ev
    chain = res.setdefault("rescored", [])
    if args.replace:          # how the replaced network was made leaves the remake chain
        key = "merged_inverse" if args.what == "inverse" else "merged_forward"
        gone = [r for r in chain if r.get(key) or (args.what == "inverse" and " --only inverse" in f" {r['command']}")
                or (args.what == "forward" and " distill " in f" {r['command']} ")]
        res.setdefault("superseded", []).extend(gone)
        chain[:] = [r for r in chain if r not in gone]
    for m in added:       # how each added network was made, then the merge
        chain.append({"command": str(m.metadata.get("command")), "merged_inverse": args.what == "inverse",
                      "merged_forward": args.what == "forward",
                      "note": "run in a copy of this directory (the pair it trains against), output "
                              + ("taken over" if args.replace else "merged") + " below"})
    chain.append({"command": cmd, "before": before, "after": ev, "merged_inverse": args.what == "inverse",
                  "merged_forward": args.what == "forward", "members": merged.members})
    mpath.write_text(json.dumps(res, indent=2, default=str) + "\n")
    if args.readme:
        _write_readme(d, res, fwd, inv, "")
    print(json.dumps({"before": before, "after": ev, "members": merged.members}, indent=2))
    return 0


def cmd_evaluate(args) -> int:
    from .mlp import load_model
    from .study import evaluate

    data, tr, te = _load(args)
    d = Path(args.models)
    fwd, inv = load_model(d / "forward.pt"), load_model(d / "inverse.pt")
    print(json.dumps(evaluate(fwd, data.V[te], data.U[te], inv).as_dict(), indent=2))
    return 0


@cli("python -m parmslab.models")
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m parmslab.models", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("train", help="train forward + inverse MLPs and save them")
    _common(p)
    p.add_argument("--out", default="data/models", help="output directory")
    p.add_argument("--field", default="z", choices=("z", "total", "displacement"))
    p.add_argument("--fresh", action="store_true", help="ignore checkpoints of an interrupted run")
    p.add_argument("--finish", action="store_true",
                   help="end every interrupted network of this run at its best epoch so far (early stopping "
                        "decided by hand: interrupt a fit whose validation loss has flattened out, re-run the "
                        "same command with --finish); networks not yet started train as usual")
    p.add_argument("--only", default="both", choices=("both", "inverse"),
                   help="'inverse': retrain only the inverse of the pair in --out (same data and split), keeping "
                        "its forward model and distillation teacher; the run joins the remake chain")
    p.add_argument("--augment", default="d4", choices=SYMMETRIES,
                   help="add the exact mirror images of the training samples (default d4: 8x)")
    p.add_argument("--symmetry", default="auto", choices=("auto",) + SYMMETRIES,
                   help="the inverse predicts with the group average over these symmetries (default auto: the "
                        "--augment group; measured on 483 FEM test samples: inverse R2 0.910 -> 0.917)")
    p.add_argument("--forward-symmetry", default="none", choices=("auto",) + SYMMETRIES,
                   help="the same for the forward model (default none: d4 gains forward R2 0.856 -> 0.869 but "
                        "costs 8x the evaluations, over the 0.5 ms single-sample budget)")
    p.add_argument("--taylor", type=int, default=0,
                   help="first-order pseudo-samples per training sample from its exact Jacobian (default 0)")
    p.add_argument("--taylor-radius", type=float, default=0.1, help="their voltage step per pixel, V")
    p.add_argument("--sobolev", type=float, default=0.0,
                   help="weight of the directional-derivative loss on the samples that carry their exact "
                        "Jacobian (default 0: values only)")
    p.add_argument("--inverse-data", default="all", choices=("all", "jacobian"),
                   help="train the inverse on all training samples or only on those that carry their Jacobian")
    p.add_argument("--sobolev-models", default="both", choices=("forward", "inverse", "both"),
                   help="which models get the Sobolev loss (measured: it helps the inverse most)")
    p.add_argument("--forward-arch", default="mlp", choices=("mlp", "conv"),
                   help="forward network: 'mlp' (3 x 512) or 'conv' (a convolutional trunk on the pixel grid, "
                        "CONV_TRUNK + CONV_HEAD: more accurate, about 10 x the cost per prediction; meant as the "
                        "teacher of 'distill'). Measured, one network, held-out R2: 0.882 on the 2417-sample set "
                        "(the MLP ensemble of 2: 0.856); 0.892 (d4 0.911) on 4370 samples; 0.897 (d4 0.918) on the "
                        "complete 5000 + 1000 set. Its 3 x 512 student from 240 000 d4-teacher labels, 60 000 per "
                        "epoch (distill --per-epoch): 0.891 on the 4370-sample set; 0.8957 (d4 0.909) on the complete set "
                        "with the teacher's slopes (distill --sobolev 1 --jacobian-samples 4000: the shipped one)")
    p.add_argument("--forward-members", type=int, default=None,
                   help="ensemble size of the forward model (default: --members)")
    p.add_argument("--members", type=int, default=4,
                   help="ensemble size of each model (default 4: the mean of 4 networks from seeds seed..seed+3)")
    p.add_argument("--source", default="FEM",
                   help="what the data are, for the metadata (anything but FEM marks the models provisional)")
    p.add_argument("--readme", action=argparse.BooleanOptionalAction, default=True,
                   help="write <out>/README.md with the metrics and the command")
    p.set_defaults(func=cmd_train)
    p = sub.add_parser("rescore", help="set the shipped models' prediction symmetry and re-score them on "
                                       "their own test split (metrics.json, README and metadata updated)")
    p.add_argument("--models", default="data/models")
    p.add_argument("--root", default=".", help="where the dataset paths of metrics.json are relative to")
    p.add_argument("--forward", default="none", choices=SYMMETRIES)
    p.add_argument("--inverse", default="d4", choices=SYMMETRIES)
    p.add_argument("--threads", type=arg_int(1), default=1)
    p.add_argument("--readme", action=argparse.BooleanOptionalAction, default=True)
    p.set_defaults(func=cmd_rescore)
    p = sub.add_parser("merge", help="grow a shipped model into an ensemble with networks trained separately on "
                                     "the same dataset and split (e.g. train --only inverse --seed 1 in a copy); "
                                     "re-scored on the pair's test split")
    p.add_argument("--models", default="data/models")
    p.add_argument("--what", default="inverse", choices=("inverse", "forward"))
    p.add_argument("--add", nargs="+", required=True, help="model files (.pt) whose networks join the ensemble")
    p.add_argument("--replace", action="store_true",
                   help="the added networks replace the shipped one instead of joining it (e.g. the network "
                        "with the lower validation loss of two trained separately)")
    p.add_argument("--root", default=".", help="where the dataset paths of metrics.json are relative to")
    p.add_argument("--threads", type=arg_int(1), default=1)
    p.add_argument("--readme", action=argparse.BooleanOptionalAction, default=True)
    p.set_defaults(func=cmd_merge)
    p = sub.add_parser("distill", help="replace the shipped forward model by one network trained on the FEM "
                                       "samples and on its own (symmetrised) labels at fresh voltages; the "
                                       "teacher is kept as forward_teacher.pt")
    p.add_argument("--models", default="data/models")
    p.add_argument("--root", default=".", help="where the dataset paths of metrics.json are relative to")
    p.add_argument("--teacher-symmetry", default="d4", choices=SYMMETRIES)
    p.add_argument("--synthetic", type=int, default=60000, help="teacher-labelled voltage patterns")
    p.add_argument("--seed", type=int, default=1000, help="their sampler seed (the dataset uses 0)")
    p.add_argument("--split-seed", type=int, default=0, help="the early-stopping split of train (its --seed)")
    p.add_argument("--sobolev", type=float, default=0.0,
                   help="weight of matching the teacher's directional derivatives (0: values only)")
    p.add_argument("--jacobian-samples", type=int, default=10000,
                   help="synthetic patterns that carry the teacher's Jacobian (with --sobolev)")
    p.add_argument("--per-epoch", type=int, default=None,
                   help="synthetic patterns drawn afresh from the --synthetic pool each epoch (default: all; "
                        "measured with a conv teacher on 4370 samples: --synthetic 240000 --per-epoch 60000 "
                        "--teacher-symmetry d4 gave a student of held-out R2 0.891 (0.864 for the shipped "
                        "student on those 728 samples; 0.868 with 40 000 fixed labels on the 4000-sample set)")
    p.add_argument("--patience", type=int, default=None,
                   help="the student's early-stopping patience, epochs (default 15; the R2 0.891 run: 20)")
    p.add_argument("--max-epochs", type=int, default=None,
                   help="the student's epoch limit (default 80; the R2 0.891 run: 150, best epoch 96)")
    p.add_argument("--threads", type=arg_int(1), default=1)
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--readme", action=argparse.BooleanOptionalAction, default=True)
    p.set_defaults(func=cmd_distill)
    p = sub.add_parser("design", help="fine-tune the shipped inverse on the FEM samples and on the optimiser's "
                                      "voltages for random design targets (strokes, domes, saddles, ridges, "
                                      "waves); the starting network is kept as inverse_base.pt")
    p.add_argument("--models", default="data/models")
    p.add_argument("--root", default=".", help="where the dataset paths of metrics.json are relative to")
    p.add_argument("--targets", type=int, default=8000, help="random design targets labelled by the optimiser")
    p.add_argument("--seed", type=int, default=1, help="their seed (target i: random_target(seed * 10^6 + i))")
    p.add_argument("--workers", type=int, default=2, help="labelling processes")
    p.add_argument("--sobolev", type=float, default=1.0, help="weight of the FEM Jacobians' loss (0: values only)")
    p.add_argument("--max-epochs", type=int, default=40)
    p.add_argument("--patience", type=int, default=15)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--split-seed", type=int, default=0, help="the early-stopping split's seed")
    p.add_argument("--fem-weight", type=int, default=1,
                   help="repeats of the FEM training rows per epoch (their weight against the design rows)")
    p.add_argument("--threads", type=arg_int(1), default=1)
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--readme", action=argparse.BooleanOptionalAction, default=True)
    p.set_defaults(func=cmd_design)
    p = sub.add_parser("study", help="R2/MSE against training-set size")
    _common(p)
    p.add_argument("--out", default="docs/models_study.json")
    p.add_argument("--sizes", nargs="+", default=[250, 500, 1000, 2000, 5000])
    p.add_argument("--directions", nargs="+", default=["forward", "inverse"])
    p.add_argument("--fields", nargs="+", default=["z", "total"])
    p.add_argument("--archs", nargs="+", default=["ours", "paper"])
    p.add_argument("--patience", type=int, default=None, help="early-stopping patience of every network, epochs")
    p.add_argument("--checkpoint", default=None,
                   help="directory of the resumable state (default: --out with the suffix .checkpoints); "
                        "a killed study resumes from it")
    p.add_argument("--fresh", action="store_true", help="ignore the checkpoint of an interrupted study")
    p.add_argument("--snapshot", action="store_true",
                   help="train nothing: write --out from the points the checkpoint holds so far (a run still "
                        "going or killed; the record says it is partial), keeping the checkpoint")
    p.add_argument("--augment", default="d4", choices=SYMMETRIES,
                   help="train every network on the sheet's exact mirror images, as the shipped models are "
                        "(default d4; 'none': the paper's way). Measured, forward z at 5000 samples, patience 60, "
                        "without them: R2 0.782 (ours) and 0.726 (the paper's architecture): the networks "
                        "overfit after about 10 epochs")
    p.set_defaults(func=cmd_study)
    p = sub.add_parser("spread", help="FEM surface change under +-eps V perturbations (multistability bound)")
    p.add_argument("--samples", type=int, default=2, help="random voltage patterns (paper's sampler)")
    p.add_argument("--count", type=int, default=3, help="perturbations per pattern")
    p.add_argument("--eps", type=float, default=0.01, help="perturbation per pixel, V")
    p.add_argument("--seed", type=int, default=2024)
    p.add_argument("--threads", type=arg_int(1), default=1)
    p.add_argument("--out", default="data/models/multistability.json")
    p.set_defaults(func=cmd_spread)
    p = sub.add_parser("identify", help="voltage R2 an ideal inverse reaches at a surface precision "
                                        "(the conditioning bound, from the dataset's Jacobians)")
    p.add_argument("--data", nargs="+", default=["data/dataset"], help="dataset files or directories (HDF5)")
    p.add_argument("--sigma", type=float, nargs="+",
                   default=[0.01, 0.02, 0.03, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0],
                   help="surface precisions, mm per grid point")
    p.add_argument("--models", default="data/models", help="score this directory's inverse.pt beside the bound "
                                                           "('' for none)")
    p.add_argument("--out", default="data/models/identifiability.json")
    p.set_defaults(func=cmd_identify)
    p = sub.add_parser("standin", help="stand-in data from the virtual device's linear plate (NOT FEM)")
    p.add_argument("--n", type=int, default=3000)
    p.add_argument("--m", type=int, default=25, help="plate nodes per side (odd)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="plate_standin.h5")
    p.set_defaults(func=cmd_standin)
    p = sub.add_parser("evaluate", help="score shipped models on the held-out test split")
    _common(p)
    p.add_argument("--models", default="data/models")
    p.set_defaults(func=cmd_evaluate)
    args = ap.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    return int(args.func(args))


def _command(args) -> str:
    """The command line of this run (the arguments ``main`` parsed, not the process's)."""
    return "python -m parmslab.models " + " ".join(getattr(args, "argv", sys.argv[1:]))


if __name__ == "__main__":
    raise SystemExit(main())
