"""Figures of the crossbar circuit model (Fig. 2, Table 1, Fig. S7 analogues).

Only drawing: every function takes results from :mod:`parmslab.circuit` /
:mod:`parmslab.scan` and returns the matplotlib figure.
"""

from __future__ import annotations

from typing import Iterable, Optional, Sequence

import matplotlib.pyplot as plt
import numpy as np


def _heat(ax, a, title: str, vmax: float = 1.0, cmap: str = "RdBu_r", annotate: bool = True, fmt: str = "{:+.2f}"):
    a = np.asarray(a, float)
    im = ax.imshow(a, origin="lower", cmap=cmap, vmin=-vmax if cmap == "RdBu_r" else 0.0, vmax=vmax)
    ax.set_title(title, fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])
    if annotate and a.size <= 64:
        for (i, j), v in np.ndenumerate(a):
            ax.text(j, i, fmt.format(v), ha="center", va="center", fontsize=6)
    return im


def plot_voltage_maps(target, achieved, title: str = "", axes=None):
    """Target, achieved and |error| heat maps of pixel voltages (V), rows along y (origin lower)."""
    target = np.asarray(target, float)
    achieved = np.asarray(achieved, float)
    if target.ndim != 2 or achieved.shape != target.shape:
        raise ValueError(f"target and achieved must be (rows, cols) voltage maps of one shape, got "
                         f"{target.shape} and {achieved.shape}")
    if axes is None:
        fig, axes = plt.subplots(1, 3, figsize=(9, 3))
    else:
        fig = axes[0].figure
    _heat(axes[0], target, "target (V)")
    _heat(axes[1], achieved, "achieved (V)")
    err = np.abs(achieved - target)
    im = _heat(axes[2], err, f"|error| (V), mean {100 * np.nanmean(err):.1f} %",
               vmax=max(0.2, float(np.nanmax(err))) if np.isfinite(err).any() else 0.2,
               cmap="magma_r", fmt="{:.2f}")
    fig.colorbar(im, ax=axes[2], fraction=0.046)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return fig


def plot_table1(study, blockers: bool = True):
    """Fig. 2E-H analogue: per demo, target, DPA and PS results and their errors."""
    names = list(study.targets)
    fig, axes = plt.subplots(len(names), 5, figsize=(11, 2.3 * len(names)))
    axes = np.atleast_2d(axes)
    for r, n in enumerate(names):
        V = study.targets[n]
        _heat(axes[r, 0], V, f"Demo {n}: target")
        for c, p in enumerate(("DPA", "PS")):
            a = study.achieved[(n, p, blockers)]
            if a is None:
                axes[r, 1 + c].axis("off")
                axes[r, 3 + c].axis("off")
                axes[r, 1 + c].set_title(f"{p}: not possible", fontsize=9)
                continue
            _heat(axes[r, 1 + c], a, f"{p} achieved")
            e = study.error[(n, p, blockers)]
            _heat(axes[r, 3 + c], np.abs(a - V), f"{p} |error|, {e:.1f} %", vmax=0.6, cmap="magma_r",
                  fmt="{:.2f}")
    fig.suptitle(f"DPA vs PS ({'with' if blockers else 'without'} blockers)")
    fig.tight_layout()
    return fig


def plot_ir_drop(ir, ax=None):
    """Fig. S7 analogue: fraction of the contact voltage across each pixel (%)."""
    if ax is None:
        fig, ax = plt.subplots(figsize=(4, 3.5))
    else:
        fig = ax.figure
    im = _heat(ax, 100 * np.asarray(ir.fraction), f"device share of 1 V (%), far pixel {100 * ir.far_fraction:.1f} %",
               vmax=100.0, cmap="viridis", fmt="{:.0f}")
    ax.set_xlabel("data line j (contacts at j = 0 end of rows)")
    ax.set_ylabel("scan line i")
    fig.colorbar(im, ax=ax, fraction=0.046)
    fig.tight_layout()
    return fig


def plot_trace(trace, pixels: Optional[Sequence[tuple[int, int]]] = None, ax=None):
    """Pixel voltages (V) against time (s), step boundaries dotted."""
    if ax is None:
        fig, ax = plt.subplots(figsize=(7, 3))
    else:
        fig = ax.figure
    nr, nc = trace.final.shape
    if pixels is None:
        pixels = [(i, j) for i in range(nr) for j in range(nc)]
    for i, j in pixels:
        ax.plot(trace.t, trace.pixel[:, i, j], lw=0.8, label=f"({i},{j})" if len(pixels) <= 8 else None)
    for k in np.nonzero(np.diff(trace.step_index) != 0)[0]:
        ax.axvline(trace.t[k], color="0.85", lw=0.5, ls=":")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("pixel voltage (V)")
    if len(pixels) <= 8:
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return fig


def plot_error_vs_size(results: dict, ax=None, labels: Optional[Iterable[str]] = None):
    """Average error (%) against N for one or several ``{N: error}`` dicts (``results``: name -> dict)."""
    if ax is None:
        fig, ax = plt.subplots(figsize=(4.5, 3))
    else:
        fig = ax.figure
    for name, d in results.items():
        ns = sorted(d)
        ax.plot(ns, [d[n] for n in ns], "o-", label=str(name))
    ax.set_xlabel("N (N x N array)")
    ax.set_ylabel("average error (% of 1 V)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


__all__ = ["plot_voltage_maps", "plot_table1", "plot_ir_drop", "plot_trace", "plot_error_vs_size"]
