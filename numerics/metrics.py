"""How far a learned matrix is from a reference: the measures every accuracy figure of adpdock is stated in; and
whether a filter's innovations say its model fits (the χ² test the estimator and the learner share)."""

from __future__ import annotations

import numpy as np

from numerics.kron import Array


def max_abs(a: Array, b: Array) -> float:
    """max |a − b| over the entries."""
    return float(np.max(np.abs(a - b)))


def relative_error(a: Array, b: Array) -> float:
    """max |a − b| / max |b|: the accuracy measure the targets are stated in."""
    return max_abs(a, b) / float(np.max(np.abs(b)))


# A window's innovations pass their χ² test when their mean normalized innovation squared per degree of freedom lies
# within this many standard deviations (√(2/(3N)) for N position measurements) of 1: a false alarm once in ~3e6.
NIS_SIGMAS = 5.0


def nis_bound(fused: int, sigmas: float = NIS_SIGMAS) -> float:
    """The largest mean NIS per degree of freedom that N = ``fused`` position measurements pass the test with."""
    return 1.0 + sigmas * (2.0 / (3.0 * fused)) ** 0.5


def nis_fits(nis: float, fused: int, sigmas: float = NIS_SIGMAS) -> bool:
    """The innovations say nothing against the filter's model (or there were none to say it)."""
    return fused < 1 or nis <= nis_bound(fused, sigmas)
