"""A strip clamped at one end: ``solve_strip`` (validation and calibration).

The strip lies along x in [0, length] (mm), y in [-width/2, width/2]; the clamp
holds the nodes at x <= 0 (two element rows, so the end rotation is fixed). The
load is either a prescribed *uniaxial* natural curvature ``k`` about the y axis
(natural curvature tensor diag(k, 0): the strip's stress-free shape is a
circular arc of curvature k, the large-rotation test) or a voltage ``V``, which
gives the pixel's *isotropic* natural curvature ``Laminate.natural_curvature(V,
beta)`` (a wide strip then bends cylindrically, a narrow one like a beam: the
shell finds out by itself).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..checks import real
from ..laminate import DEFAULT_BETA, Laminate
from .mesh import ShellMesh, strip_mesh
from .shell import ShellModel, check_membrane
from .solver import NewtonOptions, continuation

Array = NDArray[np.float64]


@dataclass
class StripSolution:
    """Equilibrium of a clamped strip.

    Attributes
    ----------
    tip : (x, z) of the free end's mid-line, mm (the clamp is at x = 0).
    length, width : mm.
    curvature : natural curvature along the strip, 1/mm.
    mesh : ShellMesh; reference, deformed : (n, 3) mm.
    converged, iterations, seconds.

    Examples
    --------
    >>> s = solve_strip(length=10.0, width=2.0, curvature=0.05, h=1.0)
    >>> x, z = s.tip
    >>> round(x, 2), round(z, 2)
    (9.59, 2.45)
    """

    tip: tuple[float, float]
    length: float
    width: float
    curvature: float
    mesh: ShellMesh
    reference: Array
    deformed: Array
    energy: float
    converged: bool
    iterations: int
    factorizations: int
    seconds: float

    @property
    def tip_displacement(self) -> float:
        """Straight-line distance the tip moved, mm."""
        return float(math.hypot(self.tip[0] - self.length, self.tip[1]))

    def centreline(self) -> Array:
        """Deformed mid-line (x, z) points along the strip, (k, 2) mm."""
        ys = self.mesh.ys
        j = int(np.argmin(np.abs(ys)))
        nx = len(self.mesh.xs)
        idx = j * nx + np.arange(nx)
        return self.deformed[idx][:, [0, 2]]


def _check(name: str, v, lo: float = 0.0, strict: bool = True) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a number, got {v!r}") from None
    if not math.isfinite(f) or (f <= lo if strict else f < lo):
        raise ValueError(f"{name} must be finite and {'>' if strict else '>='} {lo}, got {v!r}")
    return f


def solve_strip(length: float = 54.0, width: float = 9.0, *, curvature: float | None = None,
                voltage: float | None = None, beta: float = DEFAULT_BETA, laminate: Laminate = Laminate(),
                h: float | None = None, options: NewtonOptions | None = None,
                membrane: str | None = None) -> StripSolution:
    """Bend a strip clamped at x = 0 by a natural curvature or a voltage.

    Parameters
    ----------
    length, width : float
        Free length and width, mm, > 0.
    curvature : float, optional
        Uniaxial natural curvature along the strip, 1/mm (|k| * length <= 2.2 pi).
    voltage : float, optional
        Voltage, V, in [-1, 1]: isotropic natural curvature of the laminate (mode "plate").
    beta : float
        Electrical expansion coefficient, 1/V (with ``voltage``).
    laminate : Laminate
    h : float, optional
        Element size, mm (default min(1, width / 4, length / 20)).
    membrane : {"cst", "patch"}, optional
        The shell's membrane strain (:class:`~parmslab.fem.shell.ShellModel`; default
        :data:`~parmslab.fem.shell.DEFAULT_MEMBRANE`).

    Returns
    -------
    StripSolution
    """
    t0 = time.perf_counter()
    L = _check("length", length)
    W = _check("width", width)
    if (curvature is None) == (voltage is None):
        raise ValueError("give exactly one of curvature (1/mm) or voltage (V)")
    if h is None:
        h = min(1.0, W / 4, L / 20)
    h = _check("h", h)
    if h > min(L, W) / 2:
        raise ValueError(f"h must be in (0, {min(L, W) / 2}] mm (two elements across), got {h!r}")
    if not isinstance(laminate, Laminate):
        raise TypeError(f"laminate must be a parmslab.Laminate, got {type(laminate).__name__}")
    if curvature is not None:
        k = real("curvature", curvature, "1/mm")
        if not math.isfinite(k) or abs(k) * L > 2.2 * math.pi:
            raise ValueError(f"curvature must be finite with |k| * length <= 2.2 pi, got {curvature!r} 1/mm")
        kk = np.array([k, 0.0, 0.0])
    else:
        v = real("voltage", voltage, "V", -1.0, 1.0)
        beta = real("beta", beta, "1/V", 0.0, 1.0)
        k = float(laminate.natural_curvature(v, beta, mode="plate"))
        kk = np.array([k, k, 0.0])
    membrane = check_membrane(membrane)
    mesh = strip_mesh(L, W, h)
    model = ShellModel(mesh, laminate.membrane_stiffness, laminate.bending_stiffness, laminate.nu_eff,
                       membrane=membrane)
    b0 = np.tile(kk, (mesh.n_tris, 1))
    # clamp rows carry no natural curvature (they are held flat)
    b0[mesh.centroid[:, 0] < 0] = 0.0
    opts = options or NewtonOptions(first_step=0.1, max_step=0.2)
    x, e, stats = continuation(model, b0, None, opts)
    tipn = np.nonzero(np.abs(mesh.nodes[:, 0] - L) < 1e-9)[0]
    tip = x[tipn].mean(axis=0)
    return StripSolution(tip=(float(tip[0]), float(tip[2])), length=L, width=W, curvature=k, mesh=mesh,
                         reference=model.reference(), deformed=x, energy=float(e), converged=True,
                         iterations=stats.iterations, factorizations=stats.factorizations,
                         seconds=time.perf_counter() - t0)
