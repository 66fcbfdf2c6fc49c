"""Closed loop on the FEM-shaped virtual device: the identified loop (bounded memory and gains) against
reset-each without identification, against each target's achievable floor (multi-start, exact FEM Jacobian).

CPU-heavy (minutes per run): not part of benchmarks/run.py. Usage::

    python benchmarks/closed_loop_fem_study.py dome,saddle,wave [variants] [electronics] [--reuse] [--floor=dome:1.478]
        [--nofloor] [--refine=2]
    python benchmarks/closed_loop_fem_study.py --table        # the markdown table of the JSON

``variants`` is a comma list of names in VARIANTS (default ident,each), ``electronics`` of
ideal,deadband (default deadband,ideal). The variants are spelled out in full (not "the defaults"),
so a row keeps its meaning when the defaults change. The loops run first; each target's floor is
then computed by ``feedback.achievable`` on the ideal-electronics unit-1 FEM device with the runs'
applied voltages among its starts (so the floor is at most what any run's voltages give on the
device's own response, ramped from flat). ``--floor=name:mm`` gives a floor measured before
(the study then takes the smaller of it and a new one only when ``--refloor``), ``--reuse`` keeps
runs already in the JSON (same code path: the variant's settings are stored with the run).
Results go to docs/benchmarks/closed_loop_fem.json, rewritten after every run (session 6's runs,
made before ``keep_best`` and the controller-model variants, are kept under ``session6``).

Session 7 variants carry ``model`` (the controller: "plate" = ``demo_forward_model()``'s linear plate,
"fem" = ``parmslab.fem.FEMForward(follow=True)``, the nominal FEM with its exact Jacobian, "mlp" = the
shipped ForwardMLP) and ``V0`` ("plate": the plate's open-loop voltages for every model, so each
target's open loop is the same application in every variant and only the corrections differ).
"""
import json
import math
import os
import sys
import time

import numpy as np

from parmslab.feedback import achievable, closed_loop, demo_device, demo_forward_model
from parmslab.targets import load_all

VARIANTS = {
    # the session-5 default: identification (memory now bounded to 0-0.6, gains 0.7-1.3 x (1 - memory)),
    # trust region "auto", step back, device state carried between applications
    "ident": dict(reset=False, identify=True, trust="auto", step_back=True),
    # every application from a reset (flat), plain Jacobian steps from the best voltages
    "each": dict(reset="each", identify=False, trust="auto", step_back=True),
    # every application from a reset, the unit's per-pixel gain and offset identified (memory held at 0)
    "each_id": dict(reset="each", identify=True, trust="auto", step_back=True),
    "old": dict(reset=False, identify=True, trust=None, step_back=False),
    # session 7: every application from a reset, plain steps, the best re-applied at the end; the
    # controller's Jacobian from the plate, the nominal FEM (exact, at the step's voltages) or the
    # shipped MLP, each either as is or Broyden-updated from the measured changes
    "plate": dict(model="plate", V0="plate", reset="each", identify=False, update=None, keep_best=True),
    "plate_broyden": dict(model="plate", V0="plate", reset="each", identify=False, update="broyden",
                          keep_best=True),
    "fem": dict(model="fem", V0="plate", reset="each", identify=False, update=None, keep_best=True),
    "fem_broyden": dict(model="fem", V0="plate", reset="each", identify=False, update="broyden", keep_best=True),
    "mlp_broyden": dict(model="mlp", V0="plate", reset="each", identify=False, update="broyden", keep_best=True),
    "mlp": dict(model="mlp", V0="plate", reset="each", identify=False, update=None, keep_best=True),
    # session 13: plate + Broyden with two scan frames per application (the unit's pixels reach
    # ~0.72 of the level in one frame: the charge shortfall the corrections otherwise chase)
    "plate_broyden_f2": dict(model="plate", V0="plate", reset="each", identify=False, update="broyden",
                             keep_best=True, frames=2),
    # session 14: defect correction (closed_loop(step="defect")): the shipped ForwardMLP inverted again
    # for the target shifted by its measured defect at the best voltages so far
    "mlp_defect": dict(model="mlp", V0="plate", reset="each", identify=False, update=None, keep_best=True,
                       step="defect"),
    "mlp_defect_f2": dict(model="mlp", V0="plate", reset="each", identify=False, update=None, keep_best=True,
                          step="defect", frames=2),
    # session 15: the shipped ForwardMLP now predicts with the reversal symmetry (forward "sign", held-out
    # R2 0.907 >= 0.9, so demo_forward_model() returns it instead of the plate); same settings as
    # mlp_broyden, whose session-7 runs used an earlier network
    "mlp_broyden_s15": dict(model="mlp", V0="plate", reset="each", identify=False, update="broyden",
                            keep_best=True),
    # session 15: the nominal FEM seen through the device's nominal drive (feedback.DriveModel: the pixel
    # states a command reaches in one frame, from a copy of the device's electrical stage), its exact
    # Jacobian at those states times the drive's, no update
    "fem_drive": dict(model="fem_drive", V0="plate", reset="each", identify=False, update=None, keep_best=True),
    # session 15: the plate seen through the drive for the open loop too (closed_loop's default V0="optimise"
    # through DriveModel(plate): levels the pixels reach in one frame), corrections Broyden-updated
    "drive_broyden": dict(model="plate_drive", reset="each", identify=False, update="broyden", keep_best=True),
}


def controller(kind, plate, device=None):
    """The controller's forward model for a variant's ``model`` key."""
    if kind == "plate":
        return plate
    if kind == "plate_drive":
        from parmslab.feedback import DriveModel
        return DriveModel(plate, device)
    if kind == "fem_drive":
        from parmslab.feedback import DriveModel
        from parmslab.fem import FEMForward
        return DriveModel(FEMForward(n=20, follow=True), device)
    if kind == "fem":
        from parmslab.fem import FEMForward
        return FEMForward(n=20, follow=True)
    if kind == "mlp":
        from parmslab.feedback import demo_forward_model
        m, _ = demo_forward_model(min_r2=-math.inf)
        return m
    raise ValueError(kind)


def plate_open_loop(t, dev, plate, dwell=3.0):
    """The plate's open-loop voltages in the device's level window (what closed_loop's default computes)."""
    from parmslab.feedback import device_offset, level_window, open_loop
    lo, hi = level_window(dev, device_offset(dev, dwell))
    return open_loop(t, plate, "optimise", vmin=lo, vmax=hi)
PATH = "docs/benchmarks/closed_loop_fem.json"


def _load():
    if os.path.exists(PATH):
        with open(PATH) as f:
            return json.load(f)
    return {"conditions": {}, "runs": {}, "floors": {}}


def fair_fields(run, fl):
    e = [math.sqrt(max(x * x - fl * fl, 0.0)) for x in run["rmse"]]
    run["floor"] = round(fl, 4)
    run["fair"] = round(e[-1] / e[0], 3) if e[0] > 0 else None
    run["raw"] = round(run["rmse"][-1] / run["rmse"][0], 3)


TARGETS = ["dome", "saddle", "wave", "ridge", "letter_P", "letter_U"]


def _steps(run):
    r = [f"{x:.2f}" for x in run["rmse"]]
    if run.get("reapplied") is not None:
        return " -> ".join(r[:-1]) + f" [-> {r[-1]} (it. {run['reapplied']})]"
    return " -> ".join(r)


def table(out=None):
    """The markdown table of the JSON: per target and electronics, each variant's RMSEs, raw and fair ratios."""
    out = out or _load()
    rows = ["| target | electronics | floor (mm) | variant | RMSE open -> 3 corrections [-> best re-applied] (mm) | "
            "raw final/open | fair | step backs | memory | s |",
            "| --- | --- | ---: | --- | --- | ---: | ---: | --- | ---: | ---: |"]
    order = {v: i for i, v in enumerate(VARIANTS)}
    keys = sorted(out["runs"], key=lambda k: (TARGETS.index(k.split(" ")[0]) if k.split(" ")[0] in TARGETS else 99,
                                               k.split(" ")[1], order.get(k.split(" ")[2], 99)))
    for key in keys:
        run = out["runs"][key]
        name, el, vn = key.split(" ")
        if "rmse" not in run:
            rows.append(f"| {name} | {el} | | {vn} | error: {run.get('error')} | | | | | |")
            continue
        fair, raw = run.get("fair"), run.get("raw")
        mem = "" if run.get("memory") is None else f"{run['memory']:.2f}"
        sb = ", ".join(f"at {int(k)}: {v:.2f}" for k, v in run.get("step_backs", [])) or "-"
        rows.append(f"| {name} | {el} | {run.get('floor', float('nan')):.3f} | {vn} | "
                    f"{_steps(run)} | {raw if raw is not None else ''} | "
                    f"{'**%.2f**' % fair if fair is not None and fair < 0.5 else fair} | {sb} | {mem} | "
                    f"{run.get('seconds', '')} |")
    return "\n".join(rows)


def main(argv):
    if "--table" in argv:
        print(table())
        return
    flags = [a for a in argv[1:] if a.startswith("--")]
    args = [a for a in argv[1:] if not a.startswith("--")]
    names = args[0].split(",")
    variants = args[1].split(",") if len(args) > 1 else ["ident", "each"]
    electronics = args[2].split(",") if len(args) > 2 else ["deadband", "ideal"]
    reuse = "--reuse" in flags
    refloor = "--refloor" in flags
    nofloor = "--nofloor" in flags             # runs only (the floor in a later call, with --reuse)
    refine = 2
    for fl in flags:
        if fl.startswith("--refine="):
            refine = int(fl.split("=")[1])
    given = {}
    for fl in flags:
        if fl.startswith("--floor="):
            for item in fl[len("--floor="):].split(","):
                k, v = item.split(":")
                given[k] = float(v)
    targets = load_all("data/targets")
    # the plate itself (not demo_forward_model(), which returns the shipped MLP once its R2 >= 0.9):
    # the "plate" variants and the plate's open loop keep their meaning
    from parmslab.feedback import PlateSurrogate
    fwd, desc = PlateSurrogate(), "PlateSurrogate (linear plate)"
    out = _load()
    if "session6" not in out:          # the runs before keep_best / controller variants
        out["session6"] = dict(conditions=out.get("conditions"), runs=out.get("runs", {}))
        out["runs"] = {}
    out["conditions"] = dict(plate_model=desc, unit=1, shape="fem", measure="grid", corrections=3,
                             variants=VARIANTS, load_at_start=os.getloadavg(),
                             note="2 cores shared with the dataset generator (2 workers); this study "
                                  "single-threaded at nice 0; wall seconds under that load (each run stores "
                                  "its own load average)")

    def save():
        with open(PATH, "w") as f:
            json.dump(out, f, indent=1)

    for name in names:
        t = targets[name]
        applied = {}
        for el in electronics:
            for vn in variants:
                key = f"{name} {el} {vn}"
                old = out["runs"].get(key)
                if reuse and old and "rmse" in old and old.get("settings") == VARIANTS[vn]:
                    print(key, "reused", old["rmse"], flush=True)
                    if "V_open" in old:           # the floor's starts
                        applied.setdefault(f"{el} open", np.array(old["V_open"]))
                        applied[f"{el} {vn} best"] = np.array(old["V_best"])
                    continue
                t0 = time.time()
                dev = demo_device(el, unit=1, shape="fem", camera=None)
                kw = dict(VARIANTS[vn])
                model = controller(kw.pop("model", "plate"), fwd, dev)
                if kw.pop("V0", None) == "plate":
                    kw["V0"] = plate_open_loop(t, dev, fwd)
                try:
                    r = closed_loop(t, dev, model, 3, measure="grid", **kw)
                except Exception as e:     # noqa: BLE001 - record and go on
                    print(key, "ERROR", repr(e), flush=True)
                    out["runs"][key] = dict(error=repr(e), settings=VARIANTS[vn])
                    save()
                    continue
                rm = [round(float(x), 3) for x in r.rmse]
                applied.setdefault(f"{el} open", r.V[0])      # the same open loop for every variant
                applied[f"{el} {vn} best"] = r.V[int(np.argmin(r.rmse))]
                out["runs"][key] = dict(
                    settings=VARIANTS[vn], rmse=rm, step_backs=[list(map(float, s)) for s in r.info["step_backs"]],
                    gain_range=None if r.estimate is None else [float(r.estimate.gain.min()),
                                                                float(r.estimate.gain.max())],
                    memory=None if r.estimate is None else float(r.estimate.memory),
                    seconds=round(time.time() - t0, 1), load=os.getloadavg()[0],
                    V_open=np.round(r.V[0], 6).tolist(), V_best=np.round(r.V[int(np.argmin(r.rmse))], 6).tolist(),
                    reapplied=getattr(r, "reapplied", None), best=int(r.best), final=r.info.get("final"),
                    controller=type(model).__name__, model_solves=getattr(model, "solves", None),
                    broyden_updates=[round(float(x), 4) for x in r.info.get("broyden_updates", [])],
                    prediction_miss_mm=[round(float(x), 3) for x in r.info.get("prediction_miss_mm", [])])
                if name in given:
                    fair_fields(out["runs"][key], given[name])
                print(key, rm, "sb", r.info["step_backs"],
                      "mem", out["runs"][key]["memory"], "%.0fs" % (time.time() - t0), flush=True)
                save()
        if nofloor:
            continue
        if not applied:         # runs reused: their best voltages are not stored, start from the defaults
            applied = None
        if name in given and not refloor:
            if out["floors"].get(name, {}).get("rmse") is None or \
                    abs(out["floors"][name]["rmse"] - given[name]) > 5e-4:    # keep a stored floor's record
                out["floors"][name] = dict(rmse=given[name], start="given (measured before)", seconds=None)
            fl = given[name]
        else:
            t0 = time.time()
            a = achievable(t, demo_device("ideal", unit=1, shape="fem", camera=None), starts=applied, refine=refine)
            fl = min(a.rmse, given.get(name, math.inf))
            out["floors"][name] = dict(rmse=round(fl, 4), start=a.start, measured=round(a.rmse, 4), refine=refine,
                                       tried={k: round(v, 4) for k, v in a.tried.items()},
                                       seconds=round(time.time() - t0, 1), load=os.getloadavg()[0])
            print(name, "floor", round(a.rmse, 3), a.start, "%.0fs" % (time.time() - t0), flush=True)
        for key, run in out["runs"].items():
            if key.startswith(name + " ") and "rmse" in run:
                fair_fields(run, fl)
        save()


if __name__ == "__main__":
    main(sys.argv)
