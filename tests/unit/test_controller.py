"""The controller's mode machine with time passed in: the action sequence, and what must never happen."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from bus_schema.messages import EventCode, Exostate, LearnerStatus, Severity, StateEstimate
from services.common.exploration import ExplorationSignal
from services.controller.core import Controller, ControllerLimits, Gains, Mode, ModeMachine, Timing
from services.controller.spec import LIMIT_PARAMS

LIMITS = ControllerLimits(thrust_limit=0.05, stale_s=0.5, max_position_sigma=0.5, recover_s=1.0, max_gain=1e3)
P_OK = 0.01 * np.eye(6)
X = np.array([1.0, -30.0, 0.5, 0.0, 0.0, 0.0])
V = np.array([1.0, 0.0, 0.0])


def machine(explore=lambda t: np.array([0.01, -0.01, 0.0])):
    return ModeMachine(LIMITS, np.zeros((3, 6)), explore, q=3)


def good_gains(version=1, **changes):
    g = dict(version=version, K=0.01 * np.ones((3, 6)), L=0.02 * np.ones((3, 3)), converged=True, rank=57,
             rank_required=57)
    g.update(changes)
    return Gains(**g)


def texts(events):
    return [e.text for e in events]


def healthy(m, t):
    return m.step(t, X, P_OK, t, V)


def test_nominal_sequence_standby_explore_track():
    m = machine()
    assert m.mode is Mode.STANDBY
    r = healthy(m, 0.0)
    assert r.mode is Mode.EXPLORE and texts(r.events) == ["mode STANDBY -> EXPLORE at t = 0.00 s: estimate healthy"]
    np.testing.assert_allclose(r.u, [0.01, -0.01, 0.0])  # u = −K0 x + η with K0 = 0
    events = texts(m.offer_gains(good_gains(), 130.0))
    assert events[-1].startswith("mode EXPLORE -> TRACK at t = 130.00 s")
    r = healthy(m, 130.0)
    g = good_gains()
    np.testing.assert_allclose(r.u, np.clip(-g.K @ X + g.L @ V, -0.05, 0.05))


@pytest.mark.parametrize(("changes", "why"), [
    ({"converged": False}, "did not converge"),
    ({"rank": 50}, "rank condition failed"),
    ({"K": np.full((3, 6), np.nan)}, "non-finite"),
    ({"L": 1e4 * np.ones((3, 3))}, "exceeds the limit"),
    ({"L": np.ones((3, 8))}, "expected (3, 6) and (3, 3)"),
])
def test_never_track_on_unvalidated_gains(changes, why):
    m = machine()
    healthy(m, 0.0)
    events = texts(m.offer_gains(good_gains(**changes), 1.0))
    assert why in events[0] and "refused" in events[0]
    for t in np.arange(1.0, 5.0, 0.1):
        assert healthy(m, t).mode is Mode.EXPLORE
    assert m.gains is None


def test_invalid_gains_while_tracking_send_safe_and_keep_the_good_ones_out():
    m = machine()
    healthy(m, 0.0)
    m.offer_gains(good_gains(), 1.0)
    events = texts(m.offer_gains(good_gains(version=2, converged=False), 2.0))
    assert m.mode is Mode.SAFE and any("invalid gains while tracking" in e for e in events)
    np.testing.assert_array_equal(healthy(m, 2.0).u, 0.0)  # SAFE fires no thrust
    assert m.gains.version == 1


def test_stale_estimate_enters_safe_and_recovers_after_recover_s():
    m = machine()
    healthy(m, 0.0)
    m.offer_gains(good_gains(), 0.0)
    r = m.step(2.0, X, P_OK, 1.0, V)  # the last measurement fused 1 s ago
    assert r.mode is Mode.SAFE and "no measurement for 1 s" in r.events[0].text
    np.testing.assert_array_equal(r.u, 0.0)
    assert healthy(m, 2.5).mode is Mode.SAFE  # healthy again, but not yet for recover_s
    assert healthy(m, 3.2).mode is Mode.SAFE
    r = healthy(m, 3.5)
    assert r.mode is Mode.TRACK and "healthy for 1 s" in r.events[0].text


def test_uncertain_estimate_enters_safe_then_back_to_explore_without_gains():
    m = machine()
    healthy(m, 0.0)
    r = m.step(1.0, X, np.eye(6), 1.0, V)  # position σ = 1 > 0.5
    assert r.mode is Mode.SAFE and "position σ 1 exceeds 0.5" in r.events[0].text
    healthy(m, 1.1)
    assert healthy(m, 2.2).mode is Mode.EXPLORE


def test_an_unknown_velocity_enters_safe_only_with_a_velocity_limit_tuned_in():
    """SAFE_VEL_SIGMA (controller.max_velocity_sigma): off by default (0), so a filter that knows where the deputy
    is but not how fast flies on; tuned to 0.15 it sends SAFE, and a known velocity (σ 0.1) hands back."""
    unsure = np.diag([0.01, 0.01, 0.01, 0.04, 0.04, 0.04])  # position σ 0.1, velocity σ 0.2
    ctl = realtime_controller()
    m = ctl.machine
    healthy(m, 0.0)
    assert m.step(0.5, X, unsure, 0.5, V).mode is Mode.EXPLORE
    out = ctl.apply_params({"SAFE_VEL_SIGMA": 0.15})
    assert m.limits.max_velocity_sigma == 0.15 and "SAFE_VEL_SIGMA 0.15" in out.events[0].text
    r = m.step(0.6, X, unsure, 0.6, V)
    assert r.mode is Mode.SAFE and "velocity σ 0.2 exceeds 0.15" in r.events[0].text
    healthy(m, 0.7)
    assert healthy(m, 1.8).mode is Mode.EXPLORE


def test_missing_inputs_enter_safe():
    m = machine()
    healthy(m, 0.0)
    assert m.step(0.1, None, None, None, V).mode is Mode.SAFE
    m2 = machine()
    healthy(m2, 0.0)
    assert m2.step(0.1, X, P_OK, 0.1, None).mode is Mode.SAFE


def test_standby_waits_for_a_healthy_estimate():
    m = machine()
    assert m.step(0.0, None, None, None, V).mode is Mode.STANDBY
    assert texts(m.offer_gains(good_gains(), 0.0)) == ["gains v1 accepted"]
    assert m.mode is Mode.STANDBY  # gains alone do not start the mission


def test_older_gains_are_ignored():
    m = machine()
    healthy(m, 0.0)
    m.offer_gains(good_gains(version=2), 0.0)
    assert "not newer" in m.offer_gains(good_gains(version=1), 1.0)[0].text


@given(arrays(float, 6, elements=st.floats(-1e4, 1e4)), st.sampled_from(["explore", "track", "safe"]))
def test_no_command_ever_exceeds_the_thrust_limit(x, mode):
    m = machine(explore=lambda t: np.array([1.0, -1.0, 0.5]))  # exploration beyond the limit on purpose
    healthy(m, 0.0)
    if mode == "track":
        m.offer_gains(good_gains(K=np.ones((3, 6)) * 900), 0.0)
    if mode == "safe":
        m.step(1.0, x, 100 * np.eye(6), 1.0, V)
    u = m.step(1.0, x, P_OK if mode != "safe" else 100 * np.eye(6), 1.0, V).u
    assert np.all(np.abs(u) <= LIMITS.thrust_limit)


def tracking(m, t=130.0):
    healthy(m, 0.0)
    m.offer_gains(good_gains(), t)
    return m


def test_abort_holds_safe_until_resume_then_hands_back_after_recover_s():
    m = tracking(machine())
    outcome = m.command("abort", 131.0)
    assert outcome.result == "accepted"
    assert texts(outcome.events) == ["mode TRACK -> SAFE at t = 131.00 s: operator abort"]
    for t in np.arange(131.0, 140.0, 0.1):  # healthy all along: an abort is never left by itself
        r = healthy(m, t)
        assert r.mode is Mode.SAFE and not r.u.any()
    assert m.command("resume", 140.0).result == "accepted"
    assert healthy(m, 140.0).mode is Mode.SAFE  # recovery counts from the resume
    assert healthy(m, 140.5).mode is Mode.SAFE
    assert healthy(m, 141.0).mode is Mode.TRACK


def test_resume_without_an_abort_is_refused_with_the_reason():
    m = tracking(machine())
    assert m.command("resume", 131.0).result == "denied"
    m.step(132.0, X, P_OK, 131.0, V)  # a stale estimate: SAFE on a fault
    outcome = m.command("resume", 132.0)
    assert outcome.result == "temporarily_rejected" and "hands back by itself" in outcome.reason


def test_relearn_explores_around_the_held_gains_until_new_ones_arrive():
    eta = np.array([0.001, -0.002, 0.003])
    m = tracking(machine(explore=lambda t: eta))
    outcome = m.command("relearn", 140.0)
    assert outcome.result == "accepted" and outcome.events[-1].text.endswith(": re-learn")
    g = good_gains()
    np.testing.assert_allclose(healthy(m, 140.0).u, np.clip(-g.K @ X + g.L @ V + eta, -0.05, 0.05))
    assert m.command("relearn", 141.0).result == "temporarily_rejected"  # one window at a time
    events = texts(m.offer_gains(good_gains(version=2), 260.0))
    assert events[-1].startswith("mode EXPLORE -> TRACK") and m.gains.version == 2
    assert m.command("relearn", 261.0).result == "accepted"  # the window was answered: another may open


def test_relearn_is_refused_in_safe_and_before_the_first_estimate():
    m = machine()
    assert m.command("relearn", 0.0).result == "temporarily_rejected"
    tracking(m)
    m.command("abort", 131.0)
    assert m.command("relearn", 131.5).result == "denied"


def test_a_learner_refusal_closes_the_window():
    m = machine()
    healthy(m, 0.0)
    assert m.command("relearn", 1.0).result == "temporarily_rejected"  # the first window is open
    m.learner_refused("rank condition")
    assert m.command("relearn", 2.0).result == "accepted" and m.mode is Mode.EXPLORE


def test_exploration_peak_can_be_retuned():
    from services.common.exploration import ExplorationSignal

    eta = ExplorationSignal.sum_of_sines(axes=3, tones=8, band=(0.1, 2.0), peak=0.04, seed=3)
    assert eta.peak == pytest.approx(0.04)
    half = eta.with_peak(0.02)
    t = np.linspace(0, 100, 1001)
    np.testing.assert_allclose([half(x) for x in t], [0.5 * eta(x) for x in t], rtol=1e-12)
    assert not eta.with_peak(0.0)(1.0).any()


def test_a_relearn_and_its_new_gains_come_in_without_a_jump_in_thrust():
    """Bumpless transfer: the re-learn's exploration fades in over transfer_s, and when its gains replace the held
    ones the difference to the last command fades out over the same time."""
    from msgspec.structs import replace

    eta = np.array([0.004, -0.002, 0.001])
    m = ModeMachine(replace(LIMITS, transfer_s=5.0), np.zeros((3, 6)), lambda t: eta, q=3)
    x = np.array([0.1, -0.2, 0.05, 0.0, 0.0, 0.0])  # small enough that nothing saturates

    def step(t):
        return m.step(t, x, P_OK, t, V).u

    healthy(m, 0.0)
    m.offer_gains(good_gains(), 130.0)
    g1, g2 = good_gains(), good_gains(version=2, K=0.02 * np.ones((3, 6)), L=0.01 * np.ones((3, 3)))
    old, new = -g1.K @ x + g1.L @ V, -g2.K @ x + g2.L @ V
    np.testing.assert_allclose(step(139.98), old)
    m.command("relearn", 140.0)
    np.testing.assert_allclose(step(140.0), old)  # the exploration starts from nothing ...
    np.testing.assert_allclose(step(142.5), old + 0.5 * eta)  # ... and is whole after 5 s
    np.testing.assert_allclose(step(199.98), old + eta)
    m.offer_gains(g2, 200.0)
    np.testing.assert_allclose(step(200.0), old + eta)  # the new gains' first command is the last one given
    np.testing.assert_allclose(step(202.5), new + 0.5 * (old + eta - new))
    np.testing.assert_allclose(step(205.0), new)
    np.testing.assert_allclose(step(205.02), new)


def test_the_first_gains_take_over_at_once():
    """No held gains, nothing to transfer from: the nominal EXPLORE → TRACK is the run it always was."""
    from msgspec.structs import replace

    m = ModeMachine(replace(LIMITS, transfer_s=5.0), np.zeros((3, 6)), lambda t: np.full(3, 0.004), q=3)
    x = np.array([0.1, -0.2, 0.05, 0.0, 0.0, 0.0])
    m.step(0.0, x, P_OK, 0.0, V)
    m.offer_gains(good_gains(), 130.0)
    g = good_gains()
    np.testing.assert_allclose(m.step(130.0, x, P_OK, 130.0, V).u, -g.K @ x + g.L @ V)


def realtime_controller(stale_s=0.5, lockstep=False):
    limits = ControllerLimits(thrust_limit=0.05, stale_s=stale_s, max_position_sigma=0.5, recover_s=1.0, max_gain=1e3)
    timing = Timing(dt=0.01, hold=1, barrier_k=10_000, lockstep=lockstep, relearn_window_s=10.0,
                    barrier_timeout_s=1.0, telemetry_every=10)
    eta = ExplorationSignal.sum_of_sines(axes=3, tones=2, band=(0.1, 1.0), peak=0.01, seed=1)
    return Controller(ModeMachine(limits, np.zeros((3, 6)), eta, q=3), timing, LIMIT_PARAMS)


def fly_to(ctl, k, now):
    """Estimate and exostate of step k heard at wall time ``now``; the modes of the commands it gave."""
    t = 0.01 * k
    modes = []
    for stream, msg in (("exostate", Exostate(k=k, t=t, v=V.tolist())),
                        ("estimate", StateEstimate(k=k, t=t, x=X.tolist(), P=P_OK.reshape(-1).tolist(),
                                                   measured=True))):
        modes += [m.mode for name, m in ctl.on_message(stream, msg, now).messages if name == "cmd/thrust"]
    return modes


def exostate_only(ctl, k, now):
    out = ctl.on_message("exostate", Exostate(k=k, t=0.01 * k, v=V.tolist()), now)
    return [m.mode for name, m in out.messages if name == "cmd/thrust"], out


def test_safe_stale_s_tuned_in_flight_decides_when_real_time_staleness_sends_safe():
    """SAFE_STALE_S raised from 0.5 s to 2 s: estimates stopping for 1 s no longer send SAFE; 2.5 s still do.
    (The node's wall-clock check used to read the configured value and ignore the tuned one.)"""
    ctl = realtime_controller(stale_s=0.5)
    assert fly_to(ctl, 0, now=100.0) == [Mode.EXPLORE]
    out = ctl.apply_params({"SAFE_STALE_S": 2.0})
    assert ctl.machine.limits.stale_s == 2.0 and "SAFE_STALE_S 2" in out.events[0].text
    modes, _ = exostate_only(ctl, 1, now=101.0)  # 1 s without an estimate: within the tuned limit
    assert modes == [] and ctl.machine.mode is Mode.EXPLORE
    modes, out = exostate_only(ctl, 2, now=102.5)  # 2.5 s: stale
    assert modes == [Mode.SAFE]
    safe = next(e for e in out.events if e.code is EventCode.MODE)
    assert safe.severity is Severity.ERROR and "no estimate" in safe.text


def test_untuned_stale_limit_still_applies():
    """The negative case: with the configured 0.5 s, 1 s without an estimate is stale."""
    ctl = realtime_controller(stale_s=0.5)
    fly_to(ctl, 0, now=100.0)
    modes, _ = exostate_only(ctl, 1, now=101.0)
    assert modes == [Mode.SAFE]


def commands(out):
    return [(m.k, m.mode) for name, m in out.messages if name == "cmd/thrust"]


@pytest.mark.parametrize("order", [("exostate", "estimate"), ("estimate", "exostate")])
def test_a_stalled_clock_finds_safe_waiting_whichever_input_comes_first_after_it(order):
    """The plant's clock stops after step 1: nothing comes in at all. Past the stale limit the controller commands
    step 2, the one the plant sends next, SAFE, once; when the clock runs on, step 2's inputs are absorbed in
    either order (CI once saw the estimate first, which flew step 2 as if nothing had happened), and the
    controller hands back after recover_s of healthy estimates."""
    ctl = realtime_controller(stale_s=0.5)
    fly_to(ctl, 0, now=100.0)
    fly_to(ctl, 1, now=100.01)
    assert commands(ctl.tick(100.4)) == []  # within the stale limit
    assert commands(ctl.tick(100.6)) == [(2, Mode.SAFE)]
    assert commands(ctl.tick(101.5)) == []  # said once; the plant holds it
    inputs = {"exostate": Exostate(k=2, t=0.02, v=V.tolist()),
              "estimate": StateEstimate(k=2, t=0.02, x=X.tolist(), P=P_OK.reshape(-1).tolist(), measured=True)}
    for stream in order:
        out = ctl.on_message(stream, inputs[stream], 102.01)
        assert commands(out) == [] and out.notes == []
    modes = [fly_to(ctl, k, now=102.01 + 0.01 * (k - 2)) for k in range(3, 110)]
    assert modes[0] == [Mode.SAFE] and modes[-1] == [Mode.EXPLORE]
    assert modes.index([Mode.EXPLORE]) + 3 == 103  # 1 s after the first healthy step (3)


def test_a_repeated_step_is_answered_with_the_same_command_and_counted():
    ctl = realtime_controller()
    first = fly_to(ctl, 0, now=0.0)
    out = ctl.on_message("estimate", StateEstimate(k=0, t=0.0, x=X.tolist(), P=P_OK.reshape(-1).tolist(),
                                                   measured=True), 0.01)
    assert [m.mode for name, m in out.messages if name == "cmd/thrust"] == first
    assert out.notes == [("duplicates", "estimate")]


def test_event_severity_is_typed_not_read_from_text():
    m = machine()
    healthy(m, 0.0)
    accepted = m.offer_gains(good_gains(), 1.0)
    assert [(e.severity, e.code, e.version) for e in accepted] == [
        (Severity.INFO, EventCode.GAINS_ACCEPTED, 1), (Severity.INFO, EventCode.MODE, 0)]
    refused = m.offer_gains(good_gains(version=2, converged=False), 2.0)
    assert [(e.severity, e.code) for e in refused] == [(Severity.ERROR, EventCode.GAINS_REFUSED),
                                                       (Severity.ERROR, EventCode.MODE)]


def test_lockstep_waits_at_the_learner_s_value_check_and_gives_way_after_the_timeout():
    """The learner's status names the step of its next value check (check_k): a lockstep controller commands up
    to it and waits there until the learner says it has checked (so a re-learn it asks for opens from that
    step, as in one process); with no word for barrier_timeout_s it flies on and says so."""
    ctl = realtime_controller(lockstep=True)
    status = LearnerStatus(k=0, t=0.0, state="published", progress=1.0, evaluations=1, message="", check_k=3)
    ctl.on_message("learner/status", status, 0.0)
    assert [fly_to(ctl, k, now=0.0) for k in range(3)] == [[Mode.EXPLORE]] * 3
    assert fly_to(ctl, 3, now=0.0) == []  # waits at the check
    checked = msgspec.structs.replace(status, k=3, t=0.03, state="checked", check_k=6)
    out = ctl.on_message("learner/status", checked, 0.1)
    assert [m.k for name, m in out.messages if name == "cmd/thrust"] == [3]
    assert [fly_to(ctl, k, now=0.2) for k in (4, 5)] == [[Mode.EXPLORE]] * 2
    assert fly_to(ctl, 6, now=0.3) == []
    late = exostate_only(ctl, 7, now=1.5)[1]  # no word within 1 s of waiting: fly on
    assert any("gave no word within 1 s" in e.text for e in late.events)
    assert [m.k for name, m in late.messages if name == "cmd/thrust"] == [6]


def test_lockstep_explores_on_to_the_end_of_a_window_the_learner_grew():
    """A window whose gains were too uncertain to release grows (learner/status "extended", its new end in
    window_k1): a lockstep controller waiting at the old end moves its barrier there and explores on; a status of
    an older, shorter window moves nothing."""
    limits = ControllerLimits(thrust_limit=0.05, stale_s=0.5, max_position_sigma=0.5, recover_s=1.0, max_gain=1e3)
    timing = Timing(dt=0.01, hold=1, barrier_k=3, lockstep=True, relearn_window_s=10.0, barrier_timeout_s=1.0,
                    telemetry_every=10)
    eta = ExplorationSignal.sum_of_sines(axes=3, tones=2, band=(0.1, 1.0), peak=0.01, seed=1)
    ctl = Controller(ModeMachine(limits, np.zeros((3, 6)), eta, q=3), timing, LIMIT_PARAMS)
    assert [fly_to(ctl, k, now=0.0) for k in range(3)] == [[Mode.EXPLORE]] * 3
    assert fly_to(ctl, 3, now=0.0) == []  # waits for the learner at the window's end
    stale = LearnerStatus(k=3, t=0.03, state="extended", progress=0.5, evaluations=0, message="", window_k0=0,
                          window_k1=2)
    assert not [m for name, m in ctl.on_message("learner/status", stale, 0.1).messages if name == "cmd/thrust"]
    grown = msgspec.structs.replace(stale, window_k1=6)
    out = ctl.on_message("learner/status", grown, 0.1)
    assert [(m.k, m.mode) for name, m in out.messages if name == "cmd/thrust"] == [(3, Mode.EXPLORE)]
    assert [fly_to(ctl, k, now=0.2) for k in (4, 5)] == [[Mode.EXPLORE]] * 2
    assert fly_to(ctl, 6, now=0.2) == []  # and waits again at the new end
