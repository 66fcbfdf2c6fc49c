"""Nonlinear FEM of the PARMS sheet (discrete Kirchhoff-Love shell), calibration, CalculiX reference.

Stable names: ``solve_sheet, solve_strip, SheetSolution, StripSolution,
FEMConvergenceError, calibrate_beta``.
"""

from __future__ import annotations

from .sheet import SheetSolution, sheet_model, solve_sheet
from .strip import StripSolution, solve_strip
from .calibrate import CalibrationResult, calibrate_beta
from .branches import AmplitudeSweep, amplitude_sweep
from .solver import FEMConvergenceError, NewtonOptions
from .sensitivity import FEMForward, sheet_sensitivity
from .convergence import MeshStudy, mesh_convergence, observed_order

__all__ = ["solve_sheet", "solve_strip", "calibrate_beta", "amplitude_sweep", "AmplitudeSweep", "CalibrationResult", "StripSolution", "SheetSolution", "FEMConvergenceError", "NewtonOptions", "sheet_model",
           "FEMForward", "sheet_sensitivity", "MeshStudy", "mesh_convergence", "observed_order"]
