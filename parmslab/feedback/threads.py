"""BLAS on one thread for the small dense algebra of the loop (it slows down badly when
spread over busy cores)."""

from __future__ import annotations

def _one_blas_thread(func):
    """Run ``func`` with BLAS on one thread (see :func:`_single_thread`)."""
    import functools

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        with _single_thread():
            return func(*args, **kwargs)
    return wrapper


def _single_thread():
    """BLAS on one thread (small dense algebra slows down badly when spread over busy cores)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover
        import contextlib
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")
