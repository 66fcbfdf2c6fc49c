"""Newton's method with adaptive load continuation, and the sheet solve.

The load is the natural curvature, ramped from flat (``lambda`` from 0 to 1) as
Abaqus ramps a thermal load: the path is deterministic. Each load step starts
from a secant predictor and takes *full* Newton steps on the exact sparse
Hessian; a step that fails (no convergence in ``max_iter`` iterations, a blow-up,
NaN) is retried with half the increment, a step that converges quickly lets the
increment grow. At a limit point (snap-through) the increment collapses; the
solver then switches to an energy-decreasing damped Newton (Levenberg-Marquardt
shift) at the target load to pass it and records this in the load path.

At the end the smallest eigenvalues of the constrained Hessian are computed
(shift-invert Lanczos): a negative value means the ramped equilibrium is unstable;
with ``stabilise=True`` the solver then descends along the unstable mode to a
stable equilibrium and reports the branch as ``"ramp+descent"``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from .linalg import Factoriser
from .shell import ShellModel

Array = NDArray[np.float64]
_DEBUG = bool(__import__('os').environ.get('PARMSLAB_FEM_DEBUG'))


class FEMConvergenceError(RuntimeError):
    """The nonlinear solve failed; ``load_fraction`` is the last converged load (0..1).

    Examples
    --------
    >>> e = FEMConvergenceError("stalled", load_fraction=0.42)
    >>> e.load_fraction
    0.42
    """

    def __init__(self, message: str, load_fraction: float = 0.0) -> None:
        super().__init__(f"{message} (load fraction reached: {load_fraction:.4g})")
        self.load_fraction = float(load_fraction)


@dataclass
class SolverStats:
    """Counters of one nonlinear solve."""

    iterations: int = 0
    factorizations: int = 0
    load_steps: int = 0
    rejected_steps: int = 0
    load_path: list[float] = field(default_factory=list)
    events: list[str] = field(default_factory=list)


@dataclass
class NewtonOptions:
    """Tolerances and step control.

    Parameters
    ----------
    xtol : float
        Convergence when the largest Newton correction is below this, mm.
    max_iter : int
        Newton iterations per load step before the step is cut.
    first_step, max_step, min_step : float
        Load increments (fractions of the full load).
    """

    xtol: float = 1e-6
    rtol: float = 1e-7
    max_iter: int = 25
    chord_rate: float = 0.3
    xtol_path: float = 1e-4
    first_step: float = 0.06
    max_step: float = 0.5
    min_step: float = 1e-3
    blowup: float = 20.0
    allow_snap: bool = True


def _newton(model: ShellModel, x: Array, b0: Array, opts: NewtonOptions, fac: Factoriser,
            stats: SolverStats, xtol: float | None = None) -> tuple[bool, Array, int, float]:
    """Newton at fixed load with full steps. Returns (converged, x, iterations, energy).

    A factorisation is reused (chord steps: one gradient and one solve each) while
    the corrections shrink at least by ``opts.chord_rate`` per step; otherwise the
    Hessian is recomputed and refactorised (a full Newton step).
    """
    free = model.free
    xtol = opts.xtol if xtol is None else xtol
    x = x.copy()
    xf = x.reshape(-1)
    solve = None
    last = math.inf
    chords = 0
    for it in range(1, opts.max_iter + 1):
        if solve is None:
            e, g, K = model.gradient_hessian(x, b0)
            solve = fac.factor(K)
            stats.factorizations += 1
            chords = 0
        else:
            g = model.gradient(x, b0)
            chords += 1
        gf = g[free]
        if not np.all(np.isfinite(gf)):
            return False, x, it, math.inf
        dx = -solve(gf)
        step = float(np.max(np.abs(dx)))
        if not math.isfinite(step) or step > opts.blowup:
            return False, x, it, math.inf
        if chords and step > opts.chord_rate * last:
            # the stale factorisation is not good enough: refactorise here
            solve = None
            e, g, K = model.gradient_hessian(x, b0)
            solve = fac.factor(K)
            stats.factorizations += 1
            chords = 0
            dx = -solve(g[free])
            step = float(np.max(np.abs(dx)))
            if not math.isfinite(step) or step > opts.blowup:
                return False, x, it, math.inf
        xf[free] += dx
        stats.iterations += 1
        if _DEBUG:
            print(f"    it {it} chord {chords} step {step:.3e}")
        last = step
        if step < xtol:
            return True, x, it, model.energy(x, b0)
    return False, x, opts.max_iter, math.inf


def _damped_newton(model: ShellModel, x: Array, b0: Array, opts: NewtonOptions, fac: Factoriser,
                   stats: SolverStats, max_iter: int = 300) -> tuple[bool, Array]:
    """Energy-decreasing Newton with a Levenberg-Marquardt shift (passes limit points)."""
    free = model.free
    x = x.copy()
    e, g, K = model.gradient_hessian(x, b0)
    diag = np.abs(K.diagonal()).mean()
    mu = 1e-3 * diag
    I = sp.identity(K.shape[0], format="csr")
    for _ in range(max_iter):
        gf = g[free]
        solve = fac.factor((K + mu * I).tocsr())
        stats.factorizations += 1
        dx = -solve(gf)
        xt = x.copy()
        xt.reshape(-1)[free] += dx
        et = model.energy(xt, b0)
        stats.iterations += 1
        if math.isfinite(et) and et <= e + 1e-12 * abs(e):
            step = float(np.max(np.abs(dx)))
            x, e = xt, et
            e, g, K = model.gradient_hessian(x, b0)
            mu = max(mu / 4, 1e-12 * diag)
            if step < opts.xtol and mu < 1e-6 * diag:
                return True, x
            if mu < 1e-8 * diag:
                ok, xn, _, _ = _newton(model, x, b0, opts, fac, stats)
                if ok:
                    return True, xn
        else:
            mu *= 4
            if mu > 1e12 * diag:
                return False, x
    return False, x


def continuation(model: ShellModel, b0: Array, x0: Array | None = None,
                 opts: NewtonOptions | None = None, fac: Factoriser | None = None,
                 stats: SolverStats | None = None, callback=None) -> tuple[Array, float, SolverStats]:
    """Ramp the natural curvature ``lambda * b0`` from 0 to 1 starting at ``x0`` (flat by default).

    Returns (positions (n, 3) mm, energy N mm, stats). Raises FEMConvergenceError.
    """
    opts = opts or NewtonOptions()
    fac = fac or Factoriser()
    stats = stats or SolverStats()
    x = model.reference() if x0 is None else np.array(x0, dtype=float)
    lam, dlam = 0.0, opts.first_step
    x_prev, lam_prev = None, None
    energy = model.energy(x, 0 * b0)
    stats.load_path.append(0.0)
    while lam < 1.0 - 1e-12:
        lt = min(1.0, lam + dlam)
        if x_prev is not None:
            xp = x + (lt - lam) / (lam - lam_prev) * (x - x_prev)
        else:
            xp = x
        tol = opts.xtol if lt >= 1.0 else opts.xtol_path
        if _DEBUG:
            print(f"  load {lt:.4f}")
        ok, xn, its, e = _newton(model, xp, lt * b0, opts, fac, stats, tol)
        if ok:
            x_prev, lam_prev = x, lam
            x, lam, energy = xn, lt, e
            stats.load_steps += 1
            stats.load_path.append(lam)
            if callback is not None:
                callback(lam, x)
            if its <= 6:
                dlam = min(opts.max_step, dlam * 1.5)
            elif its >= 14:
                dlam *= 0.7
            continue
        stats.rejected_steps += 1
        dlam *= 0.5
        if dlam < opts.min_step:
            if not opts.allow_snap:
                raise FEMConvergenceError("Newton continuation stalled (load step below min_step)", lam)
            # limit point: damped, energy-decreasing Newton at the target load
            lt = min(1.0, lam + 4 * opts.min_step)
            ok, xn = _damped_newton(model, x, lt * b0, opts, fac, stats)
            if not ok:
                raise FEMConvergenceError("Newton continuation stalled and damped Newton failed", lam)
            stats.events.append(f"snap at load {lam:.4f}")
            x_prev, lam_prev = None, None
            x, lam = xn, lt
            energy = model.energy(x, lt * b0)
            stats.load_steps += 1
            stats.load_path.append(lam)
            dlam = 4 * opts.min_step
    return x, energy, stats


def smallest_eigenvalues(K: sp.spmatrix, k: int = 2) -> Array:
    """The k eigenvalues of the symmetric matrix K nearest to (just below) zero."""
    d = float(np.abs(K.diagonal()).mean())
    sigma = -1e-9 * d
    try:
        vals = spla.eigsh(K.tocsc(), k=k, sigma=sigma, which="LM", return_eigenvectors=False, tol=1e-8)
    except Exception:  # pragma: no cover
        vals = spla.eigsh(K.tocsc(), k=k, which="SA", return_eigenvectors=False)
    return np.sort(vals)


def lowest_mode(K: sp.spmatrix) -> tuple[float, Array]:
    d = float(np.abs(K.diagonal()).mean())
    vals, vecs = spla.eigsh(K.tocsc(), k=1, sigma=-1e-9 * d, which="LM", tol=1e-8)
    return float(vals[0]), vecs[:, 0]
