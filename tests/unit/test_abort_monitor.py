"""The independent abort monitor and the retreat it orders: the worst case it predicts, when it orders the retreat
and when not, and the controller flying the retreat (the monitor's or an operator's) and waiting, in lockstep, for
each verdict before the step it is heeded at."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from bus_schema.messages import AbortVerdict, Exostate, Measurement, Mode, StateEstimate, ThrustCommand
from numerics.discretise import zoh
from services.abort_monitor.core import AbortMonitor
from services.abort_monitor.spec import period_steps
from services.common.exploration import ExplorationSignal
from services.controller.core import VERDICT_TIMEOUT_S, Controller, ControllerLimits, ModeMachine, Timing
from services.controller.spec import LIMIT_PARAMS
from services.safety.core import Retreat, SafetyLimits

N = 0.0011314  # docking's mean motion, 1/s
LIMITS = SafetyLimits(keep_out_radius=1.5, abort=True, retreat_speed=0.1, abort_margin=0.1)
THRUST = 0.05
P_OK = 0.01 * np.eye(6)


def simulated(x, u, react_s, retreat: Retreat, step=0.01, horizon_s=120.0):
    """The worst case flown step by step (0.01 s, ten times finer than the monitor's table): u held for react_s,
    then full thrust away from the chief until moving away at the retreat's speed, then the drift; its closest
    approach to the sphere's surface."""
    A = np.zeros((6, 6))
    A[0:3, 3:6] = np.eye(3)
    A[3, 0], A[3, 4], A[4, 3], A[5, 2] = 3 * N * N, 2 * N, -2 * N, -N * N
    Phi, Psi = zoh(A, np.vstack([np.zeros((3, 3)), np.eye(3)]), step)
    x, closest, d = np.array(x, float), np.inf, None
    for i in range(round((react_s + horizon_s) / step)):
        if i * step >= react_s - 1e-12:
            d = retreat.direction(x[:3]) if d is None else d
            u = retreat.thrust(d, THRUST) if d @ x[3:] < retreat.speed else np.zeros(3)
        x = Phi @ x + Psi @ u
        closest = min(closest, np.linalg.norm(x[:3]))
    return closest - LIMITS.keep_out_radius


@pytest.mark.parametrize("x", [[0.0, -3.0, 0.0, 0.0, 0.2, 0.0],    # closing along V-bar at 0.2 m/s
                               [0.3, -4.0, 0.2, 0.0, 0.5, -0.05],  # faster, off the axis
                               [0.0, -2.0, 0.0, 0.0, 0.0, 0.0]])   # at rest at the port
def test_the_predicted_worst_case_is_the_one_flown_step_by_step(x):
    monitor = AbortMonitor(LIMITS, N, THRUST, every=10)
    u = np.array([0.0, -0.01, 0.0])
    got = monitor.closest(np.array(x), u)
    want = simulated(x, u, LIMITS.abort_reaction_s, Retreat.of(LIMITS))
    assert got == pytest.approx(want, abs=0.02)  # the table's 0.1 s sampling and its whole-sample burn


def test_a_declared_disturbance_makes_the_worst_case_worse_by_what_it_pushes():
    """0.01 m/s² toward the chief over the second of reaction and the burn, which then brakes at 0.04 m/s², not
    0.05: from 0.2 m/s at 3 m the stop takes 0.21²/0.08 = 0.551 m, not 0.2²/0.1 = 0.4 (and 5 mm more in the
    second): 0.156 m closer."""
    x, u = np.array([0.0, -3.0, 0.0, 0.0, 0.2, 0.0]), np.zeros(3)
    plain = AbortMonitor(LIMITS, N, THRUST, every=10).closest(x, u)
    pushed = AbortMonitor(msgspec.structs.replace(LIMITS, disturbance_bound=0.01), N, THRUST, 10).closest(x, u)
    assert plain - pushed == pytest.approx(0.156, abs=0.005)


def verdicts(monitor, steps):
    """Estimate and command of each (k, x, mode), in the order the bus may bring them; the verdicts and events."""
    out_v, out_e = [], []
    for k, x, mode in steps:
        for stream, msg in (("abort/command", ThrustCommand(k=k, t=0.01 * k, u=[0.0, 0.0, 0.0], mode=mode)),
                            ("abort/estimate", StateEstimate(k=k, t=0.01 * k, x=list(x), P=P_OK.ravel().tolist(),
                                                       measured=True))):
            out = monitor.on_message(stream, msg)
            out_v += [m for _name, m in out.messages]
            out_e += [e.text for e in out.events]
    return out_v, out_e


def test_it_orders_the_retreat_at_the_last_moment_once_and_never_before_flight_or_during_a_retreat():
    monitor = AbortMonitor(LIMITS, N, THRUST, every=10)
    far, close = [0.0, -20.0, 0.0, 0.0, 0.05, 0.0], [0.0, -2.0, 0.0, 0.0, 0.3, 0.0]  # the second cannot stop
    steps = [(5, close, Mode.TRACK),  # not a judged step (every 10)
             (10, close, Mode.STANDBY), (20, far, Mode.TRACK), (30, close, Mode.TRACK), (40, close, Mode.TRACK),
             (50, close, Mode.ABORT)]
    got, events = verdicts(monitor, steps)
    assert [(v.k, v.abort) for v in got] == [(10, False), (20, False), (30, True), (40, True), (50, False)]
    assert got[1].closest > 10 and got[2].closest < 0
    assert len(events) == 1 and events[0].startswith("abort ordered at t = 0.30 s: a retreat after 1 s would come")


def test_a_step_the_plant_sends_again_is_judged_once():
    """Lockstep sends a step again when its command is late; the estimator and the controller answer it again, and
    the monitor must not judge it twice (CI once counted 1851 verdicts in a 1850-step flight)."""
    monitor = AbortMonitor(LIMITS, N, THRUST, every=10)
    far = [0.0, -20.0, 0.0, 0.0, 0.05, 0.0]
    got, _ = verdicts(monitor, [(10, far, Mode.TRACK), (10, far, Mode.TRACK), (20, far, Mode.TRACK),
                                (10, far, Mode.TRACK), (30, far, Mode.TRACK)])
    assert [v.k for v in got] == [10, 20, 30]


def test_the_period_is_a_whole_number_of_command_holds():
    assert period_steps(0.01, 2) == 10 and period_steps(0.01, 3) == 9 and period_steps(1.0, 1) == 1


def retreating_machine():
    limits = ControllerLimits(thrust_limit=THRUST, stale_s=0.5, max_position_sigma=0.5, recover_s=1.0, max_gain=1e3)
    return ModeMachine(limits, np.zeros((3, 6)), lambda t: np.zeros(3), q=3, retreat=Retreat.of(LIMITS))


def test_an_abort_retreats_along_the_line_from_the_chief_then_holds_safe_until_resumed():
    m = retreating_machine()
    x = np.array([0.0, -2.0, 0.0, 0.0, 0.05, 0.0])  # closing at 0.05 m/s
    m.step(0.0, x, P_OK, 0.0, np.zeros(3))
    outcome = m.command("abort", 1.0)
    assert outcome.result == "accepted" and m.mode is Mode.ABORT and m.aborts == 1
    r = m.step(1.0, x, P_OK, 1.0, np.zeros(3))
    np.testing.assert_allclose(r.u, [0.0, -THRUST, 0.0])  # away from the chief, full thrust
    assert m.command("resume", 1.5).result == "temporarily_rejected"
    x_away = np.array([0.0, -2.1, 0.0, 0.0, -0.1, 0.0])  # moving away at the retreat's speed
    r = m.step(4.0, x_away, P_OK, 4.0, np.zeros(3))
    assert r.mode is Mode.SAFE and np.all(r.u == 0) and "retreat done" in r.events[0].text
    assert m.step(10.0, x_away, P_OK, 10.0, np.zeros(3)).mode is Mode.SAFE  # held: healthy is not enough
    assert m.command("resume", 10.0).result == "accepted"
    m.step(10.0, x_away, P_OK, 10.0, np.zeros(3))
    assert m.step(11.0, x_away, P_OK, 11.0, np.zeros(3)).mode is Mode.EXPLORE


def test_a_retreat_that_loses_its_estimate_burns_no_longer_than_twice_the_burn_it_needed():
    m = retreating_machine()
    x = np.array([0.0, -2.0, 0.0, 0.0, 0.05, 0.0])
    m.step(0.0, x, P_OK, 0.0, np.zeros(3))
    m.abort("test", 0.0)
    m.step(0.0, x, P_OK, 0.0, np.zeros(3))  # the line fixed: 0.15 m/s to gain at 0.05 m/s², 3 s
    assert m.step(5.9, None, None, None, None).mode is Mode.ABORT
    assert m.step(6.01, None, None, None, None).mode is Mode.SAFE


@pytest.mark.parametrize(("y", "mode"), [(-8.0, Mode.ABORT), (-12.0, Mode.SAFE)])
def test_a_fault_inside_the_escape_range_starts_the_retreat_and_outside_it_goes_safe(y, mode):
    """A stale estimate 8 m out (inside docking's 10 m): the approach is not to be resumed on it, so the
    retreat starts and SAFE is then held; 12 m out it is SAFE, handed back once healthy."""
    limits = ControllerLimits(thrust_limit=THRUST, stale_s=0.5, max_position_sigma=0.5, recover_s=1.0, max_gain=1e3)
    retreat = Retreat.of(msgspec.structs.replace(LIMITS, escape_range=10.0))
    m = ModeMachine(limits, np.zeros((3, 6)), lambda t: np.zeros(3), q=3, retreat=retreat)
    x = np.array([0.0, y, 0.0, 0.0, 0.05, 0.0])
    m.step(0.0, x, P_OK, 0.0, np.zeros(3))
    r = m.step(1.0, x, P_OK, 0.0, np.zeros(3))  # no measurement fused for 1 s
    assert r.mode is mode and m.operator_hold is (mode is Mode.ABORT)
    assert "no measurement for 1 s" in r.events[0].text


def test_an_uninitialised_estimate_is_not_where_the_escape_judges_the_deputy_to_be():
    """A restarted estimator's first estimate says x = 0 (the chief's centre) with a huge σ. 12 m out, that is SAFE
    on the σ, not the escape's retreat: the escape judges from the last healthy estimate (measured on
    fault-service-hang: the retreat at 180.46 s, "0 from the chief", before this)."""
    limits = ControllerLimits(thrust_limit=THRUST, stale_s=0.5, max_position_sigma=0.5, recover_s=1.0, max_gain=1e3)
    m = ModeMachine(limits, np.zeros((3, 6)), lambda t: np.zeros(3), q=3,
                    retreat=Retreat.of(msgspec.structs.replace(LIMITS, escape_range=10.0)))
    m.step(0.0, np.array([0.0, -12.0, 0.0, 0.0, 0.05, 0.0]), P_OK, 0.0, np.zeros(3))
    r = m.step(0.1, np.zeros(6), 1e12 * np.eye(6), 0.1, np.zeros(3))
    assert r.mode is Mode.SAFE and "position σ" in r.events[0].text


def test_without_a_retreat_an_abort_holds_safe_at_once():
    limits = ControllerLimits(thrust_limit=THRUST, stale_s=0.5, max_position_sigma=0.5, recover_s=1.0, max_gain=1e3)
    m = ModeMachine(limits, np.zeros((3, 6)), lambda t: np.zeros(3), q=3)
    m.step(0.0, np.zeros(6), P_OK, 0.0, np.zeros(3))
    assert m.command("abort", 1.0).reason == "SAFE, held until resume" and m.mode is Mode.SAFE


def lockstep_controller(every=10):
    timing = Timing(dt=0.01, hold=2, barrier_k=10**9, lockstep=True, relearn_window_s=10.0, barrier_timeout_s=1.0,
                    telemetry_every=10, abort_every=every, abort_lag=2 * every)
    eta = ExplorationSignal.sum_of_sines(axes=3, tones=2, band=(0.1, 1.0), peak=0.01, seed=1)
    return Controller(ModeMachine(retreating_machine().limits, np.zeros((3, 6)), eta, 3,
                                  retreat=Retreat.of(LIMITS)), timing, LIMIT_PARAMS)


def step_inputs(ctl, k, now=0.0):
    x = [0.0, -2.0, 0.0, 0.0, 0.0, 0.0]
    out = ctl.on_message("exostate", Exostate(k=k, t=0.01 * k, v=[1.0, 0.0, 0.0]), now)
    out2 = ctl.on_message("estimate", StateEstimate(k=k, t=0.01 * k, x=x, P=P_OK.ravel().tolist(), measured=True),
                          now)
    return [(m.k, Mode(m.mode)) for name, m in out.messages + out2.messages if name == "cmd/thrust"]


def verdict(k, abort):
    return AbortVerdict(k=k, t=0.01 * k, abort=abort, closest=-0.5 if abort else 5.0, mode=int(Mode.EXPLORE))


def test_lockstep_waits_for_each_verdict_two_periods_back_and_heeds_an_abort_at_that_step():
    ctl = lockstep_controller()
    for k in range(20):
        assert step_inputs(ctl, k) == [(k, Mode.EXPLORE)]  # the first two periods: no verdict is owed yet
    assert step_inputs(ctl, 20) == []  # waits for the verdict of step 0
    out = ctl.on_message("abort/verdict", verdict(0, False), 0.0)
    assert [(m.k, Mode(m.mode)) for name, m in out.messages if name == "cmd/thrust"] == [(20, Mode.EXPLORE)]
    ctl.on_message("abort/verdict", verdict(10, True), 0.0)  # heard early; heeded at step 30, not before
    for k in range(21, 30):
        assert step_inputs(ctl, k) == [(k, Mode.EXPLORE)]
    assert step_inputs(ctl, 30) == [(30, Mode.ABORT)]


def test_a_silent_monitor_holds_a_step_no_longer_than_the_timeout_and_a_restart_owes_nothing_older():
    ctl = lockstep_controller()
    for k in range(100, 120):  # a controller (re)started at step 100 owes no verdict of the steps before it
        assert step_inputs(ctl, k) == [(k, Mode.EXPLORE)]
    assert step_inputs(ctl, 120, now=50.0) == []
    out = ctl.tick(50.0 + VERDICT_TIMEOUT_S)
    assert [m.k for name, m in out.messages if name == "cmd/thrust"] == [120]
    assert any("no verdict from the abort monitor on step 100" in e.text for e in out.events)


@pytest.mark.parametrize(("change", "why"), [
    ({"retreat_speed": 0.0}, "safety.abort needs a safety.retreat_speed"),
    ({"keep_out_radius": 0.0}, "safety.abort needs a safety.keep_out_radius"),
    ({"abort_reaction_s": 0.2}, "safety.abort_reaction_s must be at least 0.3 s"),
    ({"abort": False, "retreat_speed": 0.0, "escape_range": 5.0}, "safety.escape_range needs a safety.retreat_speed"),
])
def test_an_abort_monitor_that_cannot_guard_is_refused_with_a_reason(change, why):
    assert msgspec.structs.replace(LIMITS, **change).check().startswith(why)


def test_the_monitor_is_fed_the_estimate_and_the_command_of_the_steps_it_judges_alone():
    """The estimator and the controller send abort/estimate and abort/command one step a period, the steps the
    monitor judges (every step's, judged one in ten, was most of its cost); without a monitor, nothing."""
    from deploy.scenario import derive, load_scenario
    from deploy.scenario.configs import service_configs
    from services.estimator.spec import build_stream

    s = load_scenario("docking")
    cfg = service_configs(s, steps=10)
    assert cfg.abort_monitor.every == cfg.estimator.abort_every == cfg.controller.abort_every == 10
    assert service_configs(derive(s, {"safety.abort": False}), steps=10).estimator.abort_every == 0
    stream, fed = build_stream(cfg.estimator), []
    for k in range(25):
        position = [1.0, -30.0, 0.5] if k % s.sensor_every == 0 else None
        out = stream.on_measurement(Measurement(k=k, t=0.01 * k, position=position, thrust_prev=[0.0, 0.0, 0.0]))
        fed += [m.k for name, m in out.messages if name == "abort/estimate"]
        if k % cfg.estimator.publish_every == 0:  # lockstep: a command step (configs.command_steps)
            assert out.messages[0][0] == "estimate"  # the controller's, first: the critical path
        else:
            assert "estimate" not in dict(out.messages)
    assert fed == [0, 10, 20]
    ctl, commands = lockstep_controller(), []
    for k in range(20):
        out = ctl.on_message("exostate", Exostate(k=k, t=0.01 * k, v=[1.0, 0.0, 0.0]), 0.0)
        out2 = ctl.on_message("estimate", StateEstimate(k=k, t=0.01 * k, x=[0.0, -2.0, 0.0, 0.0, 0.0, 0.0],
                                                        P=P_OK.ravel().tolist(), measured=True), 0.0)
        sent = dict(out.messages + out2.messages)
        if "abort/command" in sent:
            assert sent["abort/command"] == sent["cmd/thrust"]  # the very command the plant is given
            commands.append(sent["abort/command"].k)
    assert commands == [0, 10]


def test_a_rangefinder_that_disagrees_with_the_estimate_three_periods_in_a_row_orders_the_retreat_once():
    """With a rangefinder (σ 1 cm) a step is judged once its range is in too. The estimate 20 m out, σ 1 cm per
    axis: ranges 1 cm off agree (1σ); 10 cm off (7σ of the combined 1.4 cm) disagree, and the third such period in a
    row orders the retreat, once, saying why; one that agrees starts the count again. Without one, the monitor
    waits for no range and never speaks of it."""
    from bus_schema.messages import Range

    far = [0.0, -20.0, 0.0, 0.0, 0.05, 0.0]
    monitor = AbortMonitor(LIMITS, N, THRUST, every=10, range_sigma=0.01)
    P = (1e-4 * np.eye(6)).reshape(-1).tolist()
    offsets = {10: 0.01, 20: 0.1, 30: 0.1, 40: -0.01, 50: 0.1, 60: 0.1, 70: 0.1, 80: 0.1}
    got, events = [], []
    for k, off in offsets.items():
        est = StateEstimate(k=k, t=k * 0.01, x=far, P=P, measured=True)
        cmd = ThrustCommand(k=k, t=k * 0.01, u=[0.0, 0.0, 0.0], mode=int(Mode.TRACK))
        assert not monitor.on_message("abort/estimate", est).messages
        assert not monitor.on_message("abort/command", cmd).messages  # the range of the step is not in yet
        out = monitor.on_message("range", Range(k=k, t=k * 0.01, range=20.0 + off))
        got += [m for _, m in out.messages]
        events += [e.text for e in out.events]
    assert [v.k for v in got if v.abort] == [70] and got[-1].reason == ""
    assert len(events) == 1 and "the rangefinder says 20.1 from the chief, the estimate 20: 0.1 apart" in events[0]
    assert "periods in a row" in got[6].reason
    plain = AbortMonitor(LIMITS, N, THRUST, every=10)
    seen, _ = verdicts(plain, [(10, far, Mode.TRACK)])
    assert len(seen) == 1 and seen[0].reason == ""
