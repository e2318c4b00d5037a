"""Data-driven VI (Algorithm 2) and off-policy PI against the oracle, from exact states."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from deploy.analysis.learn import learn_from
from deploy.scenario import derive
from numerics.kron import vec, vecs
from numerics.metrics import relative_error
from services.learner.core import (
    DataMatrices,
    IntervalIntegrals,
    JointLeastSquares,
    LearningError,
    LeastSquares,
    Trajectory,
    data_matrices,
    hold_weights,
    interval_integrals,
    policy_iteration_from_data,
    residual_correlation,
    theta,
    tracking_basis,
    value_iteration_from_data,
)
from sim_bridge.oracle import optimum


def test_paper_scenario_learns_the_oracle_from_exact_states(paper_outcome):
    """Measured: K 2.0e-9, L 3.7e-9 relative (the stop rule's 1e-9), B̂ and D̂ within 4.3e-10 and 2.3e-10."""
    lc, best = paper_outcome.learned, paper_outcome.best
    assert lc.vi.converged
    assert lc.rank == lc.rank_required == 87
    assert relative_error(lc.K, best.K) < 1e-8
    assert relative_error(lc.L, best.L) < 1e-8
    # What the data say about the plant matches it, although the learner was never told.
    model = paper_outcome.scenario.model()
    np.testing.assert_allclose(lc.B_hat, model.B, atol=2e-9)
    np.testing.assert_allclose(lc.D_hat, model.D, atol=1e-9)
    assert lc.phi == 0.0  # exact states: the residuals are quadrature and round-off, not correlated (clipped at 0)


def data_equation_residual(paper, traj, interval_steps):
    """|Θ_0 y* − δ vecs P*| / |δ vecs P*| with the model's own H, K and D: zero but for quadrature and rounding."""
    model = paper.model()
    P = optimum(model, paper.Q, paper.R, paper.Qbar, paper.Rbar).P
    H = model.A.T @ P + P @ model.A
    K = np.linalg.solve(paper.R, model.B.T @ P)
    dm = data_matrices(interval_integrals(traj, interval_steps), np.zeros((6, 8)))
    lhs = theta(dm, paper.R) @ np.concatenate([vecs(H), vec(K), vec(model.D.T @ P)])
    rhs = dm.delta @ vecs(P)
    return np.linalg.norm(lhs - rhs) / np.linalg.norm(rhs)


def test_data_equation_holds_with_the_true_unknowns(paper, paper_trajectory):
    """The Kronecker bookkeeping and the held-input quadrature together, on real dynamics: with Simpson over
    each held command the data equation holds to rounding (measured 3.5e-13)."""
    assert data_equation_residual(paper, paper_trajectory, paper.learning.interval_steps) < 1e-11


def test_trapezoid_on_one_sample_per_command_is_far_less_accurate(paper, paper_trajectory):
    """The negative case for the quadrature: the same flight sampled once per command, integrated by the
    trapezoid, leaves a data-equation error over 10⁴ times larger (measured 1.4e-7) — the reason for
    samples_per_command = 2."""
    coarse = Trajectory(t=paper_trajectory.t[::2], x=paper_trajectory.x[::2], u=paper_trajectory.u[::2],
                        v=paper_trajectory.v[::2], hold=1)
    fine = data_equation_residual(paper, paper_trajectory, paper.learning.interval_steps)
    assert data_equation_residual(paper, coarse, paper.learning.interval_steps // 2) > 1e4 * fine


@pytest.mark.parametrize("hold", [1, 2, 4])
def test_hold_weights_integrate_polynomials_exactly(hold):
    """Trapezoid is exact for lines, Simpson for cubics, over one held segment."""
    dt = 0.3
    tau = np.arange(hold + 1) * dt
    w = hold_weights(hold, dt)
    T = hold * dt
    degree = 3 if hold % 2 == 0 else 1
    for p in range(degree + 1):
        assert w @ tau**p == pytest.approx(T ** (p + 1) / (p + 1), rel=1e-12)


def test_held_input_integral_is_state_integral_times_input():
    """∫ z uᵀ over a hold = (∫ z) uᵀ: with z linear in t and u held, the result is exact."""
    t = np.linspace(0.0, 1.0, 5)
    x = np.column_stack([t, 2 * t, np.ones_like(t), t, t, t])
    u = np.repeat(np.array([[1.0, -2.0, 3.0], [4.0, 5.0, 6.0]]), 2, axis=0)
    v = np.column_stack([np.ones_like(t)] * 8)
    ints = interval_integrals(Trajectory(t, x, u, v, hold=2), 4)
    expected = np.outer(np.trapezoid(x[:3], t[:3], axis=0), u[0]) + np.outer(np.trapezoid(x[2:], t[2:], axis=0), u[2])
    np.testing.assert_allclose(ints.zu[0, :6], expected, rtol=1e-12)


def test_tracking_basis_spans_the_papers_sets(paper):
    model = paper.model()
    basis = tracking_basis(model.C, model.F)
    assert len(basis) == 2 + (6 - 3) * 8  # X_0, X_1 and h = (n − p) q
    np.testing.assert_array_equal(basis[0], 0)
    np.testing.assert_allclose(model.C @ basis[1] + model.F, 0, atol=1e-14)
    kernel = np.column_stack([vec(X) for X in basis[2:]])
    assert np.linalg.matrix_rank(kernel) == 24
    np.testing.assert_allclose(model.C @ basis[5], 0, atol=1e-14)


def test_policy_iteration_from_vi_converges_in_under_10(paper, paper_trajectory, paper_outcome):
    coarse = value_iteration_from_data(
        paper_trajectory, C=paper.model().C, F=paper.model().F, Q=paper.Q, R=paper.R, Qbar=paper.Qbar,
        Rbar=paper.Rbar, interval_steps=paper.learning.interval_steps, P0=paper.P0, threshold=1e-1)
    assert relative_error(coarse.K, paper_outcome.best.K) > 1e-3  # a start worth refining
    dm = data_matrices(interval_integrals(paper_trajectory, paper.learning.interval_steps), np.zeros((6, 8)))
    P, K, iterations = policy_iteration_from_data(dm, coarse.K, paper.Q, paper.R, threshold=1e-9)
    assert iterations < 10  # measured: 5, from a start 3.7 % off, to 1.6e-10
    assert relative_error(K, paper_outcome.best.K) < 1e-9
    assert relative_error(P, paper_outcome.best.P) < 1e-9


def test_pi_algorithm_end_to_end(paper, paper_trajectory, paper_outcome):
    lc = learn_from(derive(paper, {"learning.algorithm": "pi"}), paper_trajectory)
    assert lc.pi_iterations is not None and lc.pi_iterations < 10  # measured: 2, K 1.6e-10, L 9.8e-10
    assert relative_error(lc.K, paper_outcome.best.K) < 1e-9
    assert relative_error(lc.L, paper_outcome.best.L) < 5e-9


def test_policy_iteration_refuses_a_non_stabilising_start(paper, paper_trajectory):
    """K = 2[I3 0] pushes on position without damping velocity: not stabilising, so PI's precondition fails
    and it says so."""
    dm = data_matrices(interval_integrals(paper_trajectory, paper.learning.interval_steps), np.zeros((6, 8)))
    with pytest.raises(LearningError):
        policy_iteration_from_data(dm, 2.0 * np.eye(3, 6), paper.Q, paper.R, threshold=1e-9, max_iterations=50)


def test_short_window_fails_the_rank_condition_and_says_what_to_do(paper, paper_trajectory):
    short = Trajectory(t=paper_trajectory.t[:5001], x=paper_trajectory.x[:5001], u=paper_trajectory.u[:5000],
                       v=paper_trajectory.v[:5001], hold=2)  # 25 s, the printed window
    model = paper.model()
    with pytest.raises(LearningError, match=r"rank condition failed: rank .* = \d+ < 87.*lengthen learning"):
        value_iteration_from_data(short, C=model.C, F=model.F, Q=paper.Q, R=paper.R, Qbar=paper.Qbar,
                                  Rbar=paper.Rbar, interval_steps=paper.learning.interval_steps, P0=paper.P0,
                                  threshold=1e-6)
    with pytest.raises(LearningError, match="holds 50 intervals but the rank condition needs at least 87"):
        value_iteration_from_data(short, C=model.C, F=model.F, Q=paper.Q, R=paper.R, Qbar=paper.Qbar,
                                  Rbar=paper.Rbar, interval_steps=100, P0=paper.P0, threshold=1e-6)


def test_trajectory_validation():
    t = np.linspace(0, 1, 5)
    with pytest.raises(LearningError, match="not constant over each hold"):
        Trajectory(t, np.zeros((5, 6)), np.arange(12.0).reshape(4, 3), np.zeros((5, 8)), hold=2)
    with pytest.raises(LearningError, match="non-finite"):
        Trajectory(t, np.full((5, 6), np.nan), np.zeros((4, 3)), np.zeros((5, 8)))
    with pytest.raises(LearningError, match="uniform"):
        Trajectory(np.array([0, 1, 3, 4, 5.0]), np.zeros((5, 6)), np.zeros((4, 3)), np.zeros((5, 8)))


def test_fresh_data_miss_the_value_function_only_when_the_plant_changed():
    """The Bellman residual of learned P on 10 s of fresh flight: ~0 on the plant it was learned on, large once
    the radial thruster delivers 70 %; no rank condition needed, the same inputs fly both."""
    from deploy.analysis.learn import fly_learning_window, learn_from
    from deploy.scenario import load_scenario
    from services.learner.core import Trajectory, bellman_residual
    from sim_bridge.model import OutputRegulationModel
    from sim_bridge.plant.core import Plant

    s = load_scenario("docking")
    lc = learn_from(s, fly_learning_window(s))
    m = s.model()
    weak = OutputRegulationModel(A=m.A, B=m.B @ np.diag([0.7, 1.0, 1.0]), C=m.C, D=m.D, E=m.E, F=m.F)

    def residual(model):
        plant = Plant(model, s.dt, np.array([0.5, -10.0, 0.2, 0.0, 0.01, 0.0]), s.v0)
        x, v, u = [plant.x], [plant.v], []
        for k in range(1000):
            command = -lc.K @ plant.x + lc.L @ plant.v + 0.01 * np.sin([0.3 * k * s.dt, 0.7 * k * s.dt, 1.1 * k * s.dt])
            u.append(command if k % 2 == 0 else u[-1])
            plant.step(u[-1])
            x.append(plant.x)
            v.append(plant.v)
        traj = Trajectory(t=np.arange(1001) * s.dt, x=np.array(x), u=np.array(u), v=np.array(v), hold=2)
        return bellman_residual(traj, lc.P, lc.prediction, s.R, s.learning.interval_steps).residual

    same, changed = residual(m), residual(weak)
    assert same < 1e-8 and changed > 1e-4 and changed > 1e5 * same, (same, changed)


def test_a_new_window_ends_the_watch_and_its_first_status_says_no_check_is_due():
    """A lockstep controller waits at the step the learner's status names for its next value check; when a
    re-learn opens a new window (an operator's), no check of the old release will come, and the next status
    says so (check_k 0) instead of leaving the controller waiting."""
    from bus_schema.messages import Exostate, RelearnRequest
    from deploy.scenario import load_scenario
    from deploy.scenario.configs import service_configs
    from services.learner.windows import WindowLearner

    cfg = service_configs(load_scenario("thrust-loss"), steps=10).learner
    wl = WindowLearner(cfg, fetch=lambda k0, k1: None, ask_relearn=lambda: None)
    wl.done, wl.watch, wl.next_check = True, (np.eye(6), np.zeros(1)), 500  # watching a release
    assert wl._status(400, 4.0, "checked").check_k == 500
    wl.on_request(RelearnRequest(k=400, t=4.0, window_k0=402, window_k1=900))
    out = wl.on_exostate(Exostate(k=401, t=4.01, v=[0.0] * len(cfg.F[0])))
    statuses = [m for name, m in out.messages if name == "learner/status"]
    assert statuses and statuses[0].check_k == 0 and statuses[0].state == "waiting"


def test_a_restarted_learner_says_it_watches_nothing_so_no_controller_waits_for_its_check():
    """The release's prediction is not persisted: a restarted learner cannot check it. Its first status says so
    (check_k 0), so a lockstep controller waiting at the check it had announced flies on instead of waiting out
    barrier_timeout_s (longer than the plant waits for a command)."""
    from bus_schema.messages import GainSet
    from deploy.scenario import load_scenario
    from deploy.scenario.configs import service_configs
    from services.learner.windows import WindowLearner

    cfg = service_configs(load_scenario("thrust-loss"), steps=10).learner
    wl = WindowLearner(cfg, fetch=lambda k0, k1: None, ask_relearn=lambda: None)
    g = GainSet(k=13000, t=130.0, version=1, K=[0.0] * 18, L=[0.0] * 9, P=np.eye(6).reshape(-1).tolist(), q=3,
                rank=57, rank_required=57, window_k0=1000, window_k1=13000, algorithm="vi", converged=True)
    out = wl.restore(g)
    [(stream, status)] = out.messages
    assert stream == "learner/status" and status.state == "published" and status.check_k == 0
    assert wl.done and wl.version == 1 and wl.watch is None


def test_the_windows_innovation_test_passes_a_consistent_filter_and_names_a_wrong_model():
    """χ² per degree of freedom: 1 ± √(2/(3N)); at N = 1,200 the bound is 1 + 5·0.024 = 1.118."""
    from services.learner.core import model_mismatch

    assert model_mismatch(0.99, 1200) is None and model_mismatch(1.11, 1200) is None
    said = model_mismatch(1.18, 1200)
    assert said and "1.18 per degree of freedom over 1200 measurements, beyond 1.12" in said
    assert model_mismatch(50.0, 0) is None  # no measurement fused: nothing to test


@pytest.mark.parametrize("name", ["paper", "docking"])
def test_one_qr_gives_every_basis_matrix_s_least_squares(name):
    """JointLeastSquares against an SVD of each Θ_j on the scenario's window: the same solution for every X_j,
    relative to its size (the paper's Φ_v depends on Θ_0's columns at 1e-16, docking's does not)."""
    from deploy.analysis.learn import fly_learning_window
    from deploy.scenario import load_scenario

    s = load_scenario(name)
    m = s.model()
    ints = interval_integrals(fly_learning_window(s), s.learning.interval_steps)
    basis = tracking_basis(m.C, m.F)
    joint = JointLeastSquares(ints, theta(data_matrices(ints, basis[0]), s.R), s.R)
    P = optimum(m, s.Q, s.R, s.Qbar, s.Rbar).P
    worst = 0.0
    rhss, ys = [], []
    for Xj in basis:
        dm = data_matrices(ints, Xj)
        assert joint.joins(Xj)
        rhs = dm.delta @ vecs(P)
        y, y_svd = joint.solve(Xj, rhs), LeastSquares(theta(dm, s.R)).solve(rhs)
        worst = max(worst, float(np.linalg.norm(y - y_svd) / np.linalg.norm(y_svd)))
        rhss.append(rhs)
        ys.append(y)
    assert worst < 1e-10, worst  # measured: 3.2e-12 (paper), 1.3e-12 (docking)
    # every X_j at once, as the disturbance blocks are solved: the one-by-one solutions up to round-off (measured
    # 1.2e-12 paper, 2.3e-13 docking: the shared products sum in another order)
    together = joint.solve_each(basis, rhss)
    assert max(float(np.linalg.norm(a - b) / np.linalg.norm(b)) for a, b in zip(together, ys, strict=True)) < 1e-11


def test_correlated_residuals_are_fitted_and_whitened_away():
    """The data equation's rows with AR(1) errors (φ = 0.95) on slowly varying regressors, as the smoothed states'
    errors are: the window's φ is fitted from the residuals (measured 0.933: projecting on Θ takes some of the
    correlation), and generalised least squares with it is 8.0× closer to the true unknowns than ordinary least
    squares (measured errors 0.110 and 0.0139)."""
    rng = np.random.default_rng(5)
    rho = 2000
    t = np.arange(rho) * 0.5

    def slow(columns):
        return np.column_stack([np.sin(rng.uniform(0.01, 0.3) * t + rng.uniform(0, 6)) + 0.3 * rng.standard_normal(rho)
                                for _ in range(columns)])

    R = np.eye(1)  # n = 2, m = q = 1
    dm = DataMatrices(I_xx=slow(3), G_xx=np.zeros((rho, 4)), G_xu=slow(2), G_xv=slow(2), delta=np.zeros((rho, 3)),
                      n=2)
    Th = theta(dm, R)
    Y = rng.standard_normal((Th.shape[1], 3))
    noise, e = np.zeros((rho, 3)), rng.standard_normal((rho, 3))
    for k in range(1, rho):
        noise[k] = 0.95 * noise[k - 1] + e[k]
    dm = replace(dm, delta=Th @ Y + 0.1 * noise)
    ints = IntervalIntegrals(zz=np.zeros((rho, 3, 3)), zu=np.zeros((rho, 3, 1)), z_start=np.zeros((rho, 3)),
                             z_end=np.zeros((rho, 3)), n=2)
    phi = residual_correlation(ints, dm, R)
    assert 0.92 < phi < 0.95
    white = replace(ints, phi=phi).whiten
    ols = np.linalg.lstsq(Th, dm.delta, rcond=None)[0]
    gls = np.linalg.lstsq(white(Th), white(dm.delta), rcond=None)[0]
    assert np.linalg.norm(gls - Y) < np.linalg.norm(ols - Y) / 6


def test_the_disturbance_s_uncertainty_moves_L_as_the_model_says(paper, paper_trajectory, paper_outcome):
    """A window whose disturbance may be off by ΔD (one column of the estimator's factor, F_s = ΔD v_s) makes L
    uncertain by what the oracle's L moves on D + ΔD: the learner propagates it through Problem 1 with no model.
    Past learning.max_uncertainty the gains are refused, saying why and what would help. Measured: 4.76e-5."""
    model = paper.model()
    dD = np.zeros_like(model.D)
    dD[4] = 0.1 * np.abs(model.D).max()  # the along-track acceleration, through every exostate
    N = paper_trajectory.u.shape[0]
    steps = np.linspace(0, N, 16).round().astype(int)
    traj = replace(paper_trajectory, d_steps=steps, d_factor=(paper_trajectory.v[steps] @ dD.T)[:, :, None])
    lc = learn_from(paper, traj)
    moved = optimum(replace(model, D=model.D + dD), paper.Q, paper.R, paper.Qbar, paper.Rbar).L
    expected = np.linalg.norm(moved - paper_outcome.best.L) / np.linalg.norm(paper_outcome.best.L)
    assert lc.L_uncertainty == pytest.approx(expected, rel=1e-7)
    assert paper_outcome.learned.L_uncertainty is None  # exact states: no estimator, no factor
    with pytest.raises(LearningError, match=r"uncertain by 0\.0048 % \(1σ\), beyond learning\.max_uncertainty "
                                            r"0\.001 %.*lengthen learning\.duration_s"):
        learn_from(derive(paper, {"learning.max_uncertainty": 1e-5}), traj)


def test_only_a_lockstep_learner_looks_at_its_exostates_every_2_ms():
    """In lockstep the controller waits at a window's end for the learner's answer; in real time nothing does, and
    each look costs the learner's process a wake (measured at 100 Hz: 1.2 s of CPU per 30 s every 2 ms, 0.51 s
    every 50 ms)."""
    from deploy.scenario import load_scenario
    from deploy.scenario.configs import service_configs

    s = load_scenario("docking")
    assert service_configs(s, steps=10).learner.lockstep
    assert not service_configs(s, steps=10, realtime=True).learner.lockstep
