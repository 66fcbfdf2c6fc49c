"""Compiled element loop of the shell energy (numba): energy, gradient and Hessian assembly.

The same formulas as :func:`parmslab.fem.shell.element_derivatives` (the vectorised NumPy
reference, itself checked against ``torch.func`` and finite differences), written as one
loop over triangles that goes from nodal positions to the assembled gradient and the CSR
values of the Hessian without the (m, 15, 15) and (m, 3, 3, 6, 6) temporaries. On the
default 6 x 6 sheet (8712 triangles) this is about 8x faster than the NumPy path, and it
gives the same numbers to rounding (``tests/test_fem_kernel.py``). One source serves the
triangle shell's six-node stencils and the spline shell's 3 x 3 control points per Gauss
point (:func:`_make_loop`: each width, and number of points per cell, is compiled with literal
loop bounds). The spline shell's Gauss points are summed per knot cell (its 2 x 2 points share
the cell's control points) in local arrays and scattered once per cell: on its default sheet
(h = 1.5 mm, 10 816 Gauss points in 2 704 cells) the Hessian assembly went from 43 to 26 ms on
one thread (measured alternately in one process, 2026-12-24, AVX-512 EPYC; 7.5 ms on two
threads, against 3.5 ms for the triangle shell's default sheet).

The loop runs in parallel over a fixed partition of the triangles (:func:`partition`: strips
across x, then the triangles on the cuts), so it scales with ``numba`` threads without locks
and returns bit-identical results on any number of threads (measured on the default sheet:
Hessian assembly 18.7 ms serial before, 13-14 ms on one thread with the symmetric blocks,
about 8 ms on two; ``docs/benchmarks.md``).

``numba`` is optional: without it (or with ``PARMSLAB_FEM_KERNEL=numpy``) the shell uses
the NumPy path. The first call in a fresh environment compiles (a few seconds); the result
is cached on disk next to this file (``NUMBA_CACHE_DIR`` moves it).
"""

from __future__ import annotations

import os

import numpy as np

try:  # pragma: no cover - exercised when numba is installed
    import numba
    HAVE_NUMBA = True
except Exception:  # pragma: no cover
    numba = None
    HAVE_NUMBA = False

__all__ = ["HAVE_NUMBA", "use_kernel", "assemble", "partition", "linear_strains", "CompiledShellMixin"]


def use_kernel() -> bool:
    """Whether the compiled kernel is used (numba present and not disabled by the environment)."""
    return HAVE_NUMBA and os.environ.get("PARMSLAB_FEM_KERNEL", "numba").lower() != "numpy"


def _moments(D, nu, w, k0, k1, k2, M):
    """The bending moments of the curvature change ``(k0, k1, k2)`` into ``M`` (3,):
    ``D [(1 - nu) w_k k_k + nu (k0 + k1) (1, 1, 0)]`` (``w`` = (1, 1, 2): the twist counts twice)."""
    tr = k0 + k1
    M[0] = D * (1 - nu) * k0 * w[0]
    M[1] = D * (1 - nu) * k1 * w[1]
    M[2] = D * (1 - nu) * k2 * w[2]
    M[0] += D * nu * tr
    M[1] += D * nu * tr


if HAVE_NUMBA:  # pragma: no branch - inlined into the compiled loops
    _moments = numba.njit(cache=True, nogil=True, inline="always")(_moments)


def _make_loop(ns: int, npe: int = 1):
    """The element loop for stencils of width ``ns`` and ``npe`` integration points per cell
    (a plain Python function; numba compiles it)."""
    nb = ns * ns

    def loop(x, stencil, G, area, b0, A, D, nu, pos5, n_dof, nnz, order, g, data, elems, geo, geo_mode, cellpts):
        """Energy of the cells ``elems`` (returned); their gradient is added into ``g`` (length
        n_dof) and their Hessian into the CSR values ``data``.

        An integration point is what the energy sums over (a triangle of the triangle shell, a
        Gauss point of the spline shell); a cell is a set of ``npe`` points with one stencil
        (``cellpts`` (n_cells, npe) their indices: a triangle is its own cell, a knot cell of the
        spline shell holds its 2 x 2 or 3 x 3 Gauss points). The cell's gradient and Hessian are
        summed in local arrays over its points and scattered once per cell (the scatter was half
        of the spline shell's assembly time when it was done per point; figures in the module
        docstring). With one point per cell (``npe`` 1, the triangle shell) the point's blocks are
        scattered directly, as before cells existed, and give the same bits.

        x (n, 3); stencil (m, ns) per point (all the points of a cell have the same);
        G (m, 5, ns) with rows [F_.0, F_.1, r_,xx, r_,yy, r_,xy]; area (m,) the integration
        weights; b0 (m, 3); pos5 (n_cells * 9 ns^2,) position of entry (i, p, j, l) of each cell
        block in ``data``
        (length nnz + 1, the last bin collects fixed DOFs). ``order`` 0, 1 or 2. ``ns`` is the
        stencil width: 6 for the triangle shell, 9 for the spline shell's 3 x 3 control points per
        Gauss point; ``ns`` is a constant of each loop made by :func:`_make_loop` (numba compiles
        closure variables as constants: the stencil loops get literal bounds, which the compiler
        unrolls; a run-time width made the triangle shell 27 % slower, measured).
        The element block of coordinate pair (p, i) is the transpose of (i, p)'s (the element
        Hessian is symmetric): only p >= i is computed (a third less work), and those blocks of the
        assembled matrix are exactly symmetric. With several points per cell the diagonal blocks
        (i, i) are summed in full (the rows vectorise; computing only their upper triangle was
        slower, measured) and their upper triangle is scattered to both halves, so they are exactly
        symmetric too.

        ``geo`` (m, 6) [e00, e11, e01, K0, K1, K2] and ``geo_mode``: the strains whose stresses
        multiply the second derivatives of the strains in the Hessian (its geometric part), instead
        of the element's own (the mixed integration point Newton of :mod:`parmslab.fem.solver`):
        0 none (the exact Hessian), 1 the membrane stresses, 2 the membrane stresses and the
        bending moments. The energy and the gradient are always the element's own.
        """
        w = np.array([1.0, 1.0, 2.0])
        Q = np.zeros((3, 3))
        for k in range(3):
            Q[k, k] = D * (1.0 - nu) * w[k]
        Q[0, 0] += D * nu
        Q[0, 1] += D * nu
        Q[1, 0] += D * nu
        Q[1, 1] += D * nu
        uq = np.empty((5, 3))
        f0 = np.empty(3)
        f1 = np.empty(3)
        H = np.empty((3, 3))
        c = np.empty(3)
        n = np.empty(3)
        K = np.empty(3)
        M = np.empty(3)
        Mg = np.empty(3)
        htg = np.empty(3)
        ht = np.empty(3)
        P = np.empty((3, 3))
        Jc = np.zeros((3, 6))
        N = np.empty((3, 6))
        HN = np.empty((3, 6))
        QH = np.empty((3, 6))
        gz = np.empty(15)
        Hz = np.empty((15, 15))
        Ph = np.empty(3)
        Scc = np.empty((3, 3))
        SJ = np.empty((3, 6))
        Hb = np.empty((5, 5))
        T = np.empty((5, ns))
        zq = np.empty((5, 3), dtype=np.int64)   # z index of u-quantity (q, i)
        gl = np.zeros((ns, 3))                  # the cell's gradient
        Kc = np.zeros((9, ns, ns))              # the cell's Hessian blocks (i, p), p >= i (index 3 i + p)
        for i in range(3):
            zq[0, i] = i
            zq[1, i] = 3 + i
            for k in range(3):
                zq[2 + k, i] = 6 + 3 * i + k
        energy = 0.0
        for t in range(elems.shape[0]):
            cc = elems[t]
            if order >= 1 and npe > 1:
                for j in range(ns):
                    for i in range(3):
                        gl[j, i] = 0.0
            if order >= 2 and npe > 1:
                for i in range(3):
                    for p in range(i, 3):
                        for j in range(ns):
                            for ll in range(ns):
                                Kc[i * 3 + p, j, ll] = 0.0
            for kp in range(npe):
                e = cellpts[cc, kp]
                # element quantities uq[q, i] = sum_j G[q, j] x[stencil[j], i]
                for q in range(5):
                    for i in range(3):
                        s = 0.0
                        for j in range(ns):
                            s += G[e, q, j] * x[stencil[e, j], i]
                        uq[q, i] = s
                for i in range(3):
                    f0[i] = uq[0, i]
                    f1[i] = uq[1, i]
                    for k in range(3):
                        H[i, k] = uq[2 + k, i]
                e00 = 0.5 * (f0[0] * f0[0] + f0[1] * f0[1] + f0[2] * f0[2] - 1.0)
                e11 = 0.5 * (f1[0] * f1[0] + f1[1] * f1[1] + f1[2] * f1[2] - 1.0)
                e01 = 0.5 * (f0[0] * f1[0] + f0[1] * f1[1] + f0[2] * f1[2])
                tr = e00 + e11
                wm = 0.5 * A * ((1 - nu) * (e00 * e00 + e11 * e11 + 2 * e01 * e01) + nu * tr * tr)
                c[0] = f0[1] * f1[2] - f0[2] * f1[1]
                c[1] = f0[2] * f1[0] - f0[0] * f1[2]
                c[2] = f0[0] * f1[1] - f0[1] * f1[0]
                r = np.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2])
                for i in range(3):
                    n[i] = c[i] / r
                for k in range(3):
                    K[k] = n[0] * H[0, k] + n[1] * H[1, k] + n[2] * H[2, k] - b0[e, k]
                trk = K[0] + K[1]
                wb = 0.5 * D * ((1 - nu) * (K[0] * K[0] + K[1] * K[1] + 2 * K[2] * K[2]) + nu * trk * trk)
                ar = area[e]
                energy += ar * (wm + wb)
                if order == 0:
                    continue
                # ---------------------------------------------------------------- gradient
                S00 = A * (e00 + nu * e11)
                S11 = A * (e11 + nu * e00)
                S01 = A * (1 - nu) * e01
                _moments(D, nu, w, K[0], K[1], K[2], M)
                for i in range(3):
                    ht[i] = H[i, 0] * M[0] + H[i, 1] * M[1] + H[i, 2] * M[2]
                for i in range(3):
                    for j in range(3):
                        P[i, j] = (1.0 if i == j else 0.0) - n[i] * n[j]
                # Jc = [-[f1]x, [f0]x]
                Jc[0, 0] = 0.0
                Jc[0, 1] = f1[2]
                Jc[0, 2] = -f1[1]
                Jc[1, 0] = -f1[2]
                Jc[1, 1] = 0.0
                Jc[1, 2] = f1[0]
                Jc[2, 0] = f1[1]
                Jc[2, 1] = -f1[0]
                Jc[2, 2] = 0.0
                Jc[0, 3] = 0.0
                Jc[0, 4] = -f0[2]
                Jc[0, 5] = f0[1]
                Jc[1, 3] = f0[2]
                Jc[1, 4] = 0.0
                Jc[1, 5] = -f0[0]
                Jc[2, 3] = -f0[1]
                Jc[2, 4] = f0[0]
                Jc[2, 5] = 0.0
                for i in range(3):
                    for a in range(6):
                        N[i, a] = (P[i, 0] * Jc[0, a] + P[i, 1] * Jc[1, a] + P[i, 2] * Jc[2, a]) / r
                for i in range(3):
                    gz[i] = S00 * f0[i] + S01 * f1[i]
                    gz[3 + i] = S01 * f0[i] + S11 * f1[i]
                for a in range(6):
                    gz[a] += ht[0] * N[0, a] + ht[1] * N[1, a] + ht[2] * N[2, a]
                for i in range(3):
                    for k in range(3):
                        gz[6 + 3 * i + k] = M[k] * n[i]
                for j in range(ns):
                    for i in range(3):
                        s = 0.0
                        for q in range(5):
                            s += G[e, q, j] * gz[zq[q, i]]
                        if npe == 1:
                            g[3 * stencil[e, j] + i] += ar * s
                        else:
                            gl[j, i] += ar * s
                if order == 1:
                    continue
                # ---------------------------------------------------------------- Hessian (z order)
                h2 = A * (1 - nu) / 2
                # the stresses of the geometric part: the element's own, or those of ``geo``
                G00 = S00
                G11 = S11
                G01 = S01
                for k in range(3):
                    Mg[k] = M[k]
                if geo_mode >= 1:
                    G00 = A * (geo[e, 0] + nu * geo[e, 1])
                    G11 = A * (geo[e, 1] + nu * geo[e, 0])
                    G01 = A * (1 - nu) * geo[e, 2]
                if geo_mode >= 2:
                    _moments(D, nu, w, geo[e, 3], geo[e, 4], geo[e, 5], Mg)
                for i in range(3):
                    htg[i] = H[i, 0] * Mg[0] + H[i, 1] * Mg[1] + H[i, 2] * Mg[2]
                for i in range(3):
                    for j in range(3):
                        d = 1.0 if i == j else 0.0
                        Hz[i, j] = G00 * d + A * f0[i] * f0[j] + h2 * f1[i] * f1[j]
                        Hz[i, 3 + j] = G01 * d + A * nu * f0[i] * f1[j] + h2 * f1[i] * f0[j]
                        Hz[3 + i, 3 + j] = G11 * d + h2 * f0[i] * f0[j] + A * f1[i] * f1[j]
                for i in range(3):
                    for j in range(3):
                        Hz[3 + j, i] = Hz[i, 3 + j]
                for k in range(3):
                    for a in range(6):
                        HN[k, a] = H[0, k] * N[0, a] + H[1, k] * N[1, a] + H[2, k] * N[2, a]
                for k in range(3):
                    for a in range(6):
                        QH[k, a] = Q[k, 0] * HN[0, a] + Q[k, 1] * HN[1, a] + Q[k, 2] * HN[2, a]
                hn = htg[0] * n[0] + htg[1] * n[1] + htg[2] * n[2]
                r2 = r * r
                for i in range(3):
                    Ph[i] = htg[i] - hn * n[i]
                for i in range(3):
                    for j in range(3):
                        Scc[i, j] = -(Ph[i] * n[j] + n[i] * Ph[j] + hn * P[i, j]) / r2
                for i in range(3):
                    for a in range(6):
                        SJ[i, a] = Scc[i, 0] * Jc[0, a] + Scc[i, 1] * Jc[1, a] + Scc[i, 2] * Jc[2, a]
                for a in range(6):
                    for b in range(6):
                        s = 0.0
                        for k in range(3):
                            s += HN[k, a] * QH[k, b] + Jc[k, a] * SJ[k, b]
                        Hz[a, b] += s
                # X = -[gc]x with gc = Ph / r, added to the f0-f1 block and its transpose
                gc0 = Ph[0] / r
                gc1 = Ph[1] / r
                gc2 = Ph[2] / r
                for r_, c_, v_ in ((0, 4, gc2), (0, 5, -gc1), (1, 3, -gc2), (1, 5, gc0), (2, 3, gc1), (2, 4, -gc0)):
                    Hz[r_, c_] += v_
                    Hz[c_, r_] += v_
                for i in range(3):
                    for k in range(3):
                        ik = 6 + 3 * i + k
                        for j in range(3):
                            for l in range(3):
                                Hz[ik, 6 + 3 * j + l] = n[i] * n[j] * Q[k, l]
                        for a in range(6):
                            v = Mg[k] * N[i, a] + n[i] * QH[k, a]
                            Hz[ik, a] = v
                            Hz[a, ik] = v
                # element stiffness per coordinate pair (i, p): K = G^T Hb G
                for i in range(3):
                    for p in range(i, 3):
                        for q in range(5):
                            zi = zq[q, i]
                            for rr in range(5):
                                Hb[q, rr] = Hz[zi, zq[rr, p]]
                        if npe == 1:
                            # one point per cell (the triangle shell): scattered into the CSR values at once
                            for q in range(5):
                                for ll in range(ns):
                                    s = 0.0
                                    for rr in range(5):
                                        s += Hb[q, rr] * G[e, rr, ll]
                                    T[q, ll] = s
                            off = cc * 9 * nb + (i * 3 + p) * nb
                            offt = cc * 9 * nb + (p * 3 + i) * nb
                            for j in range(ns):
                                for ll in range(ns):
                                    s = 0.0
                                    for q in range(5):
                                        s += G[e, q, j] * T[q, ll]
                                    v = ar * s
                                    data[pos5[off + j * ns + ll]] += v
                                    if p != i:
                                        data[pos5[offt + ll * ns + j]] += v
                        else:
                            # summed into the cell's blocks (loops along contiguous rows: they vectorise)
                            for q in range(5):
                                for ll in range(ns):
                                    T[q, ll] = 0.0
                                for rr in range(5):
                                    hq = Hb[q, rr]
                                    for ll in range(ns):
                                        T[q, ll] += hq * G[e, rr, ll]
                            ip = i * 3 + p
                            for j in range(ns):
                                for q in range(5):
                                    gq = ar * G[e, q, j]
                                    for ll in range(ns):
                                        Kc[ip, j, ll] += gq * T[q, ll]
            if order == 0 or npe == 1:
                continue
            # scatter the cell's gradient and Hessian (its first point's stencil is the cell's)
            e0 = cellpts[cc, 0]
            for j in range(ns):
                nj = stencil[e0, j]
                for i in range(3):
                    g[3 * nj + i] += gl[j, i]
            if order == 1:
                continue
            base = cc * 9 * nb
            for i in range(3):
                for p in range(i, 3):
                    ip = i * 3 + p
                    off = base + ip * nb
                    offt = base + (p * 3 + i) * nb
                    for j in range(ns):
                        for ll in range(j if p == i else 0, ns):
                            v = Kc[ip, j, ll]
                            data[pos5[off + j * ns + ll]] += v
                            if p != i:
                                data[pos5[offt + ll * ns + j]] += v
                            elif ll != j:
                                data[pos5[off + ll * ns + j]] += v
        return energy

    loop.__name__ = loop.__qualname__ = f"_assemble_{ns}_{npe}"       # its own numba cache file
    return loop


#: the element loops, by (stencil width, points per cell): triangles (6 nodes, each its own cell),
#: quadratic splines (3 x 3 control points; 2 x 2 or 3 x 3 Gauss points per knot cell)
_LOOPS_PY = {(6, 1): _make_loop(6, 1), (9, 4): _make_loop(9, 4), (9, 9): _make_loop(9, 9)}


if HAVE_NUMBA:  # pragma: no branch
    _LOOPS_NB = {k: numba.njit(cache=True, nogil=True, fastmath=False)(f) for k, f in _LOOPS_PY.items()}
    _loop6_nb, _loop94_nb, _loop99_nb = _LOOPS_NB[6, 1], _LOOPS_NB[9, 4], _LOOPS_NB[9, 9]

    @numba.njit(cache=True, nogil=True, fastmath=False, parallel=True)
    def _assemble_parts_nb(x, stencil, G, area, b0, A, D, nu, pos5, n_dof, nnz, order, g, data,
                           elems, groups, n_stages, geo, geo_mode, cellpts):  # pragma: no cover - compiled
        """The element loop over a partition of the cells (see :func:`partition`): stage s runs its
        groups concurrently (``prange``), the stages one after another; the energy is summed over the
        groups in their fixed order. The loop of the stencil's width and points per cell runs each group."""
        n_groups = groups.shape[0] - 1
        per = n_groups // n_stages
        wide = stencil.shape[1] == 9
        npe = cellpts.shape[1]
        energies = np.zeros(n_groups)
        for s in range(n_stages):
            for k in numba.prange(per):
                c = s * per + k
                el = elems[groups[c]:groups[c + 1]]
                if wide and npe == 4:
                    energies[c] = _loop94_nb(x, stencil, G, area, b0, A, D, nu, pos5, n_dof, nnz, order, g, data, el,
                                             geo, geo_mode, cellpts)
                elif wide:
                    energies[c] = _loop99_nb(x, stencil, G, area, b0, A, D, nu, pos5, n_dof, nnz, order, g, data, el,
                                             geo, geo_mode, cellpts)
                else:
                    energies[c] = _loop6_nb(x, stencil, G, area, b0, A, D, nu, pos5, n_dof, nnz, order, g, data, el,
                                            geo, geo_mode, cellpts)
        total = 0.0
        for c in range(n_groups):
            total += energies[c]
        return total
else:  # pragma: no cover
    _LOOPS_NB = {}
    _assemble_parts_nb = None


def partition(stencil, x_nodes, n_strips: int = 4):
    """Split the triangles into groups that can be assembled concurrently and reproducibly.

    The sheet is cut into ``n_strips`` strips across x (equal numbers of triangles): stage 0
    holds the triangles whose whole six-node stencil lies in one strip, stage 1 those that
    straddle a cut (one group per cut). Two groups of one stage share no node, so they write
    disjoint gradient entries and Hessian values. Returns ``(elems, groups, n_stages)``
    (``elems`` a permutation of the triangles, ``groups`` offsets, every stage with the same
    number of groups), or the trivial one-group partition when the mesh is too small or a
    check of the disjointness fails.
    """
    stencil = np.asarray(stencil)
    m = stencil.shape[0]
    trivial = (np.arange(m, dtype=np.int64), np.array([0, m], dtype=np.int64), 1)
    if n_strips < 2 or m < 64 * n_strips:
        return trivial
    cx = np.asarray(x_nodes, float)[stencil].mean(axis=1)
    cuts = np.quantile(cx, np.arange(1, n_strips) / n_strips)
    node_strip = np.searchsorted(cuts, np.asarray(x_nodes, float))       # strip of each node
    ns = node_strip[stencil]                                            # (m, 6)
    lo, hi = ns.min(axis=1), ns.max(axis=1)
    if np.any(hi - lo > 1):
        return trivial                                                  # strips narrower than a stencil
    parts = [np.flatnonzero((lo == k) & (hi == k)) for k in range(n_strips)]
    parts += [np.flatnonzero((lo == k) & (hi == k + 1)) for k in range(n_strips - 1)]
    parts.append(np.zeros(0, dtype=np.int64))                           # pad: n_strips groups per stage
    stages = [parts[:n_strips], parts[n_strips:]]
    for st in stages:                                                    # disjoint nodes within a stage
        nodes = np.concatenate([np.unique(stencil[p]) for p in st])
        if len(nodes) != len(np.unique(nodes)):
            return trivial
    elems = np.concatenate(parts).astype(np.int64)
    groups = np.concatenate([[0], np.cumsum([len(p) for p in parts])]).astype(np.int64)
    return elems, groups, 2


def assemble(x, stencil, G, area, b0, A, D, nu, pos5, n_dof, nnz, order, compiled=True, parts=None,
             threads=None, geo=None, geo_mode=0, cells=None):
    """Run the element loop; returns (energy, gradient (n_dof,) or None, CSR values (nnz,) or None).

    ``cells`` (n_cells, npe): the integration points of each cell (default: every point its own cell,
    as the triangle shell); ``pos5`` is per cell and ``parts`` a partition of the cells.

    ``geo`` (m, 6) and ``geo_mode`` (0, 1 or 2): the strains of the Hessian's geometric part
    (see the loop; :func:`linear_strains` makes them), ignored with ``geo_mode`` 0.

    ``parts`` is a :func:`partition` (default: all cells in one group). The compiled loop runs
    the groups of a stage on ``threads`` threads (default: :func:`parmslab.fem.linalg.threads`;
    numba's setting is per calling thread, so it is set here each time); the result does not
    depend on the number of threads.
    """
    x = np.ascontiguousarray(x, dtype=np.float64)
    b0 = np.ascontiguousarray(b0, dtype=np.float64)
    g = np.zeros(n_dof if order >= 1 else 0)
    data = np.zeros(nnz + 1 if order >= 2 else 0)
    m = stencil.shape[0]
    cells = np.arange(m, dtype=np.int64)[:, None] if cells is None else np.ascontiguousarray(cells, dtype=np.int64)
    nc = cells.shape[0]
    if parts is None:
        parts = (np.arange(nc, dtype=np.int64), np.array([0, nc], dtype=np.int64), 1)
    elems, groups, n_stages = parts
    geo_mode = int(geo_mode)
    if geo_mode not in (0, 1, 2):
        raise ValueError(f"geo_mode must be 0 (the exact Hessian), 1 (membrane) or 2 (membrane and bending), "
                         f"got {geo_mode!r}")
    if geo_mode:
        geo = np.ascontiguousarray(geo, dtype=np.float64)
        if geo.shape != (stencil.shape[0], 6):
            raise ValueError(f"geo must be (m, 6) strains per element (m = {stencil.shape[0]}), got {geo.shape}")
    else:
        geo = np.zeros((1, 6))
    args = (x, stencil, G, area, b0, float(A), float(D), float(nu), pos5, n_dof, nnz, order, g, data)
    ns = int(stencil.shape[1])
    key = (ns, int(cells.shape[1]))
    if key not in _LOOPS_PY or G.shape[1:] != (5, ns) or len(pos5) != 9 * ns * ns * nc:
        raise ValueError(f"the element loop takes stencils of width 6 (triangles, one point per cell) or 9 "
                         f"(quadratic splines, 4 or 9 Gauss points per cell) with G (m, 5, width) and pos5 of "
                         f"length 9 width^2 n_cells; got width {ns} with {cells.shape[1]} points per cell, "
                         f"G {G.shape} and pos5 of length {len(pos5)} for {nc} cells")
    if compiled and _LOOPS_NB:
        if len(groups) == 2:              # one group: no parallel region at all
            e = _LOOPS_NB[key](*args, elems, geo, geo_mode, cells)
        else:
            if threads is None:
                from .linalg import threads as _threads
                threads = _threads()
            nt = max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS))
            if numba.get_num_threads() != nt:
                numba.set_num_threads(nt)
            e = _assemble_parts_nb(*args, elems, groups, n_stages, geo, geo_mode, cells)
    else:
        loop = _LOOPS_PY[key]
        e = 0.0
        for c in range(len(groups) - 1):
            e += loop(*args, elems[groups[c]:groups[c + 1]], geo, geo_mode, cells)
    return float(e), (g if order >= 1 else None), (data[:nnz] if order >= 2 else None)


def _linear_strains(x, dx, stencil, G, b0):
    """Per element [e00, e11, e01, K0, K1, K2] at ``x`` + ``dx`` to first order in ``dx``: the
    membrane strains and the curvature change (against ``b0``) linearised at ``x``."""
    m = stencil.shape[0]
    ns = stencil.shape[1]
    out = np.empty((m, 6))
    uq = np.empty((5, 3))
    dq = np.empty((5, 3))
    for e in range(m):
        for q in range(5):
            for i in range(3):
                s = 0.0
                t = 0.0
                for j in range(ns):
                    s += G[e, q, j] * x[stencil[e, j], i]
                    t += G[e, q, j] * dx[stencil[e, j], i]
                uq[q, i] = s
                dq[q, i] = t
        f00, f01, f02 = uq[0, 0], uq[0, 1], uq[0, 2]
        f10, f11, f12 = uq[1, 0], uq[1, 1], uq[1, 2]
        d00, d01, d02 = dq[0, 0], dq[0, 1], dq[0, 2]
        d10, d11, d12 = dq[1, 0], dq[1, 1], dq[1, 2]
        out[e, 0] = 0.5 * (f00 * f00 + f01 * f01 + f02 * f02 - 1.0) + f00 * d00 + f01 * d01 + f02 * d02
        out[e, 1] = 0.5 * (f10 * f10 + f11 * f11 + f12 * f12 - 1.0) + f10 * d10 + f11 * d11 + f12 * d12
        out[e, 2] = (0.5 * (f00 * f10 + f01 * f11 + f02 * f12)
                     + 0.5 * (d00 * f10 + d01 * f11 + d02 * f12 + f00 * d10 + f01 * d11 + f02 * d12))
        c0 = f01 * f12 - f02 * f11
        c1 = f02 * f10 - f00 * f12
        c2 = f00 * f11 - f01 * f10
        dc0 = d01 * f12 - d02 * f11 + f01 * d12 - f02 * d11        # d(f0 x f1) = df0 x f1 + f0 x df1
        dc1 = d02 * f10 - d00 * f12 + f02 * d10 - f00 * d12
        dc2 = d00 * f11 - d01 * f10 + f00 * d11 - f01 * d10
        r = np.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
        n0 = c0 / r
        n1 = c1 / r
        n2 = c2 / r
        ndc = n0 * dc0 + n1 * dc1 + n2 * dc2
        dn0 = (dc0 - ndc * n0) / r
        dn1 = (dc1 - ndc * n1) / r
        dn2 = (dc2 - ndc * n2) / r
        for k in range(3):
            h0, h1, h2 = uq[2 + k, 0], uq[2 + k, 1], uq[2 + k, 2]
            out[e, 3 + k] = (n0 * h0 + n1 * h1 + n2 * h2 - b0[e, k] + dn0 * h0 + dn1 * h1 + dn2 * h2
                             + n0 * dq[2 + k, 0] + n1 * dq[2 + k, 1] + n2 * dq[2 + k, 2])
    return out


_linear_strains_nb = numba.njit(cache=True, nogil=True)(_linear_strains) if HAVE_NUMBA else None


def linear_strains(x, dx, stencil, G, b0, compiled=True):
    """The strains of every element at ``x + dx`` to first order in ``dx`` (m, 6): [e00, e11, e01]
    membrane (Green-Lagrange) and [K0, K1, K2] the curvature change ``n . r_,ab - b0`` (against the
    natural curvature ``b0``), linearised at ``x``. With ``dx = 0`` they are the element's own. The
    mixed integration point Newton (:mod:`parmslab.fem.solver`) takes its stresses from them."""
    args = (np.ascontiguousarray(x, dtype=np.float64), np.ascontiguousarray(dx, dtype=np.float64),
            np.ascontiguousarray(stencil, dtype=np.int64), np.ascontiguousarray(G, dtype=np.float64),
            np.ascontiguousarray(b0, dtype=np.float64))
    if compiled and _linear_strains_nb is not None:
        return _linear_strains_nb(*args)
    return _linear_strains(*args)


class CompiledShellMixin:
    """What the mixed integration point Newton needs of a shell whose element loop is this
    module's (the triangle shell and the spline shell): ``mixed_hessian`` and ``linear_strains``.
    The shell provides ``_kernel_args(x, b0)`` (the loop's arguments, stencil and G second and
    third) and ``gradient_hessian(x, b0, geo=None, geo_mode=0)``."""

    @property
    def mixed_hessian(self) -> bool:
        """Whether ``gradient_hessian`` takes ``geo`` strains (the compiled loop is in use)."""
        return use_kernel()

    def linear_strains(self, x, dx, b0):
        """Per element [e00, e11, e01, K0, K1, K2] at ``x + dx`` to first order in ``dx``
        (:func:`linear_strains`; ``dx = 0``: the element's own strains)."""
        args = self._kernel_args(x, b0)
        return linear_strains(x, dx, args[1], args[2], b0)

