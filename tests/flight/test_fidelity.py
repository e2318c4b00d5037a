"""The fidelity of whole flights in one process, pinned where the learner stands (issue 15): on docking, with the
estimator carrying the unknown acceleration, the learner extracts from the smoothed window what a least-squares
fit does; where the estimator's own model is wrong, both inherit its error and lose to the nominal model."""

from __future__ import annotations

from deploy.analysis.closed_loop import fly_mission
from deploy.scenario import derive, load_scenario


def test_on_docking_the_learner_matches_identification_from_the_same_window():
    """Measured: learned K 3.0e-7, L 8.5e-5; identified K 3.0e-7, L 8.5e-5; no model K 6.2e-4, L 1.3e-2 (before the
    estimator carried the unknown disturbance: learned K 3.1e-5, L 1.5e-3, identified 7× better)."""
    r = fly_mission(load_scenario("docking"))
    f = r["fidelity"]
    learned, identified = f["learned"], f["identified"]
    assert r["estimator"]["within_3sigma"] > 0.99  # measured 99.68 % over the 300 s run
    assert learned["K_rel_fro"] < 5e-7 and learned["L_rel_fro"] < 1.2e-4
    assert learned["K_rel_fro"] < 2 * identified["K_rel_fro"] and learned["L_rel_fro"] < 2 * identified["L_rel_fro"]
    assert learned["L_rel_fro"] < f["no_model"]["L_rel_fro"] / 100


def test_where_the_estimators_model_is_wrong_the_learner_loses_to_the_nominal_model():
    """fault-mean-motion-error: learned L 3.5e-3 against the true plant's optimum, identified 3.5e-3, nominal 2.6e-3.
    The estimator holds the wrong mean motion and its smoother pulls the window toward it."""
    f = fly_mission(load_scenario("fault-mean-motion-error"))["fidelity"]
    assert f["learned"]["L_rel_fro"] > 1.2 * f["nominal"]["L_rel_fro"]
    assert abs(f["learned"]["L_rel_fro"] / f["identified"]["L_rel_fro"] - 1) < 0.05
    assert f["nominal"]["L_rel_fro"] > 1e-3  # the nominal model is wrong here: its optimum is not the plant's


def test_the_papers_scenario_flown_from_noisy_measurements_learns_and_docks():
    """paper (10 cm at 20 Hz, km units): measured learned K 1.3e-7, L 1.4e-5, identified 1.2e-7, 1.4e-5, docked at
    144.6 s (before the estimator's disturbance model: K 3.2e-2, L 0.36, not docked)."""
    r = fly_mission(load_scenario("paper"))
    f = r["fidelity"]
    assert r["docked"]
    assert r["estimator"]["within_3sigma"] > 0.99  # measured 99.17 % (74 % with no disturbance model)
    assert f["learned"]["K_rel_fro"] < 3e-7 and f["learned"]["L_rel_fro"] < 3e-5
    assert f["learned"]["L_rel_fro"] < 2 * f["identified"]["L_rel_fro"]


def test_on_the_approach_learning_beats_the_design_without_a_model_where_the_orbit_matters():
    """approach (R = 1e10, poles at a few n̄, a 1200 s window): measured learned K 2.5e-5, L 1.4e-3; identified
    2.3e-5, 5.8e-4 (the learner 2.5× behind in L: issue 15's 2× not met here); no model 9.1e-2, 0.53 (so 3,600×
    and 370× closer); docked at 4,849 s."""
    r = fly_mission(load_scenario("approach"))
    f = r["fidelity"]
    learned, identified, no_model = f["learned"], f["identified"], f["no_model"]
    assert r["docked"]
    # measured 99.98 %: the navigation filter lets the modes drift, the learner's smoother holds them (50.7 % when
    # one filter served both)
    assert r["estimator"]["within_3sigma"] > 0.999
    assert no_model["K_rel_fro"] > 0.05 and no_model["L_rel_fro"] > 0.05  # the orbit matters here
    for G in ("K_rel_fro", "L_rel_fro"):
        assert learned[G] < no_model[G] / 100
    assert learned["K_rel_fro"] < 1.3 * identified["K_rel_fro"] and learned["L_rel_fro"] < 3 * identified["L_rel_fro"]


def test_learning_through_a_kinematic_estimator_is_flagged_not_silently_wrong():
    """With estimator.model = "kinematic" the smoother imposes a double integrator on the window and the learner
    learns that model's gains (measured: K 6.2e-4 from the optimum, no_model's 6.2e-4). The estimator's innovations
    fail their χ² test (2.72 per degree of freedom against a bound of 1.12), and the learner says so with the
    release; the nominal estimator's (0.99) passes."""
    kinematic = fly_mission(derive(load_scenario("docking"), {"estimator.model": "kinematic"}))
    f = kinematic["fidelity"]
    assert abs(f["learned"]["K_rel_fro"] / f["no_model"]["K_rel_fro"] - 1) < 0.05  # it learned the smoother's model
    flagged = [e for e in kinematic["events"] if "does not fit the vehicle" in e]
    assert len(flagged) == 1 and "2.72 per degree of freedom" in flagged[0]
    nominal = fly_mission(load_scenario("docking"))
    assert not [e for e in nominal["events"] if "does not fit the vehicle" in e]
