"""Exact discretisation of ẋ = A x + B u under a zero-order-hold input."""

from __future__ import annotations

import numpy as np
import scipy.linalg

from numerics.kron import Array


def zoh(A: Array, B: Array, dt: float) -> tuple[Array, Array]:
    """Φ = e^{A dt} and Γ = ∫₀^dt e^{Aτ} dτ B, as blocks of expm(dt·[[A, B], [0, 0]]) (Van Loan).

    Args: A (n×n), B (n×m), dt > 0 seconds. Returns (Φ n×n, Γ n×m); exact to rounding.
    """
    n, m = B.shape
    big = np.zeros((n + m, n + m))
    big[:n, :n] = A
    big[:n, n:] = B
    ex = scipy.linalg.expm(dt * big)
    return ex[:n, :n], ex[:n, n:]
