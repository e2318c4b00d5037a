"""The CW + J2 model and its exact discretisation, checked against independent computations."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from sim_bridge.model import (
    ModelError,
    OutputRegulationModel,
    cw_j2_matrices,
    exosystem_matrix,
    j2_s,
    paper_disturbance_matrix,
    paper_tracking_matrix,
    position_output_matrix,
    zoh_discretise,
)
from sim_bridge.plant.core import Plant

N_BAR, R_REF = 0.00108, 7000.0


def test_cw_j2_matrix_follows_the_papers_equations():
    A, B = cw_j2_matrices(N_BAR, R_REF, 51.6)
    c = np.sqrt(1 + j2_s(R_REF, np.deg2rad(51.6), 1.08262668e-3, 6378.137))
    assert A[3, 0] == pytest.approx((5 * c**2 - 2) * N_BAR**2)
    assert A[3, 4] == pytest.approx(2 * N_BAR * c)
    assert A[4, 3] == pytest.approx(-2 * N_BAR)
    assert A[5, 2] == pytest.approx(-(N_BAR**2))  # z̈ + n̄² z = …
    np.testing.assert_array_equal(A[:3], np.hstack([np.zeros((3, 3)), np.eye(3)]))
    np.testing.assert_array_equal(B, np.vstack([np.zeros((3, 3)), np.eye(3)]))


def test_without_j2_it_is_clohessy_wiltshire():
    A, _ = cw_j2_matrices(N_BAR, R_REF, 0.0, j2=0.0)
    assert A[3, 0] == pytest.approx(3 * N_BAR**2) and A[3, 4] == pytest.approx(2 * N_BAR)


def test_free_motion_is_marginal_so_zero_gain_does_not_stabilise():
    """Eigenvalues 0, 0 and three pairs near ±jn̄: A is not Hurwitz, policy iteration cannot start at K = 0."""
    A, _ = cw_j2_matrices(N_BAR, R_REF, 51.6)
    eig = np.linalg.eigvals(A)
    assert np.max(eig.real) >= -1e-12
    assert np.sort(np.abs(eig))[:2] == pytest.approx([0, 0], abs=1e-9)
    assert np.sort(np.abs(eig))[2:] == pytest.approx([N_BAR] * 4, rel=2e-3)


def test_paper_d_entries_are_minus_three_n2_j2_re2_over_rref():
    D = paper_disturbance_matrix(N_BAR, R_REF)
    d = -3 * N_BAR**2 * 1.08262668e-3 * 6378.137**2 / R_REF
    assert d == pytest.approx(-2.2e-5, rel=0.01)
    assert {(3, 2), (3, 5), (4, 4), (5, 0), (5, 6)} == {tuple(i) for i in np.argwhere(D != 0)}
    assert np.all(D[D != 0] == d)


def test_exosystem_blocks_rotate():
    E = exosystem_matrix([0.1, 0.4])
    np.testing.assert_array_equal(E, [[0, 0.1, 0, 0], [-0.1, 0, 0, 0], [0, 0, 0, 0.4], [0, 0, -0.4, 0]])
    with pytest.raises(ModelError):
        exosystem_matrix([])


def test_model_rejects_wrong_shapes_naming_the_matrix():
    A, B = cw_j2_matrices(N_BAR, R_REF, 51.6)
    with pytest.raises(ModelError, match="matrix D must be 6×8"):
        OutputRegulationModel(A, B, position_output_matrix(), np.zeros((6, 4)), exosystem_matrix([1, 2, 3, 4]),
                              paper_tracking_matrix())


def test_zoh_step_matches_a_tight_ode_integration():
    """Φ, Γ from the matrix exponential against RK45 at 1e-12 over one held-input step."""
    A, B = cw_j2_matrices(N_BAR, R_REF, 51.6)
    model = OutputRegulationModel(A, B, position_output_matrix(), paper_disturbance_matrix(N_BAR, R_REF),
                                  exosystem_matrix([0.1, 0.2, 0.3, 0.4]), paper_tracking_matrix())
    dt = 0.7
    Phi, Gamma = zoh_discretise(model, dt)
    rng = np.random.default_rng(3)
    z0, u = rng.normal(size=14), rng.normal(size=3)

    def rhs(_t, z):
        x, v = z[:6], z[6:]
        return np.concatenate([A @ x + B @ u + model.D @ v, model.E @ v])

    sol = solve_ivp(rhs, (0, dt), z0, rtol=1e-12, atol=1e-12, method="DOP853")
    np.testing.assert_allclose(Phi @ z0 + Gamma @ u, sol.y[:, -1], rtol=1e-10, atol=1e-11)
    plant = Plant(model, dt, z0[:6], z0[6:])
    plant.step(u)
    np.testing.assert_allclose(np.concatenate([plant.x, plant.v]), sol.y[:, -1], rtol=1e-10, atol=1e-11)
    assert plant.k == 1 and plant.t == pytest.approx(dt)
    with pytest.raises(ValueError, match="thrust must be 3 finite numbers"):
        plant.step(np.array([np.nan, 0, 0]))
