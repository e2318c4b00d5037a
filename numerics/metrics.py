"""How far a learned matrix is from a reference: the measures every accuracy figure of adpdock is stated in."""

from __future__ import annotations

import numpy as np

from numerics.kron import Array


def max_abs(a: Array, b: Array) -> float:
    """max |a − b| over the entries."""
    return float(np.max(np.abs(a - b)))


def relative_error(a: Array, b: Array) -> float:
    """max |a − b| / max |b|: the accuracy measure the targets are stated in."""
    return max_abs(a, b) / float(np.max(np.abs(b)))
