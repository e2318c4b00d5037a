"""Adaptive for real: the thrust-loss scenario on real processes over Zenoh. The learner sees the plant change in its
own prediction, asks to re-learn, and the new gains, learned without the changed model, match the changed plant's
oracle and come in without a jump in thrust."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bus_schema.messages import Event, GainSet, OperatorCommand
from bus_schema.runtime import BusConfig, Node
from deploy.run.processes import free_port
from deploy.scenario import load_scenario
from tests.support import fly, wait_until

pytestmark = pytest.mark.xdist_group("relearn")  # make test: one worker builds its module-scoped fixture once


@pytest.fixture(scope="module")
def thrust_loss(tmp_path_factory):
    """The thrust-loss run, with an operator on the bus asking the controller what an operator may (the same
    controller/command the learner asks to re-learn): (scenario, summary, the operator's answers)."""
    s = load_scenario("thrust-loss")
    port = free_port()
    thread, result = fly(s, runs_dir=tmp_path_factory.mktemp("runs"), hub_port=port)
    releases: list[GainSet] = []
    detected: list[Event] = []
    with Node("operator", "deputy", BusConfig(connect=(f"tcp/127.0.0.1:{port}",)), quiet=True) as operator:
        operator.subscribe("gains", GainSet, releases.append)
        operator.subscribe("events", Event, lambda e: detected.append(e) if "plant change" in e.text else None)
        wait_until(lambda: releases or not thread.is_alive(), 120, "gains v1")
        resume = operator.query("controller/command", OperatorCommand(command="resume", source="test"), 5.0)
        wait_until(lambda: detected or not thread.is_alive(), 120, "the learner to see the change")
        relearn = operator.query("controller/command", OperatorCommand(command="relearn", source="test"), 5.0)
    thread.join(timeout=180)
    assert not thread.is_alive() and "error" not in result, result.get("error")
    return s, result, {"resume": resume, "relearn": relearn}


def test_the_change_is_detected_and_the_relearned_gains_are_the_changed_plant_s(thrust_loss):
    s, r, _ = thrust_loss
    fault = s.faults[0].at
    rl = r["relearn"]
    assert set(rl) >= {"K", "L", "reference", "detected_at_s", "swapped_at_s"}
    # from 5 s checks: 100 s after the loss under the safety filter, whose speed-capped approach shows it less
    # (measured 250.0 s; 170.0 s without the filter)
    assert fault < rl["detected_at_s"] <= fault + 100.0
    assert rl["swapped_at_s"] >= rl["detected_at_s"] + s.learning.relearn_duration_s - 0.1
    assert rl["relative_errors"]["K"] < 0.01 and rl["relative_errors"]["L"] < 0.01  # the 1 %
    assert rl["versions"] == [1, 2] and r["passed"], r["expectations"]
    # the change matters: the changed plant's optimum is far more than 1 % from the healthy one's
    changed, healthy = np.array(rl["reference"]["K"]), np.array(r["reference"]["K"])
    assert np.linalg.norm(changed - healthy) / np.linalg.norm(healthy) > 0.05


def test_the_new_gains_cost_what_the_oracle_costs_and_the_old_ones_more(thrust_loss):
    costs = thrust_loss[1]["relearn"]["costs"]
    assert costs["new"]["cost"] == pytest.approx(costs["oracle"]["cost"], rel=1e-4)
    assert costs["old"]["cost"] > costs["new"]["cost"] and costs["nominal_model"]["cost"] > costs["new"]["cost"]
    # the old L tracks the port with a steady error; the new one almost not
    assert costs["old"]["tracking_error_gain"] > 20 * costs["new"]["tracking_error_gain"]


def test_no_jump_in_thrust_when_the_relearn_starts_or_its_gains_come_in(thrust_loss):
    s, r, _ = thrust_loss
    rec = np.load(Path(r["run_dir"]) / "record.npz")
    t, du = rec["t"], np.abs(np.diff(rec["u"], axis=0)).max(axis=1)

    def largest_step_near(when):
        near = np.abs(t[1:] - when) < 0.1
        return du[near].max()

    rl = r["relearn"]
    assert largest_step_near(rl["detected_at_s"]) < 2e-3 and largest_step_near(rl["swapped_at_s"]) < 2e-3
    # the teeth: the first gains (nothing held before them) take over at once, a jump of most of the limit
    assert largest_step_near(s.window_steps()[1] * s.dt) > 10 * 2e-3


def test_an_operator_on_the_bus_is_answered_by_the_same_mode_machine(thrust_loss):
    """resume with nothing aborted is denied; a re-learn while the learner's window is open is turned away."""
    answers = thrust_loss[2]
    assert answers["resume"].result == "denied", answers["resume"]
    assert answers["relearn"].result == "temporarily_rejected" and "already open" in answers["relearn"].reason


def test_the_in_process_runner_watches_and_relearns_like_the_bus_bit_for_bit(thrust_loss):
    """The in-process runner flies the same window learner and controller cores, and the lockstep controller
    waits at each of the learner's value checks (check_k), so the re-learn the learner asks for opens at the same
    step on the bus: the two records are equal bit for bit, the re-learned gains too, and all four expectations
    pass. (Without that barrier the bus window opened wherever the controller was when the query came; before
    the window learner was shared, the in-process run had no monitor and failed two expectations.)"""
    from deploy.analysis.closed_loop import fly_mission

    s, bus, _ = thrust_loss
    r = fly_mission(s)
    assert r["passed"] and len(r["expectations"]) == 4, r["expectations"]
    record = np.load(Path(bus["run_dir"]) / "record.npz")
    np.testing.assert_array_equal(record["x"], r["log"]["x"])
    np.testing.assert_array_equal(record["u"], r["log"]["u"])
    rl, brl = r["relearn"], bus["relearn"]
    assert rl["versions"] == [1, 2] and rl["detected_at_s"] == brl["detected_at_s"]
    assert rl["K"] == brl["K"] and rl["L"] == brl["L"]
    # the same swap: a bus node stamps its events with the step it last commanded, the in-process runner with
    # the step it flies, up to a command's hold later
    assert 0 <= rl["swapped_at_s"] - brl["swapped_at_s"] <= s.learning.samples_per_command * s.dt * (1 + 1e-9)
    assert rl["relative_errors"]["K"] < 0.01 and rl["relative_errors"]["L"] < 0.01
