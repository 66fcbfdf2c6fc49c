"""Voltage presets of the slider panel (:func:`preset_voltages`) and the neighbour-step check."""

from __future__ import annotations

import math
from typing import Any, Optional

import numpy as np
from numpy.typing import ArrayLike

from ..geometry import ArrayGeometry
from .common import Voltages

#: Voltage presets of :class:`VoltagePanel`.
PRESETS = ("zero", "random", "checkerboard", "ridge", "dome")


def _check_window(vmin: float, vmax: float) -> tuple[float, float]:
    try:
        lo, hi = float(vmin), float(vmax)
    except (TypeError, ValueError):
        raise TypeError(f"vmin, vmax must be numbers (V), got {vmin!r}, {vmax!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise ValueError(f"the voltage window must be finite with vmin < vmax (V), got [{vmin!r}, {vmax!r}]")
    return lo, hi


def _check_limit(neighbour_limit: Optional[float]) -> Optional[float]:
    if neighbour_limit is None:
        return None
    try:
        L = float(neighbour_limit)
    except (TypeError, ValueError):
        raise TypeError(f"neighbour_limit must be a number (V) or None, got {neighbour_limit!r}") from None
    if not (math.isfinite(L) and L > 0):
        raise ValueError(f"neighbour_limit must be finite and > 0 V (or None), got {neighbour_limit!r}")
    return L


def max_neighbour_step(V: ArrayLike) -> float:
    """Largest ``|V_a - V_b|`` over edge-adjacent pixels, V (0 for a single pixel)."""
    a = np.asarray(V, dtype=float)
    if a.ndim != 2:
        raise ValueError(f"V must be a (rows, cols) array of volts, got shape {a.shape}")
    d = [0.0]
    if a.shape[1] > 1:
        d.append(float(np.abs(np.diff(a, axis=1)).max()))
    if a.shape[0] > 1:
        d.append(float(np.abs(np.diff(a, axis=0)).max()))
    return max(d)


def preset_voltages(name: str, geometry: Optional[ArrayGeometry] = None, *, amplitude: Optional[float] = None,
                    vmin: float = -1.0, vmax: float = 1.0, neighbour_limit: Optional[float] = 1.0,
                    step: float = 0.05, seed: Any = None) -> Voltages:
    """A preset voltage pattern inside the window and the neighbour limit.

    Parameters
    ----------
    name : {"zero", "random", "checkerboard", "ridge", "dome"}
        ``"random"``: pixels drawn uniformly in raster order from the values allowed
        by the window and by the left and lower neighbours (the paper's random
        training/forward-control voltages, "adjacent pixels differ by less than
        1 V"), quantised to ``step``; ``"checkerboard"``: alternating ``+a, -a``;
        ``"ridge"``: the middle column band at ``-a`` (folds down on both sides, a
        ridge along y); ``"dome"``: every pixel at ``-a`` (concave down both ways).
    geometry : ArrayGeometry
        The array (default the paper's 6 x 6).
    amplitude : float, optional
        Pattern amplitude ``a``, V (default the largest the window and the
        neighbour limit allow).
    vmin, vmax : float
        Actuator window, V.
    neighbour_limit : float or None
        Strict limit on ``|V_a - V_b|`` for edge-adjacent pixels, V (paper: 1 V).
    step : float
        Quantisation of the random values, V (paper: 0.05 V); 0 = continuous.
    seed : int or numpy.random.Generator, optional
        Randomness of ``"random"``.

    Returns
    -------
    ndarray
        ``(rows, cols)`` volts with ``vmin <= V <= vmax`` and every neighbour step
        ``< neighbour_limit``.
    """
    g = geometry or ArrayGeometry()
    lo, hi = _check_window(vmin, vmax)
    L = _check_limit(neighbour_limit)
    try:
        step = float(step)
    except (TypeError, ValueError):
        raise TypeError(f"step must be a number of volts >= 0, got {step!r}") from None
    if not (math.isfinite(step) and step >= 0):
        raise ValueError(f"step must be finite and >= 0 V, got {step!r}")
    if name not in PRESETS:
        raise ValueError(f"preset must be one of {PRESETS}, got {name!r}")
    # strictly inside the limit: one quantum (or 1 %) below it
    Ls = None if L is None else (L - step if step > 0 and L > step else 0.99 * L)
    big = max(abs(lo), abs(hi))
    if amplitude is None:
        a = big
    else:
        try:
            a = float(amplitude)
        except (TypeError, ValueError):
            raise TypeError(f"amplitude must be a number of volts, got {amplitude!r}") from None
        if not (math.isfinite(a) and a >= 0):
            raise ValueError(f"amplitude must be finite and >= 0 V, got {amplitude!r}")
    def q(v: float) -> float:             # a pattern level on the slider grid (never rounded up)
        return math.floor(v / step + 1e-9) * step if step > 0 else v

    rows, cols = g.shape
    if name == "zero":
        V = np.zeros(g.shape)
    elif name == "checkerboard":
        c = q(a if Ls is None else min(a, Ls / 2))
        i, j = np.indices(g.shape)
        V = np.where((i + j) % 2 == 0, c, -c)
    elif name == "ridge":
        c = q(a if Ls is None else min(a, Ls))
        V = np.zeros(g.shape)
        mid = [cols // 2] if cols % 2 else [cols // 2 - 1, cols // 2]
        V[:, mid] = -c
    elif name == "dome":
        V = np.full(g.shape, -q(a))
    else:
        V = _random_limited(g.shape, lo, hi, Ls, step, np.random.default_rng(seed), a)
    V = np.clip(V, lo, hi)                      # clipping never widens a neighbour step
    return V + 0.0


def _random_limited(shape, lo, hi, L, step, rng, a) -> Voltages:
    rows, cols = shape
    lo, hi = max(lo, -a), min(hi, a)
    V = np.zeros(shape)
    for i in range(rows):
        for j in range(cols):
            a0, b0 = lo, hi
            if L is not None:
                if j > 0:
                    a0, b0 = max(a0, V[i, j - 1] - L), min(b0, V[i, j - 1] + L)
                if i > 0:
                    a0, b0 = max(a0, V[i - 1, j] - L), min(b0, V[i - 1, j] + L)
            if step > 0:
                qa, qb = math.ceil(a0 / step - 1e-9), math.floor(b0 / step + 1e-9)
                if qa <= qb:
                    V[i, j] = step * int(rng.integers(qa, qb + 1))
                    continue
            V[i, j] = rng.uniform(a0, b0) if b0 > a0 else 0.5 * (a0 + b0)
    return V
