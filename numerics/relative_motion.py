"""The state matrix of relative motion about a circular orbit: Clohessy–Wiltshire, with Schweighart–Sedwick's J2.

One place for it: the plant (sim_bridge.model) and the navigation filter's nominal model (services.estimator)
both build it, and services may not import the plant.
"""

from __future__ import annotations

import math

import numpy as np

from numerics.kron import Array


def cw_state_matrix(mean_motion: float, j2_s: float = 0.0) -> Array:
    """A for x = [x, y, z, ẋ, ẏ, ż] in the Hill frame: ẍ = (5c² − 2)n²x + 2ncẏ, ÿ = −2nẋ, z̈ = −n²z with
    c = √(1 + s), s Schweighart–Sedwick's J2 parameter of the orbit (plain CW at s = 0: 3n², 2n).

    The out-of-plane row follows the paper's equation z̈ + n̄² z = … (its eq. CW3 J2), i.e. A[5, 2] = −n̄²;
    the printed matrix A shows +n̄², which contradicts that equation and would make the cross-track motion
    exponentially unstable."""
    n, c = mean_motion, math.sqrt(1.0 + j2_s)
    A = np.zeros((6, 6))
    A[0:3, 3:6] = np.eye(3)
    A[3, 0] = (5.0 * c**2 - 2.0) * n**2
    A[3, 4] = 2.0 * n * c
    A[4, 3] = -2.0 * n
    A[5, 2] = -(n**2)
    return A
