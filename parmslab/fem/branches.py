"""Where the forward map stops being unique: ramped-from-flat vs history-dependent equilibria."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..geometry import ArrayGeometry
from .sheet import SheetSolution, solve_sheet

Array = NDArray[np.float64]


@dataclass
class AmplitudeSweep:
    """Equilibria of ``a * V`` for increasing amplitudes a: ramped from flat at each a,
    and continued from the previous amplitude's shape (a history-dependent path).

    Attributes: amplitudes (k,); ramp, continued: lists of SheetSolution; gap (k,) the
    largest node distance between the two equilibria, mm.

    Examples
    --------
    >>> g = ArrayGeometry(rows=1, cols=1, margin=0.0)
    >>> s = amplitude_sweep([[1.0]], [0.01, 0.02], geometry=g)
    >>> s.gap.shape
    (2,)
    """

    amplitudes: Array
    ramp: list[SheetSolution]
    continued: list[SheetSolution]

    @property
    def gap(self) -> Array:
        return np.array([np.max(np.linalg.norm(a.deformed - b.deformed, axis=1))
                         for a, b in zip(self.ramp, self.continued)])

    @property
    def unique(self) -> NDArray[np.bool_]:
        """True where both paths reach the same shape (within 0.1 mm)."""
        return self.gap < 0.1


def amplitude_sweep(V, amplitudes, geometry: ArrayGeometry = ArrayGeometry(), **kw) -> AmplitudeSweep:
    """Solve ``a * V`` for each amplitude a (in [0, 1]) along both paths (see :class:`AmplitudeSweep`)."""
    V = geometry.check_voltages(V)
    amps = np.asarray(amplitudes, float)
    if amps.ndim != 1 or np.any(amps < 0) or np.any(amps > 1) or np.any(np.diff(amps) <= 0):
        raise ValueError(f"amplitudes must be increasing values in [0, 1], got {amplitudes!r}")
    ramp, cont = [], []
    prev = None
    for a in amps:
        r = solve_sheet(a * V, geometry=geometry, **kw)
        ramp.append(r)
        c = r if prev is None else solve_sheet(a * V, geometry=geometry, initial=prev, **kw)
        cont.append(c)
        prev = c
    return AmplitudeSweep(amps, ramp, cont)
