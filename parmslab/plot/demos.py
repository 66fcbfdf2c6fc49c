"""Figures of the control demos: forward control (Fig. 4), inverse control and
dynamic sequences (Fig. 5, S11), the closed loop.

Only drawing: the numbers come from :mod:`parmslab.feedback`, :mod:`parmslab.align`
and the device.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from ..geometry import ArrayGeometry
from .align import plot_error_histogram, plot_error_map, plot_heights

__all__ = ["plot_voltages", "plot_forward_demo", "plot_inverse_steps", "plot_closed_loop"]


def plot_voltages(V: Any, ax=None, title: str = "V (V)", vlim: float = 1.0):
    """Pixel voltages (V) as a (rows, cols) image, origin lower, values written in."""
    import matplotlib.pyplot as plt
    a = np.asarray(V, dtype=float)
    if ax is None:
        _, ax = plt.subplots(figsize=(3.6, 3.2))
    im = ax.imshow(a, origin="lower", cmap="coolwarm", vmin=-vlim, vmax=vlim)
    for (i, j), v in np.ndenumerate(a):
        ax.text(j, i, f"{v:+.2f}", ha="center", va="center", fontsize=6)
    ax.set_xlabel("column j (data line)")
    ax.set_ylabel("row i (scan line)")
    ax.set_title(title)
    ax.figure.colorbar(im, ax=ax, label="V")
    return ax


def plot_forward_demo(V: Any, surfaces: dict[str, Any], comparisons: dict[str, Any],
                      geometry: ArrayGeometry | None = None, title: str = ""):
    """One Fig. 4 row: voltages, each surface on a common colour scale, error maps and histograms.

    Parameters
    ----------
    V : (rows, cols) array
        Voltages, V.
    surfaces : dict
        Name -> (n, n) heights, mm (e.g. "FEM", "ML", "measured").
    comparisons : dict
        Name -> :class:`parmslab.align.Comparison` (e.g. "measured - FEM").
    """
    import matplotlib.pyplot as plt
    ns, nc = len(surfaces), len(comparisons)
    fig, axes = plt.subplots(1, 1 + ns + 2 * nc, figsize=(3.3 * (1 + ns + 2 * nc), 3.0),
                             constrained_layout=True)
    plot_voltages(V, axes[0], "V (V)")
    allz = np.concatenate([np.asarray(z, float).ravel() for z in surfaces.values()])
    lo, hi = np.nanmin(allz), np.nanmax(allz)
    for ax, (name, z) in zip(axes[1:1 + ns], surfaces.items()):
        plot_heights(z, geometry, ax, name, vmin=lo, vmax=hi)
    k = 1 + ns
    for name, c in comparisons.items():
        plot_error_map(c, geometry, axes[k], f"{name}\nRMSE {c.rmse:.2f} mm ({c.percent:.1f} %)")
        plot_error_histogram(c, axes[k + 1], title=name)
        k += 2
    if title:
        fig.suptitle(title)
    return fig


def plot_inverse_steps(targets: Sequence[Any], simulated: Sequence[Any], measured: Sequence[Any],
                       comparisons: Sequence[Any], names: Sequence[str] | None = None,
                       geometry: ArrayGeometry | None = None, title: str = ""):
    """Fig. 5 layout: per step (row) target, simulated, measured, error map (measured - simulated)."""
    import matplotlib.pyplot as plt
    n = len(targets)
    fig, axes = plt.subplots(n, 4, figsize=(13, 2.7 * n), constrained_layout=True, squeeze=False)
    for k in range(n):
        z = [targets[k], simulated[k], measured[k]]
        lo = min(np.nanmin(np.asarray(a, float)) for a in z)
        hi = max(np.nanmax(np.asarray(a, float)) for a in z)
        label = names[k] if names is not None else f"step {k + 1}"
        for ax, a, what in zip(axes[k, :3], z, ("target", "simulated", "measured")):
            plot_heights(a, geometry, ax, f"{label}: {what}", vmin=lo, vmax=hi)
        c = comparisons[k]
        plot_error_map(c, geometry, axes[k, 3], f"measured - simulated\nmean |e| {c.mae:.2f} mm")
    if title:
        fig.suptitle(title)
    return fig


def plot_closed_loop(results: dict[str, Any], ax=None, title: str = "closed loop"):
    """Measured RMSE (mm) per iteration (0 = open loop) of each :class:`ClosedLoopResult`."""
    import matplotlib.pyplot as plt
    if ax is None:
        _, ax = plt.subplots(figsize=(5, 3.4))
    for name, r in results.items():
        ax.plot(np.arange(len(r.rmse)), r.rmse, "o-", label=name)
    ax.set_xlabel("iteration (0 = open loop)")
    ax.set_ylabel("RMSE vs target (mm)")
    ax.set_title(title)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    return ax
