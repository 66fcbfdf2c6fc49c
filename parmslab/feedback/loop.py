"""Open loop (:func:`open_loop`, what the paper does) and the closed loop (:func:`closed_loop`);
the scheme is described in :mod:`parmslab.feedback`."""

from __future__ import annotations

import math
import time
from typing import Any, Callable, Optional, Union

import numpy as np
from numpy.typing import ArrayLike

from ..control import ConstraintReport, check_constraints, project_voltages
from .drive import device_offset, level_window, measure_camera
from .identification import UnitEstimate, achievable, equivalent_voltages
from .result import ClosedLoopResult
from .steps import _clip_model, _moves, _ratchet_step, dls_step, model_jacobian
from .surrogates import Array, Voltages, _predict
from .threads import _one_blas_thread


@_one_blas_thread
def open_loop(target: ArrayLike, forward_model: Any, method: str = "optimise", *, vmin: float = -1.0,
              vmax: float = 1.0, neighbour_limit: float | None = 1.0, margin: float = 1e-3,
              weights: ArrayLike | None = None, iterations: int = 10,
              start: ArrayLike | None = None) -> Voltages:
    """Open-loop voltages for a target through the forward model (what the paper does).

    A :class:`~parmslab.models.ForwardMLP` goes through :func:`parmslab.control.inverse`
    (``method`` "optimise" or "mlp"); any other model (e.g. :class:`PlateSurrogate`) by
    constrained Levenberg-Marquardt (:func:`dls_step` on the model's own residual, damping
    from 1e-3, a step kept only when it lowers the model's error, at most ``iterations``
    model evaluations; one step is exact for a linear model), from ``start`` (V, projected
    onto the constraints; default zeros; not for a ForwardMLP). Returns (rows, cols) V.
    """
    t = np.asarray(target, dtype=float)
    if callable(getattr(forward_model, "torch_module", None)):
        from ..control import default_models, inverse
        inv = None
        if method == "mlp":
            inv = default_models()[1]
        return np.asarray(inverse(t, method, forward=forward_model, inverse_model=inv, vmin=vmin, vmax=vmax,
                                  neighbour_limit=neighbour_limit, margin=margin, weights=weights), dtype=float)
    if method not in ("optimise", "optimize"):
        raise ValueError(f"method {method!r} needs a ForwardMLP and the shipped inverse model; "
                         f"{type(forward_model).__name__} supports only 'optimise'")
    g = forward_model.geometry
    w = np.ones(t.shape) if weights is None else np.broadcast_to(np.asarray(weights, dtype=float), t.shape)

    def cost(z):
        return float(np.sum(w * (z - t) ** 2) / max(np.sum(w), 1e-300))

    # Levenberg-Marquardt: a step is kept only when it lowers the model's error (a nonlinear
    # model such as the FEM overshoots on full Gauss-Newton steps); one step for a linear model
    V0 = np.zeros(g.shape) if start is None else g.check_voltages(start, -1.0, 1.0, name="start")
    V = project_voltages(V0, vmin=vmin, vmax=vmax, neighbour_limit=neighbour_limit, margin=margin)
    z = _predict(forward_model, V[None])[0]
    f = cost(z)
    damping = 1e-3
    J = None
    for _ in range(int(iterations)):
        if J is None:
            J = model_jacobian(forward_model, V)
        Vn = dls_step(J, t - z, V, damping=damping, weights=weights, vmin=vmin,
                      vmax=vmax, neighbour_limit=neighbour_limit, margin=margin)
        if np.abs(Vn - V).max() < 1e-6:
            break
        zn = _predict(forward_model, Vn[None])[0]
        fn = cost(zn)
        if fn < f:
            V, z, f, J = Vn, zn, fn, None
            damping = max(1e-3, damping / 3.0)
        else:
            damping *= 4.0
            if damping > 10.0:
                break
    return V


@_one_blas_thread
def closed_loop(target: ArrayLike, device: Any, forward_model: Any, n_iter: int = 3, *,
                V0: ArrayLike | str = "optimise", measure: Union[str, Callable[[Any], Array]] = "camera",
                plan: Optional[Callable[[Voltages], Any]] = None, dwell: float = 3.0,
                damping: float = 0.05, gain: float = 1.0, weights: ArrayLike | None = None,
                vmin: float = -1.0, vmax: float = 1.0, neighbour_limit: float | None = 1.0,
                margin: float = 1e-3, reset: bool | str = "auto", settle: float = 0.0,
                frames: int = 1, safeguard: bool = True, identify: Optional[bool] = None,
                estimate: Optional[UnitEstimate] = None, ratchet: Optional[bool] = None,
                floor: Union[None, float, str] = None, trust: Union[None, float, str] = "auto",
                step_back: bool = True, update: Optional[str] = "auto",
                keep_best: bool = True, step: str = "jacobian") -> ClosedLoopResult:
    """Measure, compare with the target, correct through the forward model's Jacobian, repeat.

    **Default** (``reset="auto"``, ``identify=None``, ``update="auto"``, ``keep_best=True``):
    on a device that can reset (``device.reset()``: discharge the pixels, flatten the
    sheet) every application starts from a reset and the correction is the plain damped
    least-squares step from the best voltages so far through the model's Jacobian,
    Broyden-updated from every measured change (``reset="each", identify=False,
    update="broyden"``), and the loop ends on the best voltages (re-applied when the last
    correction was worse); on a device that cannot, the device state is carried and the
    unit is identified (``reset=False, identify=True``). The Broyden update was chosen on the
    FEM device (docs/benchmarks/closed_loop_fem.md, session 7: unit 1, six demo targets x
    ideal and dead-band electronics, plate-model controller, keep-best in both): final /
    open-loop RMSE lower than without it on 6 of 12 runs, higher by 0.01 on 4, equal on 2; the
    fair criterion met on 5 of 12 against 3. The nominal FEM's exact Jacobian
    (:class:`parmslab.fem.FEMForward` as the model) was not better there (best on one wave,
    worst on the dome, 2-5x the time): it describes the nominal sheet at the commanded
    voltages, not the unit, whose pixels reach about 0.7 of the level in one frame and whose
    sheet, ramped from flat, changes branch between nearby voltages. Reset-each was chosen
    from the session-6 study
    (docs/benchmarks/closed_loop_fem.md: unit 1, plate-model controller, six demo targets,
    ideal and dead-band electronics): reset-each ended worse than its open loop in 1 of 12
    runs, the identified loop that carries the state in 4 of 12 (a multistable sheet's
    shape depends on its history; the fit put the model's error into the memory, at its
    0.6 bound in 6 of 12 runs). On the linear plate device the identified loop is the
    better one on the letters (the plain step converges to the model's optimum, not the
    unit's): pass ``reset=False, identify=True`` there, and for dynamic sequences.

    With ``identify=True`` every measurement is also turned into the
    pixels' model-equivalent voltages (:func:`equivalent_voltages`) and the device's
    per-pixel response is identified from them (:class:`UnitEstimate`: per-pixel
    gain and offset, and how much of the previous state one application keeps,
    which is what a charging lag and the mechanical memory look like). The
    correction is then a damped least-squares step on the measured error through
    the model's Jacobian scaled by the identified gains, taken from the voltages that
    would hold the present state (not from the last command: the device carries its
    state from frame to frame). ``identify=False`` is the plain scheme (model
    Jacobian, step from the last command).

    Parameters
    ----------
    target : array_like
        (n, n) target heights on ``geometry.sampling_grid(n)``, mm, relative to the pin
        (``n`` the forward model's grid).
    device : VirtualDevice or SerialDevice-like
        Has ``apply(schedule)`` (and ``geometry``; ``measure()`` for the camera chain).
    forward_model : object
        ``predict((B, rows, cols) V) -> (B, n, n)`` heights, mm (e.g. a ForwardMLP).
    n_iter : int
        Corrections after the open-loop application, 0..50.
    V0 : array_like or {"optimise", "mlp"}
        Open-loop voltages, V, or the inverse method (:func:`parmslab.control.inverse`
        through ``forward_model``; ``"mlp"`` uses the shipped inverse model).
    measure : {"camera", "grid"} or callable
        ``"camera"``: :func:`measure_camera` (depth camera + align chain); ``"grid"``:
        ``device.measure_grid(n)``; a callable ``measure(device) -> (n, n)`` heights, mm.
    plan : callable, optional
        ``plan(V) -> Schedule``; default ``scan.progressive(V, dwell, offset=device_offset(device))``.
    dwell : float
        Row time of the default progressive scan, s.
    damping : float
        Damping ``lambda / sigma_max(J)`` of the least-squares correction, >= 0.
    gain : float
        Fraction of each correction to apply, in (0, 2].
    weights : array_like, optional
        (n, n) non-negative weights of the grid points.
    vmin, vmax : float
        Voltage bounds, V (default the paper's [-1, 1]).
    neighbour_limit : float or None
        Strict limit on ``|V_a - V_b|`` between edge-adjacent pixels, V (default 1).
    margin : float
        Margin under the neighbour limit, V.
    reset : bool, "each" or "auto"
        Call ``device.reset()`` before the open-loop application (``"each"``: before
        every application, so each starts discharged and flat). ``"auto"`` (default):
        ``"each"`` when the device has ``reset``, else False.
    settle : float
        Virtual seconds to let pass (``device.idle``) before each measurement, s.
    frames : int
        Scan frames per application, 1..20 (each frame moves the pixels a further
        step toward their levels: the pixels carry charge from one frame to the next).
    safeguard : bool
        Line search on the measured error: a correction that made the measured RMSE
        worse makes the next one half as long (and, with ``identify=False``, start
        again from the best voltages so far); each improvement lets it grow back.
    identify : bool or None
        Identify the device's per-pixel response from the measurements (see above).
        None (default): True unless every application starts from a reset
        (``reset="each"`` on a device with ``reset``) and no ``estimate`` is given.
    estimate : UnitEstimate, optional
        Start from this identification (e.g. ``previous_result.estimate`` in a
        dynamic sequence on the same device); default the prior of an ideal unit.
    ratchet : bool, optional
        The pixels hold their charge and move only toward a level driven beyond
        their present state from the zero side (a positive level raises a pixel, a
        negative one lowers it; a pixel at 0 V is not connected and holds), as with
        a calibrated level offset (a redox dead band or a charge-transfer
        overpotential). The correction then lowers a positive pixel by driving it
        just below 0 V or holds it, whichever is nearer the least-squares step, and
        the identification uses only the pixels that moved. Default: True when the
        device has a level offset (:func:`device_offset` > 0).
    floor : float, "device" or None
        The target's achievable floor, mm (stored in the result for
        :attr:`ClosedLoopResult.excess`); ``"device"`` computes it with
        :func:`achievable` (virtual devices only; multi-start, the open-loop voltages
        among the starts): the best RMSE of this unit with its pixel voltages anywhere
        in the actuator's +-1 V window (a lower bound).

    trust : float, "auto" or None
        Trust region on the *predicted* shape change of each correction, mm (the largest
        ``|J dV|`` over the grid): a longer correction is shortened to it. The radius
        grows (x2, up to 4x its start) when the measured change followed the prediction
        (within half its size) and the error fell as predicted (at least 3/4 of the predicted
        drop), and halves when the error fell by less than 1/4 of the predicted drop. This is
        what keeps a correction on a multistable sheet from carrying it across a
        bifurcation on a linear prediction. ``"auto"``: twice the open-loop RMSE, at
        least 1 mm; None: no trust region (the step is only damped).
    step_back : bool
        When a correction predicted to lower the error made the measured RMSE worse by
        more than a quarter (on a multistable sheet: it jumped to another shape, and
        hysteresis keeps it there), go back: reset the device (if it has ``reset``) and apply the best voltages so
        far again, then continue from there with half the trust radius. Applies only
        with ``reset`` in (True, False) and a device with ``reset``; each step back is
        one more application (counted in the result's iterations).
    update : {"auto", "broyden", None}
        How the correction's Jacobian is obtained (plain scheme, ``identify=False``, only).
        ``"auto"`` (default): ``"broyden"`` when every application starts from a reset
        (``reset="each"`` on a device with ``reset``) and ``identify`` is off, else None.
        None: the forward model's Jacobian at the voltages the step starts from, every
        correction (:func:`model_jacobian`; exact for a model with ``jacobian``, e.g.
        :class:`parmslab.fem.FEMForward`). ``"broyden"``: the model's Jacobian once (at the
        open-loop voltages), then a rank-1 "good Broyden" update from every measured change
        ``dz`` for the applied change ``dV`` (from the voltages the step started from, measured
        there)::

            J <- J + (dz - J dV) dV^T / (dV^T dV + delta^2),      delta = BROYDEN_DELTA V

        so that ``J`` reproduces the measured change (the secant condition, damped for short
        steps whose ``dz`` is mostly measurement noise; a change with ``|dV| < 1e-3`` V is
        skipped; grid points without data in either measurement are not updated). The
        device's own response is so learnt along the directions the loop has stepped. This is
        consistent when every application starts from a reset (``reset="each"``: the
        measured surface is then a function of the voltages); with the state carried it
        mixes history into ``J``.
    keep_best : bool
        When every application starts from a reset (``reset="each"``) and the last one is not
        the best measured one, apply the best voltages once more (after a reset) and measure:
        the loop ends on the best surface it has seen (on a multistable sheet or with a noisy
        measurement the re-application can differ a little). The re-application is the last
        entry of the history and :attr:`ClosedLoopResult.reapplied` is the iteration whose
        voltages it holds (None when the last correction was the best). With the state
        carried from one application to the next the same voltages do not make the same
        surface again (the identified loop's commands are relative to the state), so nothing is
        re-applied: the final state is the last correction's, :attr:`ClosedLoopResult.best`
        says which iteration was best.

    step : {"jacobian", "defect"}
        How a correction is computed (plain scheme, ``identify=False``, only).
        ``"jacobian"`` (default): the damped least-squares step through the model's
        Jacobian (``update`` above). ``"defect"``: *defect correction* (iterative learning
        control by model inversion): the measured defect of the model at the voltages the
        step starts from, ``d = z_measured(V_b) - model(V_b)`` (0 where a grid point has no
        data), shifts the target, and the model is inverted again for ``target - d``
        (:func:`parmslab.control.inverse` ``"optimise"`` warm-started from ``V_b`` for a
        ForwardMLP, :func:`open_loop` from ``V_b`` otherwise); the correction is the way from
        ``V_b`` to that answer, scaled by the safeguard's step length and shortened to the trust
        radius on the model's predicted change. It uses the model globally, not only its slope
        at ``V_b``: with a nonlinear model (the shipped ForwardMLP) it is a different
        controller; with a linear one (the plate) it is the undamped Gauss-Newton step. A
        defect that does not depend on the voltages (a surface the model lacks, e.g. a
        pre-curvature) is removed in one correction when the model is exact up to it and the
        trust radius does not shorten the step.
        Measured on the FEM-shaped device in docs/benchmarks/closed_loop_fem.md (session 14).
        ``update`` is not used (``"auto"`` means None; ``"broyden"`` is refused).

    Returns
    -------
    ClosedLoopResult

    Raises
    ------
    DeviceError
        From the device, with ``.iteration`` (0 = open loop) and ``.partial``
        (a :class:`ClosedLoopResult` of the iterations completed, or None).
    """
    from ..device import DeviceError
    from ..scan import progressive

    t0 = time.perf_counter()
    if isinstance(n_iter, bool) or not isinstance(n_iter, (int, np.integer)) or not 0 <= n_iter <= 50:
        raise ValueError(f"n_iter must be an int in 0..50 corrections, got {n_iter!r}")
    if not hasattr(forward_model, "predict"):
        raise TypeError(f"forward_model must have predict(V_batch), got {type(forward_model).__name__}")
    if not hasattr(device, "apply"):
        raise TypeError(f"device must have apply(V_or_schedule), got {type(device).__name__}")
    if isinstance(dwell, bool) or not (isinstance(dwell, (int, float, np.integer, np.floating)) and 0.001 <= dwell <= 3600):
        raise ValueError(f"dwell must be a row time in [0.001, 3600] s, got {dwell!r}")
    if not (isinstance(settle, (int, float)) and 0 <= settle <= 1e6):
        raise ValueError(f"settle must be in [0, 1e6] s, got {settle!r}")
    if not (np.isfinite(vmin) and np.isfinite(vmax) and vmin < vmax):
        raise ValueError(f"need finite vmin < vmax (V), got vmin={vmin!r}, vmax={vmax!r}")
    if isinstance(gain, bool) or not (isinstance(gain, (int, float, np.integer, np.floating)) and 0 < gain <= 2):
        raise ValueError(f"gain must be a fraction of each correction in (0, 2], got {gain!r}")
    if isinstance(damping, bool) or not (isinstance(damping, (int, float, np.integer, np.floating))
                                         and math.isfinite(damping) and damping >= 0):
        raise ValueError(f"damping must be a finite number >= 0 (lambda / sigma_max), got {damping!r}")
    if estimate is not None and not isinstance(estimate, UnitEstimate):
        raise TypeError(f"estimate must be a UnitEstimate (e.g. result.estimate), got {type(estimate).__name__}")
    g = getattr(device, "geometry", None) or getattr(forward_model, "geometry", None)
    if g is None:
        from ..geometry import ArrayGeometry
        g = ArrayGeometry()
    try:
        t = np.asarray(target, dtype=float)
    except (TypeError, ValueError):
        raise TypeError("target must be an array of heights (mm)") from None
    n = int(getattr(forward_model, "n", t.shape[0] if t.ndim == 2 else 0))
    if t.shape == (n, n, 3):
        t = t[..., 2]
    if t.shape != (n, n):
        raise ValueError(f"target must be an ({n}, {n}) height map in mm for the forward model's grid, got {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("target contains NaN or inf (mm)")
    offset = device_offset(device, dwell) if plan is None else 0.0
    vmin, vmax = level_window(device, offset, vmin, vmax)
    if ratchet is None:
        ratchet = bool(device_offset(device, dwell) > 0)
    if isinstance(reset, str) and reset == "auto":
        reset = "each" if hasattr(device, "reset") else False
    elif reset not in (True, False, "each"):
        raise ValueError(f"reset must be True, False, 'each' or 'auto', got {reset!r}")
    if identify is None:
        identify = estimate is not None or not (reset == "each" and hasattr(device, "reset"))
    elif not isinstance(identify, (bool, np.bool_)):
        raise TypeError(f"identify must be True, False or None (auto), got {identify!r}")
    identify = bool(identify)
    if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or not 1 <= frames <= 20:
        raise ValueError(f"frames must be an int in 1..20, got {frames!r}")
    if isinstance(trust, str):
        if trust != "auto":
            raise ValueError(f"trust must be a radius in mm (> 0), 'auto' or None, got {trust!r}")
    elif trust is not None and not (isinstance(trust, (int, float)) and math.isfinite(trust) and trust > 0):
        raise ValueError(f"trust must be a radius in mm (> 0), 'auto' or None, got {trust!r}")
    if step not in ("jacobian", "defect"):
        raise ValueError(f"step must be 'jacobian' or 'defect', got {step!r}")
    if step == "defect":
        if identify:
            raise ValueError("step='defect' is for the plain scheme (identify=False): the identified loop "
                             "steps through the model's Jacobian scaled by the identified gains")
        if update == "broyden":
            raise ValueError("update='broyden' updates the Jacobian of step='jacobian'; step='defect' inverts "
                             "the model itself (use update='auto' or None)")
        update = None
    if update == "auto":
        update = "broyden" if (reset == "each" and hasattr(device, "reset") and not identify) else None
    elif update not in (None, "broyden"):
        raise ValueError(f"update must be 'auto', 'broyden' or None, got {update!r}")
    if update is not None and identify:
        raise ValueError("update='broyden' is for the plain scheme (identify=False): the identified loop "
                         "scales the model's Jacobian by the identified gains")
    if isinstance(floor, str):
        if floor != "device":
            raise ValueError(f"floor must be a number (mm), 'device' or None, got {floor!r}")
        if not (hasattr(device, "unit") and hasattr(device, "shape_model")):
            raise TypeError(f"floor='device' needs a VirtualDevice (unit and shape stage), got {type(device).__name__}")
        floor_mm = None           # after the open-loop voltages (one of its starts)
    elif floor is None:
        floor_mm = float("nan")
    else:
        floor_mm = float(floor)
        if not (math.isfinite(floor_mm) and floor_mm >= 0):
            raise ValueError(f"floor must be a finite RMSE >= 0 mm, got {floor!r}")
    # open-loop voltages
    if isinstance(V0, str):
        if V0 not in ("optimise", "optimize", "mlp"):
            raise ValueError(f"V0 must be voltages (V) or 'optimise' / 'mlp', got {V0!r}")
        V = open_loop(t, forward_model, V0, vmin=vmin, vmax=vmax, neighbour_limit=neighbour_limit,
                      margin=margin, weights=weights)
    else:
        V = g.check_voltages(V0, -1.0, 1.0, name="V0")
    V = project_voltages(V, vmin=vmin, vmax=vmax, neighbour_limit=neighbour_limit, margin=margin)
    if floor_mm is None:
        floor_mm = achievable(t, device, n=n, neighbour_limit=neighbour_limit, margin=margin,
                              starts={"open loop": V}).rmse
    if plan is None:
        def plan(v):
            return progressive(v, dwell, offset=offset)
    if isinstance(measure, str) and measure in ("camera", "grid") and \
            not hasattr(device, "measure" if measure == "camera" else "measure_grid"):
        raise TypeError(f"device {type(device).__name__} has no {'measure' if measure == 'camera' else 'measure_grid'}(); "
                        "pass measure=callable(device) -> (n, n) heights in mm (e.g. a RealSense capture)")
    if measure == "camera":
        def measure_fn(dev):
            return measure_camera(dev, n)
    elif measure == "grid":
        def measure_fn(dev):
            return np.asarray(dev.measure_grid(n), dtype=float)
    elif callable(measure):
        measure_fn = measure
    else:
        raise ValueError(f"measure must be 'camera', 'grid' or a callable(device) -> ({n}, {n}) mm, got {measure!r}")

    Vs: list[Array] = []
    zs: list[Array] = []
    preds: list[Array] = []
    rmses: list[float] = []
    maes: list[float] = []
    reports: list[ConstraintReport] = []
    info = {"window_V": (vmin, vmax), "frames": frames, "reset": reset, "safeguard": safeguard,
            "trust": trust, "trust_mm": [], "step_backs": [], "predicted_change_mm": [], "step_back": step_back,
            "damping": damping, "gain": gain, "update": update, "step": step, "broyden_updates": [], "keep_best": bool(keep_best), "offset_V": offset, "dwell_s": dwell, "identify": identify, "ratchet": ratchet,
            "measure": measure if isinstance(measure, str) else getattr(measure, "__name__", "callable")}
    # every application from a reset: u_next = gain V + bias from the same start, the memory has no
    # data (it multiplies the flat start) and would only shrink the gains' range; it is held at 0
    est = estimate if estimate is not None else UnitEstimate.prior(
        g.shape, **({"memory_bounds": (0.0, 0.0)} if reset == "each" and hasattr(device, "reset") else {}))

    def partial():
        k = len(zs)
        if k == 0:
            return None
        return ClosedLoopResult(t, np.array(Vs[:k]), np.array(zs), np.array(preds[:k]), np.array(rmses),
                                np.array(maes), reports[:k], time.perf_counter() - t0, info, floor_mm,
                                est if identify else None, reapplied)

    def checked(z, k):
        z = np.asarray(z, dtype=float)
        if z.shape != (n, n):
            raise ValueError(f"measure returned shape {z.shape}, expected ({n}, {n}) heights in mm")
        if not np.isfinite(z).any():
            raise ValueError(f"measurement at iteration {k} has no grid point with data")
        return z

    def device_call(k, fn):
        try:
            return fn()
        except DeviceError as e:
            err = DeviceError(f"closed loop stopped at iteration {k} of {n_iter} "
                              f"({'open loop' if k == 0 else f'correction {k}'}): {e}", code=getattr(e, "code", None))
            err.iteration = k
            err.partial = partial()
            raise err from e

    def apply_and_measure(v):
        sched = plan(v)
        for _ in range(int(frames)):
            device.apply(sched)
        if settle > 0 and hasattr(device, "idle"):
            device.idle(float(settle))
        return measure_fn(device)

    if reset and hasattr(device, "reset"):
        device.reset()
    u_prev = None
    u_start = None
    if identify:      # the state before the open loop (flat after a reset; a previous shape in a sequence)
        u_prev = u_start = equivalent_voltages(forward_model, checked(device_call(0, lambda: measure_fn(device)), 0))
    best = (V.copy(), None, math.inf)
    scale = 1.0
    radius = radius0 = None          # trust radius, mm (set after the open-loop measurement)
    z_pred = None                    # predicted next measurement, (n, n) mm
    step_size = pred_red = rm_ref = 0.0   # its largest predicted change, mm; predicted drop of RMSE^2, mm^2
    can_step_back = bool(step_back) and reset in (True, False) and hasattr(device, "reset")
    J_b = None                       # the Broyden-updated Jacobian (update="broyden")
    secant_from = None               # (V, measured z) the last correction was taken from
    reapplied = None
    for k in range(n_iter + 1):
        rep = check_constraints(V, vmin, vmax, neighbour_limit)
        if not rep.satisfied:  # cannot happen after the projection; never send it
            raise RuntimeError(f"internal error: voltages violate the constraints at iteration {k}: {rep}")
        Vs.append(V.copy())
        reports.append(rep)
        preds.append(_predict(forward_model, V[None])[0])

        def actuate_and_measure():
            if reset == "each" and k > 0 and hasattr(device, "reset"):
                device.reset()
            return apply_and_measure(V)
        z = checked(device_call(k, actuate_and_measure), k)
        ok = np.isfinite(z)
        e_map = z - t
        zs.append(z)
        rmses.append(float(np.sqrt(np.mean(e_map[ok] ** 2))))
        maes.append(float(np.mean(np.abs(e_map[ok]))))
        # trust region: did the sheet follow the last correction's prediction?
        jumped = False
        rho = None
        miss = math.inf
        if z_pred is not None:
            both = ok & np.isfinite(z_pred)
            miss = float(np.max(np.abs(z - z_pred)[both])) if both.any() else math.inf
            red_pred = pred_red
            red_act = rm_ref ** 2 - rmses[-1] ** 2
            rho = red_act / red_pred if red_pred > 1e-12 else (1.0 if red_act >= 0 else -1.0)
            # a correction predicted to help that made the error much worse: on a multistable
            # sheet, the sign of a jump to another shape (the device stays there: hysteresis)
            jumped = rmses[-1] > 1.25 * best[2] and rho < 0
            info.setdefault("prediction_miss_mm", []).append(miss)
            info["predicted_change_mm"].append(step_size)
        if J_b is not None and secant_from is not None:
            J_b, rel = _broyden(J_b, V - secant_from[0], z - secant_from[1])
            info["broyden_updates"].append(rel)
        if identify and not jumped:      # a jump to another shape says nothing about the pixels' gains
            u_k = equivalent_voltages(forward_model, z, u0=u_prev)
            u_from = u_start if reset == "each" else u_prev
            moved = _moves(V, est.hold(u_from)) if ratchet and reset != "each" else None
            est = est.update(u_from, V, u_k, moved)
            u_prev = u_k
        if k == n_iter:
            break
        if trust is not None:
            if radius is None:
                radius = radius0 = max(1.0, 2.0 * rmses[0]) if trust == "auto" else float(trust)
            elif rho is not None:
                if rho < 0.25:
                    radius *= 0.5
                elif rho > 0.75 and step_size >= 0.9 * radius and miss <= 0.5 * step_size:
                    radius = min(4.0 * radius0, 2.0 * radius)
            info["trust_mm"].append(radius)
        z_now, rm_now = z, rmses[-1]
        if jumped and can_step_back and best[1] is not None:
            # the sheet jumped to another shape: back to the best voltages from a reset (the
            # ramped branch of that application), measured again
            V = best[0].copy()
            device.reset()

            z_now = checked(device_call(k, lambda: apply_and_measure(V)), k)
            okb = np.isfinite(z_now)
            rm_now = float(np.sqrt(np.mean((z_now - t)[okb] ** 2)))
            info["step_backs"].append((k, rm_now))
            best = (V.copy(), z_now, rm_now)
            if identify:
                u_prev = u_k = equivalent_voltages(forward_model, z_now)
        # safeguard (a line search on the measured error): a correction that made the
        # measured surface worse makes the next step half as long
        improved = rm_now <= best[2]
        if improved:
            best = (V.copy(), z_now, rm_now)
        if safeguard:
            scale = min(1.0, scale * 1.5) if improved else scale * 0.5
        step_gain = min(2.0, gain * scale)

        if identify:
            if reset == "each":
                base, J = est.hold(u_start), model_jacobian(forward_model, _clip_model(forward_model, u_start))
            else:
                base, J = est.hold(u_k), model_jacobian(forward_model, _clip_model(forward_model, u_k))
            J = J * est.gain.ravel()[None, :]
            if reset == "each":     # from flat: the model of the whole application, not of the step
                resid = t - z_now + (J @ (V - base).ravel()).reshape(t.shape)
                v_from, z_ref = V.copy(), z_now      # the prediction: z_now + J (V_new - V)
            else:
                resid = t - z_now
                v_from, z_ref = base, z_now

            def correction(sg):
                Vn = dls_step(J, resid, base, damping=damping, weights=weights, vmin=vmin, vmax=vmax,
                              neighbour_limit=neighbour_limit, margin=margin, gain=sg)
                if ratchet and reset != "each":
                    Vn = _ratchet_step(J, resid, base, Vn, damping=damping, weights=weights, vmin=vmin, vmax=vmax,
                                       neighbour_limit=neighbour_limit, margin=margin, gain=sg)
                return Vn
        elif step == "defect":
            Vb, zb, _ = best if safeguard else (V, z_now, None)
            zb = np.asarray(zb, float)
            zm_b = _predict(forward_model, Vb[None])[0]
            defect = np.where(np.isfinite(zb), zb - zm_b, 0.0)
            V_inv = _invert(forward_model, t - defect, Vb, vmin, vmax, neighbour_limit, margin, weights)
            v_from, z_ref = Vb, np.where(np.isfinite(zb), zb, zm_b)
            info.setdefault("defect_rmse_mm", []).append(float(np.sqrt(np.mean(defect ** 2))))

            def correction(sg):
                return project_voltages(Vb + sg * (V_inv - Vb), vmin=vmin, vmax=vmax,
                                        neighbour_limit=neighbour_limit, margin=margin)

            def change(Vn):
                return _predict(forward_model, Vn[None])[0] - zm_b
        else:
            Vb, zb, _ = best if safeguard else (V, z_now, None)
            if update == "broyden":
                if J_b is None:
                    J_b = model_jacobian(forward_model, Vb)
                J = J_b
            else:
                J = model_jacobian(forward_model, Vb)
            v_from, z_ref = Vb, zb
            secant_from = (Vb.copy(), np.asarray(zb, float).copy())

            def correction(sg):
                return dls_step(J, t - zb, Vb, damping=damping, weights=weights, vmin=vmin, vmax=vmax,
                                neighbour_limit=neighbour_limit, margin=margin, gain=sg)
        if identify or step == "jacobian":
            def change(Vn):
                return (J @ (Vn - v_from).ravel()).reshape(t.shape)
        V = correction(step_gain)
        dz = change(V)
        if radius is not None and float(np.max(np.abs(dz))) > radius:
            if step == "defect":
                # the model is nonlinear along the way: shorten it a few times (the constraints
                # are convex, so every shortened step from the admissible V_b stays admissible)
                for _shrink in range(4):
                    size = float(np.max(np.abs(dz)))
                    if size <= radius * 1.05:
                        break
                    V = project_voltages(v_from + (radius / size) * (V - v_from), vmin=vmin, vmax=vmax,
                                         neighbour_limit=neighbour_limit, margin=margin)
                    dz = change(V)
            elif identify and reset != "each":
                # the step is taken from the holding voltages (not a command the device had):
                # shorten it through the gain (the ratchet keeps its structure); the QP is not
                # linear in the gain, hence a few passes
                for _shrink in range(4):
                    size = float(np.max(np.abs(dz)))
                    if size <= radius * 1.05:
                        break
                    step_gain *= radius / size
                    V = correction(step_gain)
                    dz = change(V)
            else:
                # from an admissible command: the constraints are convex, so the shortened
                # step stays admissible
                alpha = radius / float(np.max(np.abs(dz)))
                V = project_voltages(v_from + alpha * (V - v_from), vmin=vmin, vmax=vmax,
                                     neighbour_limit=neighbour_limit, margin=margin)
                dz = change(V)
        z_pred = z_ref + dz
        step_size = float(np.max(np.abs(dz)))
        okp = ok & np.isfinite(z_pred)
        rm_ref = rm_now if identify else best[2]
        pred_red = rm_ref ** 2 - float(np.mean((z_pred - t)[okp] ** 2)) if okp.any() else 0.0
    if keep_best and reset == "each" and hasattr(device, "reset"):
        j = int(np.argmin(rmses))
        if rmses[-1] > rmses[j]:
            # end on the best surface seen: its voltages once more, from a reset when the device has one
            Vr = Vs[j].copy()

            def reapply():
                device.reset()
                return apply_and_measure(Vr)
            reapplied = j
            k_re = len(zs)
            z = checked(device_call(k_re, reapply), k_re)
            ok = np.isfinite(z)
            Vs.append(Vr)
            reports.append(check_constraints(Vr, vmin, vmax, neighbour_limit))
            preds.append(np.asarray(preds[j]).copy())
            zs.append(z)
            rmses.append(float(np.sqrt(np.mean((z - t)[ok] ** 2))))
            maes.append(float(np.mean(np.abs((z - t)[ok]))))
    info["final"] = "last correction" if reapplied is None else f"re-applied iteration {reapplied}"
    return ClosedLoopResult(t, np.array(Vs), np.array(zs), np.array(preds), np.array(rmses), np.array(maes),
                            reports, time.perf_counter() - t0, info, floor_mm, est if identify else None,
                            reapplied)


def _invert(model: Any, target: Array, start: Array, vmin: float, vmax: float,
            neighbour_limit: float | None, margin: float, weights: Any) -> Array:
    """The model's constrained inverse of ``target`` near ``start`` (``step="defect"``): a
    ForwardMLP by :func:`parmslab.control.inverse` warm-started from ``start``, any other model
    by :func:`open_loop` from ``start``."""
    if callable(getattr(model, "torch_module", None)):
        from ..control import inverse
        return np.asarray(inverse(target, "optimise", forward=model, warm_start=start, vmin=vmin, vmax=vmax,
                                  neighbour_limit=neighbour_limit, margin=margin, weights=weights), dtype=float)
    return open_loop(target, model, vmin=vmin, vmax=vmax, neighbour_limit=neighbour_limit, margin=margin,
                     weights=weights, start=start)


BROYDEN_DELTA = 0.02
"""V: the damping length of :func:`closed_loop`'s Broyden update (``update="broyden"``): a
voltage change much shorter than it moves the Jacobian by less than its full secant
correction (the measured change of a short step is mostly noise: the FEM device's grid
measurement has 0.1 mm of noise, a typical column of the Jacobian 1-10 mm/V)."""


def _broyden(J: Array, dV: Array, dz: Array) -> tuple[Array, float]:
    """The damped good-Broyden update of ``J`` (m, k) from a voltage change ``dV`` (rows, cols)
    and its measured surface change ``dz`` (n, n), mm (NaN: no data, that grid row is not
    updated); returns the new ``J`` and the update's size relative to ``||J||`` (0: skipped)."""
    d = np.asarray(dV, float).ravel()
    y = np.asarray(dz, float).ravel()
    nd = float(d @ d)
    if math.sqrt(nd) < 1e-3:
        return J, 0.0
    ok = np.isfinite(y)
    r = np.where(ok, y - np.where(ok, J @ d, 0.0), 0.0)
    U = np.outer(r, d) / (nd + BROYDEN_DELTA ** 2)
    return J + U, float(np.linalg.norm(U) / max(np.linalg.norm(J), 1e-300))
