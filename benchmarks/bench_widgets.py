"""Interactive lab: slider change -> updated figure data (goal <= 50 ms), frame and inverse times.

Measured with the shipped forward MLP, in-process (what the kernel does on a slider
event; the browser's own drawing is not included): the slider's value is set, its
observer predicts the surface, recolours the heat map (PNG) and updates the 3-D
view (``"static"``: an off-screen VTK render encoded as PNG; ``"none"``: data only,
what the trame backend's update costs before it streams to the browser).
"""

from __future__ import annotations

import time

import numpy as np


PREDICTOR = [""]


def _slider_times(view: str, n_events: int = 120) -> tuple[np.ndarray, float]:
    from parmslab.widgets import VoltagePanel
    t0 = time.perf_counter()
    p = VoltagePanel(view=view, device_factory=lambda url: None)
    build = time.perf_counter() - t0
    PREDICTOR[0] = repr(p.predictor).split("\n")[0]
    rng = np.random.default_rng(0)
    out, ready = [], []
    for k in range(n_events):
        i, j = divmod(k % 36, 6)
        v = float(np.round(rng.uniform(-1, 1) / 0.05) * 0.05)
        if v == p.sliders[i][j].value:
            v = -v if v else 0.05
        t = time.perf_counter()
        p.sliders[i][j].value = v          # observer: predict -> heat map -> 3-D data (+ render request)
        out.append(time.perf_counter() - t)
        p.view3d.flush()                   # the 3-D image of this event is ready
        ready.append(time.perf_counter() - t)
    p.view3d.close()
    return np.array(out[5:]), np.array(ready[5:]), build


def _frame_time() -> tuple[float, float]:
    from parmslab.device import VirtualDevice
    from parmslab.widgets import DeviceLink, preset_voltages
    link = DeviceLink(factory=lambda url: VirtualDevice(unit=1, timescale=400.0, shape="plate"))
    V = preset_voltages("random", seed=0)
    link.send(V)                            # warm-up: camera and plate set-up
    r = link.send(V)
    return r.seconds, 36.0 / 400.0


def _inverse_time() -> np.ndarray:
    from parmslab.widgets import TargetSketch
    sk = TargetSketch(view="none", device_factory=lambda url: None)
    PREDICTOR.append(repr(sk._inverse))
    ts = []
    for name in ("dome", "saddle", "ridge", "wave", "letter_P", "letter_U"):
        sk.choose(name)
        t = time.perf_counter()
        sk.solve("optimise")
        ts.append(time.perf_counter() - t)
    return np.array(ts)


def run() -> str:
    import os
    load0 = os.getloadavg()[0]
    rows = []
    for view in ("none", "static"):
        t, ready, build = _slider_times(view)
        ms, rd = 1e3 * t, 1e3 * ready
        img = "-" if view == "none" else f"{np.median(rd):.1f} / {np.percentile(rd, 95):.1f}"
        rows.append(f"| `{view}` | {len(t)} | {np.median(ms):.1f} | {np.percentile(ms, 95):.1f} | "
                    f"{ms.max():.1f} | {'yes' if np.percentile(ms, 95) <= 50 else 'NO'} | {img} | {build:.1f} |")
    fr, wall = _frame_time()
    inv = 1e3 * _inverse_time()
    return "\n".join([
        "## Widgets",
        "",
        "Slider change -> updated figure data (predicted surface, heat map PNG, 3-D view), "
        f"the lab's default forward model (`{PREDICTOR[0]}`), one pixel changed per event, in the kernel's "
        "process. "
        f"Machine load average at the start: {load0:.1f} (on {os.cpu_count()} cores; other jobs share it).",
        "",
        "| 3-D view | events | median ms | p95 ms | max ms | p95 <= 50 ms | 3-D image ready, median / p95 ms "
        "| panel build s |",
        "|---|---|---|---|---|---|---|---|",
        *rows,
        "",
        "The figure data (surface, heat map, 3-D mesh points) are updated in the slider's callback; the "
        "static 3-D image is rendered off-screen (VTK, Mesa llvmpipe: software) on the render thread, "
        "coalescing events that arrive while it renders. The last column waits for each event's image "
        "(one event at a time, no coalescing).",
        "",
        "| task | time |",
        "|---|---|",
        f"| Apply: one PS frame (12 steps x 3 s virtual, timescale 400: {wall:.2f} s of waiting) on the "
        f"virtual device (plate shape) + camera + `to_grid` | {fr:.2f} s |",
        f"| Solve: the default inverse (`inverse(method='optimise')`, or the plate stand-in's least squares) "
        f"+ reachable preview, 6 library targets | median "
        f"{np.median(inv):.0f} ms, max {inv.max():.0f} ms |",
    ])


if __name__ == "__main__":
    print(run())
