"""Structured triangle meshes of a PARMS sheet and of a strip.

Nodes lie on every pixel edge, on the edges of the centre pin patch and on the
sheet edges; between those break lines the spacing is uniform and at most the
requested element size ``h`` (mm). Each rectangular cell is split into two
triangles along the diagonal that points away from the sheet centre, so the
mesh is exactly mirror symmetric in x and in y (and under x <-> y when the
geometry is square).

Each triangle also carries a six-node *bending stencil* (the triangle and the
three vertices opposite its edges, as in the rotation-free Basic Shell Triangle
of Onate & Zarate 2000): the quadratic through those six reference points gives
a constant second-derivative operator, exact for any quadratic field. Where a
triangle has no neighbour (free or clamped edges) the missing node is replaced
by the nearby node that keeps the quadratic interpolation best conditioned.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from ..geometry import ArrayGeometry

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


def _axis_nodes(breaks: list[float], h: float, short: float = 0.0, n_short: int = 1) -> Array:
    """Coordinates through sorted break points with uniform spacing <= h in each interval
    (and at least ``n_short`` elements in intervals no longer than ``short``)."""
    b = np.unique(np.round(np.asarray(breaks, dtype=float), 12))
    pts = [b[:1]]
    for a, c in zip(b[:-1], b[1:]):
        n = max(1, int(math.ceil((c - a) / h - 1e-9)))
        if c - a <= short + 1e-9:
            n = max(n, n_short)
        pts.append(np.linspace(a, c, n + 1)[1:])
    return np.concatenate(pts)


@dataclass
class ShellMesh:
    """A triangle mesh with per-triangle bending stencils.

    Attributes
    ----------
    nodes : (n, 2) reference coordinates, mm.
    tris : (m, 3) vertex indices, counter-clockwise.
    stencil : (m, 6) node indices: the triangle's vertices, then three more.
    fixed : (k,) indices of clamped nodes (all three displacements zero).
    xs, ys : the node lines of the structured grid, mm.
    h : requested element size, mm.
    """

    nodes: Array
    tris: IntArray
    stencil: IntArray
    fixed: IntArray
    xs: Array
    ys: Array
    h: float
    grad: Array = field(init=False, repr=False)      # (m, 3, 2) barycentric gradients, 1/mm
    area: Array = field(init=False, repr=False)      # (m,) mm^2
    hess: Array = field(init=False, repr=False)      # (m, 3, 6) d2/dxx, d2/dyy, d2/dxy weights, 1/mm^2
    centroid: Array = field(init=False, repr=False)  # (m, 2) mm

    def __post_init__(self) -> None:
        P = self.nodes[self.tris]                      # (m, 3, 2)
        e1 = P[:, 1] - P[:, 0]
        e2 = P[:, 2] - P[:, 0]
        det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
        if np.any(det <= 0):
            raise ValueError("mesh has degenerate or clockwise triangles")
        self.area = 0.5 * det
        Dm = np.stack([e1, e2], axis=-1)               # (m, 2, 2) columns e1, e2
        Dinv = np.linalg.inv(Dm)                       # rows: d(l1)/dx, d(l2)/dx
        g12 = Dinv                                     # (m, 2, 2): grad of l1, l2
        g0 = -g12.sum(axis=1, keepdims=True)
        self.grad = np.concatenate([g0, g12], axis=1)  # (m, 3, 2)
        self.centroid = P.mean(axis=1)
        self.hess = _quadratic_hessian_weights(self.nodes, self.stencil, self.centroid)

    @property
    def n_nodes(self) -> int:
        return int(self.nodes.shape[0])

    @property
    def n_tris(self) -> int:
        return int(self.tris.shape[0])

    @property
    def n_dof(self) -> int:
        return 3 * self.n_nodes


def _basis(d: Array) -> Array:
    """Quadratic basis [1, x, y, x^2/2, y^2/2, x y] at offsets d (..., 2)."""
    x, y = d[..., 0], d[..., 1]
    return np.stack([np.ones_like(x), x, y, 0.5 * x * x, 0.5 * y * y, x * y], axis=-1)


def _quadratic_fit(nodes: Array, stencil: IntArray, centroid: Array) -> tuple[Array, Array]:
    """The quadratic through each triangle's six stencil nodes: ``(Minv, s)`` with the coefficients
    of :func:`_basis` (offsets from the centroid scaled by ``s``) ``= Minv @ values``."""
    d = nodes[stencil] - centroid[:, None, :]          # (m, 6, 2)
    s = np.sqrt(np.mean(np.sum(d**2, axis=-1), axis=1))[:, None, None]
    return np.linalg.inv(_basis(d / s)), s             # M rows: points


def _quadratic_hessian_weights(nodes: Array, stencil: IntArray, centroid: Array) -> Array:
    """Weights w (m, 3, 6) with [r_xx, r_yy, r_xy] = w @ r[stencil] for quadratics."""
    Minv, s = _quadratic_fit(nodes, stencil, centroid)
    return Minv[:, 3:6, :] / s**2


def quadratic_gradient_weights(nodes: Array, stencil: IntArray, centroid: Array) -> Array:
    """Weights w (m, 2, 6) with [r_,x, r_,y] at the centroid = w @ r[stencil], from the same
    quadratic as :func:`_quadratic_hessian_weights` (exact for quadratics; the membrane gradient
    of ``ShellModel(membrane="patch")``)."""
    Minv, s = _quadratic_fit(nodes, stencil, centroid)
    return Minv[:, 1:3, :] / s


def _stencils(nodes: Array, tris: IntArray) -> IntArray:
    """Six-node stencils: vertices plus the vertex opposite each edge (or a substitute)."""
    m = len(tris)
    edge_owner: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for t, (a, b, c) in enumerate(tris):
        for k, (p, q) in enumerate(((b, c), (c, a), (a, b))):
            edge_owner.setdefault((min(p, q), max(p, q)), []).append((t, k))
    st = np.full((m, 6), -1, dtype=np.int64)
    st[:, :3] = tris
    for key, owners in edge_owner.items():
        if len(owners) == 2:
            (t1, k1), (t2, k2) = owners
            st[t1, 3 + k1] = tris[t2, k2]
            st[t2, 3 + k2] = tris[t1, k1]
    missing = np.nonzero((st < 0).any(axis=1))[0]
    if len(missing):
        # node adjacency (through triangles) for candidate search
        n = len(nodes)
        nbrs: list[set[int]] = [set() for _ in range(n)]
        for a, b, c in tris:
            nbrs[a].update((b, c)); nbrs[b].update((a, c)); nbrs[c].update((a, b))
        for t in missing:
            ring = set(int(v) for v in tris[t])
            for _ in range(2):
                ring = ring | set().union(*(nbrs[v] for v in ring))
            have = [int(v) for v in st[t] if v >= 0]
            cand = sorted(ring - set(have))
            slots = [k for k in range(3, 6) if st[t, k] < 0]
            cen = nodes[tris[t]].mean(axis=0)
            # choose the missing nodes jointly with a mirror-invariant key, so that the
            # mesh stays exactly symmetric: conditioning, then compactness, then |x|, |y|
            import itertools
            best, best_key = None, None
            for combo in itertools.combinations(cand, len(slots)):
                trial = have + list(combo)
                sc = _conditioning(nodes, trial, cen, final=True)
                if not np.isfinite(sc):
                    continue
                d = nodes[list(combo)] - cen
                key = (round(sc, 6), round(float(np.sum(d**2)), 9),
                       tuple(sorted((round(abs(float(p[0])), 9), round(abs(float(p[1])), 9)) for p in nodes[list(combo)])))
                if best_key is None or key < best_key:
                    best, best_key = combo, key
            if best is None:
                raise ValueError("cannot build a bending stencil: mesh too coarse")
            for k, v in zip(slots, best):
                st[t, k] = v
    return st


def _conditioning(nodes: Array, idx: list[int], cen: Array, final: bool) -> float:
    d = nodes[idx] - cen
    s = np.sqrt(np.mean(np.sum(d**2, axis=-1))) or 1.0
    M = _basis(d / s)
    sv = np.linalg.svd(M, compute_uv=False)
    if sv[-1] < 1e-9 * sv[0]:
        return np.inf
    # prefer well-conditioned and compact stencils
    return float(sv[0] / sv[-1]) * (1.0 + float(np.max(np.linalg.norm(d, axis=1))) / s)


def _grid_mesh(xs: Array, ys: Array) -> tuple[Array, IntArray]:
    X, Y = np.meshgrid(xs, ys)
    nodes = np.column_stack([X.ravel(), Y.ravel()])
    nx = len(xs)
    idx = lambda i, j: i * nx + j  # noqa: E731
    tris = []
    for i in range(len(ys) - 1):
        for j in range(nx - 1):
            a, b, c, d = idx(i, j), idx(i, j + 1), idx(i + 1, j + 1), idx(i + 1, j)
            xc = 0.5 * (xs[j] + xs[j + 1])
            yc = 0.5 * (ys[i] + ys[i + 1])
            if xc * yc >= 0:       # diagonal a-c points away from the centre
                tris += [(a, b, c), (a, c, d)]
            else:                  # diagonal b-d
                tris += [(a, b, d), (b, c, d)]
    return nodes, np.asarray(tris, dtype=np.int64)


#: elements across each half of a gap (and across the strip at the pin) in the default mesh.
#: One, since 2026-12-24: as accurate on the sampling grid as two and 1.7x faster at the median
#: (``benchmarks/gap_study.py``, docs/benchmarks/fem_gap.md: 12 random samples against a finer
#: mesh); ``data/dataset`` was made with two (its manifest records it)
DEFAULT_GAP_ELEMENTS: int = 1


def default_element_size(geometry: ArrayGeometry) -> float:
    """The default element size, mm: a fifth of a pixel, at most 1.5 mm (see the convergence study)."""
    h = min(1.5, geometry.pixel / 5)
    if geometry.gap > 0:
        h = min(h, 2 * geometry.gap)
    return h


def sheet_mesh(geometry: ArrayGeometry, h: float | None = None, gap_elements: int | None = None) -> ShellMesh:
    """Mesh of the whole sheet (active area and margin) with nodes on pixel and pin edges.

    Parameters
    ----------
    geometry : ArrayGeometry
    h : float, optional
        Largest element side, mm, > 0, at most half a pixel and twice the gap
        (each gap has at least one element across, nodes on its edges).
        Default :func:`default_element_size`.
    gap_elements : int, optional
        At least this many elements across each interval no longer than the gap: each half
        of a gap and the strip between the pin and the central gap (>= 1; default
        :data:`DEFAULT_GAP_ELEMENTS`; see the convergence study in notebook 03).
    """
    if not isinstance(geometry, ArrayGeometry):
        raise TypeError(f"geometry must be an ArrayGeometry, got {type(geometry).__name__}")
    if h is None:
        h = default_element_size(geometry)
    if gap_elements is None:
        gap_elements = DEFAULT_GAP_ELEMENTS
    if isinstance(gap_elements, bool) or not isinstance(gap_elements, (int, np.integer)) or gap_elements < 1:
        raise ValueError(f"gap_elements must be an integer >= 1, got {gap_elements!r}")
    try:
        h = float(h)
    except (TypeError, ValueError):
        raise TypeError(f"h must be a number (mm), got {h!r}") from None
    if not math.isfinite(h) or h <= 0:
        raise ValueError(f"h must be finite and > 0 mm, got {h!r}")
    if geometry.gap > 0 and h > 2 * geometry.gap + 1e-9:
        raise ValueError(f"h must be in (0, {2 * geometry.gap}] mm (twice the gap) to resolve the gaps "
                         f"with elements of aspect ratio <= 2, got {h!r}")
    if h > geometry.pixel / 2 + 1e-9:
        raise ValueError(f"h must be in (0, {geometry.pixel / 2}] mm (half a pixel), got {h!r}")
    hx, hy = geometry.half_extent
    half_pin = geometry.pin / 2

    def axis(centres: Array, half: float) -> Array:
        # mandatory break lines on the half axis x >= 0, mirrored for exact symmetry
        b = [0.0, half]
        for c in centres:
            b += [c - geometry.pixel / 2, c + geometry.pixel / 2, c - geometry.pitch / 2, c + geometry.pitch / 2]
        b = sorted({round(abs(v), 12) for v in b if abs(v) <= half + 1e-9})
        # the pin edge is always a break line (the clamp size matters for the whole shape)
        if min(abs(half_pin - v) for v in b) > 1e-6:
            b = sorted(b + [half_pin])
        pos = _axis_nodes(b, h, geometry.gap if geometry.gap > 0 else 0.0, gap_elements)
        return np.concatenate([-pos[:0:-1], pos]) if pos[0] == 0.0 else np.concatenate([-pos[::-1], pos])

    xs = axis(geometry.column_x(), hx)
    ys = axis(geometry.row_y(), hy)
    nodes, tris = _grid_mesh(xs, ys)
    fixed = np.nonzero(geometry.in_pin(nodes[:, 0], nodes[:, 1]))[0]
    if len(fixed) < 3:
        raise ValueError(f"the pin patch ({geometry.pin} mm) holds fewer than 3 nodes; use a smaller h, got {h!r}")
    if len(fixed) == len(nodes):
        raise ValueError(f"pin must leave part of the sheet free: a {geometry.pin} mm pin clamps the whole "
                         f"{2 * hx:g} x {2 * hy:g} mm sheet (use a pin smaller than the sheet or a margin > 0)")
    return ShellMesh(nodes, tris, _stencils(nodes, tris), fixed.astype(np.int64), xs, ys, h)


def _merge_close(v: Array, tol: float) -> Array:
    keep = [v[0]]
    for x in v[1:]:
        if x - keep[-1] >= tol:
            keep.append(x)
        elif x == v[-1]:
            keep[-1] = x
    return np.asarray(keep)


def strip_mesh(length: float, width: float, h: float, clamp_cells: int = 2) -> ShellMesh:
    """Mesh of a strip along x in [-clamp_cells * h, length], y in [-width/2, width/2].

    Nodes with x <= 0 are clamped (the clamp is two element rows deep so that the
    rotation at x = 0 is fixed for the rotation-free shell).
    """
    nxe = max(2, int(math.ceil(length / h - 1e-9)))
    hx = length / nxe
    nye = max(2, int(math.ceil(width / h - 1e-9)))
    xs = np.linspace(-clamp_cells * hx, length, nxe + clamp_cells + 1)
    ys = np.linspace(-width / 2, width / 2, nye + 1)
    nodes, tris = _grid_mesh(xs, ys)
    fixed = np.nonzero(nodes[:, 0] <= 1e-9)[0]
    return ShellMesh(nodes, tris, _stencils(nodes, tris), fixed.astype(np.int64), xs, ys, h)
