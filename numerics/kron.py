"""The paper's vectorisation operators (Notations section).

vec(A)   stacks the columns of A (column-major).
vecs(P)  = [p11, 2p12, ..., 2p1m, p22, 2p23, ..., pmm] for symmetric P, so vecs(P)·vecv(x) = xᵀPx.
vecv(x)  = [x1², x1x2, ..., x1xn, x2², ..., xn²].
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def vec(A: Array) -> Array:
    """Columns of ``A`` (n×m) stacked into one vector of length n·m."""
    return np.asarray(A, dtype=float).reshape(-1, order="F")


def unvec(a: Array, rows: int, cols: int) -> Array:
    """Inverse of :func:`vec`: the rows×cols matrix whose stacked columns are ``a``."""
    return np.asarray(a, dtype=float).reshape(rows, cols, order="F")


def sym_size(n: int) -> int:
    """Length n(n+1)/2 of vecs and vecv for dimension n."""
    return n * (n + 1) // 2


def vecs(P: Array) -> Array:
    """vecs of a symmetric n×n matrix: its upper triangle row by row, off-diagonal entries doubled."""
    P = np.asarray(P, dtype=float)
    n = P.shape[0]
    iu = np.triu_indices(n)
    weights = np.where(iu[0] == iu[1], 1.0, 2.0)
    return P[iu] * weights


def unvecs(p: Array, n: int) -> Array:
    """Inverse of :func:`vecs`: the symmetric n×n matrix P with vecs(P) = ``p``."""
    p = np.asarray(p, dtype=float)
    if p.shape != (sym_size(n),):
        raise ValueError(f"unvecs needs a vector of length {sym_size(n)} for n = {n}, got shape {p.shape}")
    iu = np.triu_indices(n)
    upper = np.zeros((n, n))
    upper[iu] = np.where(iu[0] == iu[1], p, p / 2.0)
    return upper + np.triu(upper, 1).T


def vecv(x: Array) -> Array:
    """vecv of a vector x (length n): the products x_i x_j for i ≤ j, row by row."""
    x = np.asarray(x, dtype=float)
    iu = np.triu_indices(x.shape[0])
    return x[iu[0]] * x[iu[1]]


def upper_rows(M: Array) -> Array:
    """vecv-ordered entries of stacked n×n matrices M (…, n, n): ∫vecv(a) from ∫a aᵀ."""
    n = M.shape[-1]
    iu = np.triu_indices(n)
    return M[..., iu[0], iu[1]]
