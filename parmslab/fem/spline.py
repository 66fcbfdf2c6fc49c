"""Isogeometric Kirchhoff-Love shell of the sheet: quadratic B-splines (C1) on the array's knot lines.

The same continuum model as :mod:`.shell` (St Venant-Kirchhoff membrane, Koiter bending
with the natural curvature of the thermal analogy, geometrically exact), discretised
differently: the mid-surface is a tensor-product quadratic B-spline ``x(X, Y) =
sum_ij N_i(X) M_j(Y) P_ij`` whose knot lines include every pixel edge, gap centre, pin
edge and the sheet edges (spacing at most ``h`` between them). A C1 quadratic may change
its curvature across a knot, which is where the natural curvature jumps (pixel edges),
so the load is represented without smearing; the curvature ``r_,ab`` is exact second
derivatives of the spline, not a stencil fit.

The energy density is integrated with 2 x 2 Gauss points per knot cell (default;
``ngauss=3`` is the full rule): the reduced rule relieves the membrane locking of
quadratic splines on tight rolls (measured: a strip rolled half a turn at radius 5.7 mm is
0.62 / 0.13 mm off at h = 1.5 / 1.0 mm with 2 x 2 against 4.4 / 1.3 mm with 3 x 3; at
h = 0.5 both are within 0.1 mm). At each Gauss point the element energy is :func:`.shell.element_derivatives`
of the 15 numbers ``[F (3 x 2), r_,ab (3 x 3)]``, linear in the 9 control points of
the cell, so the Hessian is ``G^T H G`` exactly as in :class:`.shell.ShellModel`.

The centre pin patch is clamped exactly: every control point whose basis function is
non-zero inside the patch is fixed, so the displacement vanishes on the patch and,
by C1 continuity, so does its slope at the patch edge.

Status (2026-12-24): an alternative element, ``solve_sheet(V, element="spline")``;
the default (and the shipped dataset) is still the triangle shell. The element loop is the
compiled width-9 loop of :mod:`.kernel` when numba is present, over the knot cells (``cells``:
the Gauss points of a cell are summed before the scatter; 26 ms per energy, gradient and Hessian
on the default sheet at h = 1.5 mm on one core of the AVX-512 machine, against 43 ms when each
Gauss point was scattered; the NumPy path is kept here as the reference). See ``docs/benchmarks.md`` ("the triangle
shell against the spline shell", ``benchmarks/element_study.py``; time against accuracy,
``benchmarks/element_cost.py``).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.interpolate import BSpline

from ..geometry import ArrayGeometry
from ..laminate import Laminate
from . import kernel as _kernel
from .field import DECAY_LENGTH_BLOCKERS, DECAY_LENGTH_OPEN, _bilinear, _fine_field
from .linalg import Factoriser
from .mesh import _axis_nodes
from .shell import element_derivatives, second_fundamental_form

Array = NDArray[np.float64]

#: Spline degree (quadratic: C1 across knots).
DEGREE: int = 2


def axis_breaks(geometry: ArrayGeometry, centres: Array, half: float, h: float, gap_spans: int = 1) -> Array:
    """Knot lines of one axis, mm: pixel edges, gap centres, the pin edge, the centre and the
    sheet edges, with spans of at most ``h`` between them and at least ``gap_spans`` per half gap."""
    b = [0.0, half]
    for c in centres:
        b += [c - geometry.pixel / 2, c + geometry.pixel / 2, c - geometry.pitch / 2, c + geometry.pitch / 2]
    b = sorted({round(abs(v), 12) for v in b if abs(v) <= half + 1e-9})
    hp = geometry.pin / 2
    if min(abs(hp - v) for v in b) > 1e-6:
        b = sorted(b + [hp])
    pos = _axis_nodes(b, h, geometry.gap if geometry.gap > 0 else 0.0, gap_spans)
    return np.concatenate([-pos[:0:-1], pos]) if pos[0] == 0.0 else np.concatenate([-pos[::-1], pos])


@dataclass
class SplineAxis:
    """Open quadratic B-spline basis on one axis, with Gauss points per span."""

    breaks: Array
    ngauss: int = 2

    def __post_init__(self) -> None:
        p = DEGREE
        b = np.asarray(self.breaks, float)
        if b.ndim != 1 or len(b) < 2 or np.any(np.diff(b) <= 0):
            raise ValueError("breaks must be strictly increasing knot lines (mm)")
        self.knots = np.concatenate([[b[0]] * p, b, [b[-1]] * p])
        self.nb = len(self.knots) - p - 1
        self.greville = np.array([self.knots[i + 1:i + 1 + p].mean() for i in range(self.nb)])
        self._spl = BSpline(self.knots, np.eye(self.nb), p, extrapolate=False)
        self._d = [self._spl, self._spl.derivative(1), self._spl.derivative(2)]
        gx, gw = np.polynomial.legendre.leggauss(int(self.ngauss))
        a, c = b[:-1], b[1:]
        self.points = (0.5 * (a + c)[:, None] + 0.5 * (c - a)[:, None] * gx[None]).ravel()
        self.weights = (0.5 * (c - a)[:, None] * gw[None]).ravel()
        self.first = np.repeat(np.arange(len(b) - 1), int(self.ngauss))   # span s: functions s .. s + p
        r = np.arange(len(self.points))[:, None]
        idx = self.first[:, None] + np.arange(p + 1)[None]
        self.values = [np.nan_to_num(f(self.points))[r, idx] for f in self._d]   # 3 x (npts, p + 1)

    def support(self) -> tuple[Array, Array]:
        """(lo, hi) of each basis function's support, mm."""
        p = DEGREE
        return self.knots[:self.nb], self.knots[p + 1:p + 1 + self.nb]

    def basis(self, x: Array, der: int = 0) -> Array:
        """All basis functions (or their ``der``-th derivative) at x: (len(x), nb)."""
        x = np.clip(np.asarray(x, float).ravel(), self.breaks[0], self.breaks[-1])
        return np.nan_to_num(self._d[der](x))


class SplineShell(_kernel.CompiledShellMixin):
    """Energy of the spline shell of a sheet, with the interface of :class:`.shell.ShellModel`
    that the Newton solver uses (``free``, ``reference``, ``energy``, ``gradient``,
    ``gradient_hessian``). Degrees of freedom: the control points (n, 3), mm."""

    def __init__(self, geometry: ArrayGeometry, h: float, A: float, D: float, nu: float,
                 ngauss: int = 2, gap_spans: int = 1) -> None:
        g = geometry
        hx, hy = g.half_extent
        self.geometry = g
        self.h = float(h)
        self.ax = SplineAxis(axis_breaks(g, g.column_x(), hx, h, gap_spans), ngauss)
        self.ay = SplineAxis(axis_breaks(g, g.row_y(), hy, h, gap_spans), ngauss)
        ax, ay = self.ax, self.ay
        self.A, self.D, self.nu = float(A), float(D), float(nu)
        nbx, nby = ax.nb, ay.nb
        self.n_nodes = nbx * nby
        self.n_dof = 3 * self.n_nodes
        P = np.zeros((nby, nbx, 3))
        P[..., 0], P[..., 1] = np.meshgrid(ax.greville, ay.greville)    # reproduces x(X, Y) = (X, Y, 0)
        self._ref = P.reshape(-1, 3)
        IY, IX = np.meshgrid(np.arange(len(ay.points)), np.arange(len(ax.points)), indexing="ij")
        IX, IY = IX.ravel(), IY.ravel()
        m = len(IX)
        self.points = np.column_stack([ax.points[IX], ay.points[IY]])
        self.weights = ax.weights[IX] * ay.weights[IY]
        q = DEGREE + 1
        ns = q * q
        st = np.empty((m, ns), np.int64)
        G = np.zeros((m, 5, ns))
        (Nx, Nx1, Nx2), (Ny, Ny1, Ny2) = ax.values, ay.values
        k = 0
        for b in range(q):
            for a in range(q):
                st[:, k] = (ay.first[IY] + b) * nbx + (ax.first[IX] + a)
                G[:, 0, k] = Nx1[IX, a] * Ny[IY, b]
                G[:, 1, k] = Nx[IX, a] * Ny1[IY, b]
                G[:, 2, k] = Nx2[IX, a] * Ny[IY, b]
                G[:, 3, k] = Nx[IX, a] * Ny2[IY, b]
                G[:, 4, k] = Nx1[IX, a] * Ny1[IY, b]
                k += 1
        self.stencil, self._G = st, G
        # the knot cells: the ngauss x ngauss Gauss points of a cell share its 3 x 3 control points
        ng, npx = int(ngauss), len(ax.points)
        ncy, ncx = len(ay.points) // ng, npx // ng
        cy, cx, by, bx = np.meshgrid(np.arange(ncy), np.arange(ncx), np.arange(ng), np.arange(ng), indexing="ij")
        self.cells = ((cy * ng + by) * npx + cx * ng + bx).reshape(ncy * ncx, ng * ng).astype(np.int64)
        if np.any(st[self.cells] != st[self.cells[:, :1]]):   # pragma: no cover - a construction invariant
            raise AssertionError("the Gauss points of a knot cell must share its control points")
        self._Gt = np.ascontiguousarray(G.transpose(0, 2, 1))
        self._ns = ns
        idx5 = np.array([[2 * i, 2 * i + 1, 6 + 3 * i, 7 + 3 * i, 8 + 3 * i] for i in range(3)])
        self._idx5 = idx5
        self._hq = (idx5[:, None, :, None] * 15 + idx5[None, :, None, :]).ravel()
        # clamp: every function non-zero inside the (open) pin patch
        hp = g.pin / 2
        lo, hi = ax.support()
        fx = (hi > -hp + 1e-9) & (lo < hp - 1e-9)
        lo, hi = ay.support()
        fy = (hi > -hp + 1e-9) & (lo < hp - 1e-9)
        self.fixed = np.nonzero((fy[:, None] & fx[None, :]).ravel())[0]
        free = np.ones(self.n_dof, bool)
        free[(3 * self.fixed[:, None] + np.arange(3)).ravel()] = False
        self.free = np.nonzero(free)[0]
        self._build_pattern(free)

    def _build_pattern(self, free: NDArray[np.bool_]) -> None:
        ns = self._ns
        nd = 3 * ns
        nfree = int(free.sum())
        gmap = -np.ones(len(free), dtype=np.int64)
        gmap[free] = np.arange(nfree)
        dofs = (3 * self.stencil[self.cells[:, 0], :, None] + np.arange(3)[None, None, :]).reshape(-1, nd)
        ld = gmap[dofs]
        r = np.repeat(ld[:, :, None], nd, axis=2).ravel()
        c = np.repeat(ld[:, None, :], nd, axis=1).ravel()
        keep = (r >= 0) & (c >= 0)
        key = r[keep] * nfree + c[keep]
        ukey, inv = np.unique(key, return_inverse=True)
        nnz = len(ukey)
        m = ld.shape[0]
        # entry (i, p, j, l) of a point's (3, 3, ns, ns) block is Ke[3 j + i, 3 l + p]
        i, p, j, l = np.meshgrid(np.arange(3), np.arange(3), np.arange(ns), np.arange(ns), indexing="ij")
        loc = ((3 * j + i) * nd + (3 * l + p)).ravel()
        flat = (np.arange(m)[:, None] * nd * nd + loc[None, :]).ravel()
        full = np.full(m * nd * nd, nnz, dtype=np.int64)        # fixed DOFs -> a dropped bin
        full[np.nonzero(keep)[0]] = inv
        self._pos = full[flat]
        self._nnz = nnz
        rows, cols = ukey // nfree, ukey % nfree
        indptr = np.zeros(nfree + 1, dtype=np.int64)
        np.add.at(indptr, rows + 1, 1)
        self._indptr = np.cumsum(indptr)
        self._indices = cols
        self._nfree = nfree

    # ------------------------------------------------------------------ interface
    @property
    def n_points(self) -> int:
        """Gauss points (the 'elements' of the energy sum)."""
        return int(self.points.shape[0])

    def reference(self) -> Array:
        """Reference (flat) control points (n, 3), mm."""
        return self._ref.copy()

    def _u(self, x: Array) -> Array:
        xe = x[self.stencil]                                    # (m, ns, 3)
        uq = np.matmul(self._G, xe)                             # (m, 5, 3)
        u = np.empty((xe.shape[0], 15))
        u[:, self._idx5.ravel()] = uq.transpose(0, 2, 1).reshape(-1, 15)
        return u

    def _gather(self, gu: Array) -> Array:
        gq = gu[:, self._idx5]                                  # (m, 3, 5)
        ge = np.matmul(self._Gt, gq.transpose(0, 2, 1))         # (m, ns, 3)
        return np.bincount((3 * self.stencil[:, :, None] + np.arange(3)).ravel(), ge.reshape(-1),
                           minlength=self.n_dof)

    def _kernel_args(self, x: Array, b0: Array) -> tuple:
        if not hasattr(self, "_stencilc"):
            self._stencilc = np.ascontiguousarray(self.stencil, dtype=np.int64)
            self._Gc = np.ascontiguousarray(self._G, dtype=np.float64)
            self._wc = np.ascontiguousarray(self.weights, dtype=np.float64)
            # int32 positions when they fit: half the memory traffic of the scatter (measured 5 %)
            self._posc = np.ascontiguousarray(self._pos, dtype=np.int32 if self._nnz < 2**31 - 1 else np.int64)
            self._parts = _kernel.partition(self._stencilc[self.cells[:, 0]], self._ref[:, 0])
        return (np.asarray(x, float), self._stencilc, self._Gc, self._wc, np.asarray(b0, float), self.A, self.D,
                self.nu, self._posc, self.n_dof, self._nnz)

    def energy(self, x: Array, b0: Array) -> float:
        """Total elastic energy, N mm."""
        if _kernel.use_kernel():
            return _kernel.assemble(*self._kernel_args(x, b0), 0, parts=self._parts, cells=self.cells)[0]
        e, _, _ = element_derivatives(self._u(x), b0, self.weights, self.A, self.D, self.nu, order=0)
        return float(e.sum())

    def gradient(self, x: Array, b0: Array) -> Array:
        """Gradient w.r.t. all control-point coordinates (n*3,), N."""
        if _kernel.use_kernel():
            return _kernel.assemble(*self._kernel_args(x, b0), 1, parts=self._parts, cells=self.cells)[1]
        _, gu, _ = element_derivatives(self._u(x), b0, self.weights, self.A, self.D, self.nu, order=1)
        return self._gather(gu)

    def gradient_hessian(self, x: Array, b0: Array, geo: Array | None = None,
                         geo_mode: int = 0) -> tuple[float, Array, sp.csr_matrix]:
        """Energy (N mm), full gradient (n*3,) N, and the Hessian on the free DOFs (CSR), N/mm.

        ``geo``, ``geo_mode``: the strains whose stresses make the Hessian's geometric part
        (:func:`parmslab.fem.kernel.assemble`; the compiled loop only, :attr:`mixed_hessian`).

        The compiled loop of :mod:`.kernel` (width-9 stencils) when numba is present, else NumPy."""
        if _kernel.use_kernel():
            e, g, data = _kernel.assemble(*self._kernel_args(x, b0), 2, parts=self._parts, geo=geo,
                                          geo_mode=geo_mode, cells=self.cells)
            K = sp.csr_matrix((data, self._indices, self._indptr), shape=(self._nfree, self._nfree))
            return e, g, K
        if geo_mode:
            raise ValueError("geo strains (the mixed integration point Hessian) need the compiled element loop "
                             "(numba; PARMSLAB_FEM_KERNEL is 'numpy')")
        e, gu, hu = element_derivatives(self._u(x), b0, self.weights, self.A, self.D, self.nu, order=2)
        g = self._gather(gu)
        m = hu.shape[0]
        Hq = hu.reshape(m, 225)[:, self._hq].reshape(m, 3, 3, 5, 5)
        K5 = np.matmul(np.matmul(self._Gt[:, None, None], Hq), self._G[:, None, None])   # (m, 3, 3, ns, ns)
        K5 = K5[self.cells].sum(axis=1)                                                    # per knot cell
        data = np.bincount(self._pos, K5.reshape(-1), minlength=self._nnz + 1)[:self._nnz]
        K = sp.csr_matrix((data, self._indices, self._indptr), shape=(self._nfree, self._nfree))
        return float(e.sum()), g, K

    # ------------------------------------------------------------------ the surface
    def surface(self, x: Array, X: Array, Y: Array) -> Array:
        """Deformed position (..., 3), mm, of the material points (X, Y) mm of the flat sheet."""
        X = np.asarray(X, float)
        Nx, Ny = self.ax.basis(X), self.ay.basis(np.asarray(Y, float))
        P = np.asarray(x, float).reshape(self.ay.nb, self.ax.nb, 3)
        return np.einsum("pj,jic,pi->pc", Ny, P, Nx).reshape(X.shape + (3,))

    def curvature(self, x: Array) -> Array:
        """Second fundamental form at the Gauss points (m, 3) [b_xx, b_yy, b_xy], 1/mm."""
        return second_fundamental_form(self._u(x))


@dataclass
class SplineSheetModel:
    """The voltage-independent parts of a spline sheet (cached by :func:`spline_model`)."""

    geometry: ArrayGeometry
    laminate: Laminate
    shell: SplineShell
    field_map: Array          # (n_points, rows*cols): pixel voltages -> voltage at each Gauss point
    blockers: bool
    factoriser: Factoriser

    def natural_curvature(self, V, beta: float) -> Array:
        """Natural curvature at the Gauss points (m, 3) [xx, yy, xy], 1/mm."""
        phi = self.field_map @ np.asarray(V, float).ravel()
        k = self.laminate.natural_curvature(phi, beta, mode="plate")
        return np.column_stack([k, k, np.zeros_like(k)])


@functools.lru_cache(maxsize=8)
def spline_model(geometry: ArrayGeometry = ArrayGeometry(), h: float = 1.5, laminate: Laminate = Laminate(),
                 blockers: bool = True, gap_spans: int = 1, ngauss: int = 2) -> SplineSheetModel:
    """Build (and cache) the spline shell, its clamp and the voltage-field map of a sheet."""
    h = float(h)
    if not (math.isfinite(h) and h > 0):
        raise ValueError(f"h must be finite and > 0 mm, got {h!r}")
    if isinstance(ngauss, bool) or ngauss not in (2, 3):
        raise ValueError(f"ngauss must be 2 (reduced, default) or 3 (full) Gauss points per direction, got {ngauss!r}")
    shell = SplineShell(geometry, h, laminate.membrane_stiffness, laminate.bending_stiffness, laminate.nu_eff,
                        ngauss=int(ngauss), gap_spans=int(gap_spans))
    if len(shell.fixed) == 0:
        raise ValueError("the pin patch holds no control point; use a smaller h")
    dl = DECAY_LENGTH_BLOCKERS if blockers else DECAY_LENGTH_OPEN
    spacing = min(0.25, geometry.pixel / 10, max(geometry.gap, 1e-3) / 4, dl)
    spacing = max(spacing, min(geometry.sample_size) / 800)
    xs, ys, Phi = _fine_field(geometry, float(dl), float(spacing))
    fmap = _bilinear(xs, ys, Phi, shell.points[:, 0], shell.points[:, 1])
    return SplineSheetModel(geometry, laminate, shell, fmap, bool(blockers), Factoriser())


__all__ = ["DEGREE", "SplineAxis", "SplineShell", "SplineSheetModel", "axis_breaks", "spline_model"]
