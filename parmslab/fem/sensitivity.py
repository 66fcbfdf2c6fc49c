"""Exact sensitivities of a sheet equilibrium, and the FEM as a forward model for control.

At an equilibrium ``g(x, V) = 0`` (the energy gradient on the free DOFs) the implicit
function theorem gives the response to a small voltage change::

    K dx/dV_p = - dg/dV_p,        K = d g / d x   (the Hessian, positive definite when stable)

The natural curvature is linear in the voltages and the gradient is affine in the natural
curvature, so ``dg/dV_p = g(x, b_p) - g(x, 0)`` with ``b_p`` the natural curvature of one
volt on pixel ``p`` alone: one factorisation and ``rows * cols`` solves give the whole
Jacobian of the sampled surface, exact for the branch the sheet is on (a finite-difference
FEM Jacobian would cost ``rows * cols`` nonlinear solves and could jump branches).

:class:`FEMForward` wraps this as a forward model (``predict`` / ``jacobian``) for
:func:`parmslab.control.closed_loop`: its corrections then use the physics' own Jacobian,
not a surrogate's, so the loop does not wait for a well-trained MLP.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..geometry import ArrayGeometry
from ..laminate import DEFAULT_BETA, Laminate
from .mesh import DEFAULT_GAP_ELEMENTS, default_element_size
from .sheet import SheetSolution, interpolate_nodal, sheet_model, solve_sheet
from .solver import FEMConvergenceError

Array = NDArray[np.float64]

__all__ = ["sheet_sensitivity", "FEMForward"]


def sheet_sensitivity(sol: SheetSolution, n: int = 20, *, h: float | None = None,
                      laminate: Laminate = Laminate(), blockers: bool = True,
                      gap_elements: int | None = None, component: str = "z") -> Array:
    """Jacobian of the sampled surface of an equilibrium with respect to the pixel voltages.

    Parameters
    ----------
    sol : SheetSolution
        A converged equilibrium from :func:`~parmslab.fem.solve_sheet` (made with the same
        ``h``, ``laminate``, ``blockers`` and ``gap_elements`` as given here; either element:
        the triangle shell or the spline shell; ``gap_elements`` defaults to the solver's).
    n : int
        Points per side of ``geometry.sampling_grid(n)``, >= 2.
    component : {"z", "displacement"}
        ``"z"``: ``(n * n, rows * cols)`` mm/V; ``"displacement"``: ``(n * n * 3, rows * cols)``.

    Returns
    -------
    ndarray
        Row-major grid points (and components), row-major pixels.

    Examples
    --------
    >>> from parmslab.fem import solve_sheet
    >>> g = ArrayGeometry(rows=2, cols=2, margin=0.0)
    >>> J = sheet_sensitivity(solve_sheet(np.full((2, 2), 0.1), geometry=g, stability=False), n=4)
    >>> J.shape
    (16, 4)
    """
    if not isinstance(sol, SheetSolution):
        raise TypeError(f"sol must be a SheetSolution, got {type(sol).__name__}")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
        raise ValueError(f"n must be an integer >= 2 (grid points per side), got {n!r}")
    if component not in ("z", "displacement"):
        raise ValueError(f"component must be 'z' or 'displacement', got {component!r}")
    g = sol.geometry
    hh = float(h if h is not None else default_element_size(g))
    if sol.element == "spline":
        from .spline import spline_model
        model = spline_model(g, hh, laminate, bool(blockers), int(1 if gap_elements is None else gap_elements))
        shell = model.shell
        n_nodes = shell.n_nodes
        if sol.state is None or sol.state.shape != (n_nodes, 3):
            raise ValueError(f"sol was solved on a spline of {0 if sol.state is None else len(sol.state)} control "
                             f"points, the options given here make {n_nodes}: pass the h, gap_elements of the solve")
        x = sol.state
    elif sol.element == "triangle":
        model = sheet_model(g, hh, laminate, bool(blockers), int(DEFAULT_GAP_ELEMENTS if gap_elements is None else gap_elements),
                            sol.membrane or "cst")
        shell = model.shell
        n_nodes = shell.mesh.n_nodes
        if n_nodes != sol.mesh.n_nodes:
            raise ValueError(f"sol was solved on a mesh of {sol.mesh.n_nodes} nodes, the options given here make "
                             f"{n_nodes}: pass the h, gap_elements of the solve")
        x = sol.deformed
    else:
        raise ValueError(f"sol.element must be 'triangle' or 'spline', got {sol.element!r}")
    free = shell.free
    b0 = model.natural_curvature(sol.V, sol.beta)
    _, _, K = shell.gradient_hessian(x, b0)
    solve = model.factoriser.factor(K)
    k = g.rows * g.cols
    g0 = shell.gradient(x, np.zeros_like(b0))
    R = np.empty((len(free), k))
    for p in range(k):
        e = np.zeros(k)
        e[p] = 1.0
        R[:, p] = (shell.gradient(x, model.natural_curvature(e.reshape(g.shape), sol.beta)) - g0)[free]
    dX = np.asarray(solve(R)).reshape(len(free), k)
    dx = np.zeros((3 * n_nodes, k))
    dx[free] = -dX
    dx = dx.reshape(n_nodes, 3, k)
    X, Y = g.sampling_grid(n)
    if sol.element == "spline":       # the surface is linear in the control points
        Nx, Ny = shell.ax.basis(X.ravel()), shell.ay.basis(Y.ravel())
        J = np.einsum("pj,jic,pi->pc", Ny, dx.reshape(shell.ay.nb, shell.ax.nb, 3 * k), Nx).reshape(n * n, 3, k)
        return J[:, 2, :] if component == "z" else J.reshape(n * n * 3, k)
    if component == "z":
        return interpolate_nodal(sol.mesh, dx[:, 2, :], X, Y).reshape(n * n, k)
    J = interpolate_nodal(sol.mesh, dx.reshape(n_nodes, 3 * k), X, Y)
    return J.reshape(n * n, 3, k).reshape(n * n * 3, k)


class FEMForward:
    """The FEM as a forward model: ``predict`` (heights on the grid) and its exact ``jacobian``.

    Parameters
    ----------
    geometry : ArrayGeometry, optional
    n : int
        Points per side of the sampling grid (default 20, the paper's).
    beta : float
        Electrical expansion coefficient, 1/V.
    follow : bool
        Start each new solve from the last solution (branch "continued"), as the
        device carries its mechanical state from frame to frame (default). With
        ``follow=False`` every solve is ramped from flat (the dataset's definition).
    cache : int
        Solutions kept, by voltage pattern.
    vmin, vmax : float
        Voltage window of the model, V (within the actuator's [-1, 1]).
    **solve_kw
        Passed to :func:`~parmslab.fem.solve_sheet` (``h``, ``laminate``, ``blockers``,
        ``gap_elements``, ``element``, ``membrane``...).

    ``predict`` costs one nonlinear solve per new pattern (seconds; a few Newton
    iterations when the pattern is close to the last one), ``jacobian`` one more
    factorisation and ``rows * cols`` linear solves.

    Examples
    --------
    >>> g = ArrayGeometry(rows=2, cols=2, margin=0.0)
    >>> fem = FEMForward(g, n=4)
    >>> fem.predict(np.full((2, 2), 0.1)).shape, fem.jacobian(np.full((2, 2), 0.1)).shape
    ((4, 4), (16, 4))
    """

    kind = "forward"
    field = "z"

    def __init__(self, geometry: ArrayGeometry | None = None, n: int = 20, *, beta: float = DEFAULT_BETA,
                 follow: bool = True, cache: int = 32, vmin: float = -1.0, vmax: float = 1.0,
                 **solve_kw: Any) -> None:
        g = ArrayGeometry() if geometry is None else geometry
        if not isinstance(g, ArrayGeometry):
            raise TypeError(f"geometry must be an ArrayGeometry, got {type(g).__name__}")
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
            raise ValueError(f"n must be an integer >= 2 (grid points per side), got {n!r}")
        if isinstance(cache, bool) or not isinstance(cache, (int, np.integer)) or cache < 1:
            raise ValueError(f"cache must be an integer >= 1 (solutions kept), got {cache!r}")
        bad = set(solve_kw) - {"h", "laminate", "blockers", "gap_elements", "options", "element", "membrane",
                               "load_steps"}
        if bad:
            raise TypeError(f"unknown solve_sheet options {sorted(bad)}; allowed: h, laminate, blockers, "
                            "gap_elements, options, element, membrane, load_steps")
        self.geometry, self.n, self.beta, self.follow = g, int(n), float(beta), bool(follow)
        if not (np.isfinite(vmin) and np.isfinite(vmax) and -1.0 <= vmin < vmax <= 1.0):
            raise ValueError(f"need -1 <= vmin < vmax <= 1 (V, the actuator window), got {vmin!r}, {vmax!r}")
        self.vmin, self.vmax = float(vmin), float(vmax)
        from .shell import check_membrane
        check_membrane(solve_kw.get("membrane"))
        from .solver import resolve_options
        resolve_options(solve_kw.get("options"), solve_kw.get("load_steps"))       # checked here, not at a solve
        self._kw = solve_kw
        self._cache: OrderedDict[bytes, SheetSolution] = OrderedDict()
        self._size = int(cache)
        self._last: SheetSolution | None = None
        self.solves = 0

    def reset(self) -> None:
        """Forget the history (the next solve is ramped from flat) and the cache."""
        self._cache.clear()
        self._last = None

    def solution(self, V: ArrayLike) -> SheetSolution:
        """The equilibrium for ``V`` (rows, cols) V (cached; continued from the last one with ``follow``)."""
        Vc = self.geometry.check_voltages(V, self.vmin, self.vmax)
        key = np.round(Vc, 12).tobytes()
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            self._last = hit
            return hit
        init = self._last if self.follow else None
        try:
            sol = solve_sheet(Vc, geometry=self.geometry, beta=self.beta, initial=init, stability=False, **self._kw)
        except FEMConvergenceError:
            if init is None:
                raise
            sol = solve_sheet(Vc, geometry=self.geometry, beta=self.beta, stability=False, **self._kw)
        self.solves += 1
        self._cache[key] = sol
        if len(self._cache) > self._size:
            self._cache.popitem(last=False)
        self._last = sol
        return sol

    def predict(self, V: ArrayLike) -> Array:
        """Heights (n, n) mm for one pattern (rows, cols), or (B, n, n) for a batch."""
        a = np.asarray(V, dtype=float)
        shp = self.geometry.shape
        if a.shape == shp:
            return self.solution(a).grid(self.n)[..., 2]
        if a.ndim == 3 and a.shape[1:] == shp:
            return np.stack([self.solution(v).grid(self.n)[..., 2] for v in a])
        raise ValueError(f"V must have shape {shp} or (B, {shp[0]}, {shp[1]}) V, got {a.shape}")

    def jacobian(self, V: ArrayLike) -> Array:
        """d z / d V at the equilibrium for ``V``: (n * n, rows * cols) mm/V."""
        kw = {k: v for k, v in self._kw.items() if k in ("h", "laminate", "blockers", "gap_elements")}
        return sheet_sensitivity(self.solution(V), self.n, **kw)
