"""Error between a measured and a reference surface on the same grid (:func:`compare`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .cloud import Array


@dataclass
class Comparison:
    """Error between a measured and a reference surface on the same grid.

    Attributes
    ----------
    error : ndarray
        (n, n) measured - reference, mm (NaN where either has no data).
    mse : float
        Mean squared error, mm^2.
    rmse : float
        Root mean squared error, mm.
    mae : float
        Mean absolute error, mm (the paper's "average error" per step).
    max_abs : float
        Largest absolute error, mm.
    height_range : float
        Maximum height difference of the reference, max - min, mm.
    percent : float
        ``rmse`` as % of ``height_range`` (the paper's 4.2-6.3 %).
    percent_mae : float
        ``mae`` as % of ``height_range``.
    n_valid : int
        Grid points compared.

    The paper quotes its errors as "MSE" in mm (0.86-0.88 mm measured vs FEM, 4.2-6.3 %
    of the height for measured vs ML); a squared error in mm^2 cannot be, so those are
    read as RMSE (``percent``) or mean absolute error (``percent_mae``); both are given.

    Examples
    --------
    >>> c = compare(np.ones((3, 3)), np.zeros((3, 3)) + np.arange(3))
    >>> round(c.rmse, 3), c.height_range
    (0.816, 2.0)
    """

    error: Array
    mse: float
    rmse: float
    mae: float
    max_abs: float
    height_range: float
    percent: float
    percent_mae: float
    n_valid: int

    @property
    def error_map(self) -> Array:
        """Alias of ``error``."""
        return self.error

    @property
    def percent_of_height(self) -> float:
        """Alias of ``percent``."""
        return self.percent

    def summary(self) -> str:
        return (f"RMSE {self.rmse:.3f} mm, MAE {self.mae:.3f} mm, max {self.max_abs:.3f} mm, "
                f"{self.percent:.2f} % of the {self.height_range:.2f} mm height range ({self.n_valid} points)")


def compare(a, b) -> Comparison:
    """Compare a measured surface ``a`` with a reference ``b`` (same grid).

    Parameters
    ----------
    a, b : array_like
        Heights, mm, same shape (NaN = no data; those points are left out).

    Returns
    -------
    Comparison
    """
    try:
        A = np.asarray(a, dtype=float).view(np.ndarray)
        B = np.asarray(b, dtype=float).view(np.ndarray)
    except (TypeError, ValueError):
        raise TypeError("a and b must be arrays of heights (mm)") from None
    if A.shape != B.shape:
        raise ValueError(f"a and b must have the same shape, got {A.shape} and {B.shape}")
    e = A - B
    ok = np.isfinite(e)
    if not ok.any():
        raise ValueError("no grid point has data in both a and b")
    ev = e[ok]
    mse = float(np.mean(ev ** 2))
    rng_ = float(np.nanmax(B[ok]) - np.nanmin(B[ok]))
    rmse = math.sqrt(mse)
    mae = float(np.mean(np.abs(ev)))
    pct = 100 * rmse / rng_ if rng_ > 0 else math.inf
    pmae = 100 * mae / rng_ if rng_ > 0 else math.inf
    return Comparison(np.where(ok, e, np.nan), mse, rmse, mae, float(np.max(np.abs(ev))), rng_,
                      pct, pmae, int(ok.sum()))
