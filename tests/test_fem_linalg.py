"""The sparse factorisation backends agree, and PARDISO reports the inertia."""

import numpy as np
import pytest
import scipy.sparse as sp

from parmslab.fem import linalg
from parmslab.fem.linalg import Factoriser


def _laplacian(n: int, shift: float) -> sp.csr_matrix:
    T = sp.diags([-np.ones(n - 1), 2 * np.ones(n), -np.ones(n - 1)], [-1, 0, 1])
    K = sp.kronsum(T, T).tocsr()
    return (K + shift * sp.identity(K.shape[0])).tocsr()


BACKENDS = ["superlu"] + (["cholmod"] if linalg.HAVE_CHOLMOD else []) + (["pardiso"] if linalg.HAVE_PARDISO else [])


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("shift", [0.5, -0.3])
def test_backends_solve_spd_and_indefinite(backend, shift):
    K = _laplacian(12, shift)
    b = np.random.default_rng(0).standard_normal(K.shape[0])
    f = Factoriser(backend=backend)
    for scale in (1.0, 2.0):                     # same pattern, new values: analysis reused
        x = f.factor(scale * K)(b)
        assert np.linalg.norm(scale * K @ x - b) < 1e-9 * np.linalg.norm(b)
    assert f.backend == backend
    if backend != "superlu":
        assert f.last_positive_definite is (shift > 0)


@pytest.mark.skipif(not linalg.HAVE_PARDISO, reason="pypardiso not installed")
def test_pardiso_inertia_counts_negative_eigenvalues():
    K = _laplacian(10, -0.3)
    neg = int(np.sum(np.linalg.eigvalsh(K.toarray()) < 0))
    f = Factoriser(backend="pardiso")
    f.factor(K)
    assert neg > 0 and f.last_negative == neg


def test_unknown_backend_is_a_clear_error():
    with pytest.raises(ValueError, match="backend must be"):
        Factoriser(backend="umfpack")


@pytest.mark.parametrize("backend", ["pardiso", "cholmod"])
def test_definite_only_skips_the_indefinite_factorisation(backend):
    if backend == "pardiso" and not linalg.HAVE_PARDISO or backend == "cholmod" and not linalg.HAVE_CHOLMOD:
        pytest.skip(f"{backend} not installed")
    K = sp.diags([2.0, -1.0, 3.0]).tocsr() + sp.diags([0.1, 0.1], 1) + sp.diags([0.1, 0.1], -1)
    f = linalg.Factoriser(backend=backend)
    assert f.tests_definiteness
    assert f.factor(K.tocsr(), definite_only=True) is None and f.last_positive_definite is False
    solve = f.factor((K + 2 * sp.identity(3)).tocsr(), definite_only=True)
    assert f.last_positive_definite is True
    b = np.array([1.0, 2.0, 3.0])
    assert np.allclose((K + 2 * sp.identity(3)) @ solve(b), b)
    assert not linalg.Factoriser(backend="superlu").tests_definiteness


def test_thread_setting(monkeypatch):
    old = linalg.threads()
    try:
        assert linalg.set_threads(1) == 1 and linalg.threads() == 1
        if linalg.HAVE_PARDISO:     # a new thread count re-analyses (MKL keeps the analysis' count)
            K = _laplacian(30, 0.2)
            b = np.ones(K.shape[0])
            f = Factoriser(backend="pardiso")
            x1 = f.factor(K)(b)
            linalg.set_threads(2)
            x2 = f.factor(K)(b)
            assert f._pardiso._threads == 2
            assert np.allclose(x1, x2, rtol=1e-12, atol=0)
            linalg.set_threads(1)
        with pytest.raises(ValueError, match="threads must be an integer >= 1"):
            linalg.set_threads(0)
        linalg.set_threads(None)
        monkeypatch.setenv("PARMSLAB_SOLVER_THREADS", "3")
        assert linalg.threads() == 3
        monkeypatch.setenv("PARMSLAB_SOLVER_THREADS", "two")
        with pytest.raises(ValueError, match="PARMSLAB_SOLVER_THREADS must be an integer >= 1"):
            linalg.threads()
        monkeypatch.delenv("PARMSLAB_SOLVER_THREADS")
        assert linalg.threads() >= 1
    finally:
        linalg.set_threads(None)
    assert linalg.threads() == old


@pytest.mark.skipif(not linalg.HAVE_PARDISO, reason="pypardiso not installed")
def test_pardiso_survives_a_blas_thread_limit():
    """threadpoolctl's BLAS limit (used around the kit's small dense algebra) changes MKL's
    thread-local count; PARDISO must keep the count of its analysis (MKL crashed otherwise)."""
    threadpoolctl = pytest.importorskip("threadpoolctl")
    K = _laplacian(60, 0.2)
    b = np.ones(K.shape[0])
    try:
        linalg.set_threads(2)
        f = Factoriser(backend="pardiso")
        x1 = f.factor(K)(b)
        with threadpoolctl.threadpool_limits(limits=1, user_api="blas"):
            x2 = f.factor(1.5 * K)(b)
        assert np.allclose(1.5 * x2, x1, rtol=1e-10)
    finally:
        linalg.set_threads(None)
