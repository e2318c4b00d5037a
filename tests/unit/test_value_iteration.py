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
@pytest.mark.parametrize("R_scale", [0.01, 0.1])
def test_adaptive_step_meets_1e6_within_1000_evaluations_without_tuning(q_over_r, R_scale):
    """One step rule for Q/R over five decades: a fixed step that suits one weighting diverges on another.

    The stop rule bounds the Riccati residual, so P is as close to P* as the linearised flow allows:
    |P − P*| ≲ threshold / (2σ), σ the slowest closed-loop decay rate.
    """
    Q, R = q_over_r * R_scale * np.eye(6), R_scale * np.eye(3)
    res = value_iteration(riccati_map(Q, R), np.eye(6), threshold=1e-6, step="adaptive", max_evaluations=1000)
    assert res.converged, res.stop_reason
    assert res.residual < 1e-6
    P_star = solve_are(A, B, Q, R)
    sigma = -np.max(np.linalg.eigvals(A - B @ np.linalg.solve(R, B.T @ P_star)).real)
    assert np.abs(res.P - P_star).max() < 3 * 1e-6 / (2 * sigma)


def test_linear_reset_sets_cost_evaluations_when_p_star_is_far_outside_b0():
    """The paper's B_r = 10(r+1) grows linearly: with |P*| ≈ 1e3 it restarts ~100 times, each restart climbing
    from P0 again. A bound set near |P*| (the paper's remark) removes that cost."""
    Q, R = 1e3 * np.eye(6), np.eye(3)
    paper_sets = value_iteration(riccati_map(Q, R), np.eye(6), threshold=1e-6, max_evaluations=10_000)
    known_bound = value_iteration(riccati_map(Q, R), np.eye(6), threshold=1e-6, reset_bound=2e3)
    assert paper_sets.converged and known_bound.converged
    assert paper_sets.resets > 50 and known_bound.resets == 0
    assert known_bound.evaluations < paper_sets.evaluations / 5


def test_constant_step_suited_to_one_weighting_diverges_on_another():
    """Why an adaptive rule: ε = 1 converges on the printed weights and blows up on Q/R = 10 (NOTES.md)."""
    printed = value_iteration(riccati_map(0.05 * np.eye(6), 10 * np.eye(3)), np.eye(6), threshold=1e-6,
                              step="adaptive", max_evaluations=1000)
    assert printed.converged
    Q, R = 10 * np.eye(6), np.eye(3)
    P = np.eye(6)
    for _ in range(5):
        P = P + 1.0 * riccati_residual(A, B, Q, R, P)
    assert np.abs(P).max() > 1e6


def test_reset_sets_restart_from_p0_and_still_converge():
    """|P*| ≈ 138 lies far outside B_0 = {|P| ≤ 10}: VI resets until B_r holds it, as in the paper."""
    Q, R = 100 * np.eye(6), 10 * np.eye(3)
    res = value_iteration(riccati_map(Q, R), np.eye(6), threshold=1e-6, step="adaptive", reset_bound=10.0)
    assert res.converged and res.resets >= 13
    assert np.linalg.norm(res.P, 2) <= 10.0 * (res.resets + 1)


def test_paper_step_converges_where_the_flow_is_fast():
    """ε_k = 1/k does converge when the Riccati flow is fast enough (Q/R = 10, |P*| inside a few B_r)."""
    res = value_iteration(riccati_map(10 * np.eye(6), np.eye(3)), np.eye(6), threshold=1e-3, step="paper")
    assert res.converged and res.evaluations > 100


def test_callback_sees_every_evaluation_and_history_is_recorded():
    seen = []
    res = value_iteration(riccati_map(np.eye(6), np.eye(3)), np.eye(6), threshold=1e-6,
                          callback=lambda k, P, r: seen.append((k, r)))
    assert seen[-1][0] == res.evaluations and seen[-1][1] == pytest.approx(res.residual)
    assert len(res.residual_history) == res.iterations + 1


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="unknown step rule"):
        value_iteration(riccati_map(np.eye(6), np.eye(3)), np.eye(6), threshold=1e-6, step="fast")
