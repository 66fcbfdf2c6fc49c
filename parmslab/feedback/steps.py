"""The correction step of the loop: the model's Jacobian (:func:`model_jacobian`), the damped
least-squares step under the device constraints (:func:`dls_step`) and its ratchet form
for devices with a level offset (:func:`_ratchet_step`)."""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..control import neighbour_pairs, project_voltages
from .surrogates import Array, Voltages, _predict
from .threads import _single_thread


def model_jacobian(model: Any, V: ArrayLike, *, step: float = 1e-3) -> Array:
    """Jacobian of the forward model's surface with respect to the pixel voltages.

    Parameters
    ----------
    model : object
        Forward model with ``predict((B, rows, cols) V) -> (B, n, n)`` heights, mm. A
        :class:`parmslab.models.ForwardMLP` (with ``torch_module``) is differentiated
        exactly by torch autograd (float64); anything else by central differences.
    V : array_like
        ``(rows, cols)`` voltages, V, where to linearise.
    step : float
        Central-difference step, V (only for models without ``torch_module``);
        near a window edge the differences are one-sided inside the window.

    Returns
    -------
    ndarray
        ``(n * n, rows * cols)`` sensitivities, mm/V (row-major grid and pixels).
    """
    V = np.asarray(V, dtype=float)
    if V.ndim != 2 or not np.all(np.isfinite(V)):
        raise ValueError(f"V must be a finite (rows, cols) array of volts, got shape {V.shape}")
    if not (isinstance(step, (int, float)) and 0 < step <= 0.1):
        raise ValueError(f"step must be in (0, 0.1] V, got {step!r}")
    jac = getattr(model, "jacobian", None)
    if callable(jac):
        return np.asarray(jac(V), dtype=float)
    tm = getattr(model, "torch_module", None)
    if callable(tm):
        try:
            import torch
            mod = tm(torch.float64)
            if hasattr(mod, "members") or all(hasattr(mod, a) for a in ("net", "x_mean", "x_std", "y_std")):
                from ..control import _jacobian
                return _jacobian(mod, V.ravel())       # forward mode, one pass
            x = torch.as_tensor(V.ravel(), dtype=torch.float64)
            J = torch.autograd.functional.jacobian(lambda v: mod(v.reshape(1, -1))[0], x)
            return J.detach().numpy().reshape(-1, V.size).astype(np.float64)
        except Exception:  # not a plain module: fall back to differences
            pass
    k = V.size
    vmin = float(getattr(model, "vmin", -np.inf))
    vmax = float(getattr(model, "vmax", np.inf))
    plus = np.repeat(V.ravel()[None], k, axis=0)
    minus = plus.copy()
    idx = np.arange(k)
    hi = np.minimum(plus[idx, idx] + step, vmax)
    lo = np.maximum(minus[idx, idx] - step, vmin)
    plus[idx, idx], minus[idx, idx] = hi, lo
    z = _predict(model, np.concatenate([plus, minus]).reshape((2 * k,) + V.shape)).reshape(2 * k, -1)
    return ((z[:k] - z[k:]) / (hi - lo)[:, None]).T.copy()


def dls_step(J: Array, residual: ArrayLike, V: ArrayLike, *, damping: float = 0.05,
             weights: ArrayLike | None = None, vmin: float = -1.0, vmax: float = 1.0,
             neighbour_limit: float | None = 1.0, margin: float = 1e-3,
             gain: float = 1.0, lower: ArrayLike | None = None, upper: ArrayLike | None = None) -> Voltages:
    """One damped-least-squares correction under the device constraints.

    Parameters
    ----------
    J : ndarray
        ``(m, k)`` Jacobian, mm/V (``m`` grid points, ``k`` pixels).
    residual : array_like
        Target minus measured heights, mm, ``m`` values (any shape); NaN = no data (weight 0).
    V : array_like
        ``(rows, cols)`` voltages now, V.
    damping : float
        ``lambda / sigma_max(J)``, >= 0 (0: plain least squares).
    weights : array_like, optional
        Non-negative weights of the grid points (``m`` values).
    vmin, vmax : float
        Voltage bounds, V.
    neighbour_limit : float or None
        Limit on ``|V_a - V_b|`` of edge-adjacent pixels, V (strict: ``margin`` below it).
    margin : float
        Safety margin under the neighbour limit, V.
    gain : float
        Fraction of the correction to take, in (0, 1] ... 2.
    lower, upper : array_like, optional
        Per-pixel bounds, (rows, cols) V, inside ``[vmin, vmax]`` (equal bounds fix a pixel).

    Returns
    -------
    ndarray
        The corrected ``(rows, cols)`` voltages, V, inside the constraints.
    """
    with _single_thread():
        return _dls_step(J, residual, V, damping, weights, vmin, vmax, neighbour_limit, margin, gain,
                         lower, upper)


def _dls_step(J, residual, V, damping, weights, vmin, vmax, neighbour_limit, margin, gain,
              lower=None, upper=None) -> Voltages:
    from scipy.optimize import minimize

    V = np.asarray(V, dtype=float)
    J = np.asarray(J, dtype=float)
    r = np.asarray(residual, dtype=float).ravel()
    if J.ndim != 2 or J.shape != (r.size, V.size):
        raise ValueError(f"J must have shape (residual size, pixels) = ({r.size}, {V.size}), got {J.shape}")
    if not (math.isfinite(damping) and damping >= 0):
        raise ValueError(f"damping must be a finite number >= 0 (fraction of sigma_max), got {damping!r}")
    if not (math.isfinite(gain) and 0 < gain <= 2):
        raise ValueError(f"gain must be in (0, 2], got {gain!r}")
    w = np.ones(r.size) if weights is None else np.asarray(weights, dtype=float).ravel().copy()
    if w.shape != r.shape or np.any(~np.isfinite(w)) or np.any(w < 0):
        raise ValueError(f"weights must be {r.size} finite non-negative values")
    w[~np.isfinite(r)] = 0.0
    if w.sum() <= 0:
        raise ValueError("no grid point with data to correct against (all residuals NaN or weight 0)")
    r = np.where(np.isfinite(r), r, 0.0)
    sw = np.sqrt(w / w.mean())
    A = J * sw[:, None]
    b = r * sw
    AtA = A.T @ A
    smax2 = float(np.linalg.eigvalsh(AtA)[-1]) if A.size else 0.0     # sigma_max(A)^2
    lam2 = damping ** 2 * max(smax2, 0.0) + 1e-12
    H = AtA + lam2 * np.eye(V.size)
    c = A.T @ b
    du_free = np.linalg.solve(H, c) * gain
    x0 = V.ravel()
    lo = np.full(V.size, float(vmin)) if lower is None else np.clip(np.broadcast_to(lower, V.shape).ravel(), vmin, vmax)
    hi = np.full(V.size, float(vmax)) if upper is None else np.clip(np.broadcast_to(upper, V.shape).ravel(), vmin, vmax)
    hi = np.maximum(hi, lo)
    # constraints on x = x0 + d:  lo <= x <= hi, |D x| <= L
    cons_A = [np.eye(V.size), -np.eye(V.size)]
    cons_b = [hi - x0, x0 - lo]
    if neighbour_limit is not None and V.size > 1:
        P = neighbour_pairs(V.shape)
        D = np.zeros((len(P), V.size))
        D[np.arange(len(P)), P[:, 0]] = 1.0
        D[np.arange(len(P)), P[:, 1]] = -1.0
        Lm = float(neighbour_limit) - float(margin)
        cons_A += [D, -D]
        cons_b += [Lm - D @ x0, Lm + D @ x0]
    C = np.vstack(cons_A)
    dvec = np.concatenate(cons_b)
    if np.all(C @ du_free <= dvec + 1e-12):
        d = du_free
    else:
        # gain scales the target of the QP: minimise 1/2 d^T H d - gain c^T d
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = minimize(lambda d: 0.5 * d @ H @ d - gain * c @ d, np.zeros(V.size),
                           jac=lambda d: H @ d - gain * c, method="SLSQP",
                           constraints=[{"type": "ineq", "fun": lambda d: dvec - C @ d, "jac": lambda d: -C}],
                           options={"maxiter": 200, "ftol": 1e-12})
        d = res.x
    x = x0 + d
    if lower is not None or upper is not None:
        x = np.clip(x, lo, hi)
    out = project_voltages(x.reshape(V.shape), vmin=vmin, vmax=vmax,
                           neighbour_limit=neighbour_limit, margin=margin)
    return out


_MOVE_TOL = 2e-3      # V: a level closer to 0 is not connected by the scan (half an LSB is 1.2 mV)
_CROSS = 0.02         # V: the level just across 0 that lowers a positive pixel (raises a negative one)


def _moves(V: Array, s: Array, tol: float = _MOVE_TOL) -> NDArray[np.bool_]:
    """Pixels that a ratchet device moves: a positive level above the state, or a negative one below it."""
    V = np.asarray(V, float)
    s = np.asarray(s, float)
    return ((V > tol) & (V > s)) | ((V < -tol) & (V < s))


def _ratchet_step(J: Array, resid: Array, s: Array, V_lin: Array, **kw: Any) -> Voltages:
    """The least-squares correction made realisable on a ratchet device.

    ``V_lin`` is the step of the (two-way) lag model from the holding voltages ``s``.
    A pixel it would not move (a positive level below a positive state, or a
    negative one above a negative state) is either held (0 V: not connected) or
    driven just across 0 V (``-sign(s) * _CROSS``: moves it toward 0), whichever
    state change is nearer the model's; the others are then re-solved, kept on their
    moving side, with the held pixels' columns out of the model.
    """
    s = np.asarray(s, float)
    mov = _moves(V_lin, s)
    lo = np.full(s.shape, kw["vmin"])
    hi = np.full(s.shape, kw["vmax"])
    Jq = J.copy()
    for idx in zip(*np.nonzero(~mov)):
        f = np.ravel_multi_index(idx, s.shape)
        si = s[idx]
        want = V_lin[idx] - si                        # state change of the lag model, in command volts
        vc = -math.copysign(_CROSS, si) if abs(si) > _CROSS else 0.0
        cross = vc - si
        if vc != 0.0 and abs(want - cross) < abs(want):
            lo[idx] = hi[idx] = vc                     # drive just across 0 V: the pixel moves toward 0
        else:
            lo[idx] = hi[idx] = 0.0                    # not connected: holds
            Jq[:, f] = 0.0
    for idx in zip(*np.nonzero(mov)):                  # moving pixels stay on their moving side
        if V_lin[idx] > 0:
            lo[idx] = max(s[idx], 0.0) + 2 * _MOVE_TOL
        else:
            hi[idx] = min(s[idx], 0.0) - 2 * _MOVE_TOL
        if lo[idx] > hi[idx]:
            lo[idx] = hi[idx] = 0.0
            Jq[:, np.ravel_multi_index(idx, s.shape)] = 0.0
    return dls_step(Jq, resid, s, lower=lo, upper=hi, **kw)


def _clip_model(model: Any, V: Array) -> Array:
    """``V`` clipped to the model's input window (where its Jacobian is meaningful)."""
    return np.clip(V, float(getattr(model, "vmin", -1.0)), float(getattr(model, "vmax", 1.0)))
