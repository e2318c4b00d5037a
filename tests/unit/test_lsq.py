"""numerics.lsq: what a matrix's columns leave of others, against the projection with its Q formed."""

from __future__ import annotations

import numpy as np
import pytest

from numerics.lsq import projection_residual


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
