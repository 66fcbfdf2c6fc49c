"""Voltage field over the sheet (the thermal analogy) and the natural curvature.

The paper's Abaqus model treats voltage as temperature and the electrical
expansion coefficient beta as the thermal expansion coefficient; the electrode
and ionic conductivities become thermal conductivities. Here the pixels (the
electrode overlaps) hold their voltage; outside them (the gaps between strips
and the passive margin) the voltage obeys a screened conduction equation

    -div(sigma grad phi) + g phi = 0,      phi = V_pixel on each pixel,

with no flux through the sheet edges. ``sigma / g = l^2`` sets how far the
swelling leaks out of a pixel: lateral ionic conduction in the porous PVDF
against the loss through the electrolyte. Stated assumptions (Table S1 is not
available): ``l = 1.5 mm`` without blockers (ions move freely in the open PVDF
pores) and ``l = 0.25 mm`` with the Sylgard blockers (pores filled, conductance
reduced by ~36x). The solve is one sparse LU on a fine finite-difference grid,
done once per (geometry, blockers, mesh) and reused as a linear map
``V (rows*cols) -> phi averaged over each shell triangle``.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from ..geometry import ArrayGeometry
from .mesh import ShellMesh

Array = NDArray[np.float64]

#: Decay length of the voltage outside the electrodes, mm (stated assumptions).
DECAY_LENGTH_BLOCKERS: float = 0.25
DECAY_LENGTH_OPEN: float = 1.5


@functools.lru_cache(maxsize=8)
def _fine_field(geometry: ArrayGeometry, decay_length: float, spacing: float) -> tuple[Array, Array, Array]:
    """phi on a fine grid for unit voltage on each pixel: (xs, ys, Phi (ny, nx, npix))."""
    hx, hy = geometry.half_extent
    nx = int(math.ceil(2 * hx / spacing)) + 1
    ny = int(math.ceil(2 * hy / spacing)) + 1
    xs = np.linspace(-hx, hx, nx)
    ys = np.linspace(-hy, hy, ny)
    X, Y = np.meshgrid(xs, ys)
    pix = geometry.pixel_index(X, Y).ravel()
    N = nx * ny
    dx, dy = xs[1] - xs[0], ys[1] - ys[0]
    idx = np.arange(N).reshape(ny, nx)
    rows, cols, vals = [], [], []
    # 5-point Laplacian with Neumann edges (flux form), screened
    for (a, b, w) in ((idx[:, :-1], idx[:, 1:], 1 / dx**2), (idx[:-1, :], idx[1:, :], 1 / dy**2)):
        a, b = a.ravel(), b.ravel()
        rows += [a, b, a, b]
        cols += [a, b, b, a]
        vals += [np.full(a.size, w), np.full(a.size, w), np.full(a.size, -w), np.full(a.size, -w)]
    L = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(N, N))
    A = (L * decay_length**2 + sp.identity(N)).tocsr()
    known = pix >= 0
    unk = ~known
    npix = geometry.n_pixels
    Phi = np.zeros((N, npix))
    Phi[np.nonzero(known)[0], pix[known]] = 1.0
    if unk.any():
        Auu = A[unk][:, unk].tocsc()
        rhs = -(A[unk][:, known] @ Phi[known])
        Phi[unk] = spla.splu(Auu).solve(np.asarray(rhs))
    return xs, ys, Phi.reshape(ny, nx, npix)


def triangle_field_map(geometry: ArrayGeometry, mesh: ShellMesh, blockers: bool = True,
                       decay_length: float | None = None) -> Array:
    """Linear map (n_tris, rows*cols): pixel voltages (V) -> mean voltage on each triangle (V).

    Parameters
    ----------
    geometry : ArrayGeometry
    mesh : ShellMesh
    blockers : bool
        Polymer blockers in the gaps (short decay length).
    decay_length : float, optional
        Override the decay length outside the pixels, mm, > 0.
    """
    if decay_length is None:
        decay_length = DECAY_LENGTH_BLOCKERS if blockers else DECAY_LENGTH_OPEN
    if not (isinstance(decay_length, (int, float)) and math.isfinite(decay_length) and decay_length > 0):
        raise ValueError(f"decay_length must be finite and > 0 mm, got {decay_length!r}")
    spacing = min(0.25, geometry.pixel / 10, max(geometry.gap, 1e-3) / 4, decay_length)
    spacing = max(spacing, min(geometry.sample_size) / 800)
    xs, ys, Phi = _fine_field(geometry, float(decay_length), float(spacing))
    # average over the 10 interior points of the order-6 barycentric lattice (symmetric
    # under vertex permutations, so mirrored triangles see mirrored points)
    nl = 6
    bary = np.array([(i, j, nl - i - j) for i in range(1, nl) for j in range(1, nl - i)], float) / nl
    P = mesh.nodes[mesh.tris]                                   # (m, 3, 2)
    pts = np.einsum("qk,mkd->mqd", bary, P).reshape(-1, 2)
    vals = _bilinear(xs, ys, Phi, pts[:, 0], pts[:, 1])         # (m*q, npix)
    return vals.reshape(len(P), len(bary), -1).mean(axis=1)


def _bilinear(xs: Array, ys: Array, F: Array, x: Array, y: Array) -> Array:
    i = np.clip(np.searchsorted(xs, x) - 1, 0, len(xs) - 2)
    j = np.clip(np.searchsorted(ys, y) - 1, 0, len(ys) - 2)
    tx = ((x - xs[i]) / (xs[i + 1] - xs[i]))[:, None]
    ty = ((y - ys[j]) / (ys[j + 1] - ys[j]))[:, None]
    return ((1 - tx) * (1 - ty) * F[j, i] + tx * (1 - ty) * F[j, i + 1]
            + (1 - tx) * ty * F[j + 1, i] + tx * ty * F[j + 1, i + 1])


def pixel_field(geometry: ArrayGeometry, V: Array, blockers: bool = True, n: int = 200,
                decay_length: float | None = None) -> tuple[Array, Array, Array]:
    """The voltage field phi (V) on an n x n grid over the whole sheet, for plots: (X, Y, phi)."""
    V = geometry.check_voltages(V)
    if decay_length is None:
        decay_length = DECAY_LENGTH_BLOCKERS if blockers else DECAY_LENGTH_OPEN
    spacing = min(0.25, geometry.pixel / 10, max(geometry.gap, 1e-3) / 4, decay_length)
    spacing = max(spacing, min(geometry.sample_size) / 800)
    xs, ys, Phi = _fine_field(geometry, float(decay_length), float(spacing))
    hx, hy = geometry.half_extent
    X, Y = np.meshgrid(np.linspace(-hx, hx, n), np.linspace(-hy, hy, n))
    phi = _bilinear(xs, ys, Phi, X.ravel(), Y.ravel()) @ V.ravel()
    return X, Y, phi.reshape(n, n)
