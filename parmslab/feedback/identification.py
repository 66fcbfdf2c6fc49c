"""What the loop learns of the device: the per-pixel response (:class:`UnitEstimate`) from
model-equivalent voltages (:func:`equivalent_voltages`), and what the device can achieve
at all (:class:`DeviceResponse`, :func:`achievable`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .drive import device_offset, level_window
from .steps import model_jacobian
from .surrogates import Array, Voltages, _predict, forward_geometry, plate_influence


@dataclass
class UnitEstimate:
    """Per-pixel response of the device identified from its measurements.

    The state of a pixel is expressed as its **model-equivalent voltage** ``u``: the
    voltages for which the forward model predicts the measured surface
    (:func:`equivalent_voltages`). One application of the commanded voltages ``V``
    moves it as a first-order system

        u_next = memory * u + gain * V + bias          (per pixel; ``memory`` shared)

    which covers a static unit with its own per-pixel gain and pre-curvature
    (``memory = 0``: ``u = gain V + bias``) as well as pixels that charge only part of
    the way in one frame and hold their charge (``memory = 1 - alpha``, the charged
    fraction ``alpha``). The parameters are fitted by ridge-regularised least
    squares to every transition ``(u, V, u_next)`` seen so far (older ones weighted
    by ``forget`` per application), with priors: ``gain`` close to ``1 - memory``
    (a unit's gain near 1; sd ``prior_gain_sd``), ``bias`` near 0 (sd ``prior_bias_sd`` V)
    and ``memory`` weakly near ``prior_memory``. The common shortfall of the first
    application is so attributed to the charging (memory), the per-pixel spread to
    the gain; from the second application on the data separate them.

    Attributes
    ----------
    memory : float
        Fraction of the state kept through one application, inside ``memory_bounds``.
    memory_bounds : (float, float)
        Plausible range of the memory, default 0-0.6. The source: the paper's progressive
        scan dwells 3 s per row, in which a pixel's charging current falls by 85.3 %
        (:func:`parmslab.actuator.current_decay_time`, default ``fraction=0.853``; the
        device's electrical stages, :class:`parmslab.device.stages.IdealPixels` and
        :class:`~parmslab.device.stages.CrossbarPixels`, use the same
        :class:`~parmslab.actuator.ActuatorParams`; :mod:`parmslab.circuit`: "3 s reach
        85 % of the level"), so one frame keeps about 15 % of the previous state; 0.6 is
        generous (a frame that charged only 40 %). Without it the fit put all the change
        into the memory on the FEM device with the plate model and a dead band (0.95, the
        former clip, and the gains then at their bounds x 0.05): the model error, not a
        lag. The fit is a profile over the memory in this range (a bounded least squares
        for gain and bias at each memory) whenever the free fit leaves a bound.
    gain : ndarray
        (rows, cols) response to the commanded voltage, dimensionless, inside
        ``gain_bounds`` x ``(1 - memory)``.
    gain_bounds : (float, float)
        Plausible range of a pixel's static gain (``gain / (1 - memory)``), default
        0.7-1.3: the range the virtual device's unit draws its per-pixel gain from
        (:meth:`parmslab.device.Unit.from_seed`: 1 + 8 % sd, clipped to [0.7, 1.3]).
        Without it the gains absorb the controller model's own error (on the FEM
        device with the plate model and a dead band they went to 0.05-2.6). The fit
        is then a bounded least squares for gain and bias at the fitted memory.
    bias : ndarray
        (rows, cols) constant term, V.
    transitions : list of (u, V, u_next, mask)
        The data, each (rows, cols) V (``mask``: the pixels used).

    Examples
    --------
    >>> import numpy as np
    >>> est = UnitEstimate.prior((2, 2))
    >>> rng = np.random.default_rng(0)
    >>> u = np.zeros((2, 2))
    >>> for _ in range(8):                                # a static unit: u_next = 0.8 V + 0.05
    ...     V = rng.uniform(-0.5, 0.5, (2, 2)); un = 0.8 * V + 0.05
    ...     est = est.update(u, V, un); u = un
    >>> bool(np.allclose(est.predict(u, V), 0.8 * V + 0.05, atol=0.02))
    True
    """

    memory: float
    gain: Array
    bias: Array
    transitions: list = field(default_factory=list)
    prior_memory: float = 0.3
    prior_memory_sd: float = 0.5
    prior_gain_sd: float = 0.1
    prior_bias_sd: float = 0.05
    noise_sd: float = 0.02
    forget: float = 0.7
    gain_bounds: tuple = (0.7, 1.3)
    memory_bounds: tuple = (0.0, 0.6)

    @classmethod
    def prior(cls, shape: tuple[int, int], **kw: Any) -> "UnitEstimate":
        """The estimate before any measurement: a static ideal unit."""
        return cls(0.0, np.ones(shape), np.zeros(shape), [], **kw)

    def predict(self, u: ArrayLike, V: ArrayLike) -> Array:
        """State after applying ``V`` from state ``u``, V."""
        return self.memory * np.asarray(u, float) + self.gain * np.asarray(V, float) + self.bias

    def hold(self, u: ArrayLike) -> Array:
        """The commanded voltages that keep state ``u``, V."""
        return ((1.0 - self.memory) * np.asarray(u, float) - self.bias) / self.gain

    def update(self, u: ArrayLike, V: ArrayLike, u_next: ArrayLike, mask: ArrayLike | None = None) -> "UnitEstimate":
        """A new estimate with the transition ``(u, V, u_next)`` added and the fit redone.

        ``mask`` (rows, cols) bool: the pixels whose transition is data (False: left
        out, e.g. pixels that were not driven and held).
        """
        from dataclasses import replace
        m = np.ones(np.shape(V), bool) if mask is None else np.asarray(mask, bool)
        tr = list(self.transitions) + [(np.array(u, float), np.array(V, float), np.array(u_next, float), m)]
        est = replace(self, transitions=tr)
        est._fit()
        return est

    def _fit(self) -> None:
        shape = self.gain.shape
        k = int(np.prod(shape))
        # unknowns theta = [memory, gain_1..k, bias_1..k]
        rows, rhs, wts = [], [], []
        n_tr = len(self.transitions)
        for j, (u, V, un, m) in enumerate(self.transitions):
            w = self.forget ** (n_tr - 1 - j) / self.noise_sd ** 2 * m.ravel()
            A = np.zeros((k, 1 + 2 * k))
            A[:, 0] = u.ravel()
            A[np.arange(k), 1 + np.arange(k)] = V.ravel()
            A[np.arange(k), 1 + k + np.arange(k)] = 1.0
            rows.append(A)
            rhs.append(un.ravel())
            wts.append(np.broadcast_to(w, (k,)).astype(float))
        # priors: gain_i + memory = 1, bias_i = 0, memory = prior
        Pg = np.zeros((k, 1 + 2 * k))
        Pg[:, 0] = 1.0
        Pg[np.arange(k), 1 + np.arange(k)] = 1.0
        Pb = np.zeros((k, 1 + 2 * k))
        Pb[np.arange(k), 1 + k + np.arange(k)] = 1.0
        Pm = np.zeros((1, 1 + 2 * k))
        Pm[0, 0] = 1.0
        rows += [Pg, Pb, Pm]
        rhs += [np.ones(k), np.zeros(k), np.array([self.prior_memory])]
        wts += [np.full(k, 1 / self.prior_gain_sd ** 2), np.full(k, 1 / self.prior_bias_sd ** 2),
                np.array([1 / self.prior_memory_sd ** 2])]
        A = np.vstack(rows)
        b = np.concatenate(rhs)
        sw = np.sqrt(np.concatenate(wts))
        Aw, bw = A * sw[:, None], b * sw
        theta = np.linalg.lstsq(Aw, bw, rcond=None)[0]
        m_lo, m_hi = (float(x) for x in self.memory_bounds)
        if not 0.0 <= m_lo <= m_hi < 1.0:
            raise ValueError(f"memory_bounds must satisfy 0 <= lo <= hi < 1, got {self.memory_bounds!r}")
        mem = float(theta[0])
        lo_g, hi_g = (float(x) * (1.0 - mem) for x in self.gain_bounds)
        g = theta[1:1 + k]
        if not m_lo <= mem <= m_hi or np.any(g < lo_g) or np.any(g > hi_g):
            # a bound is active: profile the memory over its range, each a bounded least
            # squares for gain and bias (their bounds scale with 1 - memory); keep the best
            from scipy.optimize import lsq_linear
            grid = np.unique(np.r_[np.linspace(m_lo, m_hi, 13), np.clip(mem, m_lo, m_hi)])
            best = None
            for m_try in grid:
                lo_m, hi_m = (float(x) * (1.0 - m_try) for x in self.gain_bounds)
                res = lsq_linear(Aw[:, 1:], bw - Aw[:, 0] * m_try,
                                 bounds=(np.r_[np.full(k, lo_m), np.full(k, -np.inf)],
                                         np.r_[np.full(k, hi_m), np.full(k, np.inf)]), method="bvls")
                cost = float(np.sum((Aw[:, 1:] @ res.x + Aw[:, 0] * m_try - bw) ** 2))
                if best is None or cost < best[0]:
                    best = (cost, float(m_try), res.x)
            _, mem, xb = best
            theta = np.r_[mem, xb]
            lo_g, hi_g = (float(x) * (1.0 - mem) for x in self.gain_bounds)
        self.memory = mem
        self.gain = np.clip(theta[1:1 + k], lo_g, hi_g).reshape(shape)
        self.bias = theta[1 + k:].reshape(shape)


def equivalent_voltages(model: Any, z: ArrayLike, u0: ArrayLike | None = None, *, iterations: int = 5,
                        damping: float = 1e-5) -> Array:
    """The model-equivalent voltages of a measured surface: ``argmin_u ||f(u) - z||^2``.

    Gauss-Newton through the forward model ``f`` (Levenberg damping ``damping`` x
    sigma_max, no neighbour limit, ``u`` inside the model's window ``vmin..vmax``),
    from ``u0`` (default 0). NaN heights (no data) are ignored. Returns (rows, cols) V.
    """
    z = np.asarray(z, dtype=float)
    g = forward_geometry(model)
    bounds = (float(getattr(model, "vmin", -1.0)), float(getattr(model, "vmax", 1.0)))
    u = np.zeros(g.shape) if u0 is None else np.clip(np.asarray(u0, dtype=float), *bounds)
    ok = np.isfinite(z).ravel()
    if not ok.any():
        raise ValueError("no grid point with data to estimate the pixel state from")
    zf = np.where(ok, z.ravel(), 0.0)
    for _ in range(int(iterations)):
        f = _predict(model, u[None])[0].ravel()
        J = model_jacobian(model, u)[ok]
        r = (zf - f)[ok]
        H = J.T @ J
        lam = damping * float(np.linalg.eigvalsh(H)[-1]) + 1e-12
        du = np.linalg.solve(H + lam * np.eye(H.shape[0]), J.T @ r)
        u = np.clip(u + du.reshape(u.shape), *bounds)
        if np.abs(du).max() < 1e-4:
            break
    return u


class DeviceResponse:
    """The virtual device's own steady response as a forward model: ``V -> shape(unit.effective(V))``.

    What the device would show if every pixel reached its commanded voltage (no
    charging lag, no crosstalk): the unit's gain and pre-curvature through its shape
    stage, sampled on ``sampling_grid(n)``. Used for the **achievable floor** of a
    target (:func:`achievable`). A linear shape stage (:class:`~parmslab.device.PlateShape`)
    is tabulated exactly (one solve per pixel); the FEM (:class:`~parmslab.device.FEMShape`)
    is solved per prediction (ramped from flat) and differentiated exactly by
    :func:`parmslab.fem.sheet_sensitivity`; any other stage is called per prediction and
    differentiated by central differences.
    """

    kind = "forward"
    field = "z"

    def __init__(self, device: Any, n: int = 20) -> None:
        from ..device.stages import FEMShape, PlateShape
        self.device = device
        self.geometry = device.geometry
        self.n = int(n)
        self.vmin, self.vmax = -1.0, 1.0
        self.unit = device.unit
        self._X, self._Y = self.geometry.sampling_grid(self.n)
        shape = device.shape_model
        self._linear = isinstance(shape, PlateShape)
        self._fem = isinstance(shape, FEMShape)
        self._sols: dict[bytes, Any] = {}
        if self._linear:
            G = plate_influence(shape, self.geometry, self._X, self._Y)
            self._G = G
            self._z0 = G @ self.unit.offset.ravel()
            self._Gu = G * self.unit.gain.ravel()[None, :]

    def predict(self, V: ArrayLike) -> Array:
        a = np.asarray(V, dtype=float)
        single = a.ndim == 2
        b = a.reshape(1, -1) if single else a.reshape(a.shape[0], -1)
        if self._linear:
            z = (b @ self._Gu.T + self._z0).reshape(-1, self.n, self.n)
        elif self._fem:
            z = np.stack([self._solution(v)[0].grid(self.n)[..., 2] for v in b])
        else:
            sm = self.device.shape_model
            z = np.stack([sm(self.unit.effective(v.reshape(self.geometry.shape)), self.geometry, None)
                          .z(self._X, self._Y) for v in b])
        return z[0] if single else z

    def _solution(self, v: Array):
        """The FEM equilibrium (ramped from flat) for flat pixel voltages ``v`` and its window scale."""
        from ..laminate import DEFAULT_BETA
        key = np.round(v, 12).tobytes()
        if key not in self._sols:
            sm = self.device.shape_model
            Ve = self.unit.effective(v.reshape(self.geometry.shape))
            kw = {k: x for k, x in sm.kwargs.items() if k != "beta"}
            Vs, beta = sm.equivalent(Ve, sm.kwargs.get("beta", DEFAULT_BETA))
            sol = sm._solve(Vs, geometry=self.geometry, beta=beta, **kw)
            if len(self._sols) > 16:
                self._sols.pop(next(iter(self._sols)))
            self._sols[key] = (sol, beta / sm.kwargs.get("beta", DEFAULT_BETA))
        return self._sols[key]

    def jacobian(self, V: ArrayLike | None = None) -> Array:
        if self._linear:
            return self._Gu.copy()
        V = np.asarray(V, dtype=float)
        if self._fem:
            # exact: the implicit-function sensitivity of the equilibrium (one factorisation),
            # chained through the unit (d Veff / d V = gain) and the window scaling
            from ..fem import sheet_sensitivity
            sol, s = self._solution(V.reshape(-1))
            kw = {k: v for k, v in self.device.shape_model.kwargs.items()
                  if k in ("h", "laminate", "blockers", "gap_elements")}
            return sheet_sensitivity(sol, self.n, **kw) / s * self.unit.gain.ravel()[None, :]

        class _P:   # central differences through predict
            pass
        p = _P()
        p.predict, p.vmin, p.vmax = self.predict, self.vmin, self.vmax
        return model_jacobian(p, V, step=1e-2)


@dataclass
class Achievable:
    """The best a device can do for a target: voltages, surface and its RMSE (the floor), mm.

    ``start`` names the start the best voltages came from; ``tried`` maps every start to
    the RMSE it reached (after refinement for the refined ones), mm.
    """

    V: Voltages
    surface: Array
    rmse: float
    start: str = "zeros"
    tried: dict = field(default_factory=dict)


def _achievable_starts(t: Array, device: Any, nn: int, starts: Any) -> dict:
    """Named starting voltages for :func:`achievable`: zeros, the caller's, the plate's and the MLP's inverse."""
    out: dict[str, Any] = {"zeros": np.zeros(device.geometry.shape)}
    if starts is not None:
        items = starts.items() if isinstance(starts, dict) else enumerate(
            [starts] if np.ndim(starts) == 2 else starts)
        for key, v in items:
            out[str(key) if isinstance(starts, dict) else f"start {key}"] = device.geometry.check_voltages(
                v, -1.0, 1.0, name="starts")
    try:   # the linear plate's inverse (a convex QP: cheap)
        from .loop import open_loop
        from .surrogates import PlateSurrogate
        out["plate"] = open_loop(t, PlateSurrogate(device.geometry, nn))
    except Exception:   # pragma: no cover - a geometry the plate cannot take
        pass
    try:   # the shipped inverse MLP (the paper's geometry and grid only)
        from ..control import default_models
        inv = default_models()[1]
        if inv is not None and getattr(inv, "n", None) == nn and \
                tuple(getattr(inv.geometry, "shape", ())) == tuple(device.geometry.shape):
            out["mlp"] = np.asarray(inv.predict(t), dtype=float).reshape(device.geometry.shape)
    except Exception:   # no shipped model
        pass
    return out


def achievable(target: ArrayLike, device: Any, *, n: int | None = None, vmin: float = -1.0, vmax: float = 1.0,
               neighbour_limit: float | None = 1.0, margin: float = 1e-3, iterations: int = 10,
               dwell: float = 3.0, window: str = "actuator", starts: Any = None,
               refine: int = 2) -> Achievable:
    """The achievable floor of a target on a virtual device: the best RMSE any admissible voltages reach.

    Constrained Levenberg-Marquardt (:func:`open_loop`, ``iterations`` model evaluations
    per start) on the device's own response (:class:`DeviceResponse`: its unit and
    shape stage, every pixel at the given voltage) under the neighbour limit, with the
    pixel voltages in ``window="actuator"``: ``[vmin, vmax]`` (the actuator's +-1 V by
    default: what any addressing could give the pixels, so the floor is a lower bound
    for every device whose pixels stay in that window), or ``window="levels"``: the
    levels the closed loop may command (shrunk by the device's level offset, see
    :func:`level_window`).

    **Multi-start**: on the FEM the problem is not convex and one start finds a local
    optimum (the wave's floor from zeros, 1.75 mm, was above what the loop's open loop
    reached). The starts are zeros, ``starts`` (one (rows, cols) array, a list, or a
    dict name -> voltages: e.g. the open-loop voltages or the loop's best ones), the
    linear plate's inverse and the shipped inverse MLP's answer (when there is one for
    this grid). Every start is evaluated once (projected onto the constraints); the
    ``refine`` best, and zeros, are refined; the best of all is returned (:attr:`Achievable.start`
    says which). For a linear shape stage the problem is a convex QP and every start
    gives the same optimum. Targets no voltage can make (letters, steps) have a floor
    > 0; it is what a fair comparison subtracts (:attr:`ClosedLoopResult.excess`).

    On the FEM the result is a local optimum, so an **upper bound** of the true floor that
    better starts can lower: in session 14 (docs/benchmarks/closed_loop_fem.md) the saddle's
    floor fell from 2.281 to 1.629 mm when a defect-correction run's best voltages joined the
    starts, the dome's from 1.478 to 1.266 mm and the letter U's from 1.902 to 1.742 mm, and the
    wave's from 0.879 to 0.788 mm in a search restricted to the dead-band device's +-0.6 V level
    window (a subset of +-1 V on the same unit response).
    """
    from ..control import project_voltages
    from .loop import open_loop
    t = np.asarray(target, dtype=float)
    nn = int(n if n is not None else t.shape[0])
    if isinstance(refine, bool) or not isinstance(refine, (int, np.integer)) or refine < 1:
        raise ValueError(f"refine must be an int >= 1 (starts refined), got {refine!r}")
    resp = DeviceResponse(device, nn)
    if window == "levels":
        vmin, vmax = level_window(device, device_offset(device, dwell), vmin, vmax)
    elif window != "actuator":
        raise ValueError(f"window must be 'actuator' or 'levels', got {window!r}")

    def rmse(V):
        z = resp.predict(V)
        return float(np.sqrt(np.mean((z - t) ** 2))), z

    cands = {}
    for name, v in _achievable_starts(t, device, nn, starts).items():
        V = project_voltages(v, vmin=vmin, vmax=vmax, neighbour_limit=neighbour_limit, margin=margin)
        cands[name] = (V,) + rmse(V)
    tried = {name: c[1] for name, c in cands.items()}
    best_name = min(cands, key=lambda k: cands[k][1])
    best = cands[best_name]
    # zeros is always refined (the former single start: the multi-start floor is never above it;
    # on the FEM dome it reached 1.478 mm from a 4.07 mm start, the best screened start 1.503)
    order = sorted(cands, key=lambda k: cands[k][1])[:int(refine)]
    for name in order + [k for k in ("zeros",) if k not in order]:
        V = open_loop(t, resp, vmin=vmin, vmax=vmax, neighbour_limit=neighbour_limit, margin=margin,
                      iterations=iterations, start=cands[name][0])
        r, z = rmse(V)
        tried[name] = r
        if r < best[1]:
            best, best_name = (V, r, z), name
    return Achievable(best[0], best[2], best[1], best_name, tried)
