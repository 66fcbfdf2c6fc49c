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
from dataclasses import dataclass, field, replace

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


#: Named load-stepping schedules of the continuation: a dataset records the one that made it
#: (``DatasetSpec.load_steps``), since on a sample that passes a limit point the load levels a ramp
#: visits can decide the branch it ends on. The equilibria on a branch are the same to ``xtol``.
#:
#: * ``"v1"``: the first increment 0.06, grown by ``grow`` after a step of at most 6 Newton
#:   iterations, a factorisation reused while the corrections shrink by 0.3 per step (the default
#:   until 2026-12-24; it made ``data/dataset``);
#: * ``"v2"``: 0.03, at most 8, and 0.2 (the default on 2026-12-24): fewer failed first
#:   increments, fewer and longer load steps, and fewer chord steps that stall. Measured on 48
#:   random samples of the paper's sampler (``benchmarks/load_steps_study.py``,
#:   ``docs/benchmarks/fem_load_steps.md``);
#: * ``"v3"``: v2 with the limit point detected at an increment of 0.005 instead of 0.001 (the
#:   default since 2026-12-24, session 27): the increments that fail at a limit point are halved
#:   two or three times fewer before the damped Newton passes it. The same 48 samples: 12 % fewer
#:   factorisations (4911 against 5579), all of it on the samples that snap (10-31 % there); the
#:   same branch as v2 and the same branch labels on all 48. 0.008 saved 2 % more but called two
#:   samples' hard load steps snaps (a damped Newton where v2 needs none).
#:
#: Each schedule names its ``min_step`` too, so that a change of :class:`NewtonOptions`'s defaults
#: never moves a named schedule.
LOAD_STEPS: dict[str, dict[str, float]] = {
    "v1": {"first_step": 0.06, "grow_its": 6, "chord_rate": 0.3, "min_step": 1e-3},
    "v2": {"first_step": 0.03, "grow_its": 8, "chord_rate": 0.2, "min_step": 1e-3},
    "v3": {"first_step": 0.03, "grow_its": 8, "chord_rate": 0.2, "min_step": 5e-3},
}
DEFAULT_LOAD_STEPS = "v3"


def check_load_steps(name: str | None) -> str:
    """The schedule's name (None: :data:`DEFAULT_LOAD_STEPS`); a one-line error for another."""
    if name is None:
        return DEFAULT_LOAD_STEPS
    if not isinstance(name, str) or name not in LOAD_STEPS:
        raise ValueError(f"load_steps must be one of {', '.join(map(repr, LOAD_STEPS))}, got {name!r}")
    return name


def resolve_options(options: "NewtonOptions | None", load_steps: str | None) -> "NewtonOptions | None":
    """The solver options of ``solve_sheet(options=, load_steps=)``: ``options``, or the named
    schedule's; a one-line error when both are given or the name is unknown."""
    if load_steps is None:
        return options
    if options is not None:
        raise ValueError("give the load-stepping schedule either as load_steps or in options, not both")
    return NewtonOptions.schedule(load_steps)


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
        Load increments (fractions of the full load). An increment that has to be halved below
        ``min_step`` marks a limit point: the damped Newton passes it (with ``allow_snap``).
    grow_its, shrink_its : int
        After a converged load step of at most ``grow_its`` Newton iterations the increment
        grows by ``grow`` (up to ``max_step``); after one of at least ``shrink_its`` it shrinks
        by 0.7. The defaults are the schedule ``"v3"`` (:data:`LOAD_STEPS`,
        :meth:`schedule`).

    Examples
    --------
    >>> NewtonOptions.schedule("v1").first_step
    0.06
    >>> NewtonOptions.schedule("v1", xtol=1e-9).grow_its
    6
    """

    xtol: float = 1e-6
    rtol: float = 1e-7
    max_iter: int = 25
    chord_rate: float = 0.2
    xtol_path: float = 1e-4
    first_step: float = 0.03
    max_step: float = 0.5
    min_step: float = 5e-3
    blowup: float = 20.0
    allow_snap: bool = True
    predictor: str = "tangent"
    trust: float = 2.0
    #: energy backtracking on full Newton steps (PD Hessians only). Off by default: it
    #: changes the branch a ramp reaches on some samples (measured: 1 of 4 random patterns),
    #: and the shipped dataset is defined by the full-step path.
    line_search: bool = False
    grow: float = 1.5
    grow_its: int = 8
    shrink_its: int = 14
    #: mixed integration point Newton (Magisano, Leonetti and Garcea, IJNME 2017): the stresses
    #: of the Hessian's geometric part are carried as their own variables, updated from the
    #: strains linearised along each step (and along the load step's predictor), instead of
    #: being recomputed from the displacements, whose large rotations put spurious membrane
    #: stresses into the tangent. It converges to the same equilibria (the residual is the
    #: exact gradient). 0: off (the default, which made data/dataset); 1: the membrane
    #: stresses; 2: also the bending moments. Needs the compiled element loop (ignored without).
    #: Measured 2026-12-24 (``benchmarks/mixed_study.py``, ``docs/benchmarks/fem_mixed.md``; the 12
    #: benchmark samples and 6 dataset samples): ``mixed=1`` takes 18 % fewer factorisations on
    #: the benchmark samples (1187-1195 against 1452 in two runs), 10-45 % fewer on most of those
    #: that stay on the default's path, and reaches the same equilibria there (max 4e-7 mm on
    #: the grid); but on 2 of
    #: the 18 its different load steps end on another branch through a snap (3.3 and 8.6 mm away,
    #: 3x the time). So it is not the default: the ramp's branch is part of what the dataset is.
    mixed: int = 0

    @classmethod
    def schedule(cls, name: str | None = None, **kw) -> "NewtonOptions":
        """The options of the load-stepping schedule ``name`` (:data:`LOAD_STEPS`; None: the
        default), with ``kw`` overriding any field."""
        return cls(**{**LOAD_STEPS[check_load_steps(name)], **kw})

    def __post_init__(self) -> None:
        for k in ("grow_its", "shrink_its", "max_iter"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{k} must be an integer >= 1, got {v!r}")
        if isinstance(self.mixed, bool) or self.mixed not in (0, 1, 2):
            raise ValueError(f"mixed must be 0 (full Newton), 1 (mixed membrane stresses) or 2 (and bending "
                             f"moments), got {self.mixed!r}")


def _newton(model: ShellModel, x: Array, b0: Array, opts: NewtonOptions, fac: Factoriser,
            stats: SolverStats, xtol: float | None = None, return_solve: bool = False,
            x_from: Array | None = None):
    """Newton at fixed load with full steps. Returns (converged, x, iterations, energy)
    (and the last factorised Hessian's solve function with ``return_solve``).

    A factorisation is reused (chord steps: one gradient and one solve each) while
    the corrections shrink at least by ``opts.chord_rate`` per step; otherwise the
    Hessian is recomputed and refactorised (a full Newton step).

    With ``opts.mixed`` (and a model whose Hessian takes them) the geometric part of each
    Hessian uses the stresses of the strains linearised along the steps taken (mixed
    integration points): at the start those of ``x_from`` linearised to ``x`` (a load step's
    predictor from the last equilibrium ``x_from``), then after each step ``dx`` those of the
    present point linearised along it.
    """
    free = model.free
    xtol = opts.xtol if xtol is None else xtol
    x = x.copy()
    xf = x.reshape(-1)
    solve = None
    last = math.inf
    chords = 0
    mixed = int(opts.mixed) if getattr(model, "mixed_hessian", False) else 0
    lin = None                        # (point, step): the next Hessian's stresses are linearised there
    if mixed:
        base = x.copy() if x_from is None else np.asarray(x_from, dtype=float)
        lin = (base, x - base)

    def hessian():
        if mixed:
            geo = model.linear_strains(lin[0], lin[1], b0)
            return model.gradient_hessian(x, b0, geo=geo, geo_mode=mixed)
        return model.gradient_hessian(x, b0)
    for it in range(1, opts.max_iter + 1):
        if solve is None:
            e, g, K = hessian()
            solve = fac.factor(K)
            stats.factorizations += 1
            chords = 0
        else:
            g = model.gradient(x, b0)
            chords += 1
        gf = g[free]
        if not np.all(np.isfinite(gf)):
            return (False, x, it, math.inf, None) if return_solve else (False, x, it, math.inf)
        dx = -solve(gf)
        step = float(np.max(np.abs(dx)))
        if not math.isfinite(step) or step > opts.blowup:
            return (False, x, it, math.inf, None) if return_solve else (False, x, it, math.inf)
        if chords and step > opts.chord_rate * last:
            # the stale factorisation is not good enough: refactorise here
            solve = None
            e, g, K = hessian()
            solve = fac.factor(K)
            stats.factorizations += 1
            chords = 0
            dx = -solve(g[free])
            step = float(np.max(np.abs(dx)))
            if not math.isfinite(step) or step > opts.blowup:
                return (False, x, it, math.inf, None) if return_solve else (False, x, it, math.inf)
        if opts.line_search and chords == 0 and fac.last_positive_definite and step > 10 * xtol:
            # backtracking (Armijo) on the energy along a descent direction
            slope = float(dx @ g[free])
            t = 1.0
            for _ls in range(6):
                xt = x.copy()
                xt.reshape(-1)[free] += t * dx
                et = model.energy(xt, b0)
                if math.isfinite(et) and et <= e + 1e-4 * t * slope:
                    break
                t *= 0.5
            if t < 1.0:
                dx = t * dx
                step *= t
                solve = None          # refactorise at the new point
        if mixed:                     # the stresses of the next Hessian: the strains along this step
            d3 = np.zeros(xf.shape)
            d3[free] = dx
            lin = (x.copy(), d3.reshape(x.shape))
        xf[free] += dx
        stats.iterations += 1
        if _DEBUG:
            print(f"    it {it} chord {chords} step {step:.3e}")
        last = step
        if step < xtol:
            out = (True, x, it, model.energy(x, b0))
            return out + (solve,) if return_solve else out
    out = (False, x, opts.max_iter, math.inf)
    return out + (None,) if return_solve else out


def _damped_newton(model: ShellModel, x: Array, b0: Array, opts: NewtonOptions, fac: Factoriser,
                   stats: SolverStats, max_iter: int = 300) -> tuple[bool, Array]:
    """Energy-decreasing Newton: passes limit points (snap-through) to a stable equilibrium.

    When the factoriser reports definiteness (PARDISO inertia, CHOLMOD success) this is an
    inertia-controlled modified Newton: the Hessian is shifted by the smallest ``mu`` that
    makes it positive definite, and the step is accepted by a backtracking (Armijo) line
    search on the energy, capped at ``opts.trust`` mm. Otherwise (SuperLU only) it is a
    Levenberg-Marquardt iteration on the energy.
    """
    if not fac.tests_definiteness:
        return _lm_newton(model, x, b0, opts, fac, stats, max_iter)
    free = model.free
    x = x.copy()
    e, g, K = model.gradient_hessian(x, b0)
    diag = float(np.abs(K.diagonal()).mean())
    if not (math.isfinite(diag) and diag > 0 and math.isfinite(e)):
        return False, x               # a non-finite state: no shift can make it definite
    I = sp.identity(K.shape[0], format="csr")
    mu = 0.0
    for _ in range(max_iter):
        gf = g[free]
        # smallest shift (from mu) that makes the Hessian positive definite
        while True:
            solve = fac.factor(K if mu == 0.0 else (K + mu * I).tocsr(), definite_only=True)
            stats.factorizations += 1
            if fac.last_positive_definite:
                break
            mu = max(8.0 * mu, 1e-8 * diag)
            if mu > 1e6 * diag:
                return False, x
        dx = -solve(gf)
        slope = float(dx @ gf)
        step = float(np.max(np.abs(dx)))
        stats.iterations += 1
        if mu == 0.0 and step < opts.xtol:
            x.reshape(-1)[free] += dx
            return True, x
        t = min(1.0, opts.trust / step) if step > 0 else 1.0
        best = None
        for _ls in range(12):
            xt = x.copy()
            xt.reshape(-1)[free] += t * dx
            et = model.energy(xt, b0)
            if math.isfinite(et) and et <= e + 1e-4 * t * slope:
                best = (et, xt, t)
                break
            t *= 0.5
        if mu > 0.0:
            # indefinite Hessian: also try the direction of negative curvature (the snap
            # direction), the lowest eigenvector by inverse iteration on the shifted factor
            v = np.random.default_rng(0).standard_normal(len(gf))
            for _ in range(8):
                v = solve(v)
                v /= np.linalg.norm(v)
            sgn = -1.0 if float(v @ gf) > 0 else 1.0
            d = sgn * v * (opts.trust / float(np.max(np.abs(v))))
            tn = 1.0
            for _ls in range(8):
                xt = x.copy()
                xt.reshape(-1)[free] += tn * d + (best[2] * dx if best is not None else 0.0)
                et = model.energy(xt, b0)
                if math.isfinite(et) and et < (best[0] if best is not None else e):
                    best = (et, xt, 1.0 if best is None else best[2])
                    break
                tn *= 0.5
        if best is None:
            mu = max(8.0 * mu, 1e-6 * diag)
            continue
        et, x, t = best
        if _DEBUG:
            print(f"    damped mu/diag {mu / diag:.1e} t {t:.3g} step {step:.3e} e {et:.6g}")
        e, g, K = model.gradient_hessian(x, b0)
        was_pd = mu == 0.0
        mu = 0.0 if mu < 1e-6 * diag else mu / 16.0
        if was_pd and t == 1.0 and step < 1e-3:
            # close to a stable minimum: finish with plain Newton (quadratic convergence)
            ok, xn, _, _ = _newton(model, x, b0, replace(opts, max_iter=8), fac, stats)
            if ok:
                return True, xn
    return False, x


def _lm_newton(model: ShellModel, x: Array, b0: Array, opts: NewtonOptions, fac: Factoriser,
               stats: SolverStats, max_iter: int = 300) -> tuple[bool, Array]:
    """Energy-decreasing Newton with a Levenberg-Marquardt shift (no inertia information)."""
    free = model.free
    x = x.copy()
    e, g, K = model.gradient_hessian(x, b0)
    diag = np.abs(K.diagonal()).mean()
    if not (math.isfinite(diag) and diag > 0 and math.isfinite(e)):
        return False, x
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
                 stats: SolverStats | None = None, callback=None,
                 b_start: Array | None = None) -> tuple[Array, float, SolverStats]:
    """Ramp the natural curvature ``b_start + lambda * (b0 - b_start)`` from lambda = 0 to 1
    starting at ``x0`` (flat and ``b_start = 0`` by default; ``x0`` must then be an
    equilibrium of ``b_start``, e.g. the previous frame's shape under its own load).

    Returns (positions (n, 3) mm, energy N mm, stats). Raises FEMConvergenceError.
    """
    opts = opts or NewtonOptions()
    fac = fac or Factoriser()
    stats = stats or SolverStats()
    bs = np.zeros_like(b0) if b_start is None else np.asarray(b_start, dtype=float)
    db = b0 - bs

    def load(lam: float) -> Array:          # the natural curvature at load fraction lam
        return bs + lam * db
    x = model.reference() if x0 is None else np.array(x0, dtype=float)
    lam, dlam = 0.0, opts.first_step
    x_prev, lam_prev = None, None
    tangent = None            # dx/dlambda at (x, lam) on the free DOFs
    last_solve = None
    energy = model.energy(x, bs)
    stats.load_path.append(0.0)
    free = model.free
    if opts.predictor == "tangent":
        _, _, K0 = model.gradient_hessian(x, bs)
        stats.factorizations += 1
        dg = (model.gradient(x, b0) - model.gradient(x, bs))[free]
        tangent = -fac.factor(K0)(dg)
    while lam < 1.0 - 1e-12:
        lt = min(1.0, lam + dlam)
        if opts.predictor == "tangent" and tangent is not None:
            xp = x.copy()
            xp.reshape(-1)[free] += (lt - lam) * tangent
        elif x_prev is not None:
            xp = x + (lt - lam) / (lam - lam_prev) * (x - x_prev)
        else:
            xp = x
        tol = opts.xtol if lt >= 1.0 else opts.xtol_path
        if _DEBUG:
            print(f"  load {lt:.4f}")
        ok, xn, its, e, last_solve = _newton(model, xp, load(lt), opts, fac, stats, tol, return_solve=True,
                                             x_from=x)
        if ok:
            x_prev, lam_prev = x, lam
            x, lam, energy = xn, lt, e
            if opts.predictor == "tangent" and lam < 1.0 and last_solve is not None:
                # d(grad)/d(lambda) = grad(x, b0) - grad(x, b_start): the gradient is affine in the load
                dg = (model.gradient(x, b0) - model.gradient(x, bs))[free]
                tangent = -last_solve(dg)
            stats.load_steps += 1
            stats.load_path.append(lam)
            if callback is not None:
                callback(lam, x)
            if its <= opts.grow_its:
                dlam = min(opts.max_step, dlam * opts.grow)
            elif its >= opts.shrink_its:
                dlam *= 0.7
            continue
        stats.rejected_steps += 1
        dlam *= 0.5
        if dlam < opts.min_step:
            if not opts.allow_snap:
                raise FEMConvergenceError("Newton continuation stalled (load step below min_step)", lam)
            # limit point: damped, energy-decreasing Newton at the target load
            lt = min(1.0, lam + 4 * opts.min_step)
            ok, xn = _damped_newton(model, x, load(lt), opts, fac, stats)
            if not ok:
                raise FEMConvergenceError("Newton continuation stalled and damped Newton failed", lam)
            stats.events.append(f"snap at load {lam:.4f}")
            x_prev, lam_prev = None, None
            tangent = None
            x, lam = xn, lt
            energy = model.energy(x, load(lt))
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


def lowest_mode(K: sp.spmatrix, fac: Factoriser | None = None) -> tuple[float, Array]:
    """Smallest eigenvalue (N/mm) and its mode of the symmetric matrix K (shift-invert Lanczos).

    With a factoriser (PARDISO or CHOLMOD) the shifted matrix is factorised by it, which
    is several times faster than SciPy's default SuperLU inside ``eigsh``.
    """
    d = float(np.abs(K.diagonal()).mean())
    sigma = -1e-9 * d
    if fac is not None and fac.backend != "superlu":
        n = K.shape[0]
        Ks = (K - sigma * sp.identity(n, format="csr")).tocsr()
        solve = fac.factor(Ks)
        op = spla.LinearOperator((n, n), matvec=lambda v: solve(np.asarray(v).ravel()), dtype=float)
        vals, vecs = spla.eigsh(K, k=1, sigma=sigma, which="LM", OPinv=op, tol=1e-8)
    else:
        vals, vecs = spla.eigsh(K.tocsc(), k=1, sigma=sigma, which="LM", tol=1e-8)
    return float(vals[0]), vecs[:, 0]
