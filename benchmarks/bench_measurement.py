"""Measurement chain: simulated depth camera -> ``align.to_grid``, against the known sheet.

FEM sheets (the first held-out test samples of ``data/dataset``: their 20 x 20 displacement,
interpolated by ``camera.as_surface``) seen by ``DepthCamera`` (848 x 480, 300 mm above the
pin, 0.2 % depth accuracy = 0.30 mm sigma there, the table, three clutter boxes and the centre
magnet in view) from three tilts, with a fraction of pixels given gross depth errors
(+/- 30 mm along the ray), 4 noise seeds each. Truth: the sheet's heights at the sampling grid
and the frame's ``camera_to_sheet`` (the pin). Reported: grid RMSE and max |error|, the pin's
x-y and z error in the frame ``clean`` found, how often the magnet was found, and the time of
``to_grid`` (which includes the cleaning).
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
SHEETS = 3
TILTS = (0.0, 15.0, 30.0)
FRACTIONS = (0.0, 0.1, 0.2, 0.3, 0.4)
SEEDS = (3, 4, 5, 6)


def _sheets(k: int):
    import h5py
    out = []
    for f in sorted((ROOT / "data" / "dataset").glob("chunk_*.h5")):
        with h5py.File(f) as h:
            test = np.asarray(h["test"], bool)
            for u in np.asarray(h["disp"])[test]:
                out.append(u)
                if len(out) == k:
                    return out
    return out


def _runs() -> list[dict]:
    from parmslab import ArrayGeometry
    from parmslab.align import clean, compare, to_grid
    from parmslab.camera import CameraPose, DepthCamera, as_surface
    g = ArrayGeometry()
    X, Y = g.sampling_grid(20)
    rows = []
    for si, u in enumerate(_sheets(SHEETS)):
        truth = as_surface(u, g).heights(X, Y)
        for tilt in TILTS:
            for frac in FRACTIONS:
                for seed in SEEDS:
                    f = DepthCamera(outliers=frac, seed=seed, pose=CameraPose(tilt=tilt)).capture(u, g)
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore", UserWarning)
                        t = time.perf_counter()
                        try:
                            z = to_grid(f.points, g, 20)
                        except ValueError as e:
                            rows.append(dict(sheet=si, tilt=tilt, frac=frac, seed=seed, error=str(e)))
                            continue
                        dt = time.perf_counter() - t
                        r = clean(f.points, g)
                    T = f.camera_to_sheet
                    pin = r.to_sheet((np.linalg.inv(T[:3, :3]) @ -T[:3, 3])[None])[0]
                    c = compare(z, truth)
                    rows.append(dict(sheet=si, tilt=tilt, frac=frac, seed=seed, rmse=c.rmse, max=c.max_abs,
                                     pct=c.percent_of_height, coverage=z.coverage, found=r.magnet_found,
                                     pin_xy=float(np.hypot(pin[0], pin[1])), pin_z=float(abs(pin[2])),
                                     seconds=dt, points=len(f.points)))
    return rows


def run() -> str:
    from parmslab.camera import DepthCamera
    t0 = time.perf_counter()
    rows = _runs()
    total = time.perf_counter() - t0
    sigma = float(DepthCamera().noise_sigma(300.0))
    ok = [r for r in rows if "error" not in r]
    out = ["## Measurement chain (simulated depth camera -> `align.to_grid`)", "",
           f"Script: `python benchmarks/run.py measurement` ({total:.0f} s). {SHEETS} FEM sheets (the first "
           "held-out test samples of `data/dataset`, their 20 x 20 displacement interpolated by "
           "`camera.as_surface`), `DepthCamera` 848 x 480 at 300 mm (depth noise sigma "
           f"{sigma:.2f} mm there; table, 3 clutter boxes, the 2 mm centre magnet), tilts "
           f"{', '.join(f'{t:g}' for t in TILTS)} degrees, {len(SEEDS)} noise seeds; a fraction of the "
           "pixels get gross depth errors (+/- 30 mm along the ray). Truth: the sheet's heights on the "
           "20 x 20 grid and the frame's `camera_to_sheet`. Nearest-neighbour resampling (the paper's; "
           "`to_grid`'s default).", "",
           "| outliers | runs | grid RMSE mean / max [mm] | max abs error, median [mm] | % of height range, "
           "mean | pin x-y error mean / max [mm] | pin z error mean [mm] | magnet found | refused | "
           "to_grid median [s] |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for frac in FRACTIONS:
        rs = [r for r in ok if r["frac"] == frac]
        bad = sum(1 for r in rows if r["frac"] == frac and "error" in r)
        if not rs:
            out.append(f"| {100 * frac:.0f} % | 0 | | | | | | | {bad} | |")
            continue
        a = {k: np.array([r[k] for r in rs], float) for k in ("rmse", "max", "pct", "pin_xy", "pin_z",
                                                                   "seconds", "found")}
        out.append(f"| {100 * frac:.0f} % | {len(rs)} | {a['rmse'].mean():.3f} / {a['rmse'].max():.3f} | "
                   f"{np.median(a['max']):.2f} | {a['pct'].mean():.2f} | {a['pin_xy'].mean():.3f} / "
                   f"{a['pin_xy'].max():.2f} | {a['pin_z'].mean():.3f} | {int(a['found'].sum())} of {len(rs)} | "
                   f"{bad} | {np.median(a['seconds']):.2f} |")
    out += ["", "By tilt (all outlier fractions):", "",
            "| tilt [deg] | grid RMSE mean / max [mm] | pin x-y error mean / max [mm] |", "|---|---|---|"]
    for tilt in TILTS:
        rs = [r for r in ok if r["tilt"] == tilt]
        e = np.array([r["rmse"] for r in rs])
        p = np.array([r["pin_xy"] for r in rs])
        out.append(f"| {tilt:g} | {e.mean():.3f} / {e.max():.3f} | {p.mean():.3f} / {p.max():.2f} |")
    base = np.array([r["rmse"] for r in ok if r["frac"] == 0.0])
    out += ["", f"Without outliers the grid RMSE is {base.mean():.2f} mm, {base.mean() / sigma:.2f} x the camera's "
            f"{sigma:.2f} mm depth sigma: nearest-neighbour resampling keeps one point's noise per grid point "
            "(`resample(method=\"local\")` averages it down), plus the pin's x-y error times the sheet's slope. "
            "The pin: the magnet's top is 4-9 camera pixels; its x-y comes from the squares that hold its top "
            "pixels and none of the sheet's (`align.cleaning._pin_by_occupancy`), and a candidate with the "
            "sheet's pixels under it is a haze of outliers, not the magnet. Under heavy outliers a magnet "
            "seen through fewer than two top pixels counts as not found (the pin then at the footprint "
            "centre, with a warning): a single stray point over a gap in the sheet's pixels looks the same, "
            "and on scans without a magnet it put the pin up to 5.6 mm off "
            "(`tests/test_align_sweep.py::test_no_magnet_in_view_is_not_invented_from_outliers`).", "",
            "Before that (commit ea861b7, 2026-12-23: the pin at the mean of the top-face pixels; same script, "
            "same scans): pin x-y error mean 0.156 / 0.191 / 0.259 / 0.269 / 0.420 mm at 0 / 10 / 20 / 30 / 40 % "
            "outliers (max 1.43 mm), magnet found in 30 of 36 runs at 40 %, grid RMSE mean 0.302 / 0.309 / 0.318 "
            "/ 0.329 / 0.352 mm; seen at 15 degrees the pin was 0.42 mm off on average (side-wall pixels "
            "joined the top's)."]
    return "\n".join(out)


if __name__ == "__main__":
    print(run())
