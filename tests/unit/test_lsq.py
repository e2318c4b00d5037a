"""numerics.lsq: what a matrix's columns leave of others, against the projection with its Q formed."""

from __future__ import annotations

import numpy as np
import pytest

from numerics.lsq import InconsistentConstraintsError, equality_constrained_least_squares, projection_residual


@pytest.mark.parametrize("rows, cols", [(200, 30), (30, 30), (20, 45)])
def test_the_residual_is_b_minus_its_projection_on_a_s_columns(rows, cols):
    rng = np.random.default_rng(rows + cols)
    A = rng.standard_normal((rows, cols)) * np.logspace(0, 5, cols)  # columns of very different sizes
    B = rng.standard_normal((rows, 7))
    Q = np.linalg.qr(A)[0]  # the orthonormal basis of A's columns, formed
    expected = B - Q @ (Q.T @ B)
    r = projection_residual(A, B)
    assert np.abs(r - expected).max() < 1e-12 * np.abs(B).max()
    assert np.abs(A.T @ r).max() < 1e-10 * np.abs(A).max() * np.abs(B).max()  # orthogonal to every column
    if rows <= cols:  # a wide A spans everything: nothing is left
        assert np.abs(r).max() < 1e-12


def test_problems_sharing_their_matrices_solve_together_as_each_alone():
    """Several right-hand sides b (Problem 1 for each column of the disturbance's factor): one solve, the columns
    each the single problem's solution up to round-off; an inconsistent column is said."""
    rng = np.random.default_rng(3)
    G, g, M = rng.standard_normal((12, 8)), rng.standard_normal(12), rng.standard_normal((5, 8))
    b = rng.standard_normal((5, 4))
    together = equality_constrained_least_squares(G, g, M, b)
    alone = np.column_stack([equality_constrained_least_squares(G, g, M, b[:, k]) for k in range(4)])
    assert np.abs(together - alone).max() < 1e-12 * np.abs(alone).max()
    tall = np.vstack([M, M[:1]])  # 6 constraints of rank 5: its first and last rows must agree
    off = np.eye(6)[:, 5]  # they do not
    with pytest.raises(InconsistentConstraintsError):
        equality_constrained_least_squares(G, g, tall, np.column_stack([tall @ alone[:, 0], off]))
    equality_constrained_least_squares(G, g, tall, (tall @ alone)[:, :2])  # consistent columns pass
