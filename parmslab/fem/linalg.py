"""Sparse factorisation with symbolic-analysis reuse.

CHOLMOD (scikit-sparse) when installed: the symbolic analysis (fill-reducing
ordering, supernodes) is done once per mesh and reused for every Newton step;
an indefinite Hessian (past a limit point) falls back to SuperLU. Without
scikit-sparse, SuperLU with a symmetric minimum-degree ordering is used.
"""

from __future__ import annotations

import warnings

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

try:  # optional
    from sksparse.cholmod import CholmodNotPositiveDefiniteError, analyze  # type: ignore
    HAVE_CHOLMOD = True
except Exception:  # pragma: no cover - depends on the environment
    HAVE_CHOLMOD = False


class Factoriser:
    """Factorise a sequence of symmetric matrices with one sparsity pattern.

    Examples
    --------
    >>> K = sp.diags([4.0, 5.0, 6.0]).tocsr()
    >>> f = Factoriser()
    >>> [round(float(v), 3) for v in f.factor(K)(np.ones(3))]
    [0.25, 0.2, 0.167]
    """

    def __init__(self, use_cholmod: bool | None = None) -> None:
        self.use_cholmod = HAVE_CHOLMOD if use_cholmod is None else (use_cholmod and HAVE_CHOLMOD)
        self._symbolic = None
        self.count = 0
        self.last_positive_definite: bool | None = None

    def factor(self, K: sp.spmatrix):
        """Return a solve function for K (CSR/CSC, symmetric)."""
        self.count += 1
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
