"""Sparse factorisation with symbolic-analysis reuse.

Backends, fastest first (measured on the 6 x 6 sheet Hessian of the mesh with 2 elements per
half gap, the default until 2026-12-24: 13 224 DOFs, 731 880 non-zeros, one thread; the default
mesh now has 8 352 DOFs, PARDISO Cholesky 24 ms on one thread and 14 ms on two on the AMD EPYC
benchmark machine; see ``docs/benchmarks.md``):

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
back to the next). PARDISO and the compiled element loop run on :func:`threads` threads
(default: the cores idle when the FEM is first used; ``PARMSLAB_SOLVER_THREADS`` or
:func:`set_threads` change it). On the 2-core benchmark machine two threads take the PARDISO
Cholesky of the default sheet from about 40 ms to 24 ms (Intel). On AMD CPUs MKL uses its
generic kernels unless :mod:`parmslab.fem.mkl_dispatch` lets it use the CPU's AVX2 ones (its
library is built by ``make setup``): 64-68 ms against 43-48 ms on one thread (AMD EPYC, Zen 3).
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
        # before MKL loads: on non-Intel CPUs, MKL's kernels for the CPU's instruction set
        # instead of its generic ones (parmslab.fem.mkl_dispatch; about 1.5x faster PARDISO on AMD)
        from .mkl_dispatch import enable
        enable()
    except Exception:  # pragma: no cover - never let this stop the solver
        pass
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
    """PARDISO's thread count (MKL's PARDISO domain: it takes precedence over the global count,
    so threadpoolctl's BLAS limits elsewhere in the kit leave PARDISO alone)."""
    if _MKL is not None:
        try:
            _MKL.MKL_Domain_Set_Num_Threads(ctypes.c_int(int(n)), ctypes.c_int(4))   # MKL_DOMAIN_PARDISO
        except Exception:  # pragma: no cover
            pass


def _set_local_threads(n: int) -> int:
    """Set MKL's thread-local count (0 = none, the global settings apply); returns the previous."""
    if _MKL is None:
        return 0
    try:
        return int(_MKL.MKL_Set_Num_Threads_Local(ctypes.c_int(int(n))))
    except Exception:  # pragma: no cover
        return 0


_THREADS: int | None = None      # set_threads's count (None: the default below)
_AUTO: int | None = None         # the default, estimated once per process (_idle_cores)


def _available_cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except Exception:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def threads() -> int:
    """Threads the FEM uses per solve (PARDISO factorisation and the compiled element loop).

    :func:`set_threads` sets it; otherwise ``PARMSLAB_SOLVER_THREADS``, else the cores this
    process may run on that are idle when it is first asked (see :func:`_idle_cores`).
    Results do not depend on it beyond round-off: the element loop is bit-identical on any
    count (its partition is fixed), threaded PARDISO is not bitwise reproducible from run to run (measured: 2e-10 mm on a sheet solve; one thread is bitwise
    reproducible). The dataset generator's worker processes use one thread each.
    """
    global _AUTO
    if _THREADS is not None:
        return _THREADS
    env = os.environ.get("PARMSLAB_SOLVER_THREADS", "").strip()
    if env:
        try:
            n = int(env)
        except ValueError:
            raise ValueError(f"PARMSLAB_SOLVER_THREADS must be an integer >= 1, got {env!r}") from None
        if n < 1:
            raise ValueError(f"PARMSLAB_SOLVER_THREADS must be an integer >= 1, got {env!r}")
        return n
    if _AUTO is None:
        _AUTO = _idle_cores()
    return _AUTO


def _idle_cores() -> int:
    """Cores not busy with other processes, estimated once: the 1-minute load average less this
    process's own average CPU use (Linux; elsewhere every core). Threaded PARDISO and the
    parallel element loop slow down several-fold when another process holds one of their cores
    (measured: a sample taking 2 s on 2 idle cores took 18 s with 2 threads beside a busy
    process, 6.5 s with 1), so a busy machine gets fewer threads."""
    cores = _available_cores()
    try:
        load = os.getloadavg()[0]
        with open("/proc/self/stat") as f:
            start = int(f.read().rsplit(")", 1)[1].split()[19])          # field 22: start time, ticks
        with open("/proc/uptime") as f:
            up = float(f.read().split()[0])
        age = max(up - start / os.sysconf("SC_CLK_TCK"), 1.0)
        t = os.times()
        own = min((t.user + t.system) / age, float(cores))
    except Exception:  # pragma: no cover - not Linux
        return cores
    return int(max(1, min(cores, round(cores - max(0.0, load - own)))))


def set_threads(n: int | None) -> int:
    """Use ``n`` threads for the FEM from now on (None: back to the default of :func:`threads`).
    Applies to PARDISO and to numba's element loop; returns the number in effect.

    Examples
    --------
    >>> old = threads(); set_threads(1)
    1
    >>> set_threads(None) == old
    True
    """
    global _THREADS
    if n is not None and (isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1):
        raise ValueError(f"threads must be an integer >= 1 or None, got {n!r}")
    _THREADS = None if n is None else int(n)
    return _apply_threads()


def _apply_threads() -> int:
    n = threads()
    _set_mkl_threads(n)
    try:
        import numba  # type: ignore
        numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
    except Exception:  # pragma: no cover - numba absent
        pass
    return n


class PardisoError(RuntimeError):
    """PARDISO returned an error code."""


class _Pardiso:
    """MKL PARDISO for a sequence of real symmetric matrices with one pattern (upper CSR).

    Each matrix is first factorised by Cholesky (``mtype=2``, the fast path: most Newton
    Hessians are positive definite); if that fails the symmetric indefinite LDL^T with
    Bunch-Kaufman pivoting and weighted matching (``mtype=-2``) is used, which also gives
    the inertia. Symbolic analyses are done once per pattern and reused.
    """

    def __init__(self) -> None:
        f = _MKL.pardiso
        f.restype = None
        self._f = f
        self._pt = {2: np.zeros(64, dtype=np.int64), -2: np.zeros(64, dtype=np.int64)}
        self._iparm = {}
        for mt in (2, -2):
            ip = np.zeros(64, dtype=np.int32)
            ip[0] = 1           # user-supplied iparm
            ip[1] = 2           # METIS nested dissection ordering
            ip[34] = 1          # zero-based indexing
            if mt == -2:
                ip[7] = 2       # up to two steps of iterative refinement
                ip[9] = 13      # pivot perturbation 1e-13 (the floppy sheet: eigenvalues ~1e-8 of the diagonal)
                ip[10] = 1      # symmetric scaling
                ip[12] = 1      # symmetric weighted matching
                ip[20] = 1      # Bunch-Kaufman pivoting
            self._iparm[mt] = ip
        self._analysed = {2: False, -2: False}
        self._threads = 0
        self.perm = np.zeros(1, dtype=np.int32)
        self._pattern = None
        self._upper = None
        self._src = None
        self.n = 0
        self.inertia: tuple[int, int] | None = None
        self.mtype = 2

    def _call(self, mtype: int, phase: int, data: np.ndarray, b: np.ndarray | None = None):
        # every phase on the thread count of the analysis (MKL crashes when it changes between
        # the phases of one analysis), whatever else changed MKL's settings meanwhile: the domain
        # count, and the calling thread's local count (threadpoolctl's BLAS limits set that one)
        n = self._threads or threads()
        _set_mkl_threads(n)
        local = _set_local_threads(n)
        try:
            return self._pardiso_call(mtype, phase, data, b)
        finally:
            _set_local_threads(local)

    def _pardiso_call(self, mtype: int, phase: int, data: np.ndarray, b: np.ndarray | None = None):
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
        self._f(self._pt[mtype].ctypes.data_as(ctypes.POINTER(ctypes.c_int64)),
                ctypes.byref(ctypes.c_int32(1)), ctypes.byref(ctypes.c_int32(1)),
                ctypes.byref(ctypes.c_int32(mtype)), ctypes.byref(ctypes.c_int32(phase)),
                ctypes.byref(ctypes.c_int32(self.n)), data.ctypes.data_as(d64),
                ia.ctypes.data_as(i32), ja.ctypes.data_as(i32), self.perm.ctypes.data_as(i32),
                ctypes.byref(ctypes.c_int32(nrhs)), self._iparm[mtype].ctypes.data_as(i32),
                ctypes.byref(ctypes.c_int32(0)), bb.ctypes.data_as(d64), xx.ctypes.data_as(d64),
                ctypes.byref(err))
        if err.value != 0:
            raise PardisoError(f"PARDISO (mtype {mtype}) phase {phase} failed with error {err.value}")
        return None if b is None else np.ascontiguousarray(xx)

    def _upper_data(self, K: sp.spmatrix) -> np.ndarray:
        """Values of the upper triangle of K (CSR), with the pattern cached."""
        K = K.tocsr()
        same = (self._src is not None and self._src[0].shape == K.indptr.shape
                and self._src[1].shape == K.indices.shape
                and np.array_equal(self._src[0], K.indptr) and np.array_equal(self._src[1], K.indices))
        if not same:
            if not K.has_sorted_indices:
                K = K.sorted_indices()
            rows = np.repeat(np.arange(K.shape[0]), np.diff(K.indptr))
            mask = K.indices >= rows
            U = sp.csr_matrix((np.arange(1, K.nnz + 1, dtype=float)[mask], K.indices[mask],
                               np.concatenate([[0], np.cumsum(np.bincount(rows[mask], minlength=K.shape[0]))])),
                              shape=K.shape)
            self.release()
            self.n = K.shape[0]
            self._pattern = (np.ascontiguousarray(U.indptr, dtype=np.int32),
                             np.ascontiguousarray(U.indices, dtype=np.int32))
            self._upper = np.flatnonzero(mask)
            self._src = (K.indptr.copy(), K.indices.copy())
            self._sorted = K.has_sorted_indices
        return np.ascontiguousarray(K.data[self._upper], dtype=np.float64)

    def factor(self, K: sp.spmatrix, definite_only: bool = False):
        """Solve function for K; with ``definite_only`` None (and ``inertia`` None) when K is
        not positive definite, without the indefinite factorisation."""
        data = self._upper_data(K)
        nt = threads()
        if nt != self._threads:
            # PARDISO keeps the thread count of its analysis: a new count needs a new analysis
            # (changing it between the phases of one analysis crashes MKL)
            for mt in (2, -2):
                if self._analysed[mt]:
                    self._call(mt, -1, np.zeros(1))
                    self._analysed[mt] = False
            _set_mkl_threads(nt)
            self._threads = nt
        for mt in (2, -2):
            if not self._analysed[mt]:
                self._call(mt, 11, data)
                self._analysed[mt] = True
            try:
                self._call(mt, 22, data)
            except PardisoError:
                if mt == 2:
                    if definite_only:
                        self.inertia = None
                        return None
                    continue          # not positive definite: the indefinite factorisation
                raise
            self.mtype = mt
            ip = self._iparm[mt]
            self.inertia = (self.n, 0) if mt == 2 else (int(ip[21]), int(ip[22]))
            break
        keep = data
        mt = self.mtype

        def solve(b: np.ndarray) -> np.ndarray:
            return self._call(mt, 33, keep, b)

        return solve

    def release(self) -> None:
        if self._pattern is not None:
            for mt in (2, -2):
                if self._analysed[mt]:
                    try:
                        self._call(mt, -1, np.zeros(1))
                    except Exception:  # pragma: no cover
                        pass
                    self._analysed[mt] = False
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


def solver_info() -> str:
    """One line on how the FEM factorises: the backend, its thread count and, for PARDISO,
    the MKL kernels it runs (:mod:`parmslab.fem.mkl_dispatch`).

    Examples
    --------
    >>> solver_info().split(",")[0] in ("pardiso", "cholmod", "superlu")
    True
    """
    name = default_backend()
    out = f"{name}, {threads()} thread{'s' if threads() > 1 else ''}"
    if name == "pardiso":
        from . import mkl_dispatch
        if mkl_dispatch.kernels() is None:        # MKL loads its kernels at the first factorisation
            Factoriser(backend="pardiso").factor(sp.diags([2.0, 3.0]).tocsr())
        st = mkl_dispatch.status()
        out += f", MKL kernels {st['kernels']} (dispatch library: {st['reason']})"
    return out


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
        _apply_threads()
        self.count = 0
        self.last_positive_definite: bool | None = None
        self.last_negative: int | None = None

    @property
    def tests_definiteness(self) -> bool:
        """Whether ``last_positive_definite`` is known after a factorisation (PARDISO, CHOLMOD)."""
        return self.backend in ("pardiso", "cholmod")

    def factor(self, K: sp.spmatrix, definite_only: bool = False):
        """Return a solve function for K (CSR/CSC, symmetric).

        With ``definite_only`` (PARDISO, CHOLMOD) a matrix that is not positive definite
        returns None after the failed Cholesky factorisation (``last_positive_definite``
        False), skipping the indefinite factorisation: the test the shifted Newton needs.
        """
        self.count += 1
        self.last_negative = None
        if self._pardiso is not None:
            try:
                solve = self._pardiso.factor(K, definite_only)
                if solve is None:
                    self.last_positive_definite = False
                    return None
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
                if definite_only:
                    return None
            except Exception:  # pragma: no cover
                self.last_positive_definite = None
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            lu = spla.splu(K.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                           options=dict(SymmetricMode=True))
        return lu.solve
