"""Closed-loop shape control (issue 6, beyond the paper's open loop).

The paper actuates the inverse model's voltages once and measures (open loop). Here
the measured surface is fed back. ``V_0`` are the open-loop voltages (by default
``control.inverse(target, "optimise")`` through the forward model ``f``), ``z_k`` the
surface measured after applying ``V_k``. After each measurement

1. the pixels' **model-equivalent voltages** ``u_k = argmin ||f(u) - z_k||`` are
   estimated (:func:`equivalent_voltages`);
2. the device's per-pixel response is **identified** from the transitions seen so far
   (:class:`UnitEstimate`): ``u_{k+1} = m u_k + b * V_{k+1} + c`` with a per-pixel
   gain ``b`` and offset ``c`` (gain spread, pre-curvature, IR drop) and a shared
   memory ``m`` (how much of the previous state an application keeps: partial
   charging of pixels that hold their charge), ridge-regularised toward an ideal
   unit, so one application already gives an estimate;
3. the correction is a damped least-squares step on the *measured* error through the
   model's Jacobian scaled by the identified gains, taken from the voltages that
   hold the present state ``s_k = ((1 - m) u_k - c) / b`` (not from the last
   command: the device carries its state, electrical and mechanical, from frame to
   frame)::

       V_{k+1} = argmin ||J(u_k) diag(b) (V - s_k) - (target - z_k)||^2 + lambda^2 ||V - s_k||^2
                 subject to  vmin <= V <= vmax,  |V_a - V_b| <= neighbour_limit - margin

   (SLSQP on the small QP, then projected onto the constraints);
4. a line search on the measured error (``safeguard``): a correction that made the
   surface worse halves the next step.

On a device with a level offset (a dead band or a charge-transfer overpotential,
:func:`device_offset`) the pixels only move toward a level driven from the zero side
(a **ratchet**); a pixel the step would not move is held (0 V) or driven just across
0 V, whichever is nearer the step (:func:`_ratchet_step`).

**Fair criterion** (targets no voltage can make: letters, steps): the *floor* of a
target is the best RMSE this unit can reach at all (:func:`achievable`: constrained
least squares on the device's own response, pixels anywhere in the actuator's +-1 V
window, neighbour limit kept); the *excess* ``sqrt(rmse^2 - floor^2)`` is a lower
bound on the distance to the best achievable surface; the criterion is
``excess after 3 corrections <= 0.5 x excess of the open loop``
(:attr:`ClosedLoopResult.fair_improvement`), which for reachable targets (floor ~ 0)
is the plain ``final / open-loop RMSE <= 0.5``.

The device is anything with ``apply(V_or_schedule, dwell=...)`` (the voltages are
sent as a schedule from ``plan(V)``, default a progressive scan whose level offset is
the device crossbar's ``level_offset`` calibration or ``ion_threshold``, 0 V if none)
and a measurement: by default the whole camera chain
``align.to_grid(device.measure(), g, n)``; ``measure="grid"`` uses
``device.measure_grid(n)``; or any callable ``measure(device) -> (n, n)`` mm. A
:class:`~parmslab.device.DeviceError` during the loop is re-raised with the iteration
reached (``err.iteration``) and the history so far (``err.partial``).

Note (the circuit engineer's finding): in the linear crossbar, with every line
floating, pixel voltages relax toward the additive form ``phi_col[j] - phi_row[i]``,
so such a device cannot hold an arbitrary pattern and no correction can make it;
with a dead band (``Crossbar(ion_threshold=...)``) or a charge transfer it holds,
and mixed-sign patterns still lose charge to the other round of the scan. Notebook 07
measures the settings side by side.

Layout: :mod:`~parmslab.feedback.loop` (:func:`open_loop`, :func:`closed_loop`),
:mod:`~parmslab.feedback.steps` (Jacobian, damped least-squares and ratchet steps),
:mod:`~parmslab.feedback.identification` (:class:`UnitEstimate`, :func:`achievable`),
:mod:`~parmslab.feedback.drive` (:func:`device_offset`, :func:`level_window`,
:func:`measure_camera`, :class:`DriveModel`), :mod:`~parmslab.feedback.result` (:class:`ClosedLoopResult`),
:mod:`~parmslab.feedback.surrogates` (:class:`PlateSurrogate`) and
:mod:`~parmslab.feedback.demos` (the notebooks' demos and tables); every name is
importable from :mod:`parmslab.feedback`.
"""

from __future__ import annotations

from .demos import (ForwardDemo, InverseStep, closed_loop_demo, closed_loop_table, demo_device, forward_demo,
                    inverse_demo, random_voltages, reference_surface)
from .drive import DRIVE_MARGIN, DriveModel, device_offset, level_window, measure_camera
from .identification import Achievable, DeviceResponse, UnitEstimate, achievable, equivalent_voltages
from .loop import BROYDEN_DELTA, closed_loop, open_loop
from .result import ClosedLoopResult
from .steps import _CROSS, _MOVE_TOL, _clip_model, _moves, _ratchet_step, dls_step, model_jacobian
from .surrogates import Array, PlateSurrogate, Voltages, _predict, demo_forward_model, forward_geometry, plate_influence

__all__ = ["closed_loop", "ClosedLoopResult", "DriveModel", "BROYDEN_DELTA", "model_jacobian", "dls_step", "device_offset", "measure_camera",
           "UnitEstimate", "equivalent_voltages", "DeviceResponse", "Achievable", "achievable", "level_window",
           "closed_loop_demo", "closed_loop_table",
           "PlateSurrogate", "demo_forward_model", "open_loop", "random_voltages", "demo_device",
           "ForwardDemo", "forward_demo", "reference_surface", "InverseStep", "inverse_demo"]
