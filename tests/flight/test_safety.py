"""Run-time assurance in flight (in-process, the same cores as the bus): docking keeps every constraint it
enforces and docks; the same flight without the filter breaks the speed limit and, exploring, passive safety, so
the expectations can fail."""

from __future__ import annotations

import pytest

from deploy.analysis.closed_loop import fly_mission
from deploy.scenario import load_scenario
from deploy.scenario.load import derive

pytestmark = pytest.mark.xdist_group("safety")


@pytest.fixture(scope="module")
def flights(docking_flight):
    return docking_flight, fly_mission(derive(load_scenario("docking"), {"safety.enabled": False}))


def test_with_the_filter_every_enforced_constraint_holds_on_the_truth_and_the_deputy_docks(flights):
    on, _off = flights
    assert on["passed"], [e for e in on["expectations"] if not e["passed"]]
    for name in ("keep_out", "corridor", "speed", "passive_safety"):
        c = on["safety"]["constraints"][name]
        assert c["violated_steps"] == 0 and c["min_margin"] >= 0
    assert on["safety"]["intervened_steps"] > 0 and on["log"]["intervened"].sum() == on["safety"]["intervened_steps"]
    assert any("safety filter engaged" in e and "speed" in e for e in on["events"])


def test_without_it_the_learned_approach_breaks_the_speed_limit_and_the_exploration_passive_safety(flights):
    _on, off = flights
    failed = {e["name"]: e["observed"] for e in off["expectations"] if not e["passed"]}
    assert list(failed) == ["within the speed limit", "passively safe outside the corridor"]
    assert all("violated at" in observed for observed in failed.values())
    passive = off["safety"]["constraints"]["passive_safety"]  # measured: 312 steps from 57.9 s, 0.76 m inside
    assert passive["violated_steps"] > 250 and passive["first_violation_s"] < 60.0
    assert off["safety"]["intervened_steps"] == 0 and not off["log"]["intervened"].any()


def test_the_filter_bends_a_few_exploring_steps_learns_as_well_and_costs_time_not_fuel(flights):
    """While exploring it changes only commands whose drift would enter the sphere, by at most a few 1e-4 m/s²
    against the tones' 0.04 (measured 1,160 of 13,000 steps, first at 16.5 s), and the gains are learned as
    accurately (K 3.649e-7 against 3.643e-7, L 6.0485e-5 against 6.0487e-5); capping the speed makes the
    approach longer and, here, cheaper in delta-v."""
    on, off = flights
    exploring = on["log"]["mode"] == 1  # EXPLORE
    changed = on["log"]["intervened"] & exploring
    assert 1000 < changed.sum() < 1300 and exploring.sum() == 13000
    for g in ("K", "L"):
        assert on["relative_errors"][g] < 1.01 * off["relative_errors"][g]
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
