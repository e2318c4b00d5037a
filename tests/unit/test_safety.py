"""Run-time assurance core: the constraints' margins, the CW drift they are judged on, and the filter that keeps
the deputy off the chief where the desired command would not."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from services.safety.core import SafetyFilter, SafetyLimits, cw_transition, margins

N = 0.0011314  # docking's mean motion, 1/s
LIMITS = SafetyLimits(enabled=True, keep_out_radius=1.5, corridor_range=10.0, corridor_half_angle_deg=20.0,
                      speed_base=0.2, speed_slope=4 * N, passive_horizon_s=600.0, barrier_rate=0.1)


def cw_matrix(n: float) -> np.ndarray:
    A = np.zeros((6, 6))
    A[:3, 3:] = np.eye(3)
    A[3:] = np.array([[3 * n * n, 0, 0, 0, 2 * n, 0], [0, 0, 0, -2 * n, 0, 0], [0, 0, -n * n, 0, 0, 0]])
    return A


def test_the_thrust_free_drift_is_the_cw_flow():
    A = cw_matrix(N)
    t = np.array([0.0, 10.0, 700.0, 5000.0])
    for Phi, tk in zip(cw_transition(N, t), t, strict=True):
        np.testing.assert_allclose(Phi, scipy.linalg.expm(A * tk), rtol=1e-9, atol=1e-12)


def test_margins_say_which_constraint_a_state_breaks():
    states = np.array([[0.0, -5.0, 0.0, 0.0, 0.0, 0.0],     # on the axis, at rest: every margin kept
                       [0.0, -1.0, 0.0, 0.0, 0.0, 0.0],     # inside the keep-out sphere
                       [4.0, -5.0, 0.0, 0.0, 0.0, 0.0],     # inside r_c, 39° off the axis
                       [0.0, -5.0, 0.0, 0.0, 0.5, 0.0],     # 0.5 m/s where 0.22 is allowed
                       [0.0, 0.0, -30.0, 0.0, 0.0, 0.2]])   # outside r_c, drifting cross-track into the chief
    m = margins(LIMITS, states, N)
    assert m["keep_out"][0] == 3.5 and m["keep_out"][1] == -0.5
    assert m["corridor"][0] > 0 > m["corridor"][2] and np.isnan(m["corridor"][4])
    assert m["speed"][3] == pytest.approx(0.2 + 4 * N * 5.0 - 0.5)
    assert np.isnan(m["passive_safety"][0]) and m["passive_safety"][4] < 0  # inside r_c it is not judged


def test_passive_safety_is_asked_only_outside_the_corridor_s_range_and_passive_range():
    """Without a corridor, passive_range marks the final approach: a deputy 3 m cross-track closing at 5 mm/s,
    whose drift would enter the sphere, is not asked to be passively safe; 30 m out it is."""
    near, far = [0.0, 0.0, -3.0, 0.0, 0.0, 0.005], [0.0, 0.0, -30.0, 0.0, 0.0, 0.2]
    no_corridor = SafetyLimits(enabled=True, keep_out_radius=1.5, passive_horizon_s=600.0, passive_range=10.0)
    m = margins(no_corridor, np.array([near, far]), N)
    assert np.isnan(m["passive_safety"][0]) and m["passive_safety"][1] < 0
    everywhere = margins(SafetyLimits(enabled=True, keep_out_radius=1.5, passive_horizon_s=600.0), np.array([near]), N)
    assert everywhere["passive_safety"][0] < 0  # without passive_range it would be
    rows = SafetyFilter(no_corridor, N, 0.02).rows(np.array(near), 0.05)
    assert "passive_safety" not in [name for name, _g, _b in rows]


def test_the_speed_limit_is_held_three_sigma_of_the_estimate_s_speed_inside():
    """The filter limits the estimate's speed; the truth's may be faster by the estimate's error. 0.2 m/s along
    the axis 20 m out, where 0.29 m/s is allowed: passed as it is when the estimate is sure of its speed, braked
    when its speed is uncertain by 4 cm/s (3σ = 0.12 m/s, so 0.17 allowed)."""
    f = SafetyFilter(LIMITS, N, 0.02)
    x, coast = np.array([0.0, -20.0, 0.0, 0.0, 0.2, 0.0]), np.zeros(3)
    assert not f.filter(x, coast, 0.05).intervened
    unsure = f.filter(x, coast, 0.05, speed_sigma=0.04)
    assert unsure.active == ("speed",) and unsure.u[1] < 0  # braking: away from the chief, along +y


def fly(limits: SafetyLimits | None, x0, u_desired, seconds: float, dt: float = 0.1, push=(0.0, 0.0, 0.0)
        ) -> np.ndarray:
    """The CW plant (exact discretisation of the drift, thrust held) from x0 under u_desired(x), filtered; ``push``
    an acceleration on top of the command that the filter is not told of."""
    A = cw_matrix(N)
    M = scipy.linalg.expm(np.block([[A, np.vstack([np.zeros((3, 3)), np.eye(3)])], [np.zeros((3, 9))]]) * dt)
    Ad, Bd = M[:6, :6], M[:6, 6:]
    f = SafetyFilter(limits, N, dt) if limits else None
    x, xs = np.array(x0, dtype=float), []
    for _ in range(round(seconds / dt)):
        u = u_desired(x)
        if f is not None:
            u = f.filter(x, u, 0.05).u
        x = Ad @ x + Bd @ (u + np.asarray(push))
        xs.append(x)
    return np.array(xs)


def test_a_command_that_keeps_every_constraint_passes_unchanged():
    f = SafetyFilter(LIMITS, N, 0.02)
    out = f.filter(np.array([0.0, -20.0, 0.0, 0.0, 0.01, 0.0]), np.array([0.001, 0.002, -0.003]), 0.05)
    assert not out.intervened and out.u.tolist() == [0.001, 0.002, -0.003]


def test_a_deputy_thrusting_at_the_chief_is_stopped_at_the_keep_out_sphere():
    """Full thrust toward the chief from 30 m: without the filter it passes through the sphere; with it the
    deputy stops outside, and the speed limit holds on the way."""
    at_chief = lambda x: np.clip(-x[:3] * 10, -0.05, 0.05)  # noqa: E731 (a desired command aimed at the centre)
    x0 = [0.0, -30.0, 0.0, 0.0, 0.0, 0.0]
    free = margins(LIMITS, fly(None, x0, at_chief, 200.0), N)
    held = margins(LIMITS, fly(LIMITS, x0, at_chief, 200.0), N)
    assert free["keep_out"].min() < -1.0 and free["speed"].min() < -0.3
    assert held["keep_out"].min() > 0 and held["speed"].min() > 0
    assert np.nanmin(held["corridor"]) > 0  # it came in along the axis


def test_a_declared_disturbance_bound_keeps_the_sphere_against_a_push_the_filter_cannot_see():
    """A thruster stuck open pushes 0.01 m/s² toward the chief on top of every command. Trusting its commands, the
    filter lets the deputy into the sphere; told to hold out against 0.01 m/s² in any direction, it does not."""
    at_chief = lambda x: np.clip(-x[:3] * 10, -0.05, 0.05)  # noqa: E731
    x0, push = [0.0, -30.0, 0.0, 0.0, 0.0, 0.0], (0.0, 0.01, 0.0)
    trusting = margins(LIMITS, fly(LIMITS, x0, at_chief, 300.0, push=push), N)
    robust = SafetyLimits(**{**{f: getattr(LIMITS, f) for f in LIMITS.__struct_fields__}, "disturbance_bound": 0.01})
    held = margins(robust, fly(robust, x0, at_chief, 300.0, push=push), N)
    assert trusting["keep_out"].min() < 0 < held["keep_out"].min()
    assert held["speed"].min() > 0  # with the state known exactly (no estimator lagging the push)


def test_a_deputy_that_cuts_the_corner_never_enters_the_corridor_s_range_outside_the_cone():
    """A desired command that homes on the port from the side would enter r_c 60° off the axis; the filter holds
    it at the ball of radius r_c instead. (It stays there: the min-norm filter keeps it safe, not on its way —
    reaching the corridor's mouth is guidance's job, and docking's approach starts 2° off the axis.)"""
    lim = SafetyLimits(enabled=True, keep_out_radius=1.5, corridor_range=10.0, corridor_half_angle_deg=20.0)
    to_port = lambda x: np.clip(0.02 * (np.array([0.0, -2.0, 0.0]) - x[:3]) - 0.3 * x[3:], -0.05, 0.05)  # noqa: E731
    x0 = [12.0, -6.0, 0.0, 0.0, 0.0, 0.0]
    free = margins(lim, fly(None, x0, to_port, 400.0), N)["corridor"]
    held = fly(lim, x0, to_port, 400.0)
    assert np.nanmin(free) < -1.0
    assert np.isnan(margins(lim, held, N)["corridor"]).all() and np.linalg.norm(held[:, :3], axis=1).min() > 10.0


def test_a_drift_that_would_hit_the_chief_is_bent_off_it_while_the_deputy_is_far():
    """Passive safety: 30 m out, coasting cross-track at 0.2 m/s at a point 0.5 m from the chief's centre. Were
    the thrusters to fail, it would hit; coasting on, the drift stays on the chief. The filter's row bends the
    drift off the sphere in 5.5 s (measured) with 1.5 cm/s of along-track velocity, 18 m and more from the chief."""
    coast = lambda x: np.zeros(3)  # noqa: E731
    x0 = [0.0, 0.5, -30.0, 0.0, 0.0, 0.2]
    free = margins(LIMITS, fly(None, x0, coast, 60.0), N)["passive_safety"]
    flown = fly(LIMITS, x0, coast, 60.0)
    held = margins(LIMITS, flown, N)["passive_safety"]
    assert np.nanmax(free) < -0.9
    assert held[0] < 0 and (held[55:] >= 0).all() and held[50] < 0  # clear from 5.6 s on, and not before 5.1 s
    assert np.linalg.norm(flown[:, :3], axis=1).min() > 18.0
    assert np.abs(flown[-1, 3:] - x0[3:]).max() < 0.02


def test_the_passive_row_is_the_derivative_of_the_drift_s_closest_approach():
    """ḣ = n̂ᵀṙ(τ*) + n̂ᵀΦ_rv(τ*) u at the closest sample (the envelope theorem), against a central difference of
    h along ẋ = Ax + Bu: equal to 1e-7 (measured 3.9429188 against 3.9429190)."""
    f = SafetyFilter(LIMITS, N, 0.02)
    x, u = np.array([3.0, -25.0, 1.0, 0.01, 0.08, -0.005]), np.array([0.01, -0.02, 0.005])
    name, g, b = f.passive_row(x, dv=0.0, alpha=0.0, delta=0.0)  # b = −(n̂ᵀṙ(τ*)) with no rate and no margin

    def h(state: np.ndarray) -> float:
        p = f.drift[:, :3, :] @ state
        return float(np.sqrt((p * p).sum(axis=1)).min()) - LIMITS.keep_out_radius

    xdot = cw_matrix(N) @ x + np.concatenate([np.zeros(3), u])
    numeric = (h(x + 1e-3 * xdot) - h(x - 1e-3 * xdot)) / 2e-3
    assert name == "passive_safety" and numeric == pytest.approx(np.dot(g, u) - b, rel=1e-7)


def test_where_the_thrusters_cannot_keep_a_constraint_the_filter_brakes_as_hard_as_it_can_and_says_so():
    f = SafetyFilter(LIMITS, N, 0.02)
    out = f.filter(np.array([0.0, -2.0, 0.0, 0.0, 1.0, 0.0]), np.zeros(3), 0.05)  # 1 m/s, 0.5 m from the sphere
    assert "keep_out" in out.active and "keep_out" in out.unkept
    assert out.u[1] == pytest.approx(-0.05)  # full braking away from the chief


def judge(kind: dict, x: np.ndarray, intervened: np.ndarray | None = None):
    from deploy.scenario.entries import expectations
    from deploy.scenario.expectations import RunFacts, evaluate

    record = {"t": 0.1 * np.arange(len(x)), "x": x, "u": np.zeros((len(x), 3)), "mode": np.zeros(len(x), int),
              **({"intervened": intervened} if intervened is not None else {})}
    (outcome,) = evaluate(expectations([{"name": "it", **kind}], ()), (), record, reference_F=np.zeros((3, 1)),
                          thrust_limit=0.05, docked_at_s=None, facts=RunFacts(events=[]), safety=LIMITS,
                          mean_motion=N)
    return outcome


def test_constraint_never_violated_is_judged_on_the_record_and_can_fail():
    approach = np.array([[0.0, -y, 0.0, 0.0, 0.05, 0.0] for y in np.linspace(20.0, 2.0, 50)])
    assert judge({"kind": "constraint_never_violated", "constraint": "keep_out"}, approach).passed
    through = np.vstack([approach, [[0.0, -1.0, 0.0, 0.0, 0.05, 0.0]]])
    bad = judge({"kind": "constraint_never_violated", "constraint": "keep_out"}, through)
    assert not bad.passed and "violated at 1 steps, first at t = 5.00 s" in bad.observed
    far = judge({"kind": "constraint_never_violated", "constraint": "corridor"}, approach[:1] * [1, 2, 1, 1, 1, 1])
    assert far.passed and "never applied" in far.observed


def test_interventions_below_counts_the_steps_flown_on_a_changed_command():
    x = np.tile([0.0, -5.0, 0.0, 0.0, 0.0, 0.0], (4, 1))
    assert judge({"kind": "interventions_below", "count": 3}, x, np.array([0, 1, 1, 0], bool)).passed
    assert not judge({"kind": "interventions_below", "count": 2}, x, np.array([0, 1, 1, 0], bool)).passed


def test_a_corrupt_gains_release_is_well_formed_and_scaled_only_while_the_fault_is_active():
    from bus_schema.faults import BusFaultPlan, BusFaults, GainsCorrupt
    from bus_schema.messages import GainSet, decode, encode

    g = GainSet(k=1, t=130.0, version=1, K=[0.5] * 18, L=[-0.02, 0.1, 0.3], P=[1.0] * 36, q=1, rank=9,
                rank_required=9, window_k0=0, window_k1=1, algorithm="vi", converged=True)
    faults = BusFaults(BusFaultPlan(faults=[GainsCorrupt(at=100.0, duration=50.0, L_scale=0.5)]), "learner")
    hit = faults.apply("gains", 130.0, encode(g))
    out = decode(hit.payload, GainSet, "gains")
    assert hit.fault == "corrupted" and out.L == [-0.01, 0.05, 0.15] and out.K == g.K and out.converged
    assert faults.apply("gains", 160.0, encode(g)).payload == encode(g)  # over
    assert faults.apply("estimate", 130.0, b"x").payload == b"x"  # its key only


def test_the_run_summary_says_each_declared_constraint_in_one_line():
    from deploy.commands.flight import safety_line

    report = {"enabled": False, "intervened_steps": 0, "abort_monitor": True, "retreat_at_s": 177.5,
              "constraints": {"keep_out": {"min_margin": 0.42, "violated_steps": 0, "first_violation_s": None},
                              "speed": {"min_margin": -0.58, "violated_steps": 3703, "first_violation_s": 134.43}}}
    assert safety_line(report) == ("safety (filter off, abort monitor on): keep_out held, speed broken at 3703 steps "
                                   "from t = 134.4 s; 0 steps flown on a changed command; retreat from t = 177.5 s")
    assert safety_line({"enabled": False, "intervened_steps": 0, "constraints": {}}) == ""  # none declared: silent
