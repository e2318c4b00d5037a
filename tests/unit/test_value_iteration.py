"""The VI driver: the adaptive step needs no tuning across weightings; the paper's step and the cap are honest."""

from __future__ import annotations

import numpy as np
import pytest

from numerics.value_iteration import value_iteration
from sim_bridge.model import cw_j2_matrices
from sim_bridge.oracle import riccati_residual, solve_are

A, B = cw_j2_matrices(0.00108, 7000.0, 51.6)


def riccati_map(Q, R):
    return lambda P: (riccati_residual(A, B, Q, R, P), np.linalg.solve(R, B.T @ P))


@pytest.mark.parametrize("q_over_r", [5e-3, 1.0, 10.0, 1e3])
@pytest.mark.parametrize("R_scale", [0.01, 0.1, 1e2, 1e4])
def test_one_relative_threshold_meets_the_optimum_over_nine_decades_of_weights(q_over_r, R_scale):
    """One step rule, one threshold and one reset bound for Q/R over five decades and R over six: the stop rule
    |G(P)| < threshold·|Q + KᵀRK| is about |P − P*|/|P*| < threshold (measured: 2e-10 to 2.3e-9 at 1e-9, 40 to
    405 evaluations, at most 7 resets), where an absolute threshold would have to follow the size of P*."""
    Q, R = q_over_r * R_scale * np.eye(6), R_scale * np.eye(3)
    res = value_iteration(riccati_map(Q, R), np.eye(6), Q=Q, R=R, threshold=1e-9, max_evaluations=1000)
    assert res.converged, res.stop_reason
    P_star = solve_are(A, B, Q, R)
    assert np.linalg.norm(res.P - P_star, 2) / np.linalg.norm(P_star, 2) < 3e-9
    assert res.resets <= 7


def test_paper_reset_sets_grow_linearly_the_adaptive_ones_geometrically():
    """The paper's B_r = 10(r+1) with its step ε_k = 1/k: |P*| ≈ 110 restarts 10 times, each climbing from P0
    again (14,703 evaluations to 1e-2). The adaptive rule's B_r = 10·10^r holds the same P* after 2 (63)."""
    Q, R = 100 * np.eye(6), np.eye(3)
    paper = value_iteration(riccati_map(Q, R), np.eye(6), Q=Q, R=R, threshold=1e-2, step="paper",
                            max_evaluations=20_000)
    adaptive = value_iteration(riccati_map(Q, R), np.eye(6), Q=Q, R=R, threshold=1e-2)
    assert paper.converged and adaptive.converged
    assert paper.resets == 10 and adaptive.resets == 2
    assert np.linalg.norm(paper.P, 2) <= 10.0 * (paper.resets + 1)
    assert adaptive.evaluations < paper.evaluations / 100


def test_constant_step_suited_to_one_weighting_diverges_on_another():
    """Why an adaptive rule: ε = 1 converges on the printed weights and blows up on Q/R = 10 (NOTES.md)."""
    printed = value_iteration(riccati_map(0.05 * np.eye(6), 10 * np.eye(3)), np.eye(6), Q=0.05 * np.eye(6),
                              R=10 * np.eye(3), threshold=1e-6, step="adaptive", max_evaluations=1000)
    assert printed.converged
    Q, R = 10 * np.eye(6), np.eye(3)
    P = np.eye(6)
    for _ in range(5):
        P = P + 1.0 * riccati_residual(A, B, Q, R, P)
    assert np.abs(P).max() > 1e6


def test_paper_step_converges_where_the_flow_is_fast():
    """ε_k = 1/k does converge when the Riccati flow is fast enough (Q/R = 10, |P*| inside a few B_r)."""
    Q, R = 10 * np.eye(6), np.eye(3)
    res = value_iteration(riccati_map(Q, R), np.eye(6), Q=Q, R=R, threshold=1e-4, step="paper")
    assert res.converged and res.evaluations > 100


def test_callback_sees_every_evaluation_and_history_is_recorded():
    seen = []
    res = value_iteration(riccati_map(np.eye(6), np.eye(3)), np.eye(6), Q=np.eye(6), R=np.eye(3), threshold=1e-6,
                          callback=lambda k, P, r: seen.append((k, r)))
    assert seen[-1][0] == res.evaluations and seen[-1][1] == pytest.approx(res.residual)
    assert len(res.residual_history) == res.iterations + 1


def test_the_callback_hears_each_evaluation_once_across_resets():
    """A reset returns to P0 without evaluating the map: the trace gets no second point for the same evaluation."""
    Q, R = 100 * np.eye(6), np.eye(3)
    seen = []
    res = value_iteration(riccati_map(Q, R), np.eye(6), Q=Q, R=R, threshold=1e-6,
                          callback=lambda k, P, r: seen.append(k))
    assert res.resets == 2
    assert seen == list(range(1, res.evaluations + 1))


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="unknown step rule"):
        value_iteration(riccati_map(np.eye(6), np.eye(3)), np.eye(6), Q=np.eye(6), R=np.eye(3), threshold=1e-6,
                        step="fast")


@pytest.mark.parametrize("R_scale", [1e-2, 1e4, 1e10])
def test_the_linearly_implicit_step_reaches_the_same_optimum(R_scale):
    """The same flow integrated A-stably (the learner's fallback when explicit Euler stops at its cap): from P0 = I,
    with no stabilising gain, to the ARE's P* (measured 15, 21 and 44 steps, within 2.2e-11 to 1.5e-10 of P*
    at 1e-9)."""
    from numerics.value_iteration import implicit_value_iteration

    Q, R = np.eye(6), R_scale * np.eye(3)
    res = implicit_value_iteration(riccati_map(Q, R), lambda P: (A.T @ P + P @ A, np.linalg.solve(R, B.T @ P)),
                                   np.eye(6), Q=Q, R=R, threshold=1e-9)
    assert res.converged, res.stop_reason
    P_star = solve_are(A, B, Q, R)
    assert np.linalg.norm(res.P - P_star, 2) / np.linalg.norm(P_star, 2) < 3e-9
    assert res.evaluations < 100 and "linearly-implicit" in res.stop_reason
