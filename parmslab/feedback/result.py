"""The history of a closed-loop run (:class:`ClosedLoopResult`) and its fair criterion."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..control import ConstraintReport
from .surrogates import Array


@dataclass
class ClosedLoopResult:
    """History of a closed-loop run: iteration 0 is the open loop.

    Attributes
    ----------
    target : ndarray
        (n, n) target heights, mm.
    V : ndarray
        (n_iter + 1, rows, cols) voltages applied at each iteration, V.
    measured : ndarray
        (n_iter + 1, n, n) measured heights after each application, mm (NaN: no data).
    predicted : ndarray
        (n_iter + 1, n, n) forward-model heights for each ``V``, mm.
    rmse : ndarray
        (n_iter + 1,) RMSE of measured vs target over the points with data, mm.
    mae : ndarray
        (n_iter + 1,) mean absolute error, mm.
    constraints : list of ConstraintReport
        Bounds and neighbour limit of every applied ``V``.
    seconds : float
        Wall time of the run, s.
    info : dict
        Settings (damping, gain, offset, measurement); ``info["final"]`` says what the
        final state is ("last correction" or "re-applied iteration j").
    floor : float
        The target's achievable floor, mm (NaN: not given).
    estimate : UnitEstimate or None
        The identified unit (identified loop only).
    reapplied : int or None
        With ``closed_loop(keep_best=True)``: the iteration whose voltages were applied once
        more at the end because the last correction was not the best (the history's last
        entry is that re-application, the final state); None when the last correction was
        the best (or ``keep_best=False``).

    Examples
    --------
    >>> import numpy as np
    >>> r = ClosedLoopResult(np.zeros((2, 2)), np.zeros((1, 1, 1)), np.ones((1, 2, 2)),
    ...                      np.zeros((1, 2, 2)), np.array([1.0]), np.array([1.0]), [])
    >>> r.open_loop_rmse, r.final_rmse, r.improvement
    (1.0, 1.0, 1.0)
    """

    target: Array
    V: Array
    measured: Array
    predicted: Array
    rmse: Array
    mae: Array
    constraints: list[ConstraintReport]
    seconds: float = 0.0
    info: dict[str, Any] = field(default_factory=dict)
    floor: float = float("nan")
    estimate: Any = None
    reapplied: Any = None

    @property
    def n_iter(self) -> int:
        """Corrections made (iterations after the open loop; a re-application of the best is not one)."""
        return len(self.rmse) - 1 - (self.reapplied is not None)

    @property
    def final(self) -> int:
        """Index of the final state in the history (the last entry): the last correction, or the
        re-applied best voltages (:attr:`reapplied`)."""
        return len(self.rmse) - 1

    @property
    def final_from(self) -> int:
        """The iteration whose voltages the final state holds (:attr:`reapplied`, else the last)."""
        return self.final if self.reapplied is None else int(self.reapplied)

    @property
    def open_loop_rmse(self) -> float:
        """RMSE of the open-loop application, mm."""
        return float(self.rmse[0])

    @property
    def final_rmse(self) -> float:
        """RMSE of the final state, mm: after the last correction, or of the re-applied best voltages."""
        return float(self.rmse[-1])

    @property
    def improvement(self) -> float:
        """``final_rmse / open_loop_rmse`` (the issue asks for <= 0.5)."""
        return float(self.rmse[-1] / self.rmse[0]) if self.rmse[0] > 0 else float("nan")

    @property
    def best(self) -> int:
        """Iteration with the lowest measured RMSE (over the corrections, not the re-application)."""
        k = len(self.rmse) - (self.reapplied is not None)
        return int(np.argmin(self.rmse[:k]))

    @property
    def excess(self) -> Array:
        """RMSE above the achievable floor per iteration, mm: ``sqrt(max(rmse^2 - floor^2, 0))``.

        For a convex achievable set (a linear shape stage under the window and
        neighbour constraints) and its best surface ``z*`` (:func:`achievable`),
        ``||t - z||^2 >= floor^2 + ||z - z*||^2``, so this is a lower bound on the
        distance between the measured surface and the best achievable one. NaN
        when no floor was given (``closed_loop(..., floor=...)``).
        """
        f = float(self.floor)
        return np.sqrt(np.maximum(np.asarray(self.rmse, float) ** 2 - f * f, 0.0))

    @property
    def fair_improvement(self) -> float:
        """``excess[-1] / excess[0]``: the improvement over what the device can achieve at all."""
        e = self.excess
        return float(e[-1] / e[0]) if e[0] > 0 else float("nan")

    def summary(self) -> str:
        steps = ", ".join(f"{r:.2f}" for r in self.rmse)
        s = (f"RMSE per iteration [{steps}] mm: open loop {self.open_loop_rmse:.2f} mm -> "
             f"{self.final_rmse:.2f} mm after {self.n_iter} corrections ({100 * self.improvement:.0f} %)")
        if self.reapplied is not None:
            s += f" (final: iteration {self.reapplied}'s voltages re-applied)"
        if math.isfinite(self.floor):
            s += (f"; floor {self.floor:.2f} mm, excess {self.excess[0]:.2f} -> {self.excess[-1]:.2f} mm "
                  f"({100 * self.fair_improvement:.0f} %)")
        return s
