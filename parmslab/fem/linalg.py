"""Sparse factorisation with symbolic-analysis reuse.

Backends, fastest first (measured on the default 6 x 6 sheet Hessian, 13 224 DOFs,
731 880 non-zeros, one thread; see ``docs/benchmarks.md``):

* **PARDISO** (Intel MKL through the optional ``pypardiso`` package, ``pip install
  parmslab[fast]``): symmetric *indefinite* LDL^T with Bunch-Kaufman pivoting
  (``mtype=-2``), symbolic analysis once per mesh, numeric factorisation about 0.04-0.06 s.
  It also reports the matrix inertia (number of negative eigenvalues), which the solver
  uses as a cheap stability test.
* **CHOLMOD** (optional ``scikit-sparse``): supernodal Cholesky with reused analysis,
  about 0.2 s with OpenBLAS; an indefinite Hessian falls back to SuperLU.
* **SuperLU** (SciPy, always available): symmetric-mode LU with minimum-degree ordering,
  about 0.5-1 s.

``PARMSLAB_SOLVER=pardiso|cholmod|superlu`` forces a backend (an unavailable one falls
back to the next).
"""

from __future__ import annotations

import ctypes
import os
import warnings

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

try:  # optional
    from sksparse.cholmod import CholmodNotPositiveDefiniteError, analyze  # type: ignore
    HAVE_CHOLMOD = True
except Exception:  # pragma: no cover - depends on the environment
    HAVE_CHOLMOD = False


def _load_mkl():
    try:
        import pypardiso  # type: ignore  # noqa: F401  (locates libmkl_rt)
        from pypardiso.pardiso_wrapper import PyPardisoSolver  # type: ignore
        s = PyPardisoSolver()
        return s.libmkl
    except Exception:  # pragma: no cover - depends on the environment
        return None


_MKL = _load_mkl()
HAVE_PARDISO = _MKL is not None


def _set_mkl_threads(n: int) -> None:
    if _MKL is not None:
        try:
            _MKL.MKL_Set_Num_Threads(ctypes.c_int(int(n)))
        except Exception:  # pragma: no cover
            pass


class PardisoError(RuntimeError):
    """PARDISO returned an error code."""


class _Pardiso:
    """MKL PARDISO for a sequence of real symmetric matrices with one pattern (upper CSR)."""

    def __init__(self, mtype: int = -2) -> None:
        self.mtype = int(mtype)
        f = _MKL.pardiso
        f.restype = None
        self._f = f
        self.pt = np.zeros(64, dtype=np.int64)
        self.iparm = np.zeros(64, dtype=np.int32)
        self.iparm[0] = 1       # user-supplied iparm
        self.iparm[1] = 2       # METIS nested dissection ordering
        self.iparm[7] = 2       # up to two steps of iterative refinement
        self.iparm[9] = 13      # pivot perturbation 1e-13 (the floppy sheet has eigenvalues ~1e-8 of the diagonal)
        self.iparm[10] = 1      # symmetric scaling
        self.iparm[12] = 1      # symmetric weighted matching (robust for indefinite Hessians)
        self.iparm[17] = -1     # report non-zeros in the factor
        self.iparm[20] = 1      # Bunch-Kaufman pivoting
        self.iparm[23] = 0
        self.iparm[34] = 1      # zero-based indexing
        self.perm = np.zeros(1, dtype=np.int32)
        self._pattern = None
        self.n = 0
        self.inertia: tuple[int, int] | None = None

    def _call(self, phase: int, data: np.ndarray, b: np.ndarray | None = None) -> np.ndarray | None:
        err = ctypes.c_int32(0)
        i32 = ctypes.POINTER(ctypes.c_int32)
        d64 = ctypes.POINTER(ctypes.c_double)
        if b is None:
            bb = np.zeros(1)
            xx = np.zeros(1)
            nrhs = 1
        else:
            bb = np.asfortranarray(b, dtype=np.float64)
            xx = np.zeros_like(bb)
            nrhs = 1 if bb.ndim == 1 else bb.shape[1]
        ia, ja = self._pattern
        self._f(self.pt.ctypes.data_as(ctypes.POINTER(ctypes.c_int64)),
                ctypes.byref(ctypes.c_int32(1)), ctypes.byref(ctypes.c_int32(1)),
                ctypes.byref(ctypes.c_int32(self.mtype)), ctypes.byref(ctypes.c_int32(phase)),
                ctypes.byref(ctypes.c_int32(self.n)), data.ctypes.data_as(d64),
                ia.ctypes.data_as(i32), ja.ctypes.data_as(i32), self.perm.ctypes.data_as(i32),
                ctypes.byref(ctypes.c_int32(nrhs)), self.iparm.ctypes.data_as(i32),
                ctypes.byref(ctypes.c_int32(0)), bb.ctypes.data_as(d64), xx.ctypes.data_as(d64),
                ctypes.byref(err))
        if err.value != 0:
            raise PardisoError(f"PARDISO phase {phase} failed with error {err.value}")
        return None if b is None else np.ascontiguousarray(xx)

    def factor(self, K: sp.spmatrix):
        U = sp.triu(K, format="csr")
        U.sort_indices()
        data = np.ascontiguousarray(U.data, dtype=np.float64)
        key = (U.shape[0], U.nnz)
        if self._pattern is None or self._key != key or not (
                np.array_equal(self._pattern[1], U.indices) and np.array_equal(self._pattern[0], U.indptr)):
            if self._pattern is not None:
                self.release()
            self.n = U.shape[0]
            self._pattern = (np.ascontiguousarray(U.indptr, dtype=np.int32),
                             np.ascontiguousarray(U.indices, dtype=np.int32))
            self._key = key
            self._call(11, data)
        self._call(22, data)
        self.inertia = (int(self.iparm[21]), int(self.iparm[22]))   # (positive, negative)
        keep = data

        def solve(b: np.ndarray) -> np.ndarray:
            return self._call(33, keep, b)

        return solve

    def release(self) -> None:
        if self._pattern is not None:
            try:
                self._call(-1, np.zeros(1))
            except Exception:  # pragma: no cover
                pass
        self._pattern = None

    def __del__(self) -> None:  # pragma: no cover - interpreter shutdown order
        try:
            self.release()
        except Exception:
            pass


def default_backend() -> str:
    """The factorisation backend used by default: "pardiso", "cholmod" or "superlu"."""
    want = os.environ.get("PARMSLAB_SOLVER", "").strip().lower()
    order = ["pardiso", "cholmod", "superlu"]
    if want in order:
        order = order[order.index(want):]
    for name in order:
        if name == "pardiso" and HAVE_PARDISO:
            return name
        if name == "cholmod" and HAVE_CHOLMOD:
            return name
        if name == "superlu":
            return name
    return "superlu"  # pragma: no cover


class Factoriser:
    """Factorise a sequence of symmetric matrices with one sparsity pattern.

    ``last_positive_definite`` is True / False after each factorisation when the
    backend can tell (PARDISO from the inertia, CHOLMOD from success), else None;
    ``last_negative`` is the number of negative eigenvalues (PARDISO only).

    Examples
    --------
    >>> K = sp.diags([4.0, 5.0, 6.0]).tocsr()
    >>> f = Factoriser()
    >>> [round(float(v), 3) for v in f.factor(K)(np.ones(3))]
    [0.25, 0.2, 0.167]
    """

    def __init__(self, use_cholmod: bool | None = None, backend: str | None = None) -> None:
        if backend is None:
            backend = default_backend()
            if use_cholmod is False and backend == "cholmod":
                backend = "superlu"
            if use_cholmod and HAVE_CHOLMOD and backend != "pardiso":
                backend = "cholmod"
        if backend not in ("pardiso", "cholmod", "superlu"):
            raise ValueError(f"backend must be 'pardiso', 'cholmod' or 'superlu', got {backend!r}")
        if backend == "pardiso" and not HAVE_PARDISO:
            backend = "cholmod" if HAVE_CHOLMOD else "superlu"
        if backend == "cholmod" and not HAVE_CHOLMOD:
            backend = "superlu"
        self.backend = backend
        self.use_cholmod = backend == "cholmod"
        self._symbolic = None
        self._pardiso = _Pardiso() if backend == "pardiso" else None
        if backend == "pardiso":
            _set_mkl_threads(int(os.environ.get("PARMSLAB_SOLVER_THREADS", "1")))
        self.count = 0
        self.last_positive_definite: bool | None = None
        self.last_negative: int | None = None

    def factor(self, K: sp.spmatrix):
        """Return a solve function for K (CSR/CSC, symmetric)."""
        self.count += 1
        self.last_negative = None
        if self._pardiso is not None:
            try:
                solve = self._pardiso.factor(K)
                pos, neg = self._pardiso.inertia
                self.last_negative = neg
                self.last_positive_definite = neg == 0
                return solve
            except PardisoError:  # pragma: no cover - singular matrix: fall through
                self.last_positive_definite = None
        if self.use_cholmod:
            Kc = K.tocsc()
            try:
                if self._symbolic is None:
                    self._symbolic = analyze(Kc, mode="supernodal", ordering_method="nesdis")
                f = self._symbolic.cholesky(Kc)
                self.last_positive_definite = True
                return f
            except CholmodNotPositiveDefiniteError:
                self.last_positive_definite = False
            except Exception:  # pragma: no cover
                self.last_positive_definite = None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            lu = spla.splu(K.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                           options=dict(SymmetricMode=True))
        return lu.solve
