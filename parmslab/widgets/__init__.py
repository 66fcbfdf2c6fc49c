"""The interactive lab: voltage sliders, target sketching and actuation (ipywidgets).

* :class:`VoltagePanel`: ``rows x cols`` sliders laid out as the array (top row of
  the panel = highest row index, as the paper's plots with ``origin="lower"``),
  presets (zero, random with the neighbour limit, checkerboard, ridge, dome), the
  predicted surface redrawn on every slider event (forward model; FEM on request)
  as a 3-D view and a heat map; *Apply* sends a progressive-scan frame to the
  selected device with a progress bar through the scan steps, then shows the
  measured surface beside the prediction.
* :class:`TargetSketch`: paint heights on a grid of cells, or pick a shape
  (dome, saddle, ridge, wave, letters), or load an STL; *Solve* runs the inverse
  (MLP or optimisation) and previews the reachable surface and its error;
  *Actuate* sends the frame and overlays the measured cloud on the target; a
  sequence mode plays a list of targets as a dynamic morph (the device keeps its
  mechanical state from frame to frame).
* :class:`LabPanel`: both on one page, with a device selector, sharing one
  :class:`DeviceLink` (one device session, so the sheet's history carries over).

Every external component is injectable, with the real one as the default:

* ``predictor``: object with ``predict(V)`` or a callable, ``(rows, cols)`` V ->
  ``(n, n)`` z mm; default the shipped forward MLP ``data/models/forward.pt``
  (:func:`default_predictor`);
* ``fem``: callable ``V -> (n, n)`` z mm, default
  ``parmslab.fem.solve_sheet(V, geometry).grid(n)[..., 2]`` (seconds per call);
* ``inverse``: callable ``(target, method) ->`` voltages (an array, or an object
  with ``V`` and ``residual_rmse``), default :func:`parmslab.control.inverse`;
* ``device_factory``: callable ``url -> device`` with ``run(schedule,
  progress=...)`` (:class:`parmslab.device.SerialDevice` API), default
  :func:`default_device_factory` (``"virtual"`` = the virtual device);
* ``measure``: callable ``device -> cloud`` ((M, 3) mm or PLY path), default the
  device's own camera when it has one (:func:`default_measure`);
* ``shapes``: dict ``name -> callable(geometry, n) -> (n, n) z mm``, default the
  shapes of :mod:`parmslab.targets`.

Everything the widgets do is reachable from Python (``panel.set_pixel``,
``panel.preset``, ``panel.apply``, ``sketch.paint``, ``sketch.solve``,
``sketch.actuate``), which is how the tests drive them. Compute lives here and in
the modules it calls; drawing is in :mod:`parmslab.plot.widgets`.

Layout: :mod:`~parmslab.widgets.voltage_panel`, :mod:`~parmslab.widgets.sketch` and
:mod:`~parmslab.widgets.lab` (one panel each), :mod:`~parmslab.widgets.link` (the
device session), :mod:`~parmslab.widgets.presets` (voltage presets),
:mod:`~parmslab.widgets.components` (the default components) and
:mod:`~parmslab.widgets.common` (shared helpers); every name is importable from
:mod:`parmslab.widgets`.
"""

from __future__ import annotations

from .common import DEFAULT_URL, MODELS_DIR, VIRTUAL_TIMESCALE, Surface, Voltages
from .components import (PlatePredictor, default_device_factory, default_fem, default_inverse, default_measure,
                         default_predictor, default_sequence, default_shapes, lab_predictor)
from .lab import LabPanel
from .link import DeviceLink, FrameResult
from .presets import PRESETS, max_neighbour_step, preset_voltages
from .sketch import InverseOutcome, TargetSketch
from .voltage_panel import VoltagePanel

__all__ = [
    "VoltagePanel", "TargetSketch", "LabPanel", "DeviceLink", "FrameResult", "InverseOutcome",
    "PlatePredictor", "lab_predictor",
    "PRESETS", "preset_voltages", "max_neighbour_step", "default_predictor", "default_fem",
    "default_inverse", "default_device_factory", "default_measure", "default_shapes", "default_sequence",
    "DEFAULT_URL", "MODELS_DIR",
]
