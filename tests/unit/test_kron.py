"""Property tests for the paper's vectorisation operators and the Kronecker identities the data equation uses."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from numerics.kron import sym_size, unvec, unvecs, upper_rows, vec, vecs, vecv

finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)


@st.composite
def sym_and_vector(draw):
    n = draw(st.integers(1, 8))
    A = draw(arrays(float, (n, n), elements=finite))
    x = draw(arrays(float, (n,), elements=finite))
    return A + A.T, x


@given(sym_and_vector())
def test_vecs_dot_vecv_is_the_quadratic_form(px):
    P, x = px
    assert np.isclose(vecs(P) @ vecv(x), x @ P @ x, rtol=1e-9, atol=1e-6)


@given(sym_and_vector())
def test_unvecs_inverts_vecs(px):
    P, _ = px
    assert vecs(P).shape == (sym_size(P.shape[0]),)
    np.testing.assert_allclose(unvecs(vecs(P), P.shape[0]), P, rtol=1e-12, atol=1e-9)


@given(st.integers(1, 6), st.integers(1, 6), st.data())
def test_vec_is_column_major_and_invertible(rows, cols, data):
    A = data.draw(arrays(float, (rows, cols), elements=finite))
    np.testing.assert_array_equal(vec(A)[:rows], A[:, 0])
    np.testing.assert_array_equal(unvec(vec(A), rows, cols), A)


@given(st.integers(1, 6), st.integers(1, 4), st.data())
def test_input_term_of_the_data_equation(n, m, data):
    """uᵀ R K x = (x⊗u)ᵀ (I_n⊗R) vec(K): the 2Γ_{x̄,u}(I_n⊗R) block of Θ."""
    x = data.draw(arrays(float, (n,), elements=finite))
    u = data.draw(arrays(float, (m,), elements=finite))
    K = data.draw(arrays(float, (m, n), elements=finite))
    Rh = data.draw(arrays(float, (m, m), elements=finite))
    R = Rh @ Rh.T + np.eye(m)
    lhs = u @ R @ K @ x
    rhs = np.kron(x, u) @ np.kron(np.eye(n), R) @ vec(K)
    assert np.isclose(lhs, rhs, rtol=1e-8, atol=1e-3)


@given(st.integers(1, 6), st.integers(1, 6), st.data())
def test_kron_rows_are_row_major_outer_products(n, q, data):
    """a⊗b = row-major flattening of a bᵀ: how Γ rows are read off ∫ a bᵀ; and vᵀWx = (x⊗v)ᵀvec(W)."""
    a = data.draw(arrays(float, (n,), elements=finite))
    b = data.draw(arrays(float, (q,), elements=finite))
    np.testing.assert_array_equal(np.kron(a, b), np.outer(a, b).reshape(-1))
    W = data.draw(arrays(float, (q, n), elements=finite))
    assert np.isclose(b @ W @ a, np.kron(a, b) @ vec(W), rtol=1e-8, atol=1e-3)


@given(sym_and_vector())
def test_upper_rows_of_outer_product_is_vecv(px):
    _, x = px
    np.testing.assert_array_equal(upper_rows(np.outer(x, x)), vecv(x))
