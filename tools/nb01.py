import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from nbbuild import build  # noqa: E402

cells = [
("md", """
# 01 · Actuator characterisation

**Goal.** Characterise one PPy/PVDF/PPy ionic actuator strip the way the paper does
(Fig. 1E, 1F, S2/S8, S5): fit the electrical expansion coefficient β to a steady-state
voltage sweep, fit the equivalent circuit (series resistance, double-layer capacitance,
slow reservoir, leakage, residual set) to time series, and derive the progressive-scan
dwell time as the time for the charging current to fall 85.3 %.

**Data.** The paper's strip data are not public. The files in `data/strip/` are
**synthetic**: made by the kit's simulated strip bench (`python -m parmslab.strip_bench
--out data/strip --seed 2024`) with known ground truth (`data/strip/ground_truth.json`),
camera and current noise. The bench is our stand-in for the real strip, so its tip comes from
the nonlinear **shell FEM** of the clamped 20 x 5 mm strip (isotropic natural curvature of the
laminate, large rotations, a 0.25 mm mesh), not from a circular arc (`data/strip/README.md`).

**Modules.** `parmslab.actuator` (circuit, strip, fits), `parmslab.fem` (FEM strip calibration),
`parmslab.laminate` (curvature per volt), `parmslab.plot` (figures).
"""),
("code", """
import json
import numpy as np
import matplotlib.pyplot as plt
import parmslab
from parmslab import actuator as act
from parmslab.fem import calibrate_beta
from parmslab.laminate import Laminate
from parmslab.plot import plot_sweep, plot_recording, plot_float_vs_ground, plot_current_decay
from parmslab.plot.fem import plot_strip_calibration

FAST = parmslab.FAST
DATA = act.DATA_DIR / "strip"
truth = json.loads((DATA / "ground_truth.json").read_text())
print("FAST mode:", FAST)
"""),
("md", """
## Steady-state sweep and β

The strip (20 mm free length, 5 mm wide, clamped over 5 mm; a stated assumption: Section S1
is not available) is swept from 0.1 to 1 V, 60 s per voltage from discharged. The paper's
measure is the *trajectory length of motion*, the path length travelled by the tip, which
stays monotone when the tip curls past a half circle.

First the quick analytic model: a circular arc whose curvature is the cylindrical
(plane-strain) one, (1 + ν) times the laminate's free-plate curvature, over the whole strip.
"""),
("code", """
sweep = act.load_strip_sweep()
beta_true = truth["params"]["beta"]
fit_b = act.fit_strip_sweep(sweep, "trajectory_length")
print(f"arc model: beta = {fit_b.params:.5f} ± {fit_b.stderr['beta']:.1e} 1/V, "
      f"{fit_b.params / beta_true - 1:+.1%} from the ground truth {beta_true}")
print(f"           R2 = {fit_b.r2:.5f}, RMSE = {fit_b.rmse:.3f} mm   (paper's calibration: R2 0.9977)")
plot_sweep(sweep, beta=fit_b.params);
"""),
("md", """
The arc model is **biased** (about -11.5 % in β) and misses the shape of the curve (R2 about
0.993): a 5 mm strip is not a cylinder. At small curvature (Searle's parameter
W²k/t of a few) it bends like a beam with its free anticlastic curvature, i.e. with the plate
curvature k, and even at 1 V (W²k/t ≈ 33) its free long edges and the flat clamp keep the
effective curvature at about 1.19 k instead of 1.30 k. The arc overestimates the curvature per
volt, most at small voltages, so its β comes out low. The nonlinear shell FEM finds the
strip's own mix of plate and cylindrical bending: `parmslab.fem.calibrate_beta` fits β on a
FEM strip (0.5 mm mesh; a second solve at 1 mm estimates the discretisation error, part of
the stated uncertainty). Notebook 03 shows the effective curvature along the sweep.
"""),
("code", """
cal = calibrate_beta(sweep, h=0.5)
beta = cal.beta
print(f"FEM strip: beta = {beta:.5f} ± {cal.stderr:.1e} 1/V (fit {cal.stderr_fit:.1e}, mesh {cal.mesh_error:.1e}), "
      f"{(beta - beta_true) / cal.stderr:+.1f} sigma from the ground truth")
print(f"           R2 = {cal.r2:.5f}, RMSE = {cal.rmse:.3f} mm")
lam = Laminate()
print(f"free-pixel natural curvature at 1 V: {lam.curvature_per_volt(beta):.4f} 1/mm")
plot_strip_calibration(cal);
"""),
("md", """
## Equivalent circuit from time series

All four recordings (current decay, intermittent charging, float hold, ground discharge) are
fitted together; the start point is deliberately off (1.5 x the defaults). The strip model of
the fit is the calibrated FEM strip (`cal.strip()`: the tip response of the FEM solve above,
interpolated at every time sample) with the FEM β.
"""),
("code", """
names = ["current_decay", "intermittent", "float_hold", "ground_discharge"]
recs = {n: act.load_recording(DATA / f"{n}.csv") for n in names}
fem_strip = cal.strip()
for r in recs.values():
    r.strip = fem_strip
fit = act.fit_actuator(list(recs.values()), beta=beta)
p = fit.params
print(f"tip R2 = {fit.r2:.5f}, tip RMSE = {fit.rmse:.3f} mm")
print(f"{'parameter':<12}{'fitted':>12}{'truth':>12}{'rel. err':>10}")
for k in ("c_1", "c_2", "r_s", "r_2", "r_p", "rho", "tau_set", "tau_recover"):
    t = truth["params"][k]
    print(f"{k:<12}{getattr(p, k):>12.4g}{t:>12.4g}{(getattr(p, k) - t) / t:>10.2%}")
"""),
("code", """
def model_of(rec):
    dt = float(np.median(np.diff(rec.t)))
    return act.simulate(p, rec.protocol, rec.strip.area, dt=dt, strip=rec.strip)

fig, axs = plt.subplots(1, 2, figsize=(11, 3.6), constrained_layout=True)
plot_recording(recs["intermittent"], model_of(recs["intermittent"]), ax=axs[0],
               title="Fig. 1E analogue: 0.8 V pulses, floating shaded")
plot_float_vs_ground(recs["float_hold"], recs["ground_discharge"],
                     models=(model_of(recs["float_hold"]), model_of(recs["ground_discharge"])), ax=axs[1])
axs[1].set_title("Fig. 1F analogue: charge 30 s, then float or ground");
"""),
("code", """
fr, gr = recs["float_hold"], recs["ground_discharge"]
peak = np.interp(30.0, fr.t, fr.tip_displacement)
print(f"floating: relaxes {1 - fr.tip_displacement[-20:].mean() / peak:.1%} of the maximum in 3 min (paper: ~4 %)")
print(f"grounded: residual tip displacement {gr.tip_displacement[-20:].mean():.2f} mm (paper: 2.4 mm)")
"""),
("md", """
## Progressive-scan dwell time (Fig. S5 analogue)

The paper holds each scan line for the time in which the charging current falls 85.3 %.
We derive it from the measured current and from the fitted model, for the strip and for one
7.5 mm pixel (the time constant is areal, so both agree).
"""),
("code", """
cd = recs["current_decay"]
dwell_meas = act.dwell_from_current(cd.t, cd.current, 0.853)
dwell_strip = act.current_decay_time(p, 0.853, area=cd.strip.area)
dwell_pixel = act.current_decay_time(p, 0.853, area=7.5**2)
print(f"dwell from data {dwell_meas:.2f} s, model strip {dwell_strip:.2f} s, model pixel {dwell_pixel:.2f} s")
pc = p.circuit(7.5**2)
print(f"one pixel: R_s={pc.R_s:.1f} ohm, C_1={pc.C_1*1e3:.1f} mF, R_2={pc.R_2:.0f} ohm, "
      f"C_2={pc.C_2*1e3:.2f} mF, R_p={pc.R_p/1e3:.0f} kohm, tau={pc.tau_charge:.2f} s")
plot_current_decay(cd, dwell=dwell_meas, model=model_of(cd));
"""),
("md", """
## What is assumed

* Circuit topology: series R, fast C, slow R-C reservoir, leakage R; swelling follows the
  fast capacitance with a slowly setting residual (ion trapping). Areal values are our
  assumptions, chosen so the paper's four observations come out; the fits recover them.
* β is fitted with the FEM strip (`parmslab.fem.calibrate_beta`); the analytic arc is
  shown for comparison and is biased (about -11.5 %) on a 5 mm strip. Fitting the circuit with
  the arc model and its β still recovers the elements seen by the current (C_1, C_2, R_s, R_2,
  within 1.5 %), but biases those seen only through the tip (R_p +35 %, rho -9 %, tau_set -11 %,
  tau_recover -39 %): a strip model that is wrong in shape leaks into the time constants.
* The circuit defaults (`ActuatorParams`) were chosen with the arc model so that the paper's
  2.4 mm residual after grounding and 4 % relaxation while floating come out. The bench's FEM
  strip is softer at small curvature, so the same parameters give about 1.9 mm and 5 % here
  (printed above); they are the bench's ground truth and are not re-tuned.
* Strip size and moduli: see `parmslab.laminate` and `parmslab.actuator` docstrings.
"""),
]

build(str(Path(__file__).resolve().parent.parent / "notebooks" / "01_actuator_characterisation.ipynb"), cells)
