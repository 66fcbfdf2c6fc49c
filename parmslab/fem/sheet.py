"""The PARMS sheet: ``solve_sheet(V) -> SheetSolution``.

Model (see :mod:`.shell` and :mod:`.field`): the homogenised laminate shell with
the :class:`~parmslab.laminate.Laminate`'s membrane stiffness ``A11`` (N/mm),
bending stiffness ``D11`` (N mm) and weighted Poisson ratio (the same A and D as
``equivalent_plate()``: E = 469 MPa, h = 0.1253 mm, nu = 0.3 for the default
stack) over the whole sheet, gaps and margin included; an isotropic natural
curvature ``Laminate.natural_curvature(phi, beta)`` (mode "plate") where ``phi``
is the voltage field of the conduction solve; the nodes of the centre pin patch
clamped; edges free; no gravity (as in the paper's simulations).
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from ..geometry import ArrayGeometry
from ..laminate import DEFAULT_BETA, Laminate
from .field import triangle_field_map
from .linalg import Factoriser
from .mesh import DEFAULT_GAP_ELEMENTS, ShellMesh, default_element_size, sheet_mesh
from .shell import ShellModel, check_membrane
from .solver import (FEMConvergenceError, NewtonOptions, SolverStats, _damped_newton, continuation,
                     lowest_mode, resolve_options)

Array = NDArray[np.float64]
Voltages = NDArray[np.float64]


@dataclass
class SheetSolution:
    """An equilibrium of the sheet.

    Attributes
    ----------
    V : (rows, cols) pixel voltages, V.
    geometry : ArrayGeometry
    mesh : ShellMesh
    reference : (n, 3) reference node positions (flat, z = 0), mm.
    deformed : (n, 3) deformed node positions, mm.
    energy : elastic energy, N mm.
    stability : smallest eigenvalue of the Hessian with the pin clamped, N/mm
        (> 0: stable; None when not computed).
    branch : how the equilibrium was reached: "ramp" (load ramped from flat),
        "ramp+snap" (a limit point was passed by damped Newton), "+descent"
        (an unstable ramped equilibrium was left along its unstable mode),
        "continued" (ramped from a given initial shape).
    load_path : converged load fractions.
    converged, iterations (Newton), factorizations, seconds (wall time, s).

    Examples
    --------
    >>> from parmslab.fem import solve_sheet
    >>> g = ArrayGeometry(rows=2, cols=2, margin=0.0)
    >>> sol = solve_sheet(np.full((2, 2), 0.05), geometry=g, stability=False)
    >>> sol.converged, sol.grid(4).shape
    (True, (4, 4, 3))
    """

    V: Voltages
    geometry: ArrayGeometry
    mesh: ShellMesh
    reference: Array
    deformed: Array
    energy: float
    stability: float | None
    branch: str
    load_path: list[float]
    converged: bool
    iterations: int
    factorizations: int
    seconds: float
    beta: float
    events: list[str] = field(default_factory=list)
    #: the discretisation: "triangle" (the rotation-free triangle shell, the default) or "spline"
    element: str = "triangle"
    #: the triangle shell's membrane strain, "cst" or "patch" (:class:`~parmslab.fem.shell.ShellModel`);
    #: None for the spline
    membrane: str | None = "cst"
    #: the solver's degrees of freedom when they are not the mesh nodes (the spline's control
    #: points, (n, 3) mm); None for the triangle shell, whose state is ``deformed``
    state: Array | None = field(default=None, repr=False)
    #: exact surface evaluator ``surface(X, Y) -> (..., 3)`` mm for the spline element (None:
    #: the mesh nodes, bilinearly interpolated)
    surface: object = field(default=None, repr=False, compare=False)

    @property
    def displacement(self) -> Array:
        """(n, 3) nodal displacement, mm."""
        return self.deformed - self.reference

    @property
    def stable(self) -> bool | None:
        """True when the smallest Hessian eigenvalue is positive."""
        return None if self.stability is None else bool(self.stability > 0)

    def grid(self, n: int = 20) -> Array:
        """Displacement (n, n, 3), mm, at ``geometry.sampling_grid(n)`` (z is ``[..., 2]``)."""
        X, Y = self.geometry.sampling_grid(n)
        if self.surface is not None:
            return self.surface(X, Y) - np.stack([X, Y, np.zeros_like(X)], axis=-1)
        return interpolate_nodal(self.mesh, self.displacement, X, Y)

    def height_range(self) -> float:
        """max z - min z of the deformed sheet, mm."""
        z = self.deformed[:, 2]
        return float(z.max() - z.min())


def interpolate_nodal(mesh: ShellMesh, values: Array, X: Array, Y: Array) -> Array:
    """Bilinear interpolation of nodal values (n, k) on the structured mesh at (X, Y) mm."""
    xs, ys = mesh.xs, mesh.ys
    x, y = np.asarray(X, float).ravel(), np.asarray(Y, float).ravel()
    i = np.clip(np.searchsorted(xs, x) - 1, 0, len(xs) - 2)
    j = np.clip(np.searchsorted(ys, y) - 1, 0, len(ys) - 2)
    tx = ((x - xs[i]) / (xs[i + 1] - xs[i]))[:, None]
    ty = ((y - ys[j]) / (ys[j + 1] - ys[j]))[:, None]
    nx = len(xs)
    v = values.reshape(len(ys), nx, -1)
    out = ((1 - tx) * (1 - ty) * v[j, i] + tx * (1 - ty) * v[j, i + 1]
           + (1 - tx) * ty * v[j + 1, i] + tx * ty * v[j + 1, i + 1])
    return out.reshape(np.shape(X) + (values.shape[1],))


@dataclass
class SheetModel:
    """Everything about a sheet that does not depend on the voltages (cached, reused).

    Examples
    --------
    >>> m = sheet_model(ArrayGeometry(rows=2, cols=2, margin=0.0))
    >>> m.shell.mesh.n_nodes > 0
    True
    """

    geometry: ArrayGeometry
    laminate: Laminate
    shell: ShellModel
    field_map: Array          # (n_tris, rows*cols)
    blockers: bool
    factoriser: Factoriser

    def natural_curvature(self, V: Voltages, beta: float) -> Array:
        """Natural curvature tensor per triangle (m, 3) [xx, yy, xy], 1/mm."""
        phi = self.field_map @ np.asarray(V, float).ravel()
        k = self.laminate.natural_curvature(phi, beta, mode="plate")
        return np.column_stack([k, k, np.zeros_like(k)])


@functools.lru_cache(maxsize=16)
def sheet_model(geometry: ArrayGeometry = ArrayGeometry(), h: float | None = None,
                laminate: Laminate = Laminate(), blockers: bool = True, gap_elements: int = DEFAULT_GAP_ELEMENTS,
                membrane: str = "cst") -> SheetModel:
    """Build (and cache) the mesh, stiffness and voltage-field map of a sheet."""
    mesh = sheet_mesh(geometry, h, gap_elements)
    shell = ShellModel(mesh, laminate.membrane_stiffness, laminate.bending_stiffness, laminate.nu_eff,
                       membrane=membrane)
    fmap = triangle_field_map(geometry, mesh, blockers=blockers)
    return SheetModel(geometry, laminate, shell, fmap, blockers, Factoriser())


def default_gap_elements(element: str = "triangle") -> int:
    """Elements (knot spans) across each half gap when ``solve_sheet(gap_elements=None)``:
    :data:`~parmslab.fem.mesh.DEFAULT_GAP_ELEMENTS` for the triangle shell, 1 for the spline."""
    return 1 if element == "spline" else DEFAULT_GAP_ELEMENTS


def solve_sheet(V, geometry: ArrayGeometry = ArrayGeometry(), *, beta: float = DEFAULT_BETA,
                h: float | None = None, laminate: Laminate = Laminate(), blockers: bool = True,
                initial: SheetSolution | Array | None = None, stability: bool = True,
                stabilise: bool = False, options: NewtonOptions | None = None,
                gap_elements: int | None = None, element: str = "triangle",
                membrane: str | None = None, load_steps: str | None = None) -> SheetSolution:
    """Large-deformation equilibrium of the sheet for pixel voltages ``V``.

    Parameters
    ----------
    V : array_like
        Pixel voltages, V, shape ``geometry.shape``, each in [-1, 1].
    geometry : ArrayGeometry
        Array layout (mm); the margin is part of the sheet.
    beta : float
        Electrical expansion coefficient, 1/V, finite and in [0, 1].
    h : float, optional
        Element size, mm (default :func:`~parmslab.fem.mesh.default_element_size`).
    laminate : Laminate
        Stack (mm, MPa).
    blockers : bool
        Polymer blockers in the gaps (short voltage decay length, see :mod:`.field`).
    initial : SheetSolution or (n, 3) array, optional
        Where to start (branch "continued": a history-dependent path, e.g. the previous
        frame of a sequence). A SheetSolution (same mesh): its load is ramped to the new
        one from its shape, as the pixels' charge changes (the physical path; "+snap"
        if it passes a limit point). Node positions (n, 3) mm alone: the full load is
        applied at once and an energy-decreasing damped Newton finds the nearest
        equilibrium. By default the load is ramped from flat (branch "ramp").
    stability : bool
        Compute the smallest eigenvalue of the constrained Hessian (costs one
        more factorisation and a few solves).
    stabilise : bool
        If the ramped equilibrium is unstable, descend along its unstable mode
        to a stable one.
    options : NewtonOptions, optional
    gap_elements : int, optional
        Minimum number of elements (knot spans for the spline) across each half of a gap
        (default :data:`~parmslab.fem.mesh.DEFAULT_GAP_ELEMENTS` = 1 for the triangle shell
        since 2026-12-24, 2 before and in ``data/dataset``; 1 for the spline).
    element : {"triangle", "spline"}
        The discretisation of the same shell model: "triangle" (default; the rotation-free
        triangle shell of :mod:`.shell`, which made the shipped dataset) or "spline" (the
        quadratic B-spline shell of :mod:`.spline`: C1 surface, exact clamp, an independent check;
        ``mesh``/``deformed`` are then the surface at the default triangle mesh's nodes,
        ``state`` the control points, and ``grid`` evaluates the spline exactly).
    membrane : {"cst", "patch"}, optional
        The triangle shell's membrane strain (:class:`~parmslab.fem.shell.ShellModel`; default
        :data:`~parmslab.fem.shell.DEFAULT_MEMBRANE`). Not used by the spline.
    load_steps : {"v1", "v2", "v3"}, optional
        The continuation's load-stepping schedule (:data:`~parmslab.fem.solver.LOAD_STEPS`;
        default ``"v3"``, before it ``"v2"``; ``"v1"`` made ``data/dataset``). Not with ``options``.

    Returns
    -------
    SheetSolution

    Raises
    ------
    ValueError, TypeError
        Bad voltages, geometry or mesh size.
    FEMConvergenceError
        The continuation failed after load-step refinement.
    """
    t0 = time.perf_counter()
    if not isinstance(geometry, ArrayGeometry):
        raise TypeError(f"geometry must be an ArrayGeometry, got {type(geometry).__name__}")
    Vc = geometry.check_voltages(V)
    from ..checks import real
    beta = real("beta", beta, "1/V", 0.0, 1.0)
    if h is None:
        h = default_element_size(geometry)
    h = real("h", h, "mm", 0.0, lo_open=True)
    if element not in ("triangle", "spline"):
        raise ValueError(f"element must be 'triangle' or 'spline', got {element!r}")
    if gap_elements is None:
        gap_elements = default_gap_elements(element)
    membrane = check_membrane(membrane)
    options = resolve_options(options, load_steps)
    if element == "spline":
        from .spline import spline_model
        model = spline_model(geometry, float(h), laminate, bool(blockers), int(gap_elements))
    else:
        model = sheet_model(geometry, float(h), laminate, bool(blockers), int(gap_elements), membrane)
    shell = model.shell
    n_nodes = shell.n_nodes if element == "spline" else shell.mesh.n_nodes
    b0 = model.natural_curvature(Vc, float(beta))
    stats = SolverStats()
    x0 = None
    branch = "ramp"
    if initial is not None:
        if isinstance(initial, SheetSolution) and initial.element != element:
            raise ValueError(f"initial was solved with element={initial.element!r}, this solve uses {element!r}")
        try:
            if isinstance(initial, SheetSolution):
                x0 = initial.state if initial.state is not None else initial.deformed
            else:
                x0 = np.asarray(initial, float)
        except (TypeError, ValueError):
            raise TypeError(f"initial must be a SheetSolution or an ({n_nodes}, 3) array of node "
                            f"positions in mm, got {type(initial).__name__}") from None
        if x0.shape != (n_nodes, 3):
            raise ValueError(f"initial must have shape ({n_nodes}, 3) mm (the same mesh), got {x0.shape}")
        if not np.all(np.isfinite(x0)):
            raise ValueError("initial contains NaN or inf node positions (mm)")
        branch = "continued"
        if isinstance(initial, SheetSolution):
            # the physical path: the load ramped from the previous equilibrium's own natural
            # curvature to the new one (as the pixels charge), starting at its shape
            b_prev = model.natural_curvature(initial.V, float(initial.beta))
            x, energy, stats = continuation(shell, b0, x0, options, model.factoriser, stats, b_start=b_prev)
            if any(ev.startswith("snap") for ev in stats.events):
                branch = "continued+snap"
        else:
            ok, x, = _damped_newton(shell, x0, b0, options or NewtonOptions(), model.factoriser, stats)
            if not ok:
                raise FEMConvergenceError("damped Newton from the initial shape failed", 0.0)
            energy = shell.energy(x, b0)
            stats.load_path.append(1.0)
    else:
        x, energy, stats = continuation(shell, b0, None, options, model.factoriser, stats)
        if any(ev.startswith("snap") for ev in stats.events):
            branch = "ramp+snap"
    lam_min = None
    if stability or stabilise:
        _, _, K = shell.gradient_hessian(x, b0)
        stats.factorizations += 1
        lam_min, mode = lowest_mode(K, model.factoriser)
        tries = 0
        while stabilise and lam_min < 0 and tries < 4:
            tries += 1
            d = np.zeros(3 * n_nodes)
            d[shell.free] = mode
            d = d.reshape(-1, 3)
            kmax = int(np.argmax(np.abs(d[:, 2])))
            d *= np.sign(d[kmax, 2]) * (0.05 * max(geometry.sample_size)) / max(np.abs(d).max(), 1e-300)
            ok, xm = _damped_newton(shell, x + d, b0, options or NewtonOptions(), model.factoriser, stats)
            if not ok:
                break
            x = xm
            energy = shell.energy(x, b0)
            _, _, K = shell.gradient_hessian(x, b0)
            lam_min, mode = lowest_mode(K, model.factoriser)
            if "+descent" not in branch:
                branch += "+descent"
            stats.events.append("left an unstable equilibrium along its lowest mode")
    common = dict(V=Vc, geometry=geometry, energy=float(energy), stability=lam_min, branch=branch,
                  load_path=stats.load_path, converged=True, iterations=stats.iterations,
                  factorizations=stats.factorizations, beta=float(beta), events=stats.events)
    if element == "spline":
        disp = sheet_mesh_cached(geometry)
        ref = np.column_stack([disp.nodes, np.zeros(disp.n_nodes)])
        surf = functools.partial(shell.surface, x)
        return SheetSolution(mesh=disp, reference=ref, deformed=surf(disp.nodes[:, 0], disp.nodes[:, 1]),
                             seconds=time.perf_counter() - t0, element="spline", membrane=None, state=x,
                             surface=surf, **common)
    return SheetSolution(mesh=shell.mesh, reference=shell.reference(), deformed=x,
                         seconds=time.perf_counter() - t0, membrane=membrane, **common)


@functools.lru_cache(maxsize=8)
def sheet_mesh_cached(geometry: ArrayGeometry, h: float | None = None) -> ShellMesh:
    """The (cached) triangle mesh of a sheet: where a spline solution shows its surface."""
    return sheet_mesh(geometry, h)
