"""Run-time assurance in flight (in-process, the same cores as the bus): docking-assured keeps every constraint it
enforces and docks; the same flight without the filter breaks the speed limit, so the expectation can fail."""

from __future__ import annotations

import numpy as np
import pytest

from deploy.analysis.closed_loop import fly_mission
from deploy.scenario import load_scenario
from deploy.scenario.load import derive

pytestmark = pytest.mark.xdist_group("safety")


@pytest.fixture(scope="module")
def flights():
    s = load_scenario("docking-assured")
    return fly_mission(s), fly_mission(derive(s, {"safety.enabled": False}))


def test_with_the_filter_every_enforced_constraint_holds_on_the_truth_and_the_deputy_docks(flights):
    on, _off = flights
    assert on["passed"], [e for e in on["expectations"] if not e["passed"]]
    for name in ("keep_out", "corridor", "speed"):
        c = on["safety"]["constraints"][name]
        assert c["violated_steps"] == 0 and c["min_margin"] >= 0
    assert on["safety"]["intervened_steps"] > 0 and on["log"]["intervened"].sum() == on["safety"]["intervened_steps"]
    assert any("safety filter engaged" in e and "speed" in e for e in on["events"])


def test_without_it_the_learned_approach_breaks_the_speed_limit(flights):
    _on, off = flights
    failed = {e["name"]: e["observed"] for e in off["expectations"] if not e["passed"]}
    assert list(failed) == ["within the speed limit"] and "violated at" in failed["within the speed limit"]
    assert off["safety"]["intervened_steps"] == 0 and not off["log"]["intervened"].any()


def test_the_filter_leaves_the_learning_alone_and_costs_time_not_fuel(flights):
    """It engages only once tracking begins (exploration stays inside every limit here), so both flights learn
    the same gains; capping the speed makes the approach longer and, here, cheaper in delta-v."""
    on, off = flights
    assert on["K"] == off["K"] and on["L"] == off["L"]
    first = int(np.argmax(on["log"]["intervened"]))
    assert on["log"]["mode"][first] == 2  # TRACK
    assert on["docked_at_s"] > off["docked_at_s"] and on["delta_v"] < off["delta_v"]


def test_exploring_at_the_thrust_limit_next_to_the_chief_stays_in_the_corridor_and_learns_as_well():
    """exploration-near: without the filter the exploration leaves the corridor and breaks the speed limit; with
    it neither, the filter changes thousands of exploring steps' commands (measured 3,698), and the gains are
    learned as accurately."""
    s = load_scenario("exploration-near")
    on, off = fly_mission(s), fly_mission(derive(s, {"safety.enabled": False}))
    assert on["passed"], [e for e in on["expectations"] if not e["passed"]]
    failed = {e["name"] for e in off["expectations"] if not e["passed"]}
    assert failed == {"inside the corridor within its range", "within the speed limit"}
    explored = on["log"]["intervened"] & (on["log"]["mode"] == 1)  # EXPLORE
    assert explored.sum() > 3500
    for g in ("K", "L"):  # measured: K 3.65e-7 both, L 6.047e-5 against 6.049e-5
        assert on["relative_errors"][g] < 1.01 * off["relative_errors"][g]



def test_a_thruster_stuck_open_toward_the_chief_hits_it_without_assurance():
    """fault-thruster-leak's negative beyond the one every fault scenario has (neither the bound nor the escape:
    2.8 cm inside): with no assurance at all (no filter, no monitor, no escape) the push takes the deputy to
    0.14 m from the chief's centre (measured), the keep-out sphere being 1.5 m."""
    s = derive(load_scenario("fault-thruster-leak"),
               {"safety.enabled": False, "safety.abort": False, "safety.escape_range": 0.0})
    r = fly_mission(s)
    assert r["safety"]["constraints"]["keep_out"]["min_margin"] < -1.3 and r["safety"]["retreat_at_s"] is None
