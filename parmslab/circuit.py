"""Passive-matrix crossbar network of a PARMS array and its transient simulation.

Network (one node set per pixel ``(i, j)``, ``i`` = row = scan line, ``j`` =
column = data line)::

    data line j ... c_ij --[CT]-- t --[DL_top]-- a --R_s/2-- e --R_s/2-- b --[DL_bot]-- s --[CT]-- r_ij ... scan line i
                                                             |
                                          lateral ionic conductances to the
                                          electrolyte nodes e of the neighbours

* the pixel is the foundation's single-actuator circuit
  (:meth:`parmslab.actuator.ActuatorParams.circuit` of the overlap area
  ``pixel**2``), split symmetrically about the mid-separator electrolyte node
  ``e`` so that lateral ionic currents have somewhere to enter: each face carries
  ``R_s / 2`` and a double layer ``DL = [2 C_1 || R_p / 2 || (R_2 / 2 + 2 C_2)]``;
  two such halves in series are exactly the foundation's
  ``R_s + [C_1 || R_p || (R_2 + C_2)]``. The **pixel voltage** (the actuation
  state, the voltage on ``C_1``) is the sum of the two ``DL`` capacitor
  voltages, data-line side positive: ``V[i, j] = phi_col[j] - phi_row[i]`` at rest
  (the issue writes ``r_i - c_j`` with the names the other way round; we keep the
  house convention: data line minus scan line);
* each electrode line is a chain of resistive segments between the pixel nodes
  (sheet resistance ``sheet_resistance`` ohm/sq of the thin sputtered Pt/Pd under
  12 um PPy, strip width = ``pixel``); the **contacts** are at the start of each
  line: scan lines (rows) at the ``x = -x_edge`` sheet edge (column 0 side), data
  lines (columns) at the ``y = -y_edge`` edge (row 0 side), so pixel
  ``(rows-1, cols-1)`` is the one farthest from the contacts;
* neighbouring pixels are coupled by lateral ionic conductances between their
  electrolyte nodes (4-neighbours through the gaps, diagonal ones through the
  separator outside the pixels), multiplied by ``blocker_factor`` where polymer
  blockers fill the gaps;
* **gap faces** (``gap_faces=True``, the default with charge transfer): a 4-neighbour path between two pixels of one
  strip runs through the gap electrolyte ``m`` (half the gap on either side), and there the
  continuous strip's own PPy over the gap (area ``pixel * gap``, no counter electrode across,
  not a pixel overlap, so not behind a pixel's redox gate) exchanges ions with it: a capacitor
  ``2 (C_1 + C_2)`` of that area in parallel with its leakage ``2 / R_p``, from the strip's
  electrode node to ``m``. So a pixel's charged face can share charge with the uncharged strip
  beside it, and a data line reaches its neighbours' electrolytes without their top gates;
  blockers (the Sylgard-filled gap) cut the path;
* line drivers: data lines are DACs (ideal source behind ``dac_resistance``,
  12-bit quantised, 0..vref), scan lines GPIO pins (0 V or vref behind
  ``gpio_resistance``); a relay connects or floats each line (a floating line
  keeps only the ``isolation`` conductance to ground, which also fixes the
  potential of an all-floating network).

Simulation: modified nodal analysis (drivers as Norton equivalents, so the
unknowns are the node potentials only), sparse matrices, implicit **BDF2**
time stepping started by one backward-Euler step after every step boundary (the
topology switches there); one sparse LU per time step size (the driver-free
matrix, symmetric positive definite: symmetric ordering, no pivoting) and a
Woodbury low-rank update per distinct driver topology, both cached and reused.
With charge transfer (the default) each time step is nonlinear; the default solver
(``simulate(method="fast")``) runs Newton's method on the whole sparse network: every Newton
matrix ``G + alpha C / h + drivers + diag(gate conductances)`` is symmetric positive definite
with one sparsity pattern, ordered (minimum degree or a geometric nested dissection on the pixel
grid, whichever needs fewer flops) and analysed once per Crossbar, so an iteration is a compiled
numeric sparse LDL^T (numba; with the gap faces ~0.11 M flops at 12 x 12, 1.3 M at 24 x 24, where
minimum degree needed 18 M) and a solve; the factors are reused while Newton contracts more than 10 x per iteration (3 x in the transient), and
every gate is implicit. The numeric LDL^T follows precomputed row patterns of L (the position of every
entry, no elimination-tree walk), and after the first iteration of a time step a refactorisation is
**partial**: only the rows of L above the gates whose conductance changed (their elimination-tree
ancestors) are recomputed (the same factors; ~15 % less CPU at 24 x 24, where ~64 % of the work sits
in the last 100 rows, the top separators, which every gate reaches). Since 2026-12-17 (session 7) the transient
Newton keeps its factors across the sub-steps of a schedule step (a chord Newton, refactorised partially only
when an update shrinks less than 3 x), starts from the previous state after a switch (the driven lines moved to
their sources) and from the polynomial extrapolation of the last states inside a step (linear, quadratic, then
cubic), and shifts every pixel island (the stack between its two
gates) and every floating line by the 1-D solve of its own net current (:func:`_cluster_shift`): those nodes hang
from the rest only through gates in the sharp dead band, which the full Newton approached by ~w per iteration
(the ~30 iterations after each switch); it stops at 1e-7 V. At 24 x 24: 0.22 x the rows of L refactorised, 2.2 x less
CPU than the former Newton, within ~1e-7 V of it (docs/benchmarks/circuit.md). ``method="reference"`` keeps the former solver (below); the two agree
within ~5e-5 V on PS and DPA frames (tests), the reference's lag of the non-conducting gates.

Redox gate (the default pixel interface, :class:`RedoxGate`): each PPy / electrolyte
interface (two per pixel) is a charge transfer in series with its face's double layer and
reservoir, with a smooth **dead band** ``i = g * w * [softplus((eta - h) / w) - softplus((-eta - h) / w)]``:
the doping of a face moves only when the electrode is driven past its present state by more
than ``h`` (the redox hysteresis of PPy), so the charge stored behind the gates is the pixel's
**memory**: floating loops of pixels hold non-additive patterns. Beyond ``h`` the gate is
ohmic (``share * R_s / 2`` per face, the rest of ``R_s`` is the separator), so an isolated pixel
driven at ``level + 2 h`` is the foundation's pixel driven at ``level``. Its small-signal
conductance sits in the linear matrix; the rest is solved per time step by Newton's method (the
fast solver above; the reference solver: on the reduced system of the conducting interfaces,
:meth:`Crossbar._nl_solve`). In SPICE it is a
behavioural current source per interface with the same law. The former default, Butler-Volmer
charge transfer (:class:`ChargeTransfer`, :data:`CHARGE_TRANSFER`), is an option;
``charge_transfer=None`` gives the linear network.

Parameter choices (the paper's Section S2 / Fig. S7 values are not available):

* pixel elements: the foundation's :class:`~parmslab.actuator.ActuatorParams`;
* redox gate (:data:`REDOX_GATE`): ``share = 0.5`` and ``w = 0.01 V`` are assumptions; ``h = 0.25 V`` per
  face is **fitted** (2026-12-19, :func:`table1_fit`): on the grid h = 0.150 ... 0.300 V in steps of
  0.025 V, each point with its own sheet resistance fitted to Fig. S7, the least RMS deviation from the 14
  cells of Table 1 among the points that give every ordering the paper reports (PS below DPA for I and
  II, DPA below PS for III, blockers lower every PS error, IV impossible by DPA): a constrained
  least-squares fit of one global parameter. RMS 7.7 / 7.5 / 7.6 / 7.9 / **8.3** / 8.7 / 9.2 % for
  h = 0.150 ... 0.300 V; below 0.25 V blockers raise Demo IV's PS error (by <= 0.1 %) and at 0.20 V also
  Demo I's, at 0.30 V DPA beats PS on Demo I. The former default (h = 0.15 V, fitted without the
  orderings and with the one-pixel Fig. S7 reading) had RMS 8.5 % and blockers raised IV. The
  calibrated overdrive is then ``2 h = 0.50 V`` (:meth:`Crossbar.level_offset`), with which an
  isolated pixel follows the foundation's ``V_1`` within 0.013 V through 3 s steps of 0.2..1 V and
  30 s floating (the former Butler-Volmer default needed 0.70 V and was 0.09 V off at 0.2 V).
  The 0.25 V per face is within the 0.1-0.4 V by which the oxidation and reduction waves of PPy stay
  apart at slow scan rates (Heinze et al., Chem. Rev. 2010; an assumption for this film: the shipped
  strip data were made without it). Table 1 depends on ``w`` too (not fitted);
* lateral ionic conductance: **not fitted**, the wet separator across the gap
  (:func:`separator_lateral_conductance`: 5.5 mS/cm x 0.70^1.5 x 90 um x 7.5 mm / 1.5 mm =
  0.145 mS, 1/120 of a pixel's ``1 / R_s``; 0.29 mS for each half gap to the gap node);
* gap faces: **not fitted**, the foundation's areal circuit on ``pixel * gap`` (11.25 mm^2:
  11.7 mF); its ``R_s / 2`` (146 ohm) and reservoir time (``R_2 C_2`` = 4 s) are short next to the
  2 x 3.4 kohm lateral path that charges it (~30 s), so they are lumped away (one node per gap);
* blocker factor (:data:`BLOCKER_FACTOR`): **fitted** (with the former gate, h = 0.15 V; not re-fitted), one global least-squares fit to the 7
  blocker cells of Table 1 on 0 / 0.01 / 0.03 / 0.1 / 0.3 / 1 (RMS 9.94 / 9.95 / 9.98 / 10.04 / 10.15 /
  10.18 %): minimum at the bound; 0.01 is kept (no lateral link at all stops ngspice). Re-checked with
  h = 0.25 V (2026-12-19): RMS over the 7 blocker cells 8.15 / 8.15 / 8.16 / 8.17 / 8.19 / 8.13 % for
  0 / 0.003 / 0.01 / 0.03 / 0.1 / 0.3, flat (undetermined), every ordering held at each: kept;
* ``sheet_resistance``: **fitted** (:func:`fit_sheet_resistance`) so that the far pixel
  gets 79.6 % of the contact voltage in the Fig. S7 protocol (:func:`ir_drop_map`, every pixel at
  1 V at once, the literal reading of "we applied 1 V to each pixel of a PARMS array"): 0.734 ohm/sq
  (a few 100 nm of Pt/Pd). One pixel at a time (``protocol="pixel"``, the former reading) the far
  pixel of the default device gets 92 %; that reading fits Table 1 worse at every h tried
  (RMS 8.5 / 9.1 / 10.2 / 11.8 % at h = 0.15 / 0.20 / 0.25 / 0.30 V, against 7.7 / 7.6 / 8.3 / 9.2 %).

Table 1 with the defaults (:func:`table1_study`, notebook 02; without / with blockers, % of full
scale; paper in brackets): I DPA 4.7 / 3.2 (16.4 / 13.4), PS 2.1 / 1.8 (5.9 / 3.8); II DPA 13.2 / 12.6
(22.8 / 15.3), PS 3.8 / 2.9 (5.6 / 4.1); III DPA 0.6 / 0.4 (11.7 / 2.0), PS 22.7 / 22.3 (15.6 / 9.2);
IV PS 24.4 / 24.3 (33.1 / 11.1). Every ordering of the paper holds (:func:`paper_orderings`); not
reproduced: the size of the blocker effect on the many-pixel demos (III and IV: <= 0.4 %, the paper
30-65 %), and Demo III's PS error stays above the paper's. Where the PS errors come from
(:func:`ps_error_budget`: the frame against each pixel alone, booked per pixel to its own step or to
the other steps of either round; per pixel the terms add up, their means of |.| in % of full scale do
not; without / with blockers; total | isolated pixel | own write | crosstalk of the positive |
negative round): I 2.1 / 1.8 | 0.8 | 0.1 | 1.2 / 0.9 | 0.1 / 0.0; II 3.8 / 2.9 | 1.6 | 0.1 |
1.3 / 1.0 | 1.3 / 0.9; III 22.7 / 22.3 | 17.0 (3 s reach 85 % of the level, then the reservoir
``R_2 C_2`` takes a further ~13 % while the other rows are written) | 6.5 / 6.0 (six data lines
driven at once: IR drop along the scan line, which the Fig. S7 fraction of each pixel does not
describe) | 0.6 / 0.5 | 0.2 / 0.2; IV 24.4 / 24.3 | 9.0 | 3.7 / 3.7 | 3.5 / 3.4 | **12.3 / 12.9**.
The dead band holds the sneak paths of few-pixel patterns (a chain of three pixels, six gates, holds
6 h = 1.5 V), so the crosstalk of Demos I and II is in part the lateral path, which blockers cut
(Demo II -23 %). Demo IV's largest term is the negative round: with the scan line at 5 V the
floating lines sit near the driven data lines and the held pixels of the saddle, whose loops differ
by up to ~2 V, are rewritten through them: an electronic path no ionic blocker cuts. Former model
(h = 0.15 V, session 9), why no lateral conductance gives the paper's blocker effect: scaling it by
10 / 100 / 1000 gave IV 30.2 / 29.7 / 36.1 -> 30.8 / 30.7 / 30.2 and III 26.1 / 19.6 / 13.9 -> 26.1 /
26.8 / 26.1 (strong lateral coupling *lowers* III's error: it spreads each column strip's level along
the strip). The paper's two rows are two devices, and the model attributes most of their difference to
something a network of these elements does not hold (device-to-device variation is the simplest
reading).
``gap_faces=False`` gives the former network (direct electrolyte-to-electrolyte links).
The exploratory ``ion_threshold`` dead band (:data:`EXPLORATORY_THRESHOLD`) is kept as an
alternative (not exported to SPICE).
"""

from __future__ import annotations

import math
import subprocess
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Union

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray
from scipy.optimize import brentq

try:  # pragma: no cover - numba is a dependency; without it simulate() falls back to the reference solver
    import numba
    _HAVE_NUMBA = True
except Exception:  # pragma: no cover
    numba = None
    _HAVE_NUMBA = False

from .actuator import ActuatorParams, PixelCircuit
from .geometry import ArrayGeometry
from .scan import DAC_BITS, VREF, Schedule, Step

Array = NDArray[np.float64]

#: Fitted sheet resistance of an electrode line (Pt/Pd + PPy), ohm per square
#: (:func:`fit_sheet_resistance` on the default device; test_circuit re-fits it).
SHEET_RESISTANCE: float = 0.734
#: PVDF separator thickness, mm (Fig. 1D).
SEPARATOR_THICKNESS: float = 0.090
#: Ratio of diagonal (through the separator outside the pixels) to 4-neighbour conductance.
DIAGONAL_RATIO: float = 0.25
#: Factor on the lateral conductances where polymer blockers (Sylgard 184 filling
#: the pores) fill the gaps: **fitted** by least squares to the 7 blocker cells of Table 1 on the
#: grid 0 / 0.01 / 0.03 / 0.1 / 0.3 / 1 (RMS 9.94 / 9.95 / 9.98 / 10.04 / 10.15 / 10.18 %): the minimum is at the
#: bound, filled pores pass no ions within what Table 1 resolves (weakly determined). 0.01 (RMS 9.95 %)
#: is kept: with no lateral link at all the pixels' interior islands hang from the lines only
#: through the gates and ngspice stops at the first time point.
BLOCKER_FACTOR: float = 0.01


def lateral_conductance_estimate(geometry: ArrayGeometry, params: ActuatorParams,
                                 separator: float = SEPARATOR_THICKNESS) -> float:
    """Ionic conductance between the electrolytes of two 4-neighbour pixels, S.

    The separator's ionic resistivity is taken from the pixel's series resistance
    (``rho = r_s / t``, ohm*mm, with ``r_s`` the areal value, all of it attributed
    to the separator: an upper bound on rho, so a lower bound on the lateral
    conductance); the lateral path is one pitch long through a cross-section of
    ``t * pixel``: ``G = t**2 * pixel / (r_s * pitch)``. For the default device
    about 2 uS, i.e. ~10^4 times smaller than the pixel's own 1 / R_s.

    Parameters
    ----------
    geometry : ArrayGeometry
    params : ActuatorParams
    separator : float
        Separator thickness, mm.
    """
    t = _positive("separator (mm)", separator)
    return t * t * geometry.pixel / (params.r_s * geometry.pitch)


#: Bulk ionic conductivity of the paper's electrolyte (0.5 M LiTFSI in propylene carbonate), S/mm:
#: 5.5 mS/cm, a typical literature value for 0.5-1 M LiTFSI/PC at 25 degC (an assumption: not measured).
ELECTROLYTE_CONDUCTIVITY: float = 5.5e-4
#: Porosity of the Durapore HVLP PVDF membrane (manufacturer's 70 %).
SEPARATOR_POROSITY: float = 0.70


def separator_lateral_conductance(geometry: ArrayGeometry, sigma: float = ELECTROLYTE_CONDUCTIVITY,
                                  porosity: float = SEPARATOR_POROSITY,
                                  separator: float = SEPARATOR_THICKNESS) -> float:
    """Ionic conductance across the gap between two 4-neighbour pixels through the wet separator, S.

    ``G = sigma_eff * t * pixel / gap`` with ``sigma_eff = sigma * porosity**1.5`` (Bruggeman),
    ``t`` the separator thickness, ``pixel`` the facing edge length and ``gap`` the distance between
    the pixels. Default device: 5.5 mS/cm * 0.70**1.5 = 3.2 mS/cm, 90 um, 7.5 mm / 1.5 mm:
    **0.145 mS** (about 1/120 of a pixel's ``1 / R_s``).

    Examples
    --------
    >>> round(separator_lateral_conductance(ArrayGeometry()) * 1e3, 3)
    0.145
    """
    s_ = _positive("sigma (S/mm)", sigma)
    if not (0.0 < porosity <= 1.0):
        raise ValueError(f"porosity must be in (0, 1], got {porosity!r}")
    t = _positive("separator (mm)", separator)
    # a gapless array: the path is taken at least as long as the separator is thick
    return s_ * porosity ** 1.5 * t * geometry.pixel / max(geometry.gap, t)


#: Fraction of the applied voltage the far pixel gets in the paper's Fig. S7.
FAR_PIXEL_FRACTION: float = 0.796

#: Exploratory variant (not the default): ionic dead band, V, and lateral conductance, S,
#: picked from a grid over V_th in 0.25..0.45 V and G in 0.5..4 mS against the 14
#: Table 1 cells (RMS 6.3-7.7 % over the whole grid, 6.6 % here: weakly determined;
#: Demo III's PS error and Demo IV's blocker effect are not reproduced at any point).
#: ``Crossbar(ion_threshold=EXPLORATORY_THRESHOLD, lateral_conductance=EXPLORATORY_LATERAL)``.
EXPLORATORY_THRESHOLD: float = 0.40
EXPLORATORY_LATERAL: float = 2.0e-3


#: Thermal voltage used by ngspice's diode model at its default 27 degC, V.
SPICE_VT: float = 1.380649e-23 * 300.15 / 1.602176634e-19


@dataclass(frozen=True)
class ChargeTransfer:
    """Faradaic charge transfer of a PPy / electrolyte interface (Butler-Volmer, symmetric).

    ``i = i0 * 2 sinh(eta / (2 v_t))`` with ``i0 = j0 * area`` and ``eta`` the
    overpotential across the interface. Each pixel has two interfaces (one per
    face), each in series with its double layer. Small overpotentials pass almost
    no current (small-signal resistance ``v_t / i0``), large ones pass it with a
    Tafel slope of ``2 v_t ln 10`` per decade; in SPICE it is exactly a pair of
    antiparallel ideal diodes (``IS = i0``, ``N = 2 v_t / V_T``).

    Parameters
    ----------
    j0 : float
        Exchange current density, A/mm^2.
    v_t : float
        Effective thermal voltage ``n k T / e`` of the transfer, V (kT/e = 25.7 mV
        at room temperature; ``n`` > 1 lumps the distribution of redox sites of PPy).
    """

    j0: float
    v_t: float

    def __post_init__(self) -> None:
        for f, lo, hi in (("j0", 0.0, 1.0), ("v_t", 1e-3, 1.0)):
            v = getattr(self, f)
            if not isinstance(v, (int, float, np.floating)) or not math.isfinite(v) or not (lo < v <= hi):
                raise ValueError(f"ChargeTransfer.{f} must be in ({lo}, {hi}], got {v!r}")

    def current(self, eta: Array, area: float) -> Array:
        """Current, A, through one interface of ``area`` mm^2 at overpotential ``eta``, V."""
        return 2.0 * self.j0 * area * np.sinh(np.clip(np.asarray(eta, float) / (2 * self.v_t), -60, 60))


def _sigmoid(x: Array) -> Array:
    return 0.5 * (1.0 + np.tanh(0.5 * np.asarray(x, float)))


@dataclass(frozen=True)
class RedoxGate:
    """Redox charge transfer into a PPy face with hysteresis (a smooth play): the default pixel interface.

    The charge of each PPy face (its double layer and redox capacitance, the
    foundation's ``C_1 || R_p || (R_2 + C_2)`` halves) is reached through the face's
    charge-transfer element, whose current at overpotential ``eta`` is

        ``i = g * (eta - h * tanh(eta / h))``,   ``g = 2 / (share * R_s)``,

    a smooth dead band of half-width ``h``: ``i ~ g eta^3 / (3 h^2)`` below ``h``
    (charge stays where it is: the pixel has memory), ``i ~ g (eta - h)`` beyond it
    (ohmic, the charge-transfer part ``share * R_s / 2`` of the series resistance).
    This is the smallest description of the redox hysteresis of PPy (the separation of its
    oxidation and reduction waves that does not close at slow scan rates; Heinze et al.,
    Chem. Rev. 2010; Otero's conformational relaxation): the doping level of a
    face moves only when the electrode is driven past it by more than about ``h``.
    With ``h -> 0`` the pixel is exactly the foundation's linear pixel.

    Parameters
    ----------
    threshold : float
        Half-width ``h`` of the dead band per interface, V (two interfaces per pixel).
    share : float
        Fraction of the foundation's ``R_s`` that sits in the two interfaces when they
        conduct, in (0, 1); the rest is the separator's ionic resistance.
    """

    threshold: float
    share: float = 0.5
    width: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.width, (int, float, np.floating)) or not (0.0 <= self.width <= 0.2):
            raise ValueError(f"RedoxGate.width must be in [0, 0.2] V, got {self.width!r}")
        for f, lo, hi in (("threshold", 0.0, 1.0), ("share", 0.0, 0.999)):
            v = getattr(self, f)
            if not isinstance(v, (int, float, np.floating)) or not math.isfinite(v) or not (lo < v <= hi):
                raise ValueError(f"RedoxGate.{f} must be in ({lo}, {hi}], got {v!r}")

    def current(self, eta: Array, r_s: float) -> Array:
        """Current, A, through one interface of a pixel of series resistance ``r_s`` ohm at ``eta`` V."""
        g = 2.0 / (self.share * r_s)
        e = np.asarray(eta, float)
        return g * (e - self.bounded(e))

    def conductance(self, eta: Array, r_s: float) -> Array:
        """Differential conductance ``di / d eta``, S, of one interface."""
        g = 2.0 / (self.share * r_s)
        h, w = self.threshold, self.width
        e = np.asarray(eta, float)
        if w == 0:
            return g * np.tanh(e / h) ** 2
        return g * (_sigmoid((e - h) / w) + _sigmoid((-e - h) / w))

    def bounded(self, eta: Array) -> Array:
        """``eta - i / g``: the bounded part of the law (within ``[-h, h]``), V."""
        h, w = self.threshold, self.width
        e = np.asarray(eta, float)
        if w == 0:
            return h * np.tanh(e / h)
        # smooth dead band: i / g = w * [softplus((eta - h) / w) - softplus((-eta - h) / w)]
        return e - w * (np.logaddexp(0.0, (e - h) / w) - np.logaddexp(0.0, (-e - h) / w))


#: An interface whose small-signal conductance exceeds G_ON / R_s is solved implicitly (Newton);
#: the others carry their current explicitly (lagged by one time step): see Crossbar._nl_solve.
G_ON: float = 0.02

#: Default pixel interface: the redox gate (threshold fitted, see notebook 02).
REDOX_GATE: RedoxGate = RedoxGate(threshold=0.25, share=0.5, width=0.01)
#: The former default (Butler-Volmer charge transfer), kept as an option.
CHARGE_TRANSFER: ChargeTransfer = ChargeTransfer(j0=1.0e-7, v_t=round(SPICE_VT, 5))
#: Default lateral ionic conductance between 4-neighbour pixels without blockers, S: the wet
#: separator across the gap (:func:`separator_lateral_conductance` of the default device, not fitted).
LATERAL_CONDUCTANCE: float = 1.45e-4


def default_lateral_conductance(geometry: ArrayGeometry) -> float:
    """The default lateral conductance of a geometry, S: :data:`LATERAL_CONDUCTANCE` scaled as the
    wet separator's path (:func:`separator_lateral_conductance`: facing edge ``pixel`` over ``gap``,
    the gap taken at least as long as the separator is thick), so the paper's device gets the constant
    exactly and a finer or coarser array its own path. Before 2026-12-23 every geometry got the constant.

    Examples
    --------
    >>> default_lateral_conductance(ArrayGeometry()) == LATERAL_CONDUCTANCE
    True
    >>> round(default_lateral_conductance(ArrayGeometry(pixel=3.75, gap=0.75)) / LATERAL_CONDUCTANCE, 6)
    1.0
    >>> round(default_lateral_conductance(ArrayGeometry(pixel=7.5, gap=3.0)) / LATERAL_CONDUCTANCE, 6)
    0.5
    """
    ref = ArrayGeometry()
    if geometry.pixel == ref.pixel and geometry.gap == ref.gap:
        return LATERAL_CONDUCTANCE
    gap = max(geometry.gap, SEPARATOR_THICKNESS)     # a gapless array: at least the separator's thickness
    return LATERAL_CONDUCTANCE * (geometry.pixel / gap) / (ref.pixel / ref.gap)


# ====================================================================== fast path: sparse LDL^T Newton
# The redox-gate network is linear except the gates, and the matrix of every Newton iteration
# (G + alpha C / h + drivers + the gates' differential conductances) is symmetric positive definite
# with ONE sparsity pattern for all topologies (drivers and gates only change values on existing
# entries). So the fast path orders and analyses that pattern once per Crossbar (minimum degree, an
# elimination tree) and, per Newton iteration, refactorises only the numbers: an up-looking sparse
# LDL^T (T. Davis' LDL algorithm) compiled with numba, ~12 k flops for 6 x 6 and ~0.3 M for 12 x 12,
# against 0.25 M / 16 M for the dense Newton on the gates of the reference path.

def _ldl_symbolic_py(n, Ap, Ai, Lp, Parent, Lnz, Flag):
    """Elimination tree and column counts of L for the upper triangle (CSC ``Ap``, ``Ai``) of a permuted SPD matrix."""
    for k in range(n):
        Parent[k] = -1
        Flag[k] = k
        Lnz[k] = 0
        for p in range(Ap[k], Ap[k + 1]):
            i = Ai[p]
            if i < k:
                while Flag[i] != k:
                    if Parent[i] == -1:
                        Parent[i] = k
                    Lnz[i] += 1
                    Flag[i] = k
                    i = Parent[i]
    Lp[0] = 0
    for k in range(n):
        Lp[k + 1] = Lp[k] + Lnz[k]


def _ereach_py(k, Ap, Ai, Parent, Flag, Pattern, n):
    """Non-zero pattern of row ``k`` of L: the elimination-tree reach of the upper entries of column
    ``k`` (CSparse's ``cs_ereach``), left in ``Pattern[top:n]`` in topological order; returns ``top``."""
    top = n
    Flag[k] = k
    for p in range(Ap[k], Ap[k + 1]):
        i = Ai[p]
        if i < k:
            ln = 0
            while Flag[i] != k:
                Pattern[ln] = i
                ln += 1
                Flag[i] = k
                i = Parent[i]
            while ln > 0:
                top -= 1
                ln -= 1
                Pattern[top] = Pattern[ln]
    return top


def _ldl_numeric_py(n, Ap, Ai, Ax, Lp, Parent, Lnz, Li, Lx, D, Y, Pattern, Flag):
    """Numeric LDL^T of the matrix whose upper triangle is (Ap, Ai, Ax); False on a pivot lost to rounding."""
    for k in range(n):
        Y[k] = 0.0
        Lnz[k] = 0
        top = _ereach(k, Ap, Ai, Parent, Flag, Pattern, n)
        for p in range(Ap[k], Ap[k + 1]):
            if Ai[p] <= k:
                Y[Ai[p]] += Ax[p]
        D[k] = Y[k]
        akk = Y[k]
        Y[k] = 0.0
        while top < n:
            i = Pattern[top]
            top += 1
            yi = Y[i]
            Y[i] = 0.0
            p2 = Lp[i] + Lnz[i]
            for p in range(Lp[i], p2):
                Y[Li[p]] -= Lx[p] * yi
            l_ki = yi / D[i]
            D[k] -= l_ki * yi
            Li[p2] = k
            Lx[p2] = l_ki
            Lnz[i] += 1
        if D[k] <= 1e-13 * akk:      # no correct digit left (e.g. ideal lines, 1e9 S, beside a 1 nS float)
            return False
    return True


def _ldl_rows_py(n, Ap, Ai, Lp, Parent, Rp, Ri, Rpos, Li, Lnz, Flag, Pattern):
    """Row patterns of L (in the up-looking order) and the position of every ``L[k, i]`` in ``Lx``.

    Fills ``Rp`` (n + 1), ``Ri`` / ``Rpos`` (nnz(L)): row ``k`` of L has its entries in the columns
    ``Ri[Rp[k]:Rp[k + 1]]`` (a topological order of the elimination tree, as the numeric
    factorisation visits them), stored at ``Lx[Rpos[...]]``; and ``Li`` (the row of every entry).
    """
    q = 0
    for k in range(n):
        Lnz[k] = 0
    for k in range(n):
        Rp[k] = q
        top = _ereach(k, Ap, Ai, Parent, Flag, Pattern, n)
        while top < n:
            i = Pattern[top]
            top += 1
            p2 = Lp[i] + Lnz[i]
            Li[p2] = k
            Ri[q] = i
            Rpos[q] = p2
            q += 1
            Lnz[i] += 1
    Rp[n] = q


def _ldl_rows_numeric_py(n, Ap, Ai, Ax, Lp, Li, Lx, D, Y, Rp, Ri, Rpos, mark, partial):
    """Numeric LDL^T on the precomputed row patterns (:func:`_ldl_rows`); False on a pivot lost to rounding.

    ``partial``: recompute only the rows ``k`` with ``mark[k]`` (a set closed under elimination-tree
    ancestors: the rows whose entries changed and everything that depends on them; the other rows of
    L and D are still those of the matrix), clearing the marks. ``Y`` is zero on entry and on exit.
    """
    ok = True
    for k in range(n):
        if partial:
            if mark[k] == 0:
                continue
            mark[k] = 0
        if not ok:
            continue
        for p in range(Ap[k], Ap[k + 1]):
            Y[Ai[p]] += Ax[p]
        dk = Y[k]
        akk = dk
        Y[k] = 0.0
        for q in range(Rp[k], Rp[k + 1]):
            i = Ri[q]
            p2 = Rpos[q]
            yi = Y[i]
            Y[i] = 0.0
            for p in range(Lp[i], p2):
                Y[Li[p]] -= Lx[p] * yi
            l_ki = yi / D[i]
            dk -= l_ki * yi
            Lx[p2] = l_ki
        D[k] = dk
        if dk <= 1e-13 * akk:      # no correct digit left (e.g. ideal lines, 1e9 S, beside a 1 nS float)
            ok = False
            for i in range(n):
                Y[i] = 0.0
    return ok


def _ldl_solve_py(n, Lp, Li, Lx, D, X):
    """Solve ``L D L^T y = X`` in place."""
    for j in range(n):
        xj = X[j]
        for p in range(Lp[j], Lp[j + 1]):
            X[Li[p]] -= Lx[p] * xj
    for j in range(n):
        X[j] /= D[j]
    for j in range(n - 1, -1, -1):
        s = X[j]
        for p in range(Lp[j], Lp[j + 1]):
            s -= Lx[p] * X[Li[p]]
        X[j] = s


def _symv_py(n, Ap, Ai, Ax, x, y):
    """``y = A x`` for the symmetric matrix stored as its upper triangle (CSC)."""
    for k in range(n):
        y[k] = 0.0
    for k in range(n):
        xk = x[k]
        acc = 0.0
        for p in range(Ap[k], Ap[k + 1]):
            i = Ai[p]
            a = Ax[p]
            if i == k:
                acc += a * xk
            else:
                acc += a * x[i]
                y[i] += a * xk
        y[k] += acc


def _gate_py(u, gg, g0, h, wd, kind, i0, a):
    """Nonlinear remainder of one interface's current and its derivative (kind 0: redox gate, 1: Butler-Volmer)."""
    if kind == 1:
        z = min(max(u / a, -60.0), 60.0)
        e = math.exp(z)
        return i0 * (e - 1.0 / e) - g0 * u, g0 * (0.5 * (e + 1.0 / e) - 1.0)
    if wd > 0.0:
        za = (u - h) / wd
        zb = (-u - h) / wd
        ea = math.exp(-abs(za))
        eb = math.exp(-abs(zb))
        spa = max(za, 0.0) + math.log1p(ea)
        spb = max(zb, 0.0) + math.log1p(eb)
        siga = 1.0 / (1.0 + ea) if za >= 0.0 else ea / (1.0 + ea)
        sigb = 1.0 / (1.0 + eb) if zb >= 0.0 else eb / (1.0 + eb)
        return gg * wd * (spa - spb) - g0 * u, gg * (siga + sigb) - g0
    th = math.tanh(u / h)
    return gg * (u - h * th) - g0 * u, gg * th * th - g0


def _gate_change_py(j, dd, J, pos_pp, pos_qq, pos_pq, gp, gq, mark, Parent, count):
    """Add gate ``j``'s conductance change ``dd`` (S) to the factorised matrix ``J`` and mark the rows of
    L that depend on it (the elimination-tree ancestors of its two nodes) for a partial refactorisation;
    ``count[3]`` += rows marked."""
    J[pos_pp[j]] += dd
    J[pos_qq[j]] += dd
    J[pos_pq[j]] -= dd
    for e in range(2):
        i = gp[j] if e == 0 else gq[j]
        while i != -1 and mark[i] == 0:
            mark[i] = 1
            count[3] += 1
            i = Parent[i]


def _residual_py(n, Ap, Ai, Aval, rhs, x, gp, gq, gg, g0, h, wd, kind, i0, a, r):
    """``r = A x + E F(E^T x) - rhs``, the residual of the Newton system (currents leaving each node, A)."""
    _symv(n, Ap, Ai, Aval, x, r)
    for k in range(n):
        r[k] -= rhs[k]
    for j in range(gp.size):
        f, df = _gate(x[gp[j]] - x[gq[j]], gg, g0, h, wd, kind, i0, a)
        r[gp[j]] += f
        r[gq[j]] -= f


def _cluster_g_py(n, Ap, Ai, Aval, cid, cg):
    """``cg[c]`` = the sum of the entries of the matrix over cluster ``c``'s nodes (``cid``: cluster of each node or
    -1): the conductance, S, that a common shift of the cluster sees through the linear network."""
    for c in range(cg.size):
        cg[c] = 0.0
    for k in range(n):
        ck = cid[k]
        if ck < 0:
            continue
        for p in range(Ap[k], Ap[k + 1]):
            if cid[Ai[p]] == ck:
                cg[ck] += Aval[p] if Ai[p] == k else 2.0 * Aval[p]


def _cluster_shift_py(x, r, c0, c1, cptr, cnodes, gptr, cgate, csign, cg, gp, gq, gg, g0, h, wd, kind, i0, a,
                      skip):
    """Shift each cluster ``c0 <= c < c1`` (its nodes ``cnodes[cptr[c]:cptr[c + 1]]``) by the common potential that
    zeroes its net current, all other nodes held (a 1-D monotone equation: the residual ``r`` summed over the
    cluster, plus ``cg[c]`` per volt, plus its boundary gates ``cgate`` entering with ``csign`` +1 at their p
    node, -1 at their q node); safeguarded Newton with bisection. Returns the largest shift, V.

    The clusters are the pixel islands between their two gates and the floating lines: nodes that hang from
    the rest only through gates in the dead band, where the full Newton converges by ~w per iteration."""
    big = 0.0
    for c in range(c0, c1):
        R0 = 0.0
        for q in range(cptr[c], cptr[c + 1]):
            R0 += r[cnodes[q]]
        if abs(R0) < skip * cg[c]:
            continue                        # the Newton step solved it already (within skip, V; cg <= the slope)
        for q in range(gptr[c], gptr[c + 1]):
            j = cgate[q]
            f, df = _gate(x[gp[j]] - x[gq[j]], gg, g0, h, wd, kind, i0, a)
            R0 -= csign[q] * f
        d = 0.0
        lo, hi = -math.inf, math.inf
        for it in range(60):
            R = R0 + cg[c] * d
            dR = cg[c]
            for q in range(gptr[c], gptr[c + 1]):
                j = cgate[q]
                sg = csign[q]
                f, df = _gate(x[gp[j]] - x[gq[j]] + sg * d, gg, g0, h, wd, kind, i0, a)
                R += sg * f
                dR += df
            if it == 0 and abs(R) < skip * dR:
                break
            if R < 0.0:
                lo = max(lo, d)
            elif R > 0.0:
                hi = min(hi, d)
            else:
                break
            dn = d - R / dR if dR > 0.0 else d - math.copysign(0.1, R)
            if not (lo < dn < hi):
                if lo > -math.inf and hi < math.inf:
                    dn = 0.5 * (lo + hi)
                elif lo > -math.inf:
                    dn = lo + 2.0 * max(0.01, abs(lo))
                else:
                    dn = hi - 2.0 * max(0.01, abs(hi))
            dn = min(max(dn, -2.0), 2.0)
            step = abs(dn - d)
            d = dn
            if step < 1e-12:
                break
        for q in range(cptr[c], cptr[c + 1]):
            x[cnodes[q]] += d
        if abs(d) > big:
            big = abs(d)
    return big


def _newton_py(n, Ap, Ai, Aval, rhs, x, gp, gq, pos_pp, pos_qq, pos_pq, gg, g0, h, wd, kind, i0, a, lim,
               tol, maxit, theta, fresh, lazy, Lp, Parent, Li, Lx, D, Y, Rp, Ri, Rpos, mark, dfF, tolg, J, r,
               count, cptr, cnodes, gptr, cgate, csign, cg, nlines, cthr, crate):
    """Newton's method on ``A x + E F(E^T x) = rhs`` (the full sparse system), in place on ``x``.

    The matrix ``A + E diag(F'(E^T x)) E^T`` is factorised (numeric LDL^T only) in full at the first
    iteration if ``fresh`` (``A`` changed); otherwise at the first iteration (unless ``lazy``: then the
    last factors are tried first) and whenever the update
    shrinks by less than ``theta`` per iteration it is refactorised **partially**: only the gates whose
    conductance moved by more than ``tolg`` (S) since the factors were made enter (``J`` and ``dfF``
    hold the factorised matrix and those conductances), and only the rows of L that depend on them
    (their elimination-tree ancestors) are recomputed; the smaller changes stay out of the Jacobian
    (a simplified Newton step, which the ``theta`` test watches). Stops when the update, or its
    estimated remainder ``d rho / (1 - rho)``, is below ``tol`` (V); a first update of a lazy call also
    by the contraction rate ``crate[0]`` of the last iterations (kept across calls; empty: off). While the
    update exceeds ``cthr`` (V), the clusters (``cptr`` ... ``cg``: the floating lines, the first ``nlines``,
    then the pixel islands) are shifted by their 1-D solves (:func:`_cluster_shift`). Returns the
    iterations (-1: zero pivot); ``count`` += [iterations, full factorisations, partial ones, rows recomputed].
    """
    m = gp.size
    refac = fresh or not lazy
    full = fresh
    dprev = 0.0
    for it in range(maxit):
        _symv(n, Ap, Ai, Aval, x, r)
        for k in range(n):
            r[k] -= rhs[k]
        if refac and full:
            for k in range(Aval.size):
                J[k] = Aval[k]
        nch = 0
        for j in range(m):
            f, df = _gate(x[gp[j]] - x[gq[j]], gg, g0, h, wd, kind, i0, a)
            r[gp[j]] += f
            r[gq[j]] -= f
            if refac:
                if full:
                    J[pos_pp[j]] += df
                    J[pos_qq[j]] += df
                    J[pos_pq[j]] -= df
                    dfF[j] = df
                else:
                    dd = df - dfF[j]
                    if abs(dd) > tolg:
                        _gate_change(j, dd, J, pos_pp, pos_qq, pos_pq, gp, gq, mark, Parent, count)
                        dfF[j] = df
                        nch += 1
        if refac and not full and nch == 0 and it > 0:
            # Newton slowed down with every gate change below tolg: take them all in
            for j in range(m):
                f, df = _gate(x[gp[j]] - x[gq[j]], gg, g0, h, wd, kind, i0, a)
                dd = df - dfF[j]
                if dd != 0.0:
                    _gate_change(j, dd, J, pos_pp, pos_qq, pos_pq, gp, gq, mark, Parent, count)
                    dfF[j] = df
                    nch += 1
        if refac and (full or nch > 0):
            count[1 if full else 2] += 1
            if full:
                count[3] += n
            if not _ldl_rows_numeric(n, Ap, Ai, J, Lp, Li, Lx, D, Y, Rp, Ri, Rpos, mark, not full):
                return -1
        full = False
        count[0] += 1
        _ldl_solve(n, Lp, Li, Lx, D, r)              # r is now -dx
        big = 0.0
        for j in range(m):
            du = abs(r[gp[j]] - r[gq[j]])
            if du > big:
                big = du
        s = 1.0 if big <= lim else lim / big
        dmax = 0.0
        for k in range(n):
            d = s * r[k]
            x[k] -= d
            if abs(d) > dmax:
                dmax = abs(d)
        if dmax < tol:
            return it + 1
        if it == 0 and not fresh and lazy and s == 1.0 and crate.size > 0 and 0.0 < crate[0] < 1.0 and \
                dmax * crate[0] / (1.0 - crate[0]) < tol:
            return 1            # the remainder at the contraction rate of the last iterations (CVODE's crate)
        if cg.size > 0 and dmax > cthr:
            # the islands hanging from dead-band gates (floating lines, then the pixel islands): each shifted
            # by the 1-D solve of its own net current, which Newton otherwise approaches by ~w per iteration
            if nlines > 0:
                _residual(n, Ap, Ai, Aval, rhs, x, gp, gq, gg, g0, h, wd, kind, i0, a, r)
                _cluster_shift(x, r, 0, nlines, cptr, cnodes, gptr, cgate, csign, cg, gp, gq, gg, g0, h, wd, kind,
                               i0, a, 0.1 * cthr)
            if nlines < cg.size:
                _residual(n, Ap, Ai, Aval, rhs, x, gp, gq, gg, g0, h, wd, kind, i0, a, r)
                _cluster_shift(x, r, nlines, cg.size, cptr, cnodes, gptr, cgate, csign, cg, gp, gq, gg, g0, h, wd,
                               kind, i0, a, 0.1 * cthr)
        refac = False
        if it > 0 and s == 1.0:
            rho = dmax / dprev
            if crate.size > 0:
                crate[0] = max(0.3 * crate[0], rho)
            if rho < 1.0 and dmax * rho / (1.0 - rho) < tol:
                return it + 1
            if rho > 0.5 and dmax < 1e3 * tol:     # stalled at the rounding floor (nearly floating islands)
                return it + 1
            refac = rho > theta
        elif s < 1.0:
            refac = True
        dprev = dmax
    # at the rounding floor (nearly floating islands, e.g. the DC solve of ir_drop_map) accept 1000 tol
    return maxit if dprev < 1e3 * tol else -2


def _run_step_py(n, Ap, Ai, A1, A2, Cval, b, x1, x0, nsub, h, gp, gq, pos_pp, pos_qq, pos_pq, gg, g0, hth, wd,
                 kind, i0, a, lim, tol, maxit, theta, reuse, Lp, Parent, Li, Lx, D, Y, Rp, Ri, Rpos, mark, tolg,
                 ia, ib, ic, id_, pads, pix_out, pad_out, iters, cptr, cnodes, gptr, cgate, csign, cid, nlines, cthr,
                 predict, shift0):
    """One schedule step: a backward-Euler sub-step (matrix values ``A1``) then ``nsub - 1`` BDF2 ones (``A2``).

    ``x1`` (in/out) the state, ``x0`` (in/out) the one before; pixel voltages
    ``x[ia] - x[ib] + x[ic] - x[id_]`` and pad potentials written per sub-step. Newton starts from the
    previous state plus ``shift0`` at the first sub-step and, with ``predict`` (1: up to quadratic, 2: up to
    cubic), from the previous state at the second (the topology switched just before: extrapolating across
    it doubles the jump of the lines), then from the linear, quadratic (and cubic) extrapolation of the
    last states; ``predict = 0``: the linear one from the second sub-step on (the former predictor).
    Clusters (:func:`_cluster_shift`): ``cid`` the cluster of each node or -1; ``cptr`` empty for none.
    """
    J = np.empty(A1.size)
    dfF = np.empty(gp.size)
    r = np.empty(n)
    rhs = np.empty(n)
    hist = np.empty(n)
    x = np.empty(n)
    xm = np.empty(n)
    xmm = np.empty(n)
    crate = np.zeros(1 if predict else 0)
    m = cptr.size - 1 if cptr.size > 0 else 0
    cg1 = np.zeros(m)
    cg2 = np.zeros(m)
    if m > 0:
        _cluster_g(n, Ap, Ai, A1, cid, cg1)
        _cluster_g(n, Ap, Ai, A2, cid, cg2)
    for k in range(nsub):
        if k == 0:
            for i in range(n):
                hist[i] = x1[i] / h
                x[i] = x1[i] + shift0[i]
        else:
            for i in range(n):
                hist[i] = (2.0 * x1[i] - 0.5 * x0[i]) / h
                if predict and k == 1:
                    x[i] = x1[i]
                elif predict >= 2 and k >= 4:
                    x[i] = 4.0 * x1[i] - 6.0 * x0[i] + 4.0 * xm[i] - xmm[i]
                elif predict and k >= 3:
                    x[i] = 3.0 * x1[i] - 3.0 * x0[i] + xm[i]
                else:
                    x[i] = 2.0 * x1[i] - x0[i]
        _symv(n, Ap, Ai, Cval, hist, rhs)
        for i in range(n):
            rhs[i] += b[i]
        Ak = A1 if k == 0 else A2
        fresh = k <= 1 or not reuse          # the matrix changed (new step, or BE -> BDF2)
        cgk = cg1 if k == 0 else cg2
        it = _newton(n, Ap, Ai, Ak, rhs, x, gp, gq, pos_pp, pos_qq, pos_pq, gg, g0, hth, wd,
                     kind, i0, a, lim, tol, maxit, theta, fresh, reuse, Lp, Parent, Li, Lx, D, Y, Rp, Ri, Rpos, mark,
                     dfF, tolg, J, r, iters, cptr, cnodes, gptr, cgate, csign, cgk, nlines, cthr, crate)
        if it < 0:
            return it
        for i in range(n):
            xmm[i] = xm[i]
            xm[i] = x0[i]
            x0[i] = x1[i]
            x1[i] = x[i]
        for j in range(ia.size):
            pix_out[k, j] = x[ia[j]] - x[ib[j]] + x[ic[j]] - x[id_[j]]
        for j in range(pads.size):
            pad_out[k, j] = x[pads[j]]
    return 0


def _mmd_order(A) -> NDArray[np.int64]:
    """Minimum-degree elimination order of a small symmetric pattern (SuperLU's MMD on A^T + A)."""
    sub = sp.csc_matrix(A) + sp.identity(A.shape[0], format="csc")
    lu = spla.splu(sub, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options=dict(SymmetricMode=True))
    return np.argsort(lu.perm_c)


def _nested_dissection(A, xy: Array, leaf: int = 128) -> NDArray[np.int64]:
    """Geometric nested dissection of the symmetric pattern ``A`` with node positions ``xy`` (n, 2).

    Splits the node set at the median of its longer extent, takes as separator the smaller of the two
    sets of boundary nodes (nodes with a neighbour across), recurses on both sides and numbers the
    separator last; sets of at most ``leaf`` nodes are ordered by minimum degree.
    """
    P = sp.csr_matrix(A, copy=True)
    P.data[:] = 1.0
    out: list = []

    def rec(nodes):
        if nodes.size == 0:
            return
        c = xy[nodes]
        ext = c.max(0) - c.min(0)
        if nodes.size <= leaf or ext.max() == 0:
            out.append(nodes[_mmd_order(P[nodes][:, nodes])])
            return
        ax = int(np.argmax(ext))
        med = np.median(c[:, ax])
        left = c[:, ax] < med
        if left.all() or not left.any():
            left = c[:, ax] <= med
        L, R = nodes[left], nodes[~left]
        sL = L[np.asarray(P[L][:, R].sum(axis=1)).ravel() > 0]
        sR = R[np.asarray(P[R][:, L].sum(axis=1)).ravel() > 0]
        if sL.size <= sR.size:
            sep, L = sL, np.setdiff1d(L, sL)
        else:
            sep, R = sR, np.setdiff1d(R, sR)
        rec(L)
        rec(R)
        out.append(sep)

    rec(np.arange(A.shape[0]))
    return np.concatenate(out)


#: No clusters for the compiled Newton (cptr, cnodes, gptr, cgate, csign, cg, nlines, cthr).
_NO_CLUSTERS = (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64),
                np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0), 0, 0.0)
_NO_CRATE = np.zeros(0)


class _FastSolverError(RuntimeError):
    """The compiled Newton lost a pivot to rounding or did not converge (``method="auto"`` then uses the reference)."""


if _HAVE_NUMBA:  # pragma: no branch
    _jit = numba.njit(cache=True, nogil=True)
    _ereach = _jit(_ereach_py)
    _ldl_symbolic = _jit(_ldl_symbolic_py)
    _ldl_numeric = _jit(_ldl_numeric_py)
    _ldl_rows = _jit(_ldl_rows_py)
    _ldl_rows_numeric = _jit(_ldl_rows_numeric_py)
    _ldl_solve = _jit(_ldl_solve_py)
    _symv = _jit(_symv_py)
    _gate = _jit(_gate_py)
    _gate_change = _jit(_gate_change_py)
    _residual = _jit(_residual_py)
    _cluster_g = _jit(_cluster_g_py)
    _cluster_shift = _jit(_cluster_shift_py)
    _newton = _jit(_newton_py)
    _run_step = _jit(_run_step_py)
else:  # pragma: no cover - pure Python: correct but slow; method="auto" then uses the reference solver
    _ldl_symbolic, _ldl_numeric, _ldl_solve, _symv = _ldl_symbolic_py, _ldl_numeric_py, _ldl_solve_py, _symv_py
    _gate, _newton, _run_step, _gate_change = _gate_py, _newton_py, _run_step_py, _gate_change_py
    _ldl_rows, _ldl_rows_numeric, _ereach = _ldl_rows_py, _ldl_rows_numeric_py, _ereach_py
    _residual, _cluster_g, _cluster_shift = _residual_py, _cluster_g_py, _cluster_shift_py


@dataclass
class CrossbarState:
    """Full internal state of a crossbar: every node potential, V.

    Returned as :attr:`Trace.state` and accepted back as ``v0`` by
    :meth:`Crossbar.simulate`, so a device carries its state from frame to frame.
    """

    v: Array
    shape: tuple[int, int]
    t: float = 0.0
    ion_state: Optional[NDArray[np.int64]] = None   # dead-band states (-1, 0, +1) with ion_threshold > 0


@dataclass
class Trace:
    """Result of :meth:`Crossbar.simulate`.

    Attributes
    ----------
    t : (T,) array, s
        Sample times (every internal time step, and every step boundary).
    pixel : (T, rows, cols) array, V
        Pixel actuation voltages (the voltage on ``C_1``).
    final : (rows, cols) array, V
        Pixel voltages at the end of the schedule.
    line_currents : (T, rows + cols) array, A
        Current delivered by each driver into its line (rows then columns);
        0 while floating.
    state : CrossbarState
        Full internal state at the end (pass as ``v0`` to continue).
    step_index : (T,) int array
        Index of the schedule step each sample belongs to (-1 for t = 0).
    step_end : (n_steps, rows, cols) array, V
        Pixel voltages at the end of each step.
    """

    t: Array
    pixel: Array
    final: Array
    line_currents: Array
    state: CrossbarState
    step_index: NDArray[np.int64]
    step_end: Array


def _positive(name: str, v: float, allow_zero: bool = False) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a number, got {v!r}") from None
    if not math.isfinite(f) or f < 0 or (f == 0 and not allow_zero):
        raise ValueError(f"{name} must be finite and {'>= 0' if allow_zero else '> 0'}, got {v!r}")
    return f


class UncalibratedScheduleWarning(UserWarning):
    """A planner's schedule without the level offset a crossbar's interfaces need (:meth:`Crossbar.level_offset`)."""


class Crossbar:
    """Crossbar network of a PARMS array (pixels, electrode lines, lateral ionic paths, drivers).

    Parameters
    ----------
    geometry : ArrayGeometry, optional
        Array layout (mm); default the paper's 6 x 6 device.
    blockers : bool
        Polymer blockers in the gaps (lateral conductances times ``blocker_factor``).
    params : ActuatorParams, optional
        Areal actuator circuit; the pixel is ``params.circuit(pixel**2)``.
    sheet_resistance : float
        Electrode sheet resistance, ohm/sq (fitted to Fig. S7, :data:`SHEET_RESISTANCE`).
    lateral_conductance : float, optional
        Ionic conductance between 4-neighbour pixel electrolytes without blockers, S
        (default :func:`default_lateral_conductance` of the geometry: :data:`LATERAL_CONDUCTANCE`
        for the paper's device, scaled with the facing edge over the gap for others).
    diagonal_ratio : float
        Diagonal-neighbour conductance as a fraction of ``lateral_conductance``.
    blocker_factor : float
        Multiplier on lateral conductances with blockers, in [0, 1].
    dac_resistance, gpio_resistance : float
        Output resistance of a data-line DAC and a scan-line GPIO, incl. relay and wire, ohm.
    isolation : float
        Conductance of every line contact to ground (board leakage), S; keeps a
        fully floating network well posed.
    dt : float
        Maximum internal time step, s.
    quantise : bool
        Round data-line potentials of ``hardware="rig"`` schedules to 12-bit DAC codes.
    ion_threshold : float
        **Exploratory, off by default.** A dead band, V, on the ionic path of each
        pixel (on its scan-line half): no ionic current until the voltage across
        that ``R_s / 2`` exceeds the threshold, then ohmic beyond it, a
        piecewise-linear stand-in for the redox overpotential / hysteresis of PPy.
        It is what lets a passive matrix hold non-additive patterns (notebook 02);
        the paper does not measure it, so it is not part of the default pixel.
        Simulated by an active-set piecewise-linear solve per time step (one LU per
        on/off configuration, cached): practical up to ~12 x 12. Not exported to SPICE.
    charge_transfer : RedoxGate, ChargeTransfer, None or "default"
        The element at each PPy / electrolyte interface: the default :data:`REDOX_GATE`
        (memory: a smooth redox dead band), the Butler-Volmer :class:`ChargeTransfer`
        (the former default), or None for the linear network.
    gap_faces : bool, optional
        The strips' PPy over the gaps as capacitive faces on the gap electrolyte, through which
        the 4-neighbour lateral paths run (see the module docstring). False: direct
        electrolyte-to-electrolyte links (the former network). Default: True with charge
        transfer (the default pixel), False for the linear network and ``ion_threshold``.

    Examples
    --------
    >>> from parmslab.scan import progressive
    >>> xb = Crossbar(ArrayGeometry(rows=2, cols=2))
    >>> off = xb.level_offset(3.0)        # overdrive a controller calibrates (2 h of the redox gates)
    >>> tr = xb.simulate(progressive([[0.5, 0.0], [0.0, -0.5]], dwell=3.0, offset=off))
    >>> tr.final.shape, bool(0.3 < tr.final[0, 0] < 0.6)
    ((2, 2), True)
    """

    def __init__(self, geometry: Optional[ArrayGeometry] = None, blockers: bool = True,
                 params: Optional[ActuatorParams] = None, *,
                 sheet_resistance: float = SHEET_RESISTANCE,
                 lateral_conductance: Optional[float] = None,
                 diagonal_ratio: float = DIAGONAL_RATIO,
                 blocker_factor: float = BLOCKER_FACTOR,
                 dac_resistance: float = 1.0, gpio_resistance: float = 1.0,
                 isolation: float = 1e-9, dt: float = 0.1, quantise: bool = True,
                 ion_threshold: float = 0.0,
                 charge_transfer: Union["RedoxGate", ChargeTransfer, None, str] = "default",
                 gap_faces: Optional[bool] = None) -> None:
        if geometry is None:
            geometry = ArrayGeometry()
        if not isinstance(geometry, ArrayGeometry):
            raise TypeError(f"geometry must be an ArrayGeometry, got {type(geometry).__name__}")
        if params is None:
            params = ActuatorParams()
        if not isinstance(params, ActuatorParams):
            raise TypeError(f"params must be an ActuatorParams, got {type(params).__name__}")
        self.geometry = geometry
        if not (isinstance(blockers, (bool, np.bool_)) or (isinstance(blockers, (int, np.integer)) and blockers in (0, 1))):
            raise TypeError(f"blockers must be a bool (True: polymer blockers in the gaps), got {blockers!r}")
        self.blockers = bool(blockers)
        self.params = params
        self.sheet_resistance = _positive("sheet_resistance (ohm/sq)", sheet_resistance, allow_zero=True)
        if lateral_conductance is None:
            lateral_conductance = default_lateral_conductance(geometry)
        self.lateral_conductance = _positive("lateral_conductance (S)", lateral_conductance, allow_zero=True)
        self.diagonal_ratio = _positive("diagonal_ratio", diagonal_ratio, allow_zero=True)
        bf = _positive("blocker_factor", blocker_factor, allow_zero=True)
        if bf > 1:
            raise ValueError(f"blocker_factor must be in [0, 1], got {blocker_factor!r}")
        self.blocker_factor = bf
        self.dac_resistance = _positive("dac_resistance (ohm)", dac_resistance)
        self.gpio_resistance = _positive("gpio_resistance (ohm)", gpio_resistance)
        self.isolation = _positive("isolation (S)", isolation)
        self.dt = _positive("dt (s)", dt)
        self.quantise = bool(quantise)
        self.ion_threshold = _positive("ion_threshold (V)", ion_threshold, allow_zero=True)
        if self.ion_threshold > 1.0:
            raise ValueError(f"ion_threshold must be in [0, 1] V, got {ion_threshold!r}")
        if isinstance(charge_transfer, str):
            if charge_transfer != "default":
                raise ValueError(f"charge_transfer must be a ChargeTransfer, 'default' or None, got {charge_transfer!r}")
            charge_transfer = None if self.ion_threshold > 0 else REDOX_GATE
        if charge_transfer is not None and not isinstance(charge_transfer, (ChargeTransfer, RedoxGate)):
            raise TypeError(f"charge_transfer must be a RedoxGate, a ChargeTransfer or None, "
                            f"got {type(charge_transfer).__name__}")
        if charge_transfer is not None and self.ion_threshold > 0:
            raise ValueError("ion_threshold (the exploratory dead band) replaces the charge transfer: "
                             "pass charge_transfer=None with it")
        self.charge_transfer: Union[RedoxGate, ChargeTransfer, None] = charge_transfer
        self._redox = isinstance(charge_transfer, RedoxGate)
        # default: gap faces with charge transfer (the default pixel); the linear network and the
        # exploratory dead band keep the former direct links (comparisons, their own fits)
        self.gap_faces = (charge_transfer is not None) if gap_faces is None else bool(gap_faces)
        self.pixel_circuit: PixelCircuit = params.circuit(geometry.pixel ** 2)
        self._build()
        self._lu: dict = {}
        self._zc: dict = {}
        self._cal: dict = {}
        self._fast: Optional[dict] = None
        self._theta = 0.1                        # fast-path DC Newton (ir_drop_map): refactorise unless the update shrinks 10x
        self._theta_t, self._reuse = 0.3, True   # transient: 3x; the factors are kept across sub-steps (chord Newton)
        self._tol = 1e-7                         # transient Newton: update tolerance, V (was 1e-9; 1e-6 drifts 2e-4 V in 36 s)
        self._tolg_rel = 0.0                     # fast-path Newton: every changed gate enters a partial refactorisation
        self._cluster, self._cthr = True, 1e-2   # 1-D solves of the islands on dead-band gates while the update > cthr, V
        self._predict = 2                        # predictor: none across a switch, then linear, quadratic, cubic (0: linear)
        self._preset = True                      # first guess after a switch: the driven lines at their sources

    # ------------------------------------------------------------ assembly
    def _build(self) -> None:
        g = self.geometry
        nr, nc = g.shape
        npx = nr * nc
        # node blocks per pixel: c (col electrode), a, e, b, r (row electrode), dT, dB
        ct = self.charge_transfer is not None
        names = ("c", "a", "e", "b", "r", "dT", "dB") + (("t", "s") if ct else ())
        self._blk = {n: k for k, n in enumerate(names)}
        self.n_pixel_nodes = len(names) * npx
        # contact pads: one per row line, one per column line
        self._row_pad = self.n_pixel_nodes + np.arange(nr)
        self._col_pad = self.n_pixel_nodes + nr + np.arange(nc)
        # gap faces (after the pads): one node per gap between two pixels of one strip, the gap
        # electrolyte m under the strip's PPy over the gap; column-strip gaps (between (i, j) and
        # (i + 1, j), top face) first, then row-strip gaps (between (i, j) and (i, j + 1), bottom face)
        # (a gap face without lateral links is inert, so none are built when blockers cut them to 0)
        gl_eff = self.lateral_conductance * (self.blocker_factor if self.blockers else 1.0)
        gf = self.gap_faces and g.gap > 0 and (nr > 1 or nc > 1) and gl_eff > 0
        self._n_gaps = ((nr - 1) * nc + nr * (nc - 1)) if gf else 0
        g0n = self.n_pixel_nodes + nr + nc
        self._gap_m = g0n + np.arange(self._n_gaps)
        self.n_nodes = g0n + self._n_gaps
        pc = self.pixel_circuit

        def node(name: str, i, j):
            return self._blk[name] * npx + np.asarray(i) * nc + np.asarray(j)

        self._node = node
        rows_g: list = []
        cols_g: list = []
        vals_g: list = []
        rows_c: list = []
        cols_c: list = []
        vals_c: list = []

        def stamp(lst_r, lst_c, lst_v, n1, n2, val):
            n1 = np.atleast_1d(n1).ravel()
            n2 = np.atleast_1d(n2).ravel()
            val = np.broadcast_to(np.asarray(val, float), n1.shape).ravel()
            lst_r += [n1, n2, n1, n2]
            lst_c += [n1, n2, n2, n1]
            lst_v += [val, val, -val, -val]

        def G(n1, n2, val):
            stamp(rows_g, cols_g, vals_g, n1, n2, val)

        def C(n1, n2, val):
            stamp(rows_c, cols_c, vals_c, n1, n2, val)

        I, J = np.meshgrid(np.arange(nr), np.arange(nc), indexing="ij")
        # pixel stacks: two symmetric halves
        # with charge transfer the double layers hang from t (top) and s (bottom), behind the interfaces
        self._outer = ("t", "s") if ct else ("c", "r")
        for top, (outer, inner, res) in (("T", (self._outer[0], "a", "dT")), ("B", ("b", self._outer[1], "dB"))):
            n_out, n_in, n_res = node(outer, I, J), node(inner, I, J), node(res, I, J)
            C(n_out, n_in, 2 * pc.C_1)
            G(n_out, n_in, 2.0 / pc.R_p)
            G(n_out, n_res, 2.0 / pc.R_2)
            C(n_res, n_in, 2 * pc.C_2)
        r_ion = pc.R_s * (1.0 - self.charge_transfer.share) if self._redox else pc.R_s
        G(node("a", I, J), node("e", I, J), 2.0 / r_ion)
        G(node("e", I, J), node("b", I, J), 2.0 / r_ion)
        # electrode lines: rows along x (contacts at j = 0 end), columns along y (contacts at i = 0 end)
        w = g.pixel
        rs = self.sheet_resistance
        lead = g.margin + g.pitch / 2          # contact at the sheet edge -> first pixel centre
        g_seg = 1.0 / max(rs * g.pitch / w, 1e-9)
        g_lead = 1.0 / max(rs * lead / w, 1e-9)
        if nc > 1:
            G(node("r", I[:, :-1], J[:, :-1]), node("r", I[:, 1:], J[:, 1:]), g_seg)
        if nr > 1:
            G(node("c", I[:-1, :], J[:-1, :]), node("c", I[1:, :], J[1:, :]), g_seg)
        G(self._row_pad, node("r", np.arange(nr), 0), g_lead)
        G(self._col_pad, node("c", 0, np.arange(nc)), g_lead)
        # lateral ionic conductances between electrolyte nodes
        gl = self.lateral_conductance * (self.blocker_factor if self.blockers else 1.0)
        gd = gl * self.diagonal_ratio
        if self._n_gaps:
            # gap faces: each 4-neighbour path runs through the gap electrolyte m (half the gap on
            # either side: 2 gl each, gl in series), and m meets the strip's PPy over the gap (one face
            # of the foundation's circuit of area pixel * gap, not gated), hung from the strip's
            # electrode node at the pixel nearer the contact. That face is charged through the lateral
            # path (2 x 3.4 kOhm, tau ~ 30 s), next to which its own R_s / 2 (146 Ohm) and reservoir time
            # (R_2 C_2 = 4 s) are short: it is lumped into its whole capacitance 2 (C_1 + C_2) and
            # leakage 2 / R_p (one node per gap)
            pg = self.params.circuit(w * g.gap)
            ci, cj = I[:-1, :].ravel(), J[:-1, :].ravel()            # column-strip gaps
            ri, rj = I[:, :-1].ravel(), J[:, :-1].ravel()            # row-strip gaps
            strip = np.concatenate([node("c", ci, cj), node("r", ri, rj)])
            e1 = np.concatenate([node("e", ci, cj), node("e", ri, rj)])
            e2 = np.concatenate([node("e", ci + 1, cj), node("e", ri, rj + 1)])
            m = self._gap_m
            C(strip, m, 2 * (pg.C_1 + pg.C_2))
            G(strip, m, 2.0 / pg.R_p)
            if gl > 0:
                G(m, e1, 2.0 * gl)
                G(m, e2, 2.0 * gl)
            self._gap_strip, self._gap_e = strip, (e1, e2)
        if gl > 0:
            if nc > 1 and not self._n_gaps:
                G(node("e", I[:, :-1], J[:, :-1]), node("e", I[:, 1:], J[:, 1:]), gl)
            if nr > 1 and not self._n_gaps:
                G(node("e", I[:-1, :], J[:-1, :]), node("e", I[1:, :], J[1:, :]), gl)
            if gd > 0 and nr > 1 and nc > 1:
                G(node("e", I[:-1, :-1], J[:-1, :-1]), node("e", I[1:, 1:], J[1:, 1:]), gd)
                G(node("e", I[:-1, 1:], J[:-1, 1:]), node("e", I[1:, :-1], J[1:, :-1]), gd)
        if ct:
            # small-signal part of each interface (its conductance at zero overpotential) in the linear
            # matrix, so that the double-layer islands between the interfaces stay tied to the lines
            if self._redox:
                g0 = float(self.charge_transfer.conductance(0.0, pc.R_s))
            else:
                g0 = 2.0 * self.charge_transfer.j0 * g.pixel ** 2 / (2.0 * self.charge_transfer.v_t)
            G(node("c", I, J), node("t", I, J), g0)
            G(node("s", I, J), node("r", I, J), g0)
            k0 = len(rows_g) - 8
            self._G_ct = sp.csc_matrix((np.concatenate(vals_g[k0:]), (np.concatenate(rows_g[k0:]),
                                                                      np.concatenate(cols_g[k0:]))),
                                       shape=(self.n_nodes, self.n_nodes))
        n = self.n_nodes
        pads = np.concatenate([self._row_pad, self._col_pad])
        # isolation: every node (board leakage at the pads, and a 1 / isolation shunt everywhere,
        # which is also SPICE's rshunt: it keeps the floating, diode-coupled islands well posed)
        allnodes = np.arange(n)
        rows_g.append(allnodes)
        cols_g.append(allnodes)
        vals_g.append(np.full(n, self.isolation))
        self.G = sp.csc_matrix((np.concatenate(vals_g), (np.concatenate(rows_g), np.concatenate(cols_g))),
                               shape=(n, n))
        self.C = sp.csc_matrix((np.concatenate(vals_c), (np.concatenate(rows_c), np.concatenate(cols_c))),
                               shape=(n, n))
        # pixel voltage = (v_T - v_a) + (v_b - v_B) over the two double layers (T, B = outer nodes)
        k = np.arange(npx)
        oT, oB = self._outer
        P = sp.coo_matrix((np.concatenate([np.ones(npx), -np.ones(npx), np.ones(npx), -np.ones(npx)]),
                           (np.tile(k, 4), np.concatenate([node(oT, I, J).ravel(), node("a", I, J).ravel(),
                                                           node("b", I, J).ravel(), node(oB, I, J).ravel()]))),
                          shape=(npx, n))
        self.P = P.tocsr()
        self._pads = pads
        # nonlinear interfaces: current F(v_p - v_q) from p to q (top: c -> t, bottom: s -> r)
        if ct:
            self._nl_p = np.concatenate([node("c", I, J).ravel(), node("s", I, J).ravel()])
            self._nl_q = np.concatenate([node("t", I, J).ravel(), node("r", I, J).ravel()])
        if self._redox:
            gate = self.charge_transfer
            self._gg = 2.0 / (gate.share * pc.R_s)
            self._g0 = float(gate.conductance(0.0, pc.R_s))
            self._a = gate.width if gate.width > 0 else gate.threshold     # Newton step scale
            # overpotential above which an interface conducts more than G_ON / R_s (solved implicitly)
            uu = np.linspace(0.0, 1.0, 20001)
            gc = gate.conductance(uu, pc.R_s)
            self._u_on = float(uu[np.argmax(gc > G_ON / pc.R_s)]) if np.any(gc > G_ON / pc.R_s) else 1.0
        elif ct:
            self._i0 = self.charge_transfer.j0 * g.pixel ** 2
            self._a = 2.0 * self.charge_transfer.v_t
            self._g0 = 2.0 * self._i0 / self._a
            # overpotential above which an interface conducts more than 2 % of 1 / R_s (solved implicitly)
            self._u_on = self._a * math.acosh(1.0 + G_ON / (self.pixel_circuit.R_s * self._g0))
        else:
            self._nl_p = self._nl_q = np.zeros(0, dtype=np.int64)

    # ------------------------------------------------------------ drivers
    def _drivers(self, step: Step, hardware: str, vref: float) -> tuple[Array, Array]:
        """Driver conductance (S) and source potential (V) per line (rows then cols)."""
        nr, nc = self.geometry.shape
        g = np.zeros(nr + nc)
        v = np.zeros(nr + nc)
        full = (1 << DAC_BITS) - 1
        for k, lv in enumerate(step.rows):
            if lv is not None:
                g[k] = 1.0 / self.gpio_resistance
                v[k] = lv
        for k, lv in enumerate(step.cols):
            if lv is not None:
                g[nr + k] = 1.0 / self.dac_resistance
                if hardware == "rig" and self.quantise:
                    lv = round(lv / vref * full) * vref / full
                v[nr + k] = lv
        return g, v

    def _base(self, h: float, order: int):
        """LU of the driver-free matrix ``G + alpha C / h`` and its response to unit pad currents."""
        key = (round(h, 12), order)
        base = self._lu.get(key)
        if base is None:
            A = (self.G + self.C * ((1.0 if order == 1 else 1.5) / h)).tocsc()
            # symmetric positive definite (conductance Laplacian + C/h + isolation):
            # symmetric ordering, no pivoting
            lu = spla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                           options=dict(SymmetricMode=True))
            E = np.zeros((self.n_nodes, self._pads.size))
            E[self._pads, np.arange(self._pads.size)] = 1.0
            base = (lu, lu.solve(E))
            if len(self._lu) > 64:
                self._lu.clear()
            self._lu[key] = base
        return base

    def _factor(self, gdrv: Array, h: float, order: int):
        """Solver for ``(G + alpha C / h + drivers) x = rhs`` (Woodbury update of the base LU, cached per topology)."""
        key = (tuple(np.round(gdrv, 12)), round(h, 12), order)
        sol = self._lu.get(key)
        if sol is None:
            lu, Zall = self._base(h, order)
            on = np.nonzero(gdrv > 0)[0]
            if on.size == 0:
                sol = lu.solve
            elif gdrv.max() > 1e3:
                # near-ideal drivers: the Woodbury update would cancel badly; factorise directly
                A = self.G + sp.csc_matrix((gdrv, (self._pads, self._pads)), shape=self.G.shape)
                A = (A + self.C * ((1.0 if order == 1 else 1.5) / h)).tocsc()
                sol = spla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                                options=dict(SymmetricMode=True)).solve
            else:
                Z = Zall[:, on]                                   # A0^-1 E_D
                S = np.diag(1.0 / gdrv[on]) + Z[self._pads[on], :]
                W = np.linalg.solve(S.T, Z.T).T                   # Z S^-1
                pads_on = self._pads[on]

                def sol(rhs, lu=lu, W=W, pads_on=pads_on):
                    y = lu.solve(rhs)
                    return y - W @ y[pads_on]
            self._lu[key] = sol
        return sol

    # ------------------------------------------------------------ fast path (sparse LDL^T Newton)
    def _fast_setup(self) -> dict:
        """Ordering, symbolic LDL^T and value maps of the one sparsity pattern of every Newton matrix (cached)."""
        if self._fast is not None:
            return self._fast
        n = self.n_nodes
        # the pattern: G (which holds the gates' small-signal part), C and the pad diagonals (in G already)
        A = (self.G + self.C * (1.5 / self.dt)).tocsc()
        A = A + sp.csc_matrix((np.ones(self._pads.size), (self._pads, self._pads)), shape=A.shape)
        # every gate's (p, q) entry, structurally: with a wide dead band (threshold / width >~ 18) the gates'
        # small-signal conductance underflows to exactly 0 and would leave the pattern
        gp_, gq_ = self._nl_p, self._nl_q
        if gp_.size:
            A = A + sp.csc_matrix((np.full(2 * gp_.size, 1e-300), (np.concatenate([gp_, gq_]), np.concatenate([gq_, gp_]))),
                                  shape=A.shape)
        lu = spla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options=dict(SymmetricMode=True))
        best = None
        # candidates: minimum degree (either convention of SuperLU's permutation) and a geometric nested
        # dissection on the pixel grid (at 24 x 24 with the gap faces: 1.3 M flops per factorisation
        # against 18 M for minimum degree); the one with the fewest factorisation flops is kept
        for order in (np.argsort(lu.perm_c), np.asarray(lu.perm_c), _nested_dissection(A, self._node_xy())):
            order = order.astype(np.int64)
            inv = np.empty(n, dtype=np.int64)
            inv[order] = np.arange(n)
            U = sp.triu(A[order][:, order], format="csc")
            U.sort_indices()
            Ap, Ai = U.indptr.astype(np.int64), U.indices.astype(np.int64)
            Lp = np.zeros(n + 1, dtype=np.int64)
            Parent = np.empty(n, dtype=np.int64)
            _ldl_symbolic(n, Ap, Ai, Lp, Parent, np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64))
            flops = float(np.sum(np.diff(Lp).astype(float) ** 2))
            if best is None or flops < best[0]:
                best = (flops, order, inv, Ap, Ai, Lp, Parent)
        _, order, inv, Ap, Ai, Lp, Parent = best
        nnz_l = int(Lp[n])
        keys = np.repeat(np.arange(n, dtype=np.int64), np.diff(Ap)) * n + Ai    # column-major, increasing

        def values(M) -> Array:
            Mu = sp.triu(M.tocsc()[order][:, order]).tocoo()
            pos = np.searchsorted(keys, Mu.col.astype(np.int64) * n + Mu.row)
            out = np.zeros(keys.size)
            np.add.at(out, pos, Mu.data)
            return out

        def pos_of(i, j) -> NDArray[np.int64]:
            i, j = inv[np.asarray(i)], inv[np.asarray(j)]
            lo, hi = np.minimum(i, j), np.maximum(i, j)
            p = np.searchsorted(keys, hi * n + lo)
            assert np.all(keys[p] == hi * n + lo)
            return p.astype(np.int64)

        nr, nc = self.geometry.shape
        I, J = np.meshgrid(np.arange(nr), np.arange(nc), indexing="ij")
        oT, oB = self._outer
        gp, gq = self._nl_p, self._nl_q
        # row patterns of L and the position of each entry (the numeric factorisation follows them, and a
        # partial refactorisation recomputes only the rows above the gates that changed)
        Rp = np.zeros(n + 1, dtype=np.int64)
        Ri = np.empty(nnz_l, dtype=np.int64)
        Rpos = np.empty(nnz_l, dtype=np.int64)
        Li = np.empty(nnz_l, dtype=np.int64)
        _ldl_rows(n, Ap, Ai, Lp, Parent, Rp, Ri, Rpos, Li, np.empty(n, dtype=np.int64),
                  np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64))
        self._fast = dict(
            n=n, order=order, inv=inv, Ap=Ap, Ai=Ai, Lp=Lp, Parent=Parent, nnz_l=nnz_l,
            rows=(Rp, Ri, Rpos, np.zeros(n, dtype=np.int64)), Li=Li,
            Gval=values(self.G), Cval=values(self.C), pad_pos=pos_of(self._pads, self._pads),
            pads=inv[self._pads], gp=inv[gp], gq=inv[gq],
            pos_pp=pos_of(gp, gp), pos_qq=pos_of(gq, gq), pos_pq=pos_of(gp, gq),
            ia=inv[self._node(oT, I, J).ravel()], ib=inv[self._node("a", I, J).ravel()],
            ic=inv[self._node("b", I, J).ravel()], id=inv[self._node(oB, I, J).ravel()],
            work=(np.empty(nnz_l), np.empty(n), np.zeros(n)))
        return self._fast

    def _clusters(self, floating: NDArray[np.bool_], cache: bool = True) -> tuple:
        """Clusters of the compiled Newton for a step whose lines ``floating`` (rows then columns) float.

        The floating lines (each line's electrode nodes, its pad and the gap faces hung from it), then every
        pixel island (the stack between its two gates: t, dT, a, e, b, dB, s); their boundary gates (+1 where
        the gate's p node is inside, -1 its q node). Returns (cptr, cnodes, gptr, cgate, csign, cid, nlines)
        in the permuted numbering (cached per set of floating lines unless ``cache=False``: the one-pixel
        Fig. S7 protocol has a different set for every pixel).
        """
        fs = self._fast_setup()
        key = tuple(np.flatnonzero(floating))
        store = fs.setdefault("clusters", {})
        if key in store:
            return store[key]
        nr, nc = self.geometry.shape
        npx = nr * nc
        inv = fs["inv"]
        strip = getattr(self, "_gap_strip", np.zeros(0, dtype=np.int64))
        nodes, gates, signs = [], [], []
        for k in key:
            if k < nr:
                ln = self._node("r", k, np.arange(nc)).ravel()
                pad = self._row_pad[k]
                g, sg = npx + k * nc + np.arange(nc), -1.0          # bottom gates s -> r: r is their q node
            else:
                ln = self._node("c", np.arange(nr), k - nr).ravel()
                pad = self._col_pad[k - nr]
                g, sg = np.arange(nr) * nc + (k - nr), 1.0          # top gates c -> t: c is their p node
            gm = self._gap_m[np.isin(strip, ln)] if self._n_gaps else np.zeros(0, dtype=np.int64)
            nodes.append(np.concatenate([ln, [pad], gm]))
            gates.append(g)
            signs.append(np.full(g.size, sg))
        nlines = len(nodes)
        blk = [self._blk[b] for b in ("t", "dT", "a", "e", "b", "dB", "s")]
        for q in range(npx):
            nodes.append(np.array(blk) * npx + q)
            gates.append(np.array([q, npx + q]))                   # top gate's q (t), bottom gate's p (s)
            signs.append(np.array([-1.0, 1.0]))
        cptr = np.concatenate([[0], np.cumsum([a.size for a in nodes])]).astype(np.int64)
        gptr = np.concatenate([[0], np.cumsum([a.size for a in gates])]).astype(np.int64)
        cnodes = inv[np.concatenate(nodes).astype(np.int64)]
        cid = np.full(fs["n"], -1, dtype=np.int64)
        cid[cnodes] = np.repeat(np.arange(len(nodes)), np.diff(cptr))
        out = (cptr, cnodes.astype(np.int64), gptr, np.concatenate(gates).astype(np.int64), np.concatenate(signs),
               cid, nlines)
        if cache:
            store[key] = out
        return out

    def _node_xy(self) -> Array:
        """Grid position (row, column) of every node: pixel nodes at their pixel, pads beyond line ends, gaps between."""
        nr, nc = self.geometry.shape
        npx = nr * nc
        xy = np.zeros((self.n_nodes, 2))
        k = np.arange(self.n_pixel_nodes) % npx
        xy[:self.n_pixel_nodes, 0], xy[:self.n_pixel_nodes, 1] = k // nc, k % nc
        xy[self._row_pad] = np.column_stack([np.arange(nr), np.full(nr, -1.0)])
        xy[self._col_pad] = np.column_stack([np.full(nc, -1.0), np.arange(nc)])
        if self._n_gaps:
            e1, e2 = self._gap_e
            xy[self._gap_m] = 0.5 * (xy[e1] + xy[e2])
        return xy

    def _gate_args(self) -> tuple:
        """Gate law parameters of the compiled Newton: (gg, g0, h, w, kind, i0, a, step limit)."""
        if self._redox:
            gate = self.charge_transfer
            return (self._gg, self._g0, gate.threshold, gate.width, 0, 0.0, 1.0, 1.0)
        return (0.0, self._g0, 1.0, 0.0, 1, self._i0, self._a, 4 * self._a)

    def _tolg(self) -> float:
        """Gate-conductance change, S, below which a partial refactorisation leaves a gate out (default 0: none; the
        floating lines hang from the dead-band gates' tiny conductances, so leaving even 1e-3 / R_s out slows Newton)."""
        return self._tolg_rel / self.pixel_circuit.R_s

    # ------------------------------------------------------------ calibration
    def level_offset(self, dwell: float = 3.0, level: float = 1.0) -> float:
        """Level offset, V, that a controller calibrates on one pixel of this crossbar.

        With the charge transfer: the overdrive ``off`` for which one isolated pixel
        (same pixel, drivers and ``dt``, no neighbours) driven at ``level + off`` for
        ``dwell`` s from rest reaches what the foundation's linear pixel reaches at
        ``level`` (the interfaces' overpotential at the end of the dwell). With the
        exploratory dead band: ``ion_threshold``. Linear network: 0.
        """
        if isinstance(dwell, (bool, np.bool_)) or isinstance(level, (bool, np.bool_)):
            raise TypeError(f"dwell (s) and level (V) must be numbers, got {dwell!r} and {level!r}")
        dwell = _positive("dwell (s)", dwell)
        level = _positive("level (V)", level)
        if self.ion_threshold > 0:
            return self.ion_threshold
        if self.charge_transfer is None:
            return 0.0
        key = ("offset", round(float(dwell), 9), round(float(level), 9))
        if key not in self._cal:
            from dataclasses import replace as _replace

            g1 = _replace(self.geometry, rows=1, cols=1, pin=min(self.geometry.pin, 1.0, self.geometry.pitch))  # the pin is not in the circuit
            kw = dict(params=self.params, sheet_resistance=0.0, lateral_conductance=0.0,
                      dac_resistance=self.dac_resistance, gpio_resistance=self.gpio_resistance,
                      isolation=self.isolation, dt=self.dt, quantise=False)
            lin = Crossbar(g1, charge_transfer=None, **kw)
            nl = Crossbar(g1, charge_transfer=self.charge_transfer, **kw)

            def reach(xb: "Crossbar", v: float) -> float:
                sch = Schedule([Step(rows=(0.0,), cols=(v,), dwell=dwell)], shape=(1, 1), hardware="ideal")
                return float(xb.simulate(sch, record="steps").final[0, 0])

            target = reach(lin, level)
            f = lambda o: reach(nl, level + o) - target     # noqa: E731
            self._cal[key] = 0.0 if f(0.0) >= 0 else float(brentq(f, 0.0, 2.0, xtol=1e-4))
        return self._cal[key]

    def _warn_uncalibrated(self, schedule: Schedule) -> None:
        m = schedule.meta or {}
        if getattr(self, "_warned_offset", False) or m.get("planner") not in ("progressive", "direct_passive"):
            return
        if m.get("offset", None) != 0.0 or (self.charge_transfer is None and self.ion_threshold == 0):
            return
        dwell = float(m.get("dwell", schedule.steps[0].dwell if schedule.steps else 3.0))
        off = self.level_offset(dwell)
        if off > 0.05:
            self._warned_offset = True
            warnings.warn(f"a {m['planner']} schedule planned with offset=0 on a crossbar whose interfaces need "
                          f"{off:.2f} V of overdrive (level_offset({dwell:g})): its pixels stop about that short of "
                          f"the targets; plan with offset=xb.level_offset({dwell:g}) (or filter "
                          f"UncalibratedScheduleWarning to keep the bare levels)", UncalibratedScheduleWarning,
                          stacklevel=3)

    # ------------------------------------------------------------ charge transfer
    def _F(self, u: Array) -> Array:
        """Nonlinear remainder of the interface current, A (the part beyond its small-signal conductance)."""
        if self._redox:
            return self.charge_transfer.current(u, self.pixel_circuit.R_s) - self._g0 * u
        return 2.0 * self._i0 * np.sinh(np.minimum(np.maximum(u / self._a, -60.0), 60.0)) - self._g0 * u

    def _F_dF(self, u: Array) -> tuple[Array, Array]:
        """Redox gate: ``_F`` and ``_dF`` from one evaluation of the softplus pieces."""
        gate = self.charge_transfer
        h, w = gate.threshold, gate.width
        if w == 0:
            return self._F(u), self._dF(u)
        a = (u - h) / w
        b = (-u - h) / w
        ea, eb = np.exp(-np.abs(a)), np.exp(-np.abs(b))
        spa = np.maximum(a, 0.0) + np.log1p(ea)
        spb = np.maximum(b, 0.0) + np.log1p(eb)
        siga = np.where(a >= 0, 1.0 / (1.0 + ea), ea / (1.0 + ea))
        sigb = np.where(b >= 0, 1.0 / (1.0 + eb), eb / (1.0 + eb))
        g0 = self._g0
        return self._gg * w * (spa - spb) - g0 * u, self._gg * (siga + sigb) - g0

    def _dF(self, u: Array) -> Array:
        if self._redox:
            return self.charge_transfer.conductance(u, self.pixel_circuit.R_s) - self._g0
        return self._g0 * (np.cosh(np.minimum(np.maximum(u / self._a, -60.0), 60.0)) - 1.0)

    def _zcols(self, key, sol, ks: NDArray[np.int64]) -> Array:
        """``A^-1 E_k`` for the interfaces ``ks`` under one linear topology (cached per column)."""
        if len(self._zc) > 256:
            self._zc.clear()
        cache = self._zc.setdefault(("Z",) + key, {})
        missing = [int(k) for k in ks if int(k) not in cache]
        if missing:
            E = np.zeros((self.n_nodes, len(missing)))
            cols = np.arange(len(missing))
            E[self._nl_p[missing], cols] = 1.0
            E[self._nl_q[missing], cols] = -1.0
            Zm = sol(E)
            for c, k in enumerate(missing):
                cache[k] = Zm[:, c]
        return np.column_stack([cache[int(k)] for k in ks])

    def _nl_solve(self, sol, key, rhs: Array, x_guess: Array, tol: float = 1e-9) -> Array:
        """Reference solver (``simulate(method="reference")``): ``A x + E F(E^T x) = rhs`` for the currents ``F``.

        Interfaces whose small-signal conductance at ``x_guess`` is below 2 % of the
        pixel's ``1 / R_s`` carry their current at ``x_guess`` (explicit: they pass
        micro-amperes and change slowly); the others are solved by Newton's method on
        the reduced system ``w + K F(w) = w_lin`` (``K = E_S^T A^-1 E_S``, dense,
        one column per conducting interface, cached per topology). An interface that
        turns on during the step is moved to the implicit set and the step re-solved;
        one that is on stays in the implicit set until the end of the schedule step.
        """
        p, q = self._nl_p, self._nl_q
        u0 = x_guess[p] - x_guess[q]
        u_on = self._u_on
        on = self._on | (np.abs(u0) > u_on)
        lim = 1.0 if self._redox else 4 * self._a
        redox = self._redox
        inva, g0 = 1.0 / self._a, self._g0
        i0 = 0.0 if redox else self._i0
        tol_w = 1e-7 if redox else tol       # V: the gate law is piecewise smooth, Newton ends quadratically
        for _ in range(p.size + 1):
            off = ~on
            b = rhs.copy()
            if off.any():
                jo = self._F(u0[off])
                b[p[off]] -= jo
                b[q[off]] += jo
            y = sol(b)
            if on.any():
                zk = ("ZK",) + key + (on.tobytes(),)
                ZK = self._zc.get(zk)
                if ZK is None:
                    S = np.nonzero(on)[0]
                    Z = self._zcols(key, sol, S)
                    ZK = (Z, Z[p[S], :] - Z[q[S], :], p[S], q[S], np.diag_indices(S.size))
                    self._zc[zk] = ZK
                Z, K, pS, qS, dg = ZK
                wy = y[pS] - y[qS]
                w = u0[on]
                for _it in range(60):
                    if redox:
                        f, df = self._F_dF(w)
                    else:
                        e = np.exp(np.minimum(np.maximum(w * inva, -60.0), 60.0))
                        ei = 1.0 / e
                        f = i0 * (e - ei) - g0 * w
                    r = w + K @ f - wy
                    if np.abs(r).max() < tol_w:
                        break
                    J = K * (df if redox else g0 * (0.5 * (e + ei) - 1.0))
                    J[dg] += 1.0
                    dw = np.minimum(np.maximum(np.linalg.solve(J, -r), -lim), lim)
                    w = w + dw
                    if redox:
                        w = np.minimum(np.maximum(w, -6.0), 6.0)   # no gate sees more than the 5 V rails
                x = y - Z @ f
            else:
                x = y
            u1 = x[p] - x[q]
            new = off & (np.abs(u1) > u_on)
            if not new.any():
                self._on = on
                return x
            on = on | new
            u0 = np.where(new, u1, u0)
        self._on = on
        return x

    def _pwl_solve(self, gdrv: Array, h: float, order: int, rhs: Array, ion: NDArray[np.int64]):
        """Active-set solve with the ionic dead band: states -1 / 0 / +1 per pixel."""
        nr, nc = self.geometry.shape
        I, J = np.meshgrid(np.arange(nr), np.arange(nc), indexing="ij")
        ne, nb = self._node("e", I, J).ravel(), self._node("b", I, J).ravel()
        g = 2.0 / self.pixel_circuit.R_s
        vth = self.ion_threshold
        s = ion.copy()
        for _ in range(4 * nr * nc + 4):
            key = ("pwl", tuple(np.round(gdrv, 12)), round(h, 12), order, (s != 0).tobytes())
            sol = self._lu.get(key)
            if sol is None:
                off = np.nonzero(s == 0)[0]
                e, bb = ne[off], nb[off]
                gg = np.full(off.size, -g)           # remove the conductance of the off pixels
                A = self.G + sp.csc_matrix((np.concatenate([gg, gg, -gg, -gg]),
                                            (np.concatenate([e, bb, e, bb]), np.concatenate([e, bb, bb, e]))),
                                           shape=self.G.shape)
                A = A + sp.csc_matrix((gdrv, (self._pads, self._pads)), shape=self.G.shape)
                A = (A + self.C * ((1.0 if order == 1 else 1.5) / h)).tocsc()
                sol = spla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                                options=dict(SymmetricMode=True)).solve
                if len(self._lu) > 2048:
                    self._lu.clear()
                self._lu[key] = sol
            src = np.zeros(self.n_nodes)
            src[ne] += g * vth * s
            src[nb] -= g * vth * s
            x = sol(rhs + src)
            v = x[ne] - x[nb]
            new = s.copy()
            new[(s == 0) & (v > vth)] = 1
            new[(s == 0) & (v < -vth)] = -1
            new[(s == 1) & (v < vth)] = 0
            new[(s == -1) & (v > -vth)] = 0
            if np.array_equal(new, s):
                return x, s
            s = new
        return x, s

    # ------------------------------------------------------------ state
    def initial_state(self, v0: Union[None, CrossbarState, Array] = None) -> CrossbarState:
        """Node potentials for ``v0``: None (all discharged), a CrossbarState, or (rows, cols) pixel voltages, V.

        For a pixel-voltage array each pixel's double layers and reservoirs are set
        to the given voltage (half on each face), electrode potentials to the
        additive least-squares fit ``phi_col[j] - phi_row[i]`` of the pattern.
        """
        nr, nc = self.geometry.shape
        if v0 is None:
            return CrossbarState(np.zeros(self.n_nodes), (nr, nc))
        if isinstance(v0, Trace):
            v0 = v0.state
        if isinstance(v0, CrossbarState):
            if v0.v.shape != (self.n_nodes,) or tuple(v0.shape) != (nr, nc):
                raise ValueError(f"v0 state has {v0.v.shape[0]} nodes for shape {v0.shape}; "
                                 f"this crossbar needs {self.n_nodes} for {(nr, nc)}")
            return CrossbarState(v0.v.copy(), (nr, nc), v0.t,
                                 None if v0.ion_state is None else v0.ion_state.copy())
        V = self.geometry.check_voltages(v0, vmin=-VREF, vmax=VREF, name="v0")
        # additive fit: V ~ c_j - r_i
        c = V.mean(axis=0)
        r = -(V - c[None, :]).mean(axis=1)
        x = np.zeros(self.n_nodes)
        node = self._node
        I, J = np.meshgrid(np.arange(nr), np.arange(nc), indexing="ij")
        vr = np.broadcast_to(r[:, None], (nr, nc))
        vc = np.broadcast_to(c[None, :], (nr, nc))
        x[node("r", I, J).ravel()] = vr.ravel()
        x[node("c", I, J).ravel()] = vc.ravel()
        x[node("a", I, J).ravel()] = (vc - V / 2).ravel()
        x[node("dT", I, J).ravel()] = vc.ravel()
        x[node("b", I, J).ravel()] = (vr + V / 2).ravel()
        x[node("dB", I, J).ravel()] = (vr + V / 2).ravel()
        if self.charge_transfer is not None:
            x[node("t", I, J).ravel()] = vc.ravel()
            x[node("s", I, J).ravel()] = vr.ravel()
        x[node("e", I, J).ravel()] = ((vc - V / 2 + vr + V / 2) / 2).ravel()
        x[self._row_pad] = r
        x[self._col_pad] = c
        if self._n_gaps:
            # gap electrolyte between its two pixels' electrolytes (its face's capacitor holds the rest)
            e1, e2 = self._gap_e
            x[self._gap_m] = 0.5 * (x[e1] + x[e2])
        return CrossbarState(x, (nr, nc))

    def pixel_voltages(self, state: CrossbarState) -> Array:
        """Pixel actuation voltages (rows, cols), V, of a state."""
        return (self.P @ state.v).reshape(self.geometry.shape)

    # ------------------------------------------------------------ SPICE
    def to_spice(self, schedule: Schedule, v0: Union[None, CrossbarState, Array] = None,
                 diode: Optional["Diode"] = None, path: Union[None, str, Path] = None, **kw) -> str:
        """ngspice netlist of this network under ``schedule`` (see :func:`to_spice`); written to ``path`` if given."""
        text = to_spice(self, schedule, v0=v0, diode=diode, **kw)
        if path is not None:
            Path(path).write_text(text)
        return text

    def run_spice(self, schedule: Schedule, v0: Union[None, CrossbarState, Array] = None,
                  diode: Optional["Diode"] = None) -> "SpiceResult":
        """Simulate ``schedule`` with ``ngspice -b`` (see :func:`run_spice`)."""
        return run_spice(self, schedule, v0=v0, diode=diode)

    # ------------------------------------------------------------ simulate
    def check_schedule(self, schedule: Schedule) -> None:
        """Raise ValueError/TypeError if ``schedule`` does not fit this crossbar."""
        if not isinstance(schedule, Schedule):
            raise TypeError(f"schedule must be a parmslab.scan.Schedule, got {type(schedule).__name__}")
        if tuple(schedule.shape) != self.geometry.shape:
            raise ValueError(f"schedule.shape {schedule.shape} does not match the crossbar {self.geometry.shape}")
        if len(schedule) == 0:
            raise ValueError("schedule has no steps; nothing to simulate")
        schedule.validate()

    def simulate(self, schedule: Schedule, v0: Union[None, CrossbarState, Array] = None,
                 record: str = "all", method: str = "auto") -> Trace:
        """Transient simulation of a schedule (sparse MNA, BDF2, LU cached per topology).

        Parameters
        ----------
        schedule : Schedule
            Steps of line potentials (V) and dwells (s); validated first.
        v0 : None, CrossbarState, Trace or (rows, cols) array
            Initial state: discharged, a previous :attr:`Trace.state` (or the Trace
            itself), or pixel voltages (V).
        record : {"all", "steps"}
            Store every internal time step or only the step boundaries.
        method : {"auto", "fast", "reference"}
            How the interfaces' nonlinearity is solved per time step (same time grid, same
            BDF2). ``"fast"``: Newton's method on the whole sparse network with a compiled
            sparse LDL^T refactorised per iteration on one fixed ordering (needs numba);
            ``"reference"``: the former solver (Woodbury updates of one LU per time step size,
            Newton on the dense system of the conducting interfaces, the others lagged by one
            step). They agree within 1e-4 V (tests). ``"auto"``: ``"fast"`` with charge transfer
            (redox gate or Butler-Volmer) when numba is available, the reference solver
            otherwise (and always for the linear network and the exploratory dead band).

        Returns
        -------
        Trace

        Warns
        -----
        UncalibratedScheduleWarning
            Once per Crossbar, for a :func:`~parmslab.scan.progressive` or
            :func:`~parmslab.scan.direct_passive` schedule planned with ``offset=0`` on a network
            whose interfaces need an overdrive (:meth:`level_offset` > 0.05 V): its pixels stop about
            that short of their targets.
        """
        self.check_schedule(schedule)
        self._warn_uncalibrated(schedule)
        if record not in ("all", "steps"):
            raise ValueError(f"record must be 'all' or 'steps', got {record!r}")
        if method not in ("auto", "fast", "reference"):
            raise ValueError(f"method must be 'auto', 'fast' or 'reference', got {method!r}")
        nl = self.charge_transfer is not None
        if method == "fast" and not nl:
            raise ValueError("method='fast' is for a network with charge transfer (charge_transfer=None is linear "
                             "and already direct; ion_threshold uses its active-set solver)")
        if method == "fast" or (method == "auto" and nl and _HAVE_NUMBA):
            try:
                return self._simulate_fast(schedule, v0, record)
            except _FastSolverError:
                if method == "fast":
                    raise
                # ill-conditioned networks (ideal lines or drivers beside floating ones: pivots lost to
                # rounding in the LDL^T without pivoting) go to the reference solver
        st = self.initial_state(v0)
        nr, nc = self.geometry.shape
        x = st.v.copy()
        t = st.t
        P = self.P
        C = self.C
        ts = [t]
        pix = [P @ x]
        cur = [np.zeros(nr + nc)]
        sidx = [-1]
        step_end = []
        pwl = self.ion_threshold > 0
        nl = self.charge_transfer is not None
        ion = None
        if pwl:
            ion = (st.ion_state.copy() if st.ion_state is not None
                   else np.zeros(nr * nc, dtype=np.int64))
        for k, step in enumerate(schedule.steps):
            gdrv, vsrc = self._drivers(step, schedule.hardware, schedule.vref)
            b = np.zeros(self.n_nodes)
            b[self._pads] = gdrv * vsrc
            n = max(2, int(math.ceil(step.dwell / self.dt - 1e-9)))
            h = step.dwell / n
            if pwl:
                def lu1(rhs, gdrv=gdrv, h=h):
                    nonlocal ion
                    x_, ion = self._pwl_solve(gdrv, h, 1, rhs, ion)
                    return x_

                def lu2(rhs, gdrv=gdrv, h=h):
                    nonlocal ion
                    x_, ion = self._pwl_solve(gdrv, h, 2, rhs, ion)
                    return x_
            elif nl:
                self._on = np.zeros(self._nl_p.size, dtype=bool)
                s1, s2 = self._factor(gdrv, h, 1), self._factor(gdrv, h, 2)
                k1 = (tuple(np.round(gdrv, 12)), round(h, 12), 1)
                k2 = (tuple(np.round(gdrv, 12)), round(h, 12), 2)
                lu1 = lambda rhs, g=None, s1=s1, k1=k1: self._nl_solve(s1, k1, rhs, g)   # noqa: E731
                lu2 = lambda rhs, g=None, s2=s2, k2=k2: self._nl_solve(s2, k2, rhs, g)   # noqa: E731
            else:
                lu1 = self._factor(gdrv, h, 1)
                lu2 = self._factor(gdrv, h, 2)
            x_prev = x
            # backward Euler start, then BDF2
            x = lu1(C @ (x / h) + b, x) if nl else lu1(C @ (x / h) + b)
            for m in range(1, n + 1):
                if m > 1:
                    rhs = C @ ((2.0 * x - 0.5 * x_prev) / h) + b
                    x_new = (lu2(rhs, 2.0 * x - x_prev if self._redox else x) if nl else lu2(rhs))
                    x_prev, x = x, x_new
                if record == "all" or m == n:
                    ts.append(t + m * h)
                    pix.append(P @ x)
                    cur.append(gdrv * (vsrc - x[self._pads]))
                    sidx.append(k)
            t += step.dwell
            step_end.append((P @ x).reshape(nr, nc))
        pixel = np.array(pix).reshape(-1, nr, nc)
        return Trace(t=np.array(ts), pixel=pixel, final=pixel[-1].copy(), line_currents=np.array(cur),
                     state=CrossbarState(x, (nr, nc), t, ion), step_index=np.array(sidx, dtype=np.int64),
                     step_end=np.array(step_end))


    def _simulate_fast(self, schedule: Schedule, v0, record: str) -> Trace:
        """:meth:`simulate` by the compiled sparse Newton (see ``method``): the same time grid and BDF2."""
        fs = self._fast_setup()
        st = self.initial_state(v0)
        nr, nc = self.geometry.shape
        npx, npad = nr * nc, self._pads.size
        n, order, inv = fs["n"], fs["order"], fs["inv"]
        x1 = np.ascontiguousarray(st.v[order])
        x0 = x1.copy()
        t = st.t
        gg, g0, hh, ww, kind, i0, aa, lim = self._gate_args()
        Cval, Gval = fs["Cval"], fs["Gval"]
        ts, pix, cur, sidx, step_end = [np.array([t])], [(self.P @ st.v)[None, :]], [np.zeros((1, nr + nc))], [[-1]], []
        iters = np.zeros(4, dtype=np.int64)
        Lx, D, Y = fs["work"]
        Rp, Ri, Rpos, mark = fs["rows"]
        tolg = self._tolg()
        for k, step in enumerate(schedule.steps):
            gdrv, vsrc = self._drivers(step, schedule.hardware, schedule.vref)
            nsub = max(2, int(math.ceil(step.dwell / self.dt - 1e-9)))
            h = step.dwell / nsub
            base = Gval.copy()
            base[fs["pad_pos"]] += gdrv
            A1 = base + Cval * (1.0 / h)
            A2 = base + Cval * (1.5 / h)
            b = np.zeros(n)
            b[fs["pads"]] = gdrv * vsrc
            pix_k = np.empty((nsub, npx))
            pad_k = np.empty((nsub, npad))
            shift0 = np.zeros(n)
            if self._preset and self._redox:
                # Newton's first guess: each driven line (with its pad and gap faces) moved to its source (not
                # with Butler-Volmer: the jump's exponential conductances lose the LDL^T pivots)
                lc = self._clusters(np.ones(gdrv.size, dtype=bool))
                for ln in np.flatnonzero(gdrv > 0):
                    shift0[lc[1][lc[0][ln]:lc[0][ln + 1]]] = vsrc[ln] - x1[fs["pads"][ln]]
            if self._cluster:
                cptr, cnodes, gptr, cgate, csign, cid, nlines = self._clusters(gdrv == 0)
            else:
                cptr, cnodes, gptr, cgate, csign, _, nlines, _ = _NO_CLUSTERS
                cid = np.full(n, -1, dtype=np.int64)
            rc = _run_step(n, fs["Ap"], fs["Ai"], A1, A2, Cval, b, x1, x0, nsub, h, fs["gp"], fs["gq"],
                           fs["pos_pp"], fs["pos_qq"], fs["pos_pq"], gg, g0, hh, ww, kind, i0, aa, lim,
                           self._tol, 100, self._theta_t, self._reuse, fs["Lp"], fs["Parent"], fs["Li"], Lx, D, Y,
                           Rp, Ri, Rpos, mark, tolg,
                           fs["ia"], fs["ib"], fs["ic"], fs["id"], fs["pads"], pix_k, pad_k, iters,
                           cptr, cnodes, gptr, cgate, csign, cid, nlines, self._cthr, int(self._predict), shift0)
            if rc != 0:
                raise _FastSolverError(f"fast solver: {'zero pivot' if rc == -1 else 'Newton did not converge'} "
                                   f"in schedule step {k}; use method='reference'")
            keep = slice(None) if record == "all" else slice(nsub - 1, nsub)
            ts.append(t + h * np.arange(1, nsub + 1)[keep])
            pix.append(pix_k[keep])
            cur.append((gdrv * (vsrc - pad_k))[keep])
            sidx.append([k] * len(ts[-1]))
            t += step.dwell
            step_end.append(pix_k[-1].reshape(nr, nc))
        self._fast_iterations = (int(iters[0]), int(iters[1]))
        self._fast_stats = dict(iterations=int(iters[0]), factorisations=int(iters[1]), partial=int(iters[2]),
                                rows=int(iters[3]), rows_per_full=n)
        pixel = np.concatenate(pix).reshape(-1, nr, nc)
        x = x1[inv]
        return Trace(t=np.concatenate(ts), pixel=pixel, final=pixel[-1].copy(), line_currents=np.concatenate(cur),
                     state=CrossbarState(x, (nr, nc), t, None),
                     step_index=np.concatenate([np.asarray(s, dtype=np.int64) for s in sidx]),
                     step_end=np.array(step_end))


# ====================================================================== Fig. S7: IR drop
@dataclass
class IRDrop:
    """Fig. S7 analogue: fraction of the contact voltage across each pixel.

    Attributes
    ----------
    fraction : (rows, cols) array
        Device voltage / contact voltage per pixel (1 = no electrode loss).
    far_pixel : (int, int)
        Index of the pixel farthest from the contacts, ``(rows - 1, cols - 1)`` (with strong lateral
        coupling its neighbours can get a hair less: the lateral paths feed the corner).
    far_fraction : float
        ``fraction`` at that pixel.
    """

    fraction: Array
    far_pixel: tuple[int, int]
    far_fraction: float


#: Protocols of :func:`ir_drop_map`: ``"array"`` (the default: every pixel at 1 V at once) and ``"pixel"``
#: (one pixel at a time, the others' lines floating).
IR_PROTOCOLS = ("array", "pixel")


def ir_drop_map(crossbar: Crossbar, protocol: str = "array") -> IRDrop:
    """Fig. S7 protocol: the ohmic share of the contact voltage that reaches each pixel.

    "We applied 1 V to each pixel of a PARMS array": two readings, both in the *ohmic quasi-steady
    state* of the charging current (after the line and driver transients, micro-seconds; before the
    double layers charge, t << R_s C_1 = 1.3 s), where the network is a resistive divider between the
    ionic series resistances (the low resistance through the ionic dielectric) and the electrode
    segments, which is what the paper's sentence describes (at DC the fraction is ~1: the leakage
    R_p C ~ 1 h means ~0 current, so "steady state" cannot mean DC):

    * ``"array"`` (the default since 2026-12-19): every pixel at once, each scan line at 0 V and each
      data line at 1 V at the contacts (ideal sources at the pads, so driver resistance is excluded):
      one state of the rig, the literal reading, and the one whose calibration fits Table 1 better
      (RMS over its 14 cells 7.7 / 7.6 / 8.3 / 9.2 % against 8.5 / 9.1 / 10.2 / 11.8 % for ``"pixel"``
      at h = 0.15 / 0.20 / 0.25 / 0.30 V, each point with its own fitted sheet resistance; notebook 02,
      :func:`table1_fit`);
    * ``"pixel"`` (the former default): one pixel at a time, its scan line at 0 V and its data line
      at 1 V at the contacts, every other line floating.

    The device voltage is the voltage between the two electrodes at the pixel,
    ``phi_c[i, j] - phi_r[i, j]``, divided by the contact voltage of its two lines. Computed with the
    double layers shorted (a conductance 1e6 / 1e9 times their capacitance) by the compiled Newton of
    the transient (the gates at their operating point), or one LU for the linear network.

    Parameters
    ----------
    crossbar : Crossbar
    protocol : {"array", "pixel"}

    Returns
    -------
    IRDrop
    """
    if not isinstance(crossbar, Crossbar):
        raise TypeError(f"crossbar must be a Crossbar, got {type(crossbar).__name__}")
    if protocol not in IR_PROTOCOLS:
        raise ValueError(f"protocol must be one of {IR_PROTOCOLS}, got {protocol!r}")
    xb = crossbar
    nr, nc = xb.geometry.shape
    far = (nr - 1, nc - 1)                    # the longest electrodes: contacts at row 0 / column 0
    if protocol == "array":
        x = _ohmic_state(xb, np.arange(nr), np.arange(nc))
        I, J = np.meshgrid(np.arange(nr), np.arange(nc), indexing="ij")
        v_dev = x[xb._node("c", I, J)] - x[xb._node("r", I, J)]
        v_pad = x[xb._col_pad][None, :] - x[xb._row_pad][:, None]
        frac = v_dev / v_pad
        return IRDrop(fraction=frac, far_pixel=far, far_fraction=float(frac[far]))
    if xb.charge_transfer is not None:
        return _ir_drop_nonlinear(xb)
    A = (xb.G + xb.C * 1e9).tolil()
    ref = int(xb._row_pad[0])
    A[ref, ref] += 1.0                        # one ground: balanced injections draw no current through it
    lu = spla.splu(A.tocsc())
    pads = np.concatenate([xb._row_pad, xb._col_pad])
    E = np.zeros((xb.n_nodes, pads.size))
    E[pads, np.arange(pads.size)] = 1.0
    Z = lu.solve(E)                           # potentials per unit current into each pad
    frac = np.empty((nr, nc))
    for i in range(nr):
        for j in range(nc):
            z = Z[:, nr + j] - Z[:, i]        # +1 A into column pad j, -1 A out of row pad i
            v_pad = z[xb._col_pad[j]] - z[xb._row_pad[i]]
            v_dev = z[xb._node("c", i, j)] - z[xb._node("r", i, j)]
            frac[i, j] = v_dev / v_pad
    return IRDrop(fraction=frac, far_pixel=far, far_fraction=float(frac[far]))


def _ohmic_state(xb: Crossbar, rows, cols, g_src: float = 1e6, method: str = "auto") -> Array:
    """Node potentials (original order), V, of the ohmic quasi-steady state with the scan lines ``rows`` at
    0 V and the data lines ``cols`` at 1 V behind ``1 / g_src`` at their pads, the others floating, the
    double layers shorted; the interfaces (if any) at their operating point."""
    rows = np.asarray(rows, dtype=np.int64)
    cols = np.asarray(cols, dtype=np.int64)
    pr, pc_ = xb._row_pad[rows], xb._col_pad[cols]
    if xb.charge_transfer is None:
        A = (xb.G + xb.C * 1e9).tocsc()
        d = np.zeros(xb.n_nodes)
        d[pr] += g_src
        d[pc_] += g_src
        rhs = np.zeros(xb.n_nodes)
        rhs[pc_] = g_src
        return spla.splu((A + sp.diags(d)).tocsc()).solve(rhs)
    if method == "fast" or (method == "auto" and _HAVE_NUMBA):
        fs = xb._fast_setup()
        n, inv = fs["n"], fs["inv"]
        gg, g0, hh, ww, kind, i0, aa, lim = xb._gate_args()
        Lx, D, Y = fs["work"]
        Rp, Ri, Rpos, mark = fs["rows"]
        A = fs["Gval"] + fs["Cval"] * 1e6    # shorted double layers (1e9 loses the LDL pivots)
        A[fs["pad_pos"][rows]] += g_src
        A[fs["pad_pos"][xb.geometry.rows + cols]] += g_src
        rhs = np.zeros(n)
        rhs[inv[pc_]] = g_src
        x = np.zeros(n)
        J, r, count = np.empty(A.size), np.empty(n), np.zeros(4, dtype=np.int64)
        clusters = _NO_CLUSTERS
        if xb._redox and xb._cluster:
            # the floating lines and the pixel islands shifted by their own 1-D solves, as in the transient
            # (without them the one-pixel protocol's Newton stalled on nearly floating islands from 8 x 8 on)
            nr_, nc_ = xb.geometry.shape
            fl = np.ones(nr_ + nc_, dtype=bool)
            fl[rows] = False
            fl[nr_ + cols] = False
            cptr, cnodes, gptr, cgate, csign, cid, nlines = xb._clusters(fl, cache=len(rows) == nr_)
            cg = np.zeros(cptr.size - 1)
            _cluster_g(n, fs["Ap"], fs["Ai"], A, cid, cg)
            clusters = (cptr, cnodes, gptr, cgate, csign, cg, nlines, xb._cthr)
        rc = _newton(n, fs["Ap"], fs["Ai"], A, rhs, x, fs["gp"], fs["gq"], fs["pos_pp"], fs["pos_qq"],
                     fs["pos_pq"], gg, g0, hh, ww, kind, i0, aa, lim, 1e-8, 100, xb._theta, True, False,
                     fs["Lp"], fs["Parent"], fs["Li"], Lx, D, Y, Rp, Ri, Rpos, mark, np.empty(fs["gp"].size),
                     xb._tolg(), J, r, count, *clusters, _NO_CRATE)
        if rc >= 0:
            return x[inv]
        if method == "fast":
            raise _FastSolverError(f"ir_drop_map: the fast Newton failed ({rc})")
    base = xb.G + xb.C * 1e9
    d = np.zeros(xb.n_nodes)
    d[pr] += g_src
    d[pc_] += g_src
    sol = spla.splu((base + sp.diags(d)).tocsc()).solve
    rhs = np.zeros(xb.n_nodes)
    rhs[pc_] = g_src
    saved = getattr(xb, "_on", None)
    xb._on = np.zeros(xb._nl_p.size, dtype=bool)
    try:
        x = xb._nl_solve(sol, ("ohmic", tuple(rows), tuple(cols), g_src), rhs, np.zeros(xb.n_nodes))
    finally:
        xb._zc.clear()
        xb._on = saved
    return x


def _ir_drop_nonlinear(xb: Crossbar, g_src: float = 1e6, method: str = "auto") -> IRDrop:
    """``ir_drop_map(protocol="pixel")`` with the charge-transfer interfaces: one nonlinear DC solve per pixel.

    Double layers shorted (the ohmic state), 1 V and 0 V behind ``1 / g_src`` at the
    two pads, the interfaces at their operating point (Newton, as in the transient).
    """
    nr, nc = xb.geometry.shape
    frac = np.empty((nr, nc))
    for i in range(nr):
        for j in range(nc):
            x = _ohmic_state(xb, [i], [j], g_src, method)
            frac[i, j] = ((x[xb._node("c", i, j)] - x[xb._node("r", i, j)])
                          / (x[xb._col_pad[j]] - x[xb._row_pad[i]]))
    far = (nr - 1, nc - 1)                    # the longest electrodes: contacts at row 0 / column 0
    return IRDrop(fraction=frac, far_pixel=far, far_fraction=float(frac[far]))


def fit_sheet_resistance(geometry: Optional[ArrayGeometry] = None, params: Optional[ActuatorParams] = None,
                         far_fraction: float = FAR_PIXEL_FRACTION, protocol: str = "array",
                         **crossbar_kwargs) -> float:
    """Sheet resistance (ohm/sq) that makes the far pixel get ``far_fraction`` in :func:`ir_drop_map`.

    Parameters
    ----------
    geometry : ArrayGeometry, optional
    params : ActuatorParams, optional
    far_fraction : float
        Target fraction, in (0, 1) (paper: 0.796).
    protocol : {"array", "pixel"}
        The :func:`ir_drop_map` protocol.
    **crossbar_kwargs
        Other :class:`Crossbar` arguments.
    """
    if not (0.0 < far_fraction < 1.0):
        raise ValueError(f"far_fraction must be in (0, 1), got {far_fraction!r}")
    crossbar_kwargs.pop("sheet_resistance", None)

    def f(rs: float) -> float:
        xb = Crossbar(geometry, params=params, sheet_resistance=rs, **crossbar_kwargs)
        return ir_drop_map(xb, protocol).far_fraction - far_fraction

    if protocol not in IR_PROTOCOLS:
        raise ValueError(f"protocol must be one of {IR_PROTOCOLS}, got {protocol!r}")
    return float(brentq(f, 1e-4, 1e3, xtol=1e-6, rtol=1e-8))


# ====================================================================== Table 1 study
@dataclass
class AddressingStudy:
    """Table 1 analogue: average voltage error (% of 1 V) per demo, protocol and blockers.

    Attributes
    ----------
    targets : dict name -> (rows, cols) target, V
    achieved : dict (name, protocol, blockers) -> (rows, cols) final pixel voltages, V (None: not possible)
    error : dict (name, protocol, blockers) -> float, % (NaN: not possible)
    possible : dict name -> bool (DPA can make the target)
    """

    targets: dict
    achieved: dict
    error: dict
    possible: dict

    def table(self) -> str:
        """The study as a Markdown table laid out like the paper's Table 1."""
        names = list(self.targets)
        head = "| | " + " | ".join(f"Demo {n} DPA | Demo {n} PS" for n in names) + " |"
        sep = "|---" * (1 + 2 * len(names)) + "|"
        lines = [head, sep]
        for blk in (False, True):
            if (names[0], "PS", blk) not in self.error:
                continue
            cells = []
            for n in names:
                for p in ("DPA", "PS"):
                    e = self.error[(n, p, blk)]
                    cells.append("N/A" if not np.isfinite(e) else f"{e:.1f} %")
            lines.append(f"| {'with' if blk else 'without'} blockers | " + " | ".join(cells) + " |")
        return "\n".join(lines)


def table1_study(geometry: Optional[ArrayGeometry] = None, dwell: float = 3.0,
                 dpa_hardware: str = "ideal", offset: Optional[float] = None,
                 blockers: tuple = (False, True), **crossbar_kwargs) -> AddressingStudy:
    """Simulate the four demos (:func:`parmslab.scan.demo_patterns`) by DPA and PS, with and without blockers.

    DPA: :func:`~parmslab.scan.direct_passive` (``dpa_hardware``, held one PS frame
    time); PS: :func:`~parmslab.scan.progressive` with ``dwell`` s. Each run starts
    discharged; the error is read at the end of the schedule.

    Parameters
    ----------
    geometry : ArrayGeometry, optional
    dwell : float
        PS dwell, s.
    dpa_hardware : {"ideal", "rig"}
    offset : float, optional
        Level offset of both planners, V (default: the crossbar's calibrated
        :meth:`Crossbar.level_offset`, which a controller would calibrate out).
    blockers : tuple of bool
        Which rows of the table to simulate (default both: without and with blockers).
    **crossbar_kwargs
        Other :class:`Crossbar` arguments.
    """
    from .scan import demo_patterns, direct_passive, progressive, voltage_error

    g = geometry or ArrayGeometry()
    targets = demo_patterns(g.shape)
    achieved, error, possible = {}, {}, {}
    blks = tuple(bool(b) for b in blockers)
    if not blks or len(set(blks)) != len(blks):
        raise ValueError(f"blockers must be a non-empty tuple of distinct bools, got {blockers!r}")
    for blk in blks:
        xb = Crossbar(g, blockers=blk, **crossbar_kwargs)
        off = xb.level_offset(dwell) if offset is None else float(offset)
        dpa_dwell = 2 * g.rows * dwell
        off_dpa = xb.level_offset(dpa_dwell) if offset is None else float(offset)
        for name, V in targets.items():
            d = direct_passive(V, hardware=dpa_hardware, dwell=dpa_dwell, offset=off_dpa)
            possible[name] = bool(d.meta["possible"])
            if possible[name]:
                a = xb.simulate(d, record="steps").final
                achieved[(name, "DPA", blk)], error[(name, "DPA", blk)] = a, voltage_error(a, V)
            else:
                achieved[(name, "DPA", blk)], error[(name, "DPA", blk)] = None, float("nan")
            a = xb.simulate(progressive(V, dwell, offset=off), record="steps").final
            achieved[(name, "PS", blk)], error[(name, "PS", blk)] = a, voltage_error(a, V)
    return AddressingStudy(targets=targets, achieved=achieved, error=error, possible=possible)


#: The paper's Table 1 (average voltage error, % of full scale): (demo, protocol, blockers) -> %.
PAPER_TABLE1: dict = {
    ("I", "DPA", False): 16.4, ("I", "PS", False): 5.9, ("II", "DPA", False): 22.8, ("II", "PS", False): 5.6,
    ("III", "DPA", False): 11.7, ("III", "PS", False): 15.6, ("IV", "PS", False): 33.1,
    ("I", "DPA", True): 13.4, ("I", "PS", True): 3.8, ("II", "DPA", True): 15.3, ("II", "PS", True): 4.1,
    ("III", "DPA", True): 2.0, ("III", "PS", True): 9.2, ("IV", "PS", True): 11.1}


def paper_orderings(error: dict) -> dict:
    """The orderings of the paper's Table 1 that a study's ``error`` (:attr:`AddressingStudy.error`) must show.

    Keys: ``"PS < DPA, I"`` and ``"PS < DPA, II"`` (with and without blockers), ``"DPA < PS, III"`` (both),
    ``"blockers lower PS, <demo>"`` for the four demos, ``"IV not possible by DPA"``; values bool.
    """
    e = error
    out = {}
    for n in ("I", "II"):
        out[f"PS < DPA, {n}"] = all(e[(n, "PS", b)] < e[(n, "DPA", b)] for b in (False, True))
    out["DPA < PS, III"] = all(e[("III", "DPA", b)] < e[("III", "PS", b)] for b in (False, True))
    for n in ("I", "II", "III", "IV"):
        out[f"blockers lower PS, {n}"] = bool(e[(n, "PS", True)] < e[(n, "PS", False)])
    out["IV not possible by DPA"] = bool(np.isnan(e[("IV", "DPA", False)]) and np.isnan(e[("IV", "DPA", True)]))
    return out


@dataclass
class Table1Fit:
    """The calibration of the redox gate's dead band against Table 1 (:func:`table1_fit`).

    Attributes
    ----------
    rows : list of dict
        One per threshold: ``threshold`` (V), ``sheet_resistance`` (ohm/sq, fitted to Fig. S7 there),
        ``rms`` (% over the 14 cells of :data:`PAPER_TABLE1`), ``orderings`` (:func:`paper_orderings`),
        ``ok`` (all of them hold), ``error`` (the study's cells).
    best : dict or None
        The row of least ``rms`` among those with ``ok`` (None if no threshold gives every ordering).
    protocol : str
        The :func:`ir_drop_map` protocol of the sheet-resistance fits.
    """

    rows: list
    best: Optional[dict]
    protocol: str

    def table(self) -> str:
        """The scan as a Markdown table."""
        lines = ["| h (V) | sheet resistance (ohm/sq) | RMS vs Table 1 (%) | every ordering | failed |",
                 "|---|---|---|---|---|"]
        for r in self.rows:
            bad = ", ".join(k for k, v in r["orderings"].items() if not v) or "-"
            mark = " (chosen)" if self.best is r else ""
            lines.append(f"| {r['threshold']:.3f}{mark} | {r['sheet_resistance']:.3f} | {r['rms']:.1f} | "
                         f"{'yes' if r['ok'] else 'no'} | {bad} |")
        return "\n".join(lines)


def table1_fit(thresholds=(0.15, 0.175, 0.2, 0.225, 0.25, 0.275, 0.3), protocol: str = "array",
               width: float = 0.01, share: float = 0.5, geometry: Optional[ArrayGeometry] = None,
               **crossbar_kwargs) -> Table1Fit:
    """Fit the redox gate's dead band ``h`` to the paper's Table 1 under its orderings (how :data:`REDOX_GATE` was set).

    For each ``h``: the sheet resistance is fitted to Fig. S7 (:func:`fit_sheet_resistance` with
    ``protocol``), the Table 1 study is run (:func:`table1_study`), and its RMS deviation from the 14
    cells of :data:`PAPER_TABLE1` is taken. The chosen ``h`` is the least RMS among those that give all of
    the paper's orderings (:func:`paper_orderings`, which the issue requires: PS below DPA for I and II,
    DPA below PS for III, blockers lower every PS error, IV impossible by DPA): a constrained least-squares
    fit on a grid, one global parameter, not tuned per cell. About 10 s per grid point on the 6 x 6 device.

    Parameters
    ----------
    thresholds : iterable of float
        Grid of dead-band half-widths, V.
    protocol : {"array", "pixel"}
        Fig. S7 reading for the sheet resistance.
    width, share : float
        The gate's other parameters (:class:`RedoxGate`).
    geometry : ArrayGeometry, optional
    **crossbar_kwargs
        Other :class:`Crossbar` arguments (not ``charge_transfer`` nor ``sheet_resistance``).
    """
    for k in ("charge_transfer", "sheet_resistance"):
        if k in crossbar_kwargs:
            raise ValueError(f"table1_fit sets {k} itself; do not pass it")
    rows = []
    for h in thresholds:
        gate = RedoxGate(threshold=float(h), share=share, width=width)
        rs = fit_sheet_resistance(geometry, far_fraction=FAR_PIXEL_FRACTION, protocol=protocol,
                                  charge_transfer=gate, **crossbar_kwargs)
        st = table1_study(geometry, charge_transfer=gate, sheet_resistance=rs, **crossbar_kwargs)
        e = st.error
        rms = float(np.sqrt(np.mean([(e[k] - v) ** 2 for k, v in PAPER_TABLE1.items()])))
        od = paper_orderings(e)
        rows.append(dict(threshold=float(h), sheet_resistance=rs, rms=rms, orderings=od, ok=all(od.values()),
                         error=dict(e)))
    ok = [r for r in rows if r["ok"]]
    best = min(ok, key=lambda r: r["rms"]) if ok else None
    return Table1Fit(rows=rows, best=best, protocol=protocol)


def error_vs_size(sizes=(6, 12, 18, 24), pattern: str = "IV", dwell: float = 3.0,
                  blockers: bool = True, **crossbar_kwargs) -> dict[int, float]:
    """PS error (% of 1 V) of one demo pattern on N x N arrays of the default pixel and gap (calibrated offset).

    Parameters
    ----------
    sizes : iterable of int
        Array sizes N (>= 2).
    pattern : {"I", "II", "III", "IV"}
    dwell : float
        PS dwell, s.
    blockers : bool
    """
    from .scan import demo_patterns, progressive, voltage_error

    out = {}
    for n in sizes:
        g = ArrayGeometry(rows=int(n), cols=int(n))
        V = demo_patterns(g.shape)[pattern]
        xb = Crossbar(g, blockers=blockers, **crossbar_kwargs)
        sch = progressive(V, dwell, offset=xb.level_offset(dwell))
        out[int(n)] = voltage_error(xb.simulate(sch, record="steps").final, V)
    return out


@dataclass
class ErrorBudget:
    """Where the error of a progressive-scan frame comes from, per pixel (V; see :func:`ps_error_budget`).

    ``achieved - target == isolated + write + crosstalk_positive + crosstalk_negative`` exactly.

    Attributes
    ----------
    target, achieved : (rows, cols) arrays, V
    isolated : the error the same pixel would have alone (its own 1 x 1 crossbar, no electrode
        resistance, no neighbours, the same drivers and steps): the pixel's incomplete charge in one
        dwell and its relaxation (reservoir, leakage, redox gates) while the other steps run
    write : during the pixel's own step, what the network adds to that (IR drop along the lines,
        the current its lines lose to the other pixels and the lateral paths)
    crosstalk_positive, crosstalk_negative : what the pixel gains or loses in the other steps of the
        positive / negative round (sneak paths through the floating lines, lateral paths), beyond the
        isolated pixel's own relaxation over the same time
    """

    target: Array
    achieved: Array
    isolated: Array
    write: Array
    crosstalk_positive: Array
    crosstalk_negative: Array

    def summary(self, full_scale: float = 1.0) -> dict:
        """Mean absolute value of each term, % of ``full_scale`` (``total`` is the frame's voltage error)."""
        m = lambda a: float(np.mean(np.abs(a)) / full_scale * 100.0)      # noqa: E731
        return dict(total=m(self.achieved - self.target), isolated=m(self.isolated), write=m(self.write),
                    crosstalk_positive=m(self.crosstalk_positive), crosstalk_negative=m(self.crosstalk_negative))


def ps_error_budget(target, crossbar: Optional["Crossbar"] = None, dwell: float = 3.0,
                    offset: Optional[float] = None) -> ErrorBudget:
    """Split the error of one progressive-scan frame (from rest) into its sources, per pixel.

    The frame (:func:`parmslab.scan.progressive`, ``2 rows`` steps) is simulated on ``crossbar``
    and, for every non-zero pixel, the same steps on that pixel alone (a 1 x 1 crossbar of the same
    pixel, drivers, ``dt`` and interface, with no electrode resistance and no lateral path; connected
    only in its own step). The difference of the step-by-step changes, network minus alone, is booked
    to the pixel's own step (``write``) or to the other steps of the positive / negative round
    (``crosstalk_*``); see :class:`ErrorBudget`.

    Parameters
    ----------
    target : (rows, cols) array_like
        Pixel voltages, V.
    crossbar : Crossbar, optional
        Default ``Crossbar(ArrayGeometry(rows, cols))``.
    dwell : float
        PS dwell, s.
    offset : float, optional
        Level offset of the planner, V (default the crossbar's :meth:`Crossbar.level_offset`).
    """
    from dataclasses import replace as _replace

    from .scan import check_target, progressive

    V = check_target(target)
    if crossbar is None:
        crossbar = Crossbar(ArrayGeometry(rows=V.shape[0], cols=V.shape[1]))
    if not isinstance(crossbar, Crossbar):
        raise TypeError(f"crossbar must be a Crossbar, got {type(crossbar).__name__}")
    nr, nc = crossbar.geometry.shape
    if V.shape != (nr, nc):
        raise ValueError(f"target shape {V.shape} does not match the crossbar's {(nr, nc)}")
    off = crossbar.level_offset(dwell) if offset is None else float(offset)
    sch = progressive(V, dwell, offset=off)
    tr = crossbar.simulate(sch, record="steps")
    d = np.diff(np.concatenate([np.zeros((1, nr, nc)), tr.step_end]), axis=0)
    g1 = _replace(crossbar.geometry, rows=1, cols=1, pin=min(crossbar.geometry.pin, 1.0, crossbar.geometry.pitch))
    alone = Crossbar(g1, params=crossbar.params, sheet_resistance=0.0, lateral_conductance=0.0,
                     dac_resistance=crossbar.dac_resistance, gpio_resistance=crossbar.gpio_resistance,
                     isolation=crossbar.isolation, dt=crossbar.dt, quantise=crossbar.quantise,
                     ion_threshold=crossbar.ion_threshold,
                     charge_transfer=crossbar.charge_transfer if crossbar.ion_threshold == 0 else None)
    di = np.zeros_like(d)
    own = np.full((nr, nc), -1, dtype=np.int64)
    for i in range(nr):
        for j in range(nc):
            steps = []
            for k, s in enumerate(sch.steps):
                on = s.rows[i] is not None and s.cols[j] is not None
                if on:
                    own[i, j] = k
                steps.append(Step(rows=(s.rows[i] if on else None,), cols=(s.cols[j] if on else None,),
                                  dwell=s.dwell))
            if own[i, j] < 0:
                continue
            t1 = alone.simulate(Schedule(steps, shape=(1, 1), hardware=sch.hardware, vref=sch.vref),
                                record="steps")
            di[:, i, j] = np.diff(np.concatenate([[0.0], t1.step_end[:, 0, 0]]))
    x = d - di
    ks = np.arange(len(sch.steps))[:, None, None]
    mine = ks == own[None]
    pos = (ks < nr) & ~mine
    neg = (ks >= nr) & ~mine
    return ErrorBudget(target=V, achieved=tr.final.copy(), isolated=di.sum(0) - V,
                       write=np.where(mine, x, 0.0).sum(0), crosstalk_positive=np.where(pos, x, 0.0).sum(0),
                       crosstalk_negative=np.where(neg, x, 0.0).sum(0))


# ====================================================================== SPICE
@dataclass(frozen=True)
class Diode:
    """SPICE diode in series with each pixel (anode on the data line), the paper's crosstalk fix.

    Default: a low-V_F Schottky rectifier (1N5817-like: IS = 31.7 uA, N = 1.373,
    RS = 51 mOhm, no junction capacitance), so that only ~0.2 V is lost at the
    pixel currents here.

    Examples
    --------
    >>> Diode().model_card("dpix")
    '.model dpix D(IS=3.17e-05 N=1.373 RS=0.051)'
    """

    IS: float = 31.7e-6
    N: float = 1.373
    RS: float = 0.051

    def model_card(self, name: str) -> str:
        return f".model {name} D(IS={self.IS:.3g} N={self.N:.4g} RS={self.RS:.3g})"


@dataclass
class SpiceResult:
    """ngspice transient: t (s), pixel (T, rows, cols) V, final (rows, cols) V, netlist text."""

    t: Array
    pixel: Array
    final: Array
    netlist: str


def _fmt(x: float) -> str:
    return f"{x:.10g}"


def to_spice(crossbar: Crossbar, schedule: Schedule, v0: Union[None, CrossbarState, Array] = None,
             diode: Optional[Diode] = None, output: str = "pixels.txt", tstep: Optional[float] = None,
             ramp: float = 1e-4) -> str:
    """ngspice netlist of the crossbar under a schedule (``ngspice -b``).

    Same elements as :meth:`Crossbar.simulate`; each line's driver (source
    behind its output resistance, behind its relay) is a behavioural current
    source ``I = g(t) (v_s(t) - v_pad)`` with piecewise-linear ``g`` (1 / R_driver
    when the relay is closed, 0 when open; ``ramp`` s ramps, 100 us by default: shorter ones
    made ngspice stop at a relay switch with the series diode) and ``v_s``;
    ``uic`` with ``.ic`` from ``v0``. With ``diode`` a diode sits in series with
    every pixel (anode on the data line). The control block writes the
    electrode and double-layer node voltages of every pixel to ``output``.
    """
    crossbar.check_schedule(schedule)
    xb = crossbar
    nr, nc = xb.geometry.shape
    npx = nr * nc
    if xb.ion_threshold > 0:
        # a behavioural dead band made ngspice 39 stop ("timestep too small") at the first
        # topology switch; the PWL solver is checked by time-step convergence instead
        raise ValueError(f"ion_threshold = {xb.ion_threshold} V is not exported to SPICE; use ion_threshold=0")
    ct = xb.charge_transfer is not None
    # the interfaces are written as antiparallel diodes (their whole current), not as their small-signal part
    G = sp.triu(xb.G - xb._G_ct if ct else xb.G, k=1).tocoo()
    G.eliminate_zeros()
    Cm = sp.triu(xb.C, k=1).tocoo()
    # reltol 1e-4 (ngspice's default is 1e-3): with 1e-5 the deck of a Demo IV frame with the default gate
    # (h = 0.25 V) stopped at a switch ("timestep too small", ngspice 39); the frame's pixels agree with
    # the compiled solver within the test's 1 % either way
    lines = [f"* parmslab crossbar {nr}x{nc}, blockers={xb.blockers}, {len(schedule)} steps",
             ".option reltol=1e-4 abstol=1e-12 vntol=1e-8"]
    if ct:
        # nodes behind blocked redox gates (and between a series diode and its gate) are nearly
        # floating: trapezoidal integration stopped there ("timestep too small"); Gear (BDF2, as
        # our solver) does not
        lines.append(".option method=gear")
        # and more Newton iterations per time point at the switching instants (a 4 x 4 Demo I
        # frame stopped at 9 s with "timestep too small" on ngspice 39 with the default 10)
        lines.append(".option itl4=500")
    name = lambda k: "0" if k < 0 else f"n{k}"    # noqa: E731
    c_nodes = set(int(k) for k in xb._node("c", *np.meshgrid(np.arange(nr), np.arange(nc), indexing="ij")).ravel())
    # with a diode, the top double layer hangs from a new node x_k instead of c_k
    remap = {}
    if diode is not None:
        for k in c_nodes:
            remap[k] = f"x{k}"
    # linear pixel: the double layer's elements (to a and dT) hang from c; with the charge transfer
    # only the interface does (written below)
    dl_top = set() if ct else {xb._blk["a"], xb._blk["dT"]}
    npix_block = npx

    def term(k_from: int, k_to: int) -> str:
        # element between electrode c (k_from) and a top-DL node is moved onto x
        if diode is not None and k_from in c_nodes and (k_to // npix_block) in dl_top and k_to < xb.n_pixel_nodes:
            return remap[k_from]
        return name(k_from)

    for idx, (i, j, gval) in enumerate(zip(G.row, G.col, -G.data)):
        if gval <= 0:
            continue
        lines.append(f"R{idx} {term(int(i), int(j))} {term(int(j), int(i))} {_fmt(1.0 / gval)}")
    # grounded conductances: the isolation of every node is ngspice's rshunt; any excess as resistors
    lines.append(f".option rshunt={_fmt(1.0 / xb.isolation)}")
    diag = np.asarray(xb.G.sum(axis=1)).ravel() - xb.isolation
    for k in np.nonzero(diag > 0.5 * xb.isolation)[0]:
        lines.append(f"Rg{k} {name(int(k))} 0 {_fmt(1.0 / diag[k])}")
    for idx, (i, j, cval) in enumerate(zip(Cm.row, Cm.col, -Cm.data)):
        if cval <= 0:
            continue
        lines.append(f"C{idx} {term(int(i), int(j))} {term(int(j), int(i))} {_fmt(cval)}")
    if diode is not None:
        lines.append(diode.model_card("dpix"))
        for k in sorted(c_nodes):
            lines.append(f"D{k} n{k} x{k} dpix")
    if ct and xb._redox:
        # redox gate: a behavioural current source per interface with the whole law i(eta), p -> q
        gate = xb.charge_transfer
        gg, hh, ww = xb._gg, gate.threshold, gate.width
        for k, (p_, q_) in enumerate(zip(xb._nl_p, xb._nl_q)):
            an, ca = remap.get(int(p_), name(int(p_))), name(int(q_))
            u = f"(v({an})-v({ca}))" if ca != "0" else f"v({an})"
            if ww > 0:
                sp_ = lambda x: f"((({x})+abs({x}))/2+ln(1+exp(-abs({x}))))"   # noqa: E731  stable softplus
                law = (f"{_fmt(gg * ww)}*({sp_(f'({u}-{_fmt(hh)})/{_fmt(ww)}')}"
                       f"-{sp_(f'(-{u}-{_fmt(hh)})/{_fmt(ww)}')})")
            else:
                law = f"{_fmt(gg)}*({u}-{_fmt(hh)}*tanh({u}/{_fmt(hh)}))"
            lines.append(f"Bct{k} {an} {ca} I={law}")
    elif ct:
        # Butler-Volmer 2 i0 sinh(eta / (2 v_t)) = a pair of antiparallel ideal diodes (IS = i0, N VT = 2 v_t)
        n_ideal = 2.0 * xb.charge_transfer.v_t / SPICE_VT
        lines.append(f".model dct D(IS={_fmt(xb._i0)} N={_fmt(n_ideal)} RS=0 CJO=0)")
        for k, (p_, q_) in enumerate(zip(xb._nl_p, xb._nl_q)):
            an = remap.get(int(p_), name(int(p_)))
            lines += [f"Dct{k}f {an} {name(int(q_))} dct", f"Dct{k}r {name(int(q_))} {an} dct"]
    # drivers: a behavioural current source per line, I = g(t) * (v_src(t) - v(pad)),
    # with PWL g(t) (relay on: 1 / R_driver, off: 0) and PWL v_src(t)
    pads = np.concatenate([xb._row_pad, xb._col_pad])
    t_edges = np.concatenate([[0.0], np.cumsum([s.dwell for s in schedule.steps])])
    tr = float(ramp)
    drv = [xb._drivers(s, schedule.hardware, schedule.vref) for s in schedule.steps]
    for li, pad in enumerate(pads):
        vs, cs = [], []
        for k, (gd, vsrc) in enumerate(drv):
            t0 = t_edges[k] + (tr if k > 0 else 0.0)
            t1 = t_edges[k + 1]
            vs += [(t0, vsrc[li]), (t1, vsrc[li])]
            cs += [(t0, gd[li]), (t1, gd[li])]
        pwl_v = " ".join(f"{_fmt(t)} {_fmt(v)}" for t, v in vs)
        pwl_c = " ".join(f"{_fmt(t)} {_fmt(v)}" for t, v in cs)
        lines += [f"Vs{li} s{li} 0 PWL({pwl_v})", f"Vg{li} k{li} 0 PWL({pwl_c})",
                  f"Rs{li} s{li} 0 1e6", f"Rk{li} k{li} 0 1e6",
                  f"B{li} 0 n{int(pad)} I=v(k{li})*(v(s{li})-v(n{int(pad)}))"]
    # initial conditions
    st = xb.initial_state(v0)
    ics = [f"v(n{k})={_fmt(st.v[k])}" for k in range(xb.n_nodes) if abs(st.v[k]) > 0]
    if diode is not None:
        ics += [f"v(x{k})={_fmt(st.v[k])}" for k in sorted(c_nodes) if abs(st.v[k]) > 0]
    for k in range(0, len(ics), 8):
        lines.append(".ic " + " ".join(ics[k:k + 8]))
    h = tstep or xb.dt
    lines.append(f".tran {_fmt(h / 10)} {_fmt(t_edges[-1])} 0 {_fmt(h)} uic")
    I, J = np.meshgrid(np.arange(nr), np.arange(nc), indexing="ij")
    vecs = []
    for nm in (xb._outer[0], "a", "b", xb._outer[1]):
        for k in xb._node(nm, I, J).ravel():
            vecs.append(f"v({remap.get(int(k), f'n{int(k)}') if nm == 'c' and diode is not None else f'n{int(k)}'})")
    lines += [".control", "set wr_singlescale", "set wr_vecnames", "option numdgt=10", "run",
              f"wrdata {output} " + " ".join(vecs), "quit", ".endc", ".end"]
    return "\n".join(lines) + "\n"


def run_spice(crossbar: Crossbar, schedule: Schedule, v0: Union[None, CrossbarState, Array] = None,
              diode: Optional[Diode] = None, timeout: float = 300.0) -> SpiceResult:
    """Run :func:`to_spice` through ``ngspice -b`` and return the pixel voltages.

    With a diode, the pixel voltage is read across the pixel itself (from the
    diode's cathode to the scan line), not across diode plus pixel.
    Raises RuntimeError if ngspice is missing or fails.
    """
    import shutil

    exe = shutil.which("ngspice")
    if exe is None:
        raise RuntimeError("ngspice not found on PATH (Debian package 'ngspice')")
    nr, nc = crossbar.geometry.shape
    npx = nr * nc
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "pixels.txt"
        net = to_spice(crossbar, schedule, v0=v0, diode=diode, output=str(out))
        (Path(d) / "deck.cir").write_text(net)
        p = subprocess.run([exe, "-b", "deck.cir"], cwd=d, capture_output=True, text=True, timeout=timeout)
        if p.returncode != 0 or not out.exists():
            raise RuntimeError(f"ngspice failed (rc={p.returncode}): {p.stderr[-500:] or p.stdout[-500:]}")
        data = np.loadtxt(out, skiprows=1)
    t = data[:, 0]
    if t[-1] < schedule.duration * (1 - 1e-6):
        raise RuntimeError(f"ngspice stopped at t = {t[-1]:.4g} s of {schedule.duration:.4g} s: "
                           f"{p.stdout[-300:]}")
    v = data[:, 1:]
    vc, va, vb, vr = (v[:, k * npx:(k + 1) * npx] for k in range(4))
    pix = ((vc - va) + (vb - vr)).reshape(-1, nr, nc)
    return SpiceResult(t=t, pixel=pix, final=pix[-1].copy(), netlist=net)


__all__ = ["Crossbar", "UncalibratedScheduleWarning", "RedoxGate", "REDOX_GATE", "ChargeTransfer", "CHARGE_TRANSFER", "LATERAL_CONDUCTANCE",
           "default_lateral_conductance",
           "separator_lateral_conductance", "CrossbarState", "Trace", "IRDrop", "ir_drop_map", "IR_PROTOCOLS", "PAPER_TABLE1", "paper_orderings", "Table1Fit", "table1_fit", "fit_sheet_resistance",
           "AddressingStudy", "table1_study", "error_vs_size", "ErrorBudget", "ps_error_budget", "Diode", "SpiceResult", "to_spice", "run_spice",
           "lateral_conductance_estimate", "SHEET_RESISTANCE", "BLOCKER_FACTOR", "FAR_PIXEL_FRACTION",
           "EXPLORATORY_THRESHOLD", "EXPLORATORY_LATERAL"]
