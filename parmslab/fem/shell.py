"""Discrete Kirchhoff-Love shell: energy, gradient and sparse Hessian.

Each triangle carries

* a St Venant-Kirchhoff membrane on its constant deformation gradient
  ``F = dx/dX`` (3 x 2): Green strain ``E = (F^T F - I) / 2`` and energy density
  ``A/2 [(1 - nu) E:E + nu (tr E)^2]`` (``A`` = laminate membrane stiffness A11, N/mm);
* a Koiter bending energy on the second fundamental form ``b_ab = n . r_,ab``
  where ``n`` is the triangle's unit normal and ``r_,ab`` the second derivatives of
  the quadratic through the triangle's six-node stencil (see :mod:`.mesh`):
  ``D/2 [(1 - nu) K:K + nu (tr K)^2]`` with ``K = b - b0`` and ``b0`` the natural
  (stress-free) curvature tensor (``D`` = laminate bending stiffness D11, N mm).

Both are geometrically exact (large rotations); strains are small. The element
energy depends on the nodal positions only through 15 numbers that are *linear* in
them (the 6 entries of ``F`` and the 9 of ``r_,ab``), so the element Hessian is
``B^T (d2 psi / du2) B`` with a constant ``B``; ``d2 psi / du2`` (15 x 15) is
computed for all triangles at once with ``torch.func`` (vmap of an analytic
function's Hessian, float64). Assembly into a fixed CSR pattern reuses index maps.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import torch
from numpy.typing import NDArray

from . import kernel as _kernel
from .mesh import ShellMesh, quadratic_gradient_weights

Array = NDArray[np.float64]

_FUNCS: dict = {}


#: the membrane strain's source in :class:`ShellModel`
MEMBRANES = ("cst", "patch")
#: the membrane of ``solve_sheet`` / ``solve_strip`` when not given (``membrane=None``)
DEFAULT_MEMBRANE = "cst"


def check_membrane(membrane: str | None) -> str:
    """``membrane`` checked against :data:`MEMBRANES` (None: :data:`DEFAULT_MEMBRANE`)."""
    if membrane is None:
        return DEFAULT_MEMBRANE
    if membrane not in MEMBRANES:
        raise ValueError(f"membrane must be one of {MEMBRANES}, got {membrane!r}")
    return membrane


def _psi(u: torch.Tensor, b0: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """Element energy from u = [F (3x2) row-major, H (3x3: xx, yy, xy) row-major].

    c = [area (mm^2), A (N/mm), D (N mm), nu].
    """
    area, A, D, nu = c[0], c[1], c[2], c[3]
    F = u[:6].reshape(3, 2)
    H = u[6:].reshape(3, 3)
    f0, f1 = F[:, 0], F[:, 1]
    e00 = 0.5 * (f0 @ f0 - 1.0)
    e11 = 0.5 * (f1 @ f1 - 1.0)
    e01 = 0.5 * (f0 @ f1)
    tr = e00 + e11
    wm = 0.5 * A * ((1 - nu) * (e00 * e00 + e11 * e11 + 2 * e01 * e01) + nu * tr * tr)
    cr = torch.linalg.cross(f0, f1)
    n = cr / torch.sqrt(cr @ cr)
    K = n @ H - b0
    trk = K[0] + K[1]
    wb = 0.5 * D * ((1 - nu) * (K[0] * K[0] + K[1] * K[1] + 2 * K[2] * K[2]) + nu * trk * trk)
    return area * (wm + wb)


def _skew(v: Array) -> Array:
    """Cross-product matrices [v]_x, (..., 3) -> (..., 3, 3)."""
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1),
                     np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def element_derivatives(u: Array, b0: Array, area: Array, A: float, D: float, nu: float,
                        order: int = 2) -> tuple[Array, Array | None, Array | None]:
    """Energy (m,), gradient (m, 15) and Hessian (m, 15, 15) of the element energy in u.

    Analytic and vectorised (NumPy); ``u`` as in :func:`_psi`. Used by the solver;
    :func:`_psi` (torch) is the independent reference the tests compare with.
    """
    m = u.shape[0]
    f0 = u[:, 0:6:2]
    f1 = u[:, 1:6:2]
    H = u[:, 6:].reshape(m, 3, 3)                       # H[:, i, k]: component i of r_,k
    e00 = 0.5 * (np.einsum("mi,mi->m", f0, f0) - 1.0)
    e11 = 0.5 * (np.einsum("mi,mi->m", f1, f1) - 1.0)
    e01 = 0.5 * np.einsum("mi,mi->m", f0, f1)
    tr = e00 + e11
    wm = 0.5 * A * ((1 - nu) * (e00**2 + e11**2 + 2 * e01**2) + nu * tr**2)
    c = np.cross(f0, f1)
    r = np.sqrt(np.einsum("mi,mi->m", c, c))
    n = c / r[:, None]
    K = np.einsum("mi,mik->mk", n, H) - b0
    trk = K[:, 0] + K[:, 1]
    w = np.array([1.0, 1.0, 2.0])
    wb = 0.5 * D * ((1 - nu) * np.einsum("mk,k->m", K * K, w) + nu * trk**2)
    e = area * (wm + wb)
    if order == 0:
        return e, None, None
    # ---- gradient
    S00 = A * (e00 + nu * e11)
    S11 = A * (e11 + nu * e00)
    S01 = A * (1 - nu) * e01
    gf0 = S00[:, None] * f0 + S01[:, None] * f1
    gf1 = S01[:, None] * f0 + S11[:, None] * f1
    M = D * ((1 - nu) * K * w + nu * trk[:, None] * np.array([1.0, 1.0, 0.0]))   # dWb/dK (m, 3)
    ht = np.einsum("mik,mk->mi", H, M)                  # sum_k M_k H_k
    P = np.eye(3)[None] - n[:, :, None] * n[:, None, :]
    Jc = np.concatenate([-_skew(f1), _skew(f0)], axis=2)  # dc/d[f0, f1]  (m, 3, 6)
    N = np.matmul(P, Jc) / r[:, None, None]             # dn/d[f0, f1]
    gfb = np.einsum("mi,mik->mk", ht, N)                # (m, 6) in [f0, f1] order
    gH = M[:, None, :] * n[:, :, None]                  # dWb/dH[:, i, k] = M_k n_i
    gf = np.concatenate([gf0, gf1], axis=1) + gfb       # [f0, f1] order
    # permutation [f0(3), f1(3)] -> u order F[i, a] at 2 i + a
    perm = np.array([0, 3, 1, 4, 2, 5])                  # u index j  <- f index perm[j]
    g = np.empty((m, 15))
    g[:, :6] = gf[:, perm]
    g[:, 6:] = gH.reshape(m, 9)
    g *= area[:, None]
    if order == 1:
        return e, g, None
    # ---- Hessian in [f0, f1, H] order
    I3 = np.eye(3)[None]
    Af = A
    o = lambda a, b: a[:, :, None] * b[:, None, :]  # noqa: E731
    Hff = np.empty((m, 6, 6))
    Hff[:, :3, :3] = S00[:, None, None] * I3 + Af * o(f0, f0) + Af * (1 - nu) / 2 * o(f1, f1)
    Hff[:, :3, 3:] = S01[:, None, None] * I3 + Af * nu * o(f0, f1) + Af * (1 - nu) / 2 * o(f1, f0)
    Hff[:, 3:, :3] = Hff[:, :3, 3:].transpose(0, 2, 1)
    Hff[:, 3:, 3:] = S11[:, None, None] * I3 + Af * (1 - nu) / 2 * o(f0, f0) + Af * o(f1, f1)
    Q = D * ((1 - nu) * np.diag(w) + nu * np.array([[1.0, 1, 0], [1, 1, 0], [0, 0, 0]]))
    HN = np.matmul(H.transpose(0, 2, 1), N)            # (m, 3, 6): H_k^T N
    QH = np.matmul(Q, HN)                               # (m, 3, 6)
    Hff += np.matmul(HN.transpose(0, 2, 1), QH)
    # curvature of h~ . n(c(f)) with h~ fixed
    hn = np.einsum("mi,mi->m", ht, n)
    Ph = ht - hn[:, None] * n
    Scc = -(o(Ph, n) + o(n, Ph) + hn[:, None, None] * P) / (r**2)[:, None, None]
    Hff += np.matmul(Jc.transpose(0, 2, 1), np.matmul(Scc, Jc))
    gc = Ph / r[:, None]
    X = -_skew(gc)
    Hff[:, :3, 3:] += X
    Hff[:, 3:, :3] += X.transpose(0, 2, 1)
    # H-H and H-f blocks; H flattened as (i, k) -> 3 i + k
    Hhh = ((n[:, :, None] * n[:, None, :])[:, :, None, :, None] * Q[None, None, :, None, :]).reshape(m, 9, 9)
    Hhf = (M[:, None, :, None] * N[:, :, None, :] + n[:, :, None, None] * QH[:, None, :, :]).reshape(m, 9, 6)
    Hu = np.empty((m, 15, 15))
    Hf_u = Hff[:, perm][:, :, perm]
    Hu[:, :6, :6] = Hf_u
    Hu[:, 6:, 6:] = Hhh
    Hu[:, 6:, :6] = Hhf[:, :, perm]
    Hu[:, :6, 6:] = Hu[:, 6:, :6].transpose(0, 2, 1)
    Hu *= area[:, None, None]
    return e, g, Hu


def second_fundamental_form(u: Array) -> Array:
    """``b_ab = n . r_,ab`` (m, 3) [xx, yy, xy], 1/mm, from element quantities ``u`` (m, 15) as in :func:`_psi`."""
    f0, f1 = u[:, 0:6:2], u[:, 1:6:2]
    c = np.cross(f0, f1)
    n = c / np.linalg.norm(c, axis=1, keepdims=True)
    return np.einsum("mi,mik->mk", n, u[:, 6:].reshape(-1, 3, 3))


def _funcs():
    if not _FUNCS:
        from torch.func import grad, hessian, vmap

        _FUNCS["psi"] = vmap(_psi)
        _FUNCS["grad"] = vmap(grad(_psi))

        def g_and_h(u, b0, c):
            return grad(_psi)(u, b0, c), hessian(_psi)(u, b0, c)

        _FUNCS["gh"] = vmap(g_and_h)
    return _FUNCS


@dataclass
class ShellModel(_kernel.CompiledShellMixin):
    """Energy of a shell on a :class:`~parmslab.fem.mesh.ShellMesh`.

    Parameters
    ----------
    mesh : ShellMesh
    A : float
        Membrane stiffness, N/mm.
    D : float
        Bending stiffness, N mm.
    nu : float
        Poisson ratio.
    membrane : {"cst", "patch"}
        Where the membrane strain (and the normal) comes from. "cst": the triangle's own
        linear interpolation (the constant-strain triangle of the Basic Shell Triangle, which
        made the shipped dataset). "patch": the gradient at the centroid of the quadratic
        through the six stencil nodes, the same quadratic the curvature comes from (the
        one-point EBST of Flores & Onate 2005), a membrane field of one order higher. Both
        converge to one shell; at the default mesh neither is uniformly closer to the refined
        one (docs/benchmarks/fem_membrane.md: on 7 random 6 x 6 samples "patch"'s height range
        changes less on halving h on 4, more on 2), so "cst" stays the default.

    The natural curvature ``b0`` (m, 3) [xx, yy, xy] in 1/mm is passed to each call.

    Examples
    --------
    >>> from parmslab.fem.mesh import strip_mesh
    >>> m = ShellModel(strip_mesh(10.0, 2.0, 1.0), A=50.0, D=0.06, nu=0.3)
    >>> x = m.reference()
    >>> float(m.energy(x, np.zeros((m.mesh.n_tris, 3))))
    0.0
    """

    mesh: ShellMesh
    A: float
    D: float
    nu: float
    membrane: str = "cst"
    _B: Array = field(init=False, repr=False)
    _dofs: NDArray[np.int64] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        msh = self.mesh
        m = msh.n_tris
        check_membrane(self.membrane)
        # membrane gradient weights (m, 2, 6): d/dx, d/dy of the 6 stencil nodes' positions
        gw = np.zeros((m, 2, 6))
        if self.membrane == "cst":
            gw[:, :, :3] = msh.grad.transpose(0, 2, 1)
        else:
            gw[:] = quadratic_gradient_weights(msh.nodes, msh.stencil, msh.centroid)
        B = np.zeros((m, 15, 18))
        for i in range(3):
            for a in range(2):
                for v in range(6):
                    B[:, 2 * i + a, 3 * v + i] = gw[:, a, v]
            for k in range(3):
                for j in range(6):
                    B[:, 6 + 3 * i + k, 3 * j + i] = msh.hess[:, k, j]
        self._B = B
        # per-component operator: the 5 element quantities of coordinate i
        # (F_i0, F_i1, r_,xx i, r_,yy i, r_,xy i) = G (5 x 6) @ (x_i of the 6 stencil nodes)
        G = np.zeros((m, 5, 6))
        G[:, 0:2, :] = gw
        G[:, 2:, :] = msh.hess
        self._G = G
        self._Gt = np.ascontiguousarray(G.transpose(0, 2, 1))
        idx5 = np.array([[2 * i, 2 * i + 1, 6 + 3 * i, 7 + 3 * i, 8 + 3 * i] for i in range(3)])
        self._idx5 = idx5
        # (i, p, q, r) -> flat index of Hu (15 x 15)
        self._hq = (idx5[:, None, :, None] * 15 + idx5[None, :, None, :]).ravel()
        self._Bt = torch.from_numpy(B)
        self._Bt_np = np.ascontiguousarray(B.transpose(0, 2, 1))
        self._dofs = (3 * msh.stencil[:, :, None] + np.arange(3)[None, None, :]).reshape(m, 18)
        free = np.ones(msh.n_dof, dtype=bool)
        free[(3 * msh.fixed[:, None] + np.arange(3)).ravel()] = False
        self.free = np.nonzero(free)[0]
        self._build_pattern(free)

    # --------------------------------------------------------------- helpers
    def reference(self) -> Array:
        """Reference (flat) positions (n, 3), mm."""
        return np.column_stack([self.mesh.nodes, np.zeros(self.mesh.n_nodes)])

    def _build_pattern(self, free: NDArray[np.bool_]) -> None:
        nfree = int(free.sum())
        gmap = -np.ones(len(free), dtype=np.int64)
        gmap[free] = np.arange(nfree)
        ld = gmap[self._dofs]                                  # (m, 18)
        r = np.repeat(ld[:, :, None], 18, axis=2).ravel()
        c = np.repeat(ld[:, None, :], 18, axis=1).ravel()
        keep = (r >= 0) & (c >= 0)
        key = r[keep] * nfree + c[keep]
        ukey, inv = np.unique(key, return_inverse=True)
        self._entry = np.nonzero(keep)[0]
        self._pos = inv
        self._nnz = len(ukey)
        # scatter matrix for element Hessians in the (m, i, p, j, l) layout of _hessian5:
        # entry (i, p, j, l) of element e is Ke18[e, 3 j + i, 3 l + p]
        m = ld.shape[0]
        i, p, j, l = np.meshgrid(np.arange(3), np.arange(3), np.arange(6), np.arange(6), indexing="ij")
        loc18 = ((3 * j + i) * 18 + (3 * l + p)).ravel()                 # (324,)
        flat18 = (np.arange(m)[:, None] * 324 + loc18[None, :]).ravel()  # K5 flat -> Ke18 flat
        inv18 = -np.ones(m * 324, dtype=np.int64)
        inv18[self._entry] = self._pos
        pos5 = inv18[flat18]
        k5 = np.nonzero(pos5 >= 0)[0]
        pos5[pos5 < 0] = self._nnz                                         # fixed DOFs -> a dropped bin
        self._pos5 = pos5
        rows = ukey // nfree
        cols = ukey % nfree
        indptr = np.zeros(nfree + 1, dtype=np.int64)
        np.add.at(indptr, rows + 1, 1)
        self._indptr = np.cumsum(indptr)
        self._indices = cols
        self._nfree = nfree
        self._gmap = gmap

    def _u(self, x: Array) -> torch.Tensor:
        xe = torch.from_numpy(np.ascontiguousarray(x.reshape(-1)[self._dofs]))   # (m, 18)
        return torch.einsum("mpa,ma->mp", self._Bt, xe)

    def _consts(self) -> torch.Tensor:
        m = self.mesh.n_tris
        c = np.empty((m, 4))
        c[:, 0] = self.mesh.area
        c[:, 1], c[:, 2], c[:, 3] = self.A, self.D, self.nu
        return torch.from_numpy(c)

    # ---------------------------------------------------------------- public
    def _unum(self, x: Array) -> Array:
        xe = x[self.mesh.stencil]                                          # (m, 6, 3)
        uq = np.matmul(self._G, xe)                                        # (m, 5, 3): [q, i]
        u = np.empty((xe.shape[0], 15))
        u[:, self._idx5.ravel()] = uq.transpose(0, 2, 1).reshape(-1, 15)
        return u

    def _element_gradient(self, gu: Array) -> Array:
        gq = gu[:, self._idx5]                                             # (m, 3, 5): [i, q]
        ge = np.matmul(self._Gt, gq.transpose(0, 2, 1))                    # (m, 6, 3): [j, i]
        return np.bincount(self._dofs.ravel(), ge.reshape(-1), minlength=self.mesh.n_dof)

    def curvature(self, x: Array) -> Array:
        """Second fundamental form of each triangle (m, 3) [b_xx, b_yy, b_xy], 1/mm, at x (n, 3) mm."""
        return second_fundamental_form(self._unum(x))

    def element_energy(self, x: Array, b0: Array) -> Array:
        """Energy of each triangle (m,), N mm, at positions x (n, 3) mm."""
        e, _, _ = element_derivatives(self._unum(x), np.asarray(b0, float), self.mesh.area,
                                      self.A, self.D, self.nu, order=0)
        return e

    def _kernel_args(self, x: Array, b0: Array) -> tuple:
        if not hasattr(self, "_stencil64"):
            self._stencil64 = np.ascontiguousarray(self.mesh.stencil, dtype=np.int64)
            self._Gc = np.ascontiguousarray(self._G, dtype=np.float64)
            self._areac = np.ascontiguousarray(self.mesh.area, dtype=np.float64)
            self._pos5c = np.ascontiguousarray(self._pos5, dtype=np.int64)
            self._parts = _kernel.partition(self._stencil64, self.mesh.nodes[:, 0])
        return (x, self._stencil64, self._Gc, self._areac, np.asarray(b0, float), self.A, self.D,
                self.nu, self._pos5c, self.mesh.n_dof, self._nnz)

    def energy(self, x: Array, b0: Array) -> float:
        """Total elastic energy, N mm."""
        if _kernel.use_kernel():
            return _kernel.assemble(*self._kernel_args(x, b0), 0)[0]
        return float(self.element_energy(x, b0).sum())

    def energy_torch(self, x: Array, b0: Array) -> float:
        """The same energy evaluated by the independent torch implementation (tests)."""
        with torch.no_grad():
            e = _funcs()["psi"](self._u(x), torch.from_numpy(np.asarray(b0, float)), self._consts())
        return float(e.sum())

    def gradient(self, x: Array, b0: Array) -> Array:
        """Gradient of the energy w.r.t. all nodal positions (n*3,), N."""
        if _kernel.use_kernel():
            return _kernel.assemble(*self._kernel_args(x, b0), 1)[1]
        _, gu, _ = element_derivatives(self._unum(x), np.asarray(b0, float), self.mesh.area,
                                       self.A, self.D, self.nu, order=1)
        return self._element_gradient(gu)

    def gradient_hessian(self, x: Array, b0: Array, geo: Array | None = None,
                         geo_mode: int = 0) -> tuple[float, Array, sp.csr_matrix]:
        """Energy (N mm), full gradient (n*3,) N, and the Hessian on the free DOFs (CSR), N/mm.

        ``geo``, ``geo_mode``: the strains whose stresses make the Hessian's geometric part
        (:func:`parmslab.fem.kernel.assemble`; the compiled loop only, :attr:`mixed_hessian`)."""
        if _kernel.use_kernel():
            e, g, data = _kernel.assemble(*self._kernel_args(x, b0), 2, parts=self._parts, geo=geo,
                                          geo_mode=geo_mode)
            K = sp.csr_matrix((data, self._indices, self._indptr), shape=(self._nfree, self._nfree))
            return e, g, K
        if geo_mode:
            raise ValueError("geo strains (the mixed integration point Hessian) need the compiled element loop "
                             "(numba; PARMSLAB_FEM_KERNEL is 'numpy')")
        e, gu, hu = element_derivatives(self._unum(x), np.asarray(b0, float), self.mesh.area,
                                        self.A, self.D, self.nu, order=2)
        g = self._element_gradient(gu)
        m = hu.shape[0]
        Hq = hu.reshape(m, 225)[:, self._hq].reshape(m, 3, 3, 5, 5)        # [i, p, q, r]
        K5 = np.matmul(np.matmul(self._Gt[:, None, None], Hq), self._G[:, None, None])   # (m, 3, 3, 6, 6)
        data = np.bincount(self._pos5, K5.reshape(-1), minlength=self._nnz + 1)[:self._nnz]
        K = sp.csr_matrix((data, self._indices, self._indptr), shape=(self._nfree, self._nfree))
        return float(e.sum()), g, K
