"""Figures of the single-actuator characterisation (Fig. 1E, 1F, S2/S8, S5 analogues)."""

from __future__ import annotations

import numpy as np

__all__ = ["plot_recording", "plot_float_vs_ground", "plot_current_decay", "plot_sweep"]


def _axes(ax=None, figsize=(6, 3.5)):
    import matplotlib.pyplot as plt
    if ax is None:
        _, ax = plt.subplots(figsize=figsize, constrained_layout=True)
    return ax


def _shade(ax, protocol, colour="#cfe8f7"):
    t = 0.0
    for seg in protocol:
        if seg.mode == "float":
            ax.axvspan(t, t + seg.duration, color=colour, lw=0)
        t += seg.duration


def plot_recording(rec, model=None, ax=None, title=None):
    """Tip displacement of a recording over time; floating phases shaded (Fig. 1E style).

    Parameters
    ----------
    rec : parmslab.actuator.Recording
    model : parmslab.actuator.ActuatorResponse, optional
        A simulated response drawn over the data.
    """
    ax = _axes(ax)
    _shade(ax, rec.protocol)
    ax.plot(rec.t, rec.tip_displacement, ".", ms=2, color="k", label="measured (synthetic)")
    if model is not None:
        ax.plot(model.t, model.tip_displacement, "-", color="C3", lw=1.5, label="fitted model")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("tip displacement [mm]")
    ax.set_title(title or rec.name)
    ax.legend(loc="best", fontsize=8)
    return ax


def plot_float_vs_ground(float_rec, ground_rec, models=(None, None), ax=None):
    """Charging then floating vs charging then grounding (Fig. 1F analogue)."""
    ax = _axes(ax)
    ax.plot(float_rec.t, float_rec.tip_displacement, ".", ms=2, color="C0", label="charge - disconnect (float)")
    ax.plot(ground_rec.t, ground_rec.tip_displacement, ".", ms=2, color="C1", label="charge - discharge (ground)")
    for m, c in zip(models, ("C0", "C1")):
        if m is not None:
            ax.plot(m.t, m.tip_displacement, "-", color=c, lw=1)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("tip displacement [mm]")
    ax.legend(loc="best", fontsize=8)
    return ax


def plot_current_decay(rec, dwell=None, model=None, ax=None):
    """Current after a voltage step, with the derived dwell time (Fig. S5 analogue)."""
    ax = _axes(ax)
    ax.plot(rec.t, np.asarray(rec.current) * 1e3, ".", ms=2, color="k", label="measured (synthetic)")
    if model is not None:
        ax.plot(model.t, model.current * 1e3, "-", color="C3", lw=1.2, label="fitted model")
    if dwell is not None:
        ax.axvline(dwell, color="C2", ls="--", label=f"85.3 % decay: {dwell:.2f} s")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("current [mA]")
    ax.legend(loc="best", fontsize=8)
    return ax


def plot_sweep(sweep, beta=None, ax=None):
    """Steady-state tip displacement and trajectory length against voltage (Fig. S2/S8 analogue)."""
    ax = _axes(ax)
    ax.plot(sweep.voltage, sweep.trajectory_length, "o", color="C0", label="trajectory length (synthetic)")
    ax.plot(sweep.voltage, sweep.tip_displacement, "s", color="C1", mfc="none", label="tip displacement (synthetic)")
    if beta is not None:
        v = np.linspace(0, float(np.max(sweep.voltage)), 200)
        k = sweep.strip.curvature(v, beta)
        ax.plot(v, sweep.strip.trajectory_length(k), "-", color="C0", lw=1)
        ax.plot(v, sweep.strip.tip_displacement(k), "-", color="C1", lw=1)
    ax.set_xlabel("voltage [V]")
    ax.set_ylabel("[mm]")
    ax.legend(loc="best", fontsize=8)
    return ax
