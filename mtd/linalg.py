"""Cholesky factor and solve straight from LAPACK, for the small covariances of every step.

``scipy.linalg.cho_factor`` / ``cho_solve`` call the same LAPACK routines (``potrf``, ``potrs``) but
wrap each call in argument checks (finiteness scans, dtype and shape handling) that cost more than
the factorization itself at the sizes here (n = 15, stacked ledger rows ~70): 20 -> 13 us and
27 -> 13 us at 72 x 72. The inputs are covariances the library builds itself, so those checks buy
nothing; positive definiteness is still checked (LAPACK's ``info``).
"""

from __future__ import annotations

from typing import cast

import numpy as np
from scipy.linalg import lapack

__all__ = ["cho", "cho_solve", "solve_lower"]


def cho(A: np.ndarray) -> np.ndarray:
    """Lower Cholesky factor of the symmetric positive definite ``A`` (only its lower triangle is
    read; the strict upper triangle of the result is not zeroed and must not be used).

    Raises
    ------
    numpy.linalg.LinAlgError
        If ``A`` is not positive definite.
    """
    c, info = lapack.dpotrf(A, lower=1, clean=0)
    if info != 0:
        raise np.linalg.LinAlgError(
            f"matrix is not positive definite (LAPACK potrf info {info})" if info > 0 else f"potrf argument {-info}")
    return cast("np.ndarray", c)


def cho_solve(c: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A^-1 B`` from ``c = cho(A)``."""
    x, info = lapack.dpotrs(c, B, lower=1)
    if info != 0:
        raise ValueError(f"potrs argument {-info}")
    return cast("np.ndarray", x)


def solve_lower(L: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``L^-1 B`` for the lower triangle of ``L`` (e.g. ``cho(A)``; its strict upper triangle is not
    read), LAPACK ``trtrs`` as ``scipy.linalg.solve_triangular(L, B, lower=True)`` without its checks."""
    x, info = lapack.dtrtrs(L, B, lower=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"singular triangular factor (LAPACK trtrs info {info})" if info > 0
                                    else f"trtrs argument {-info}")
    return cast("np.ndarray", x)
