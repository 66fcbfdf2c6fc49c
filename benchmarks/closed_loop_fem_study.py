"""Closed loop on the FEM-shaped virtual device: old loop, trust region + step back, and reset-each,
against each target's achievable floor (exact FEM Jacobian). CPU-heavy (minutes per run): not part of
benchmarks/run.py. Usage: python benchmarks/closed_loop_fem_study.py dome,saddle,wave  [writes JSON to
docs/benchmarks/closed_loop_fem_<targets>.json]. Session-4 numbers are in the issue-6 note."""
import numpy as np, time, json, sys
from parmslab.feedback import demo_device, demo_forward_model, closed_loop, achievable
from parmslab.targets import load_all
targets = load_all('data/targets')
fwd, desc = demo_forward_model()
variants = {"old": dict(trust=None, step_back=False), "new": dict(),
            "each": dict(reset="each", identify=False)}
out = {}
for name in sys.argv[1].split(','):
    t = targets[name]
    t0 = time.time()
    fl = achievable(t, demo_device("ideal", unit=1, shape="fem", camera=None)).rmse
    print(name, 'floor', round(fl, 3), '%.0fs' % (time.time() - t0), flush=True)
    for el in ("ideal", "deadband"):
        for vn, kw in variants.items():
            t0 = time.time()
            dev = demo_device(el, unit=1, shape="fem", camera=None)
            try:
                r = closed_loop(t, dev, fwd, 3, measure="grid", floor=fl, **kw)
                rm = [round(float(x), 3) for x in r.rmse]
                fair = (rm[-1] - fl) / max(rm[0] - fl, 1e-9)
                print(name, el, vn, rm, 'fair %.2f' % fair, 'sb', r.info['step_backs'], '%.0fs' % (time.time() - t0), flush=True)
                out[f"{name} {el} {vn}"] = dict(rmse=rm, floor=fl, fair=fair)
            except Exception as e:
                print(name, el, vn, 'ERROR', e, flush=True)
json.dump(out, open('docs/benchmarks/closed_loop_fem_%s.json' % sys.argv[1].replace(',', '_'), 'w'), indent=1)
