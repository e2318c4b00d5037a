"""The oracle checked by its residuals (ARE, regulator equations), and against the paper's printed L*."""

from __future__ import annotations

import numpy as np
import pytest

from deploy.scenario import load_scenario
from sim_bridge.model import OutputRegulationModel, cw_j2_matrices, position_output_matrix
from sim_bridge.oracle import (
    OracleError,
    model_based_vi,
    optimum,
    regulator_equations,
    riccati_residual,
    solve_are,
)


@pytest.mark.parametrize("name", ["paper", "paper-gains"])
def test_optimum_satisfies_its_equations(name):
    s = load_scenario(name)
    model = s.model()
    best = optimum(model, s.Q, s.R, s.Qbar, s.Rbar)
    A, B, C, D, E, F = model.A, model.B, model.C, model.D, model.E, model.F
    scale = np.abs(best.P).max()
    assert np.abs(riccati_residual(A, B, s.Q, s.R, best.P)).max() < 1e-10 * scale
    np.testing.assert_allclose(best.P, best.P.T, atol=1e-12 * scale)
    assert np.linalg.eigvalsh(best.P)[0] > 0
    assert np.max(np.linalg.eigvals(A - B @ best.K).real) < 0
    np.testing.assert_allclose(best.K, np.linalg.solve(s.R, B.T @ best.P), rtol=1e-12)
    np.testing.assert_allclose(best.X @ E, A @ best.X + B @ best.U + D, atol=1e-12)
    np.testing.assert_allclose(C @ best.X + F, 0, atol=1e-12)
    np.testing.assert_allclose(best.L, best.U + best.K @ best.X, atol=1e-12)


def test_paper_gains_scenario_reproduces_the_printed_l_star():
    """The paper prints L* to four decimals; its source's commented-out E (1–4 rad/s) with Q/R = 10 gives them."""
    s = load_scenario("paper-gains")
    L = optimum(s.model(), s.Q, s.R, s.Qbar, s.Rbar).L
    printed = np.zeros((3, 8))
    printed[0, :2] = [-2.1644, -4.0387]
    printed[1, :2] = [4.0387, -2.1644]
    printed[2, 2:4] = [0.8377, -8.0807]
    np.testing.assert_allclose(L, printed, atol=0.5e-4)


def test_printed_weights_do_not_give_the_printed_l_star():
    """The negative case: with the printed E (0.1–0.4 rad/s) and Q = 0.05, R = 10 the same check fails."""
    s = load_scenario("paper")
    L = optimum(s.model(), s.Q, s.R, s.Qbar, s.Rbar).L
    assert abs(L[2, 3] - (-8.0807)) > 1.0


def test_problem_1_takes_the_least_trace_solution_when_it_is_not_unique():
    """With a redundant thruster the regulator equations leave U free; Problem 1 must pick the least cost."""
    A, B = cw_j2_matrices(0.00108, 7000.0, 51.6)
    B2 = np.hstack([B, B[:, :1]])  # a second x thruster
    E = np.array([[0.0, 0.3], [-0.3, 0.0]])
    F = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
    model = OutputRegulationModel(A, B2, position_output_matrix(), np.zeros((6, 2)), E, F)
    Qbar, Rbar = np.eye(6), np.diag([1.0, 1.0, 1.0, 4.0])
    X, U = regulator_equations(model, Qbar, Rbar)
    np.testing.assert_allclose(X @ E, A @ X + B2 @ U, atol=1e-12)

    def cost(X_, U_):
        return np.trace(X_.T @ Qbar @ X_ + U_.T @ Rbar @ U_)

    # Moving thrust between the two x thrusters keeps the equations and must not lower the cost.
    for shift in (-0.1, 0.05, 0.2):
        U2 = U.copy()
        U2[0] += shift
        U2[3] -= shift
        np.testing.assert_allclose(B2 @ U2, B2 @ U, atol=1e-12)
        assert cost(X, U2) > cost(X, U)
    # The least cost splits by the weights: u_x1 = 4 u_x2.
    np.testing.assert_allclose(U[0], 4 * U[3], atol=1e-12)


def test_unsolvable_regulator_equations_say_why():
    """Velocity output tracking a constant: a transmission zero at 0 = an exosystem frequency."""
    A, B = cw_j2_matrices(0.00108, 7000.0, 51.6)
    C = np.hstack([np.zeros((3, 3)), np.eye(3)])
    model = OutputRegulationModel(A, B, C, np.zeros((6, 2)), np.zeros((2, 2)), np.eye(3, 2))
    with pytest.raises(OracleError, match="transmission zero"):
        regulator_equations(model, np.eye(6), np.eye(3))


def test_unstabilisable_pair_is_refused():
    A, B = cw_j2_matrices(0.00108, 7000.0, 51.6)
    with pytest.raises(OracleError, match="stabilis"):
        solve_are(A, B[:, :1], np.eye(6), np.eye(1))


@pytest.mark.parametrize("name", ["paper", "paper-gains"])
def test_algorithm_1_adaptive_reaches_the_are_solution(name):
    s = load_scenario(name)
    best = optimum(s.model(), s.Q, s.R, s.Qbar, s.Rbar)
    vi = model_based_vi(s.model(), s.Q, s.R, s.P0, threshold=1e-6, step="adaptive")
    assert vi.converged and vi.evaluations <= 1000
    assert np.abs(vi.K - best.K).max() / np.abs(best.K).max() < 1e-5


def test_algorithm_1_paper_step_reports_where_it_stopped():
    s = load_scenario("paper")
    vi = model_based_vi(s.model(), s.Q, s.R, s.P0, threshold=1e-6, step="paper", max_evaluations=3000)
    assert not vi.converged and vi.evaluations == 3000
    assert "cap of 3000 evaluations" in vi.stop_reason and "ln k" in vi.stop_reason
    assert vi.residual > 1e-6
