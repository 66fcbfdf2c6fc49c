"""Figures of the device layer: relay timelines of a run, pixel voltages of the virtual device."""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np


def plot_relay_timeline(t: Sequence[float], relays: Sequence[int], shape: tuple[int, int] = (6, 6),
                        t_end: Optional[float] = None, ax=None, title: str = "line connections"):
    """Draw which lines are connected over time.

    Parameters
    ----------
    t : sequence of float
        Times of relay changes, s.
    relays : sequence of int
        Relay masks at those times (bit ``i`` row ``i``, bit ``rows + j`` column ``j``).
    shape : (int, int)
        Array shape (rows, cols).
    t_end : float, optional
        End of the plot, s (default the last time plus the mean interval).
    ax : matplotlib Axes, optional
    """
    import matplotlib.pyplot as plt
    t = np.asarray(t, dtype=float)
    m = np.asarray(relays, dtype=np.int64)
    if t.shape != m.shape or t.ndim != 1 or len(t) == 0:
        raise ValueError(f"t and relays must be equal-length 1-D sequences, got {t.shape} and {m.shape}")
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) < 0):
        raise ValueError("t must be finite, non-decreasing times of the relay changes (s)")
    nr, nc = shape
    if np.any(m < 0) or np.any(m >> (nr + nc)):
        raise ValueError(f"relays must be masks of the {nr + nc} lines of a {nr} x {nc} array "
                         f"(0 <= mask < 2**{nr + nc}), got {int(m.min())}..{int(m.max())}")
    if ax is None:
        _, ax = plt.subplots(figsize=(8, 3.5))
    end = t_end if t_end is not None else t[-1] + (np.mean(np.diff(t)) if len(t) > 1 and t[-1] > t[0] else 1.0)
    if not (np.isfinite(end) and end >= t[-1] and end > t[0]):
        raise ValueError(f"t_end must be a time after the last relay change ({t[-1]:g} s), got {t_end!r}")
    edges = np.append(t, end)
    for line in range(nr + nc):
        on = (m >> line) & 1
        for k in np.flatnonzero(on):
            ax.broken_barh([(edges[k], edges[k + 1] - edges[k])], (line - 0.4, 0.8),
                           color="tab:blue" if line < nr else "tab:orange")
    ax.set_yticks(range(nr + nc))
    ax.set_yticklabels([f"row {i}" for i in range(nr)] + [f"col {j}" for j in range(nc)])
    ax.set_xlabel("time (s)")
    ax.set_title(title)
    ax.set_xlim(t[0], end)
    return ax


def plot_pixel_voltages(V, ax=None, title: str = "pixel voltage (V)", vlim: float = 1.0):
    """Heat map of pixel voltages (rows, cols), V, with values written in the cells."""
    import matplotlib.pyplot as plt
    V = np.asarray(V, dtype=float)
    if V.ndim != 2:
        raise ValueError(f"V must be a (rows, cols) array of volts, got shape {V.shape}")
    if ax is None:
        _, ax = plt.subplots(figsize=(4, 3.5))
    im = ax.imshow(V, origin="lower", cmap="RdBu_r", vmin=-vlim, vmax=vlim)
    for (i, j), v in np.ndenumerate(V):
        ax.text(j, i, f"{v:.2f}", ha="center", va="center", fontsize=7)
    ax.set_xlabel("column j (data line)")
    ax.set_ylabel("row i (scan line)")
    ax.set_title(title)
    ax.figure.colorbar(im, ax=ax)
    return ax


__all__ = ["plot_relay_timeline", "plot_pixel_voltages"]
