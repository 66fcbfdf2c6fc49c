"""Regression metrics in NumPy: R2 (as scikit-learn's ``r2_score``) and MSE.

Both flatten every sample to a row, so ``(B, 20, 20)`` surfaces count as 400
outputs and ``(B, 6, 6)`` voltages as 36.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["r2_score", "mse", "rmse"]

_MULTI = ("uniform_average", "raw_values", "variance_weighted")


def _pair(y_true: ArrayLike, y_pred: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    a = np.asarray(y_true, dtype=float)
    b = np.asarray(y_pred, dtype=float)
    if a.shape != b.shape:
        raise ValueError(f"y_true and y_pred must have the same shape, got {a.shape} and {b.shape}")
    if a.ndim == 0 or a.shape[0] < 1:
        raise ValueError(f"need at least one sample, got shape {a.shape}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ValueError("y_true and y_pred must be finite (NaN or inf found)")
    return a.reshape(a.shape[0], -1), b.reshape(b.shape[0], -1)


def r2_score(y_true: ArrayLike, y_pred: ArrayLike, multioutput: str = "uniform_average"):
    """Coefficient of determination, per output then averaged (scikit-learn semantics).

    Parameters
    ----------
    y_true, y_pred : array_like
        Same shape ``(B, ...)``; every trailing entry is one output (any unit).
    multioutput : {"uniform_average", "raw_values", "variance_weighted"}
        How the per-output scores are combined, as in ``sklearn.metrics.r2_score``.
        An output that is constant in ``y_true`` scores 1 if predicted exactly, else 0.

    Returns
    -------
    float or ndarray
        The averaged R2, or one per output for ``"raw_values"``.
    """
    if multioutput not in _MULTI:
        raise ValueError(f"multioutput must be one of {_MULTI}, got {multioutput!r}")
    a, b = _pair(y_true, y_pred)
    if a.shape[0] < 2:
        raise ValueError(f"R2 needs at least 2 samples, got {a.shape[0]}")
    num = ((a - b) ** 2).sum(axis=0)
    den = ((a - a.mean(axis=0)) ** 2).sum(axis=0)
    ok = den != 0
    scores = np.ones(a.shape[1])
    scores[ok] = 1.0 - num[ok] / den[ok]
    scores[(~ok) & (num != 0)] = 0.0
    if multioutput == "raw_values":
        return scores
    if multioutput == "variance_weighted":
        if den.sum() == 0:
            return float(scores.mean())
        return float(np.average(scores, weights=den))
    return float(scores.mean())


def mse(y_true: ArrayLike, y_pred: ArrayLike) -> float:
    """Mean squared error over all samples and outputs (unit of the data, squared)."""
    a, b = _pair(y_true, y_pred)
    return float(np.mean((a - b) ** 2))


def rmse(y_true: ArrayLike, y_pred: ArrayLike) -> float:
    """Root mean squared error over all samples and outputs (unit of the data)."""
    return float(np.sqrt(mse(y_true, y_pred)))
