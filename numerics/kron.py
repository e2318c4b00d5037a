"""The paper's vectorisation operators (Notations section).

vec(A)   stacks the columns of A (column-major).
vecs(P)  = [p11, 2p12, ..., 2p1m, p22, 2p23, ..., pmm] for symmetric P, so vecs(P)·vecv(x) = xᵀPx.
vecv(x)  = [x1², x1x2, ..., x1xn, x2², ..., xn²].
"""

from __future__ import annotations

from functools import lru_cache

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


@lru_cache(maxsize=32)
def _sym_layout(n: int) -> tuple[Array, Array, Array, Array]:
    """Row and column indices of the upper triangle, the vecs weights, and the flat index of each
    full-matrix entry in vecs order (value iteration calls vecs/unvecs thousands of times)."""
    rows, cols = np.triu_indices(n)
    weights = np.where(rows == cols, 1.0, 2.0)
    position = np.empty((n, n), dtype=np.intp)
    position[rows, cols] = np.arange(rows.size)
    position[cols, rows] = np.arange(rows.size)
    return rows, cols, weights, position.reshape(-1)


def vecs(P: Array) -> Array:
    """vecs of a symmetric n×n matrix: its upper triangle row by row, off-diagonal entries doubled."""
    P = np.asarray(P, dtype=float)
    rows, cols, weights, _ = _sym_layout(P.shape[0])
    return P[rows, cols] * weights


def unvecs(p: Array, n: int) -> Array:
    """Inverse of :func:`vecs`: the symmetric n×n matrix P with vecs(P) = ``p``."""
    p = np.asarray(p, dtype=float)
    if p.shape != (sym_size(n),):
        raise ValueError(f"unvecs needs a vector of length {sym_size(n)} for n = {n}, got shape {p.shape}")
    _, _, weights, position = _sym_layout(n)
    return (p / weights)[position].reshape(n, n)


def vecv(x: Array) -> Array:
    """vecv of a vector x (length n): the products x_i x_j for i ≤ j, row by row."""
    x = np.asarray(x, dtype=float)
    rows, cols, _, _ = _sym_layout(x.shape[0])
    return x[rows] * x[cols]


def upper_rows(M: Array) -> Array:
    """vecv-ordered entries of stacked n×n matrices M (…, n, n): ∫vecv(a) from ∫a aᵀ."""
    rows, cols, _, _ = _sym_layout(M.shape[-1])
    return M[..., rows, cols]


@lru_cache(maxsize=32)
def vecs_to_vec(n: int) -> Array:
    """The n²×n(n+1)/2 matrix taking vecs(P) to vec(P) for symmetric P."""
    _, _, weights, position = _sym_layout(n)
    M = np.zeros((n * n, sym_size(n)))
    M[np.arange(n * n), position] = 1.0 / weights[position]
    return M


@lru_cache(maxsize=32)
def vec_to_vecs(n: int) -> Array:
    """The n(n+1)/2×n² matrix taking vec(P) to vecs(P) for symmetric P."""
    rows, cols, weights, _ = _sym_layout(n)
    M = np.zeros((sym_size(n), n * n))
    M[np.arange(rows.size), cols * n + rows] = weights
    return M
