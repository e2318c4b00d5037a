"""The fidelity of whole flights in one process, pinned where the learner stands (issue 15): on docking, with the
estimator carrying the unknown acceleration, the learner extracts from the smoothed window what a least-squares
fit does; where the estimator's mean motion is wrong, it refits it to the window and the learner beats the nominal
model; with the refit off both inherit the estimator's error and lose to it."""

from __future__ import annotations

import numpy as np

from deploy.analysis.closed_loop import fly_mission
from deploy.scenario import derive, load_scenario


def test_on_docking_the_learner_matches_identification_from_the_same_window(docking_flight):
    """Measured: learned K 3.0e-7, L 8.5e-5; identified K 3.0e-7, L 8.5e-5; no model K 6.2e-4, L 1.3e-2 (before the
    estimator carried the unknown disturbance: learned K 3.1e-5, L 1.5e-3, identified 7× better)."""
    r = docking_flight
    f = r["fidelity"]
    learned, identified = f["learned"], f["identified"]
    assert r["estimator"]["within_3sigma"] > 0.99  # measured 99.68 % over the 300 s run
    assert learned["K_rel_fro"] < 5e-7 and learned["L_rel_fro"] < 1.2e-4
    assert learned["K_rel_fro"] < 2 * identified["K_rel_fro"] and learned["L_rel_fro"] < 2 * identified["L_rel_fro"]
    assert learned["L_rel_fro"] < f["no_model"]["L_rel_fro"] / 100


def test_where_the_estimators_model_is_wrong_it_refits_the_mean_motion_and_the_learner_beats_the_nominal_model(flown):
    """fault-mean-motion-error (true mean motion 1.2× the nominal): the learning window fails the refit's χ² test of
    the innovations (1.108 per degree of freedom over 1,201 measurements, beyond its 3σ bound 1.071; 1.18 without
    the safety filter, whose bent exploration shows the error less), the estimator fits the mean motion to it by
    maximum likelihood (measured 1.179× the nominal, 1.186× without the filter: the likelihood is flat within
    ~1.5 % over a 120 s window) and smooths it anew. Measured: learned K 1.4e-5, L 3.1e-4 from the true plant's
    optimum, nominal 1.3e-4, 2.6e-3 (9.3× and 8.3×; 13.6× and 11× without the filter).
    With the refit off, the smoother pulls the window to the nominal model and the learner loses to it (L 3.5e-3)."""
    s = load_scenario("fault-mean-motion-error")
    r = flown("fault-mean-motion-error")
    f = r["fidelity"]
    for G in ("K_rel_fro", "L_rel_fro"):
        assert f["learned"][G] < f["nominal"][G] / 8
    refits = [e for e in r["events"] if "smoothed at the mean motion it fitted" in e]
    assert len(refits) == 1
    fitted = float(refits[0].split("fitted to its data, ")[1].split(" ")[0])
    assert abs(fitted / (1.2 * s.orbit.mean_motion) - 1) < 0.02
    assert not [e for e in r["events"] if "does not fit the vehicle" in e]  # the refitted window passes its test
    off = fly_mission(derive(s, {"estimator.refit_mean_motion": False}), duration_s=135.0)["fidelity"]  # released
    assert off["learned"]["L_rel_fro"] > 1.2 * off["nominal"]["L_rel_fro"]
    assert abs(off["learned"]["L_rel_fro"] / off["identified"]["L_rel_fro"] - 1) < 0.05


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
    """approach (R = 1e10, poles at a few n̄, a 1200 s window, the estimator holding the orbit's J2): measured
    learned K 7.61e-7, L 3.46e-4; identified 6.33e-7, 1.99e-4 (the learner 1.20× and 1.74× its error); no model
    9.1e-2, 0.53 (so 1.2e5× and 1,540× closer); docked at 4,845 s. The learner's generalised least squares
    (learning.whiten = "ar1") is what keeps it within 2× of identification: with ordinary least squares ("none")
    the same window learned L 1.62e-3, 8.1× behind. (With the plain CW estimator: learned K 2.42e-5, L 2.19e-4,
    identified 2.34e-5, 5.76e-4.)"""
    s = load_scenario("approach")
    r = fly_mission(s)
    f = r["fidelity"]
    learned, identified, no_model = f["learned"], f["identified"], f["no_model"]
    assert r["docked"]
    # measured 99.98 %: the navigation filter lets the modes drift, the learner's smoother holds them (50.7 % when
    # one filter served both)
    assert r["estimator"]["within_3sigma"] > 0.999
    assert no_model["K_rel_fro"] > 0.05 and no_model["L_rel_fro"] > 0.05  # the orbit matters here
    for G in ("K_rel_fro", "L_rel_fro"):
        assert learned[G] < no_model[G] / 1000
    assert learned["K_rel_fro"] < 1.3 * identified["K_rel_fro"] and learned["L_rel_fro"] < 1.9 * identified["L_rel_fro"]
    ordinary = fly_mission(derive(s, {"learning.whiten": "none"}), duration_s=1260.0)["fidelity"]  # to the release
    assert ordinary["identified"] == identified  # the same window
    assert ordinary["learned"]["L_rel_fro"] > 6 * identified["L_rel_fro"]


def test_learning_through_a_kinematic_estimator_is_flagged_not_silently_wrong(docking_flight):
    """With estimator.model = "kinematic" the smoother imposes a double integrator on the window and the learner
    learns that model's gains (measured: K 6.2e-4 from the optimum, no_model's 6.2e-4). The estimator's innovations
    fail their χ² test (2.4 per degree of freedom over 1,095 measurements against a bound of 1.12; 2.72 without the
    safety filter, which bends the exploration off the chief), and the learner says so with the release; the
    nominal estimator's (0.99) passes."""
    # to just past the release at 130 s: what is judged here is the release (the whole flight's is the same)
    kinematic = fly_mission(derive(load_scenario("docking"), {"estimator.model": "kinematic"}), duration_s=135.0)
    f = kinematic["fidelity"]
    assert abs(f["learned"]["K_rel_fro"] / f["no_model"]["K_rel_fro"] - 1) < 0.05  # it learned the smoother's model
    flagged = [e for e in kinematic["events"] if "does not fit the vehicle" in e]
    assert len(flagged) == 1 and "2.4 per degree of freedom" in flagged[0]
    assert not [e for e in kinematic["events"] if "mean motion it fitted" in e]  # no mean motion to fit
    assert not [e for e in docking_flight["events"] if "does not fit the vehicle" in e or "mean motion it fitted" in e]


def test_a_refit_lets_the_navigation_filter_answer_meanwhile_and_then_catches_up():
    """The mean-motion search runs without the stream's lock; measurements that arrive meanwhile are filtered by the
    old filter, and the refitted one is fed them before it takes over: afterwards it is the filter a fresh stream at
    the fitted mean motion would be, fed everything."""
    from bus_schema.messages import Measurement
    from deploy.scenario.configs import service_configs
    from services.estimator.spec import build_stream
    from sim_bridge.plant.spec import build as build_plant
    from sim_bridge.plant.spec import change_dynamics

    s = load_scenario("fault-mean-motion-error")
    cfg = service_configs(s, steps=7000)
    plant, sensor, faults = build_plant(cfg.plant)
    stream = build_stream(cfg.estimator)
    messages = []
    u_prev = np.zeros(3)
    for k in range(7000):  # a slow sinusoidal exploration through thrust, positions at the sensor's rate
        z = faults.measure(k * s.dt, sensor.measure(k, plant.x))
        messages.append(Measurement(k=k, t=k * s.dt, position=None if z is None else z.tolist(),
                                    thrust_prev=u_prev.tolist()))
        u = 0.02 * np.sin(2 * np.pi * k * s.dt / np.array([37.0, 23.0, 17.0]))
        change_dynamics(plant, cfg.plant.dynamics_changes)  # the true mean motion, 1.2× the nominal
        plant.step(u)
        u_prev = u
    for m in messages[:6000]:
        stream.on_measurement(m)

    class ArrivingMeanwhile:
        """A lock whose second taking (after the search) finds the last 1000 measurements filtered meanwhile."""
        taken = 0

        def __enter__(self):
            self.taken += 1
            if self.taken == 2:
                for m in messages[6000:]:
                    stream.on_measurement(m)

        def __exit__(self, *exc):
            return False

    window = stream.smoothed(1000, 5999, ArrivingMeanwhile())
    assert window.refitted and abs(window.mean_motion / (1.2 * s.orbit.mean_motion) - 1) < 0.02
    assert stream.estimator.k == 6999
    fresh = build_stream(service_configs(derive(s, {"orbit.mean_motion": window.mean_motion}), steps=7000).estimator)
    for m in messages:
        fresh.on_measurement(m)
    np.testing.assert_allclose(stream.estimator.kf.x, fresh.estimator.kf.x, rtol=0, atol=1e-12)


def test_where_explicit_value_iteration_cannot_follow_the_flow_the_linearly_implicit_step_does():
    """A wide approach (run 0 of `adpdock montecarlo approach --disperse wide`): R = 6.3e11, a lightly damped loop.
    Explicit Euler on the data's Riccati flow oscillated about |P| ≈ 2e9 for its 100,000 evaluations (residual 25 %)
    and the controller refused the unconverged release; now it is given 10,000 and the A-stable step from P0
    converges in 50 steps. Measured: learned K 2.1e-4, L 0.29 % from the optimum (identified from the same window:
    4.0e-6, 7.0e-5: the learner is 41× behind it in L here). With the plain CW estimator, whose missing J2 the
    smoother folded into the drag, it learned K 0.64 %, L 1.8 % (identified 9.3e-5, 1.4e-3)."""
    from deploy.analysis.montecarlo import Wide, dispersion

    s = load_scenario("approach")
    r = fly_mission(derive(s, {**dispersion(s, 1, 0, Wide()), "run.duration_s": 1400.0}))
    published = [e for e in r["events"] if "gains v1 published" in e]
    assert len(published) == 1 and "linearly-implicit steps" in published[0], r["events"]
    assert "explicit Euler stopped at the cap of 10000 evaluations" in published[0]
    assert not [e for e in r["events"] if "refused" in e]
    learned = r["fidelity"]["learned"]
    assert learned["K_rel_fro"] < 3e-4 and learned["L_rel_fro"] < 3.5e-3


def test_a_window_whose_disturbance_the_sensor_leaves_uncertain_grows_until_its_gains_can_be_released():
    """A wide approach (run 38 of `adpdock montecarlo approach --disperse wide`: 1 Hz, σ 9.3 cm, the drag 0.9×):
    over the 1200 s window the smoother's drag was 1.1e-7 m/s² off, which alone moves L by 2.58 %, and the learned L
    was 2.58 % off (identified from the same window: 2.58 %; measured with the plain CW estimator). The learner's
    confidence says L ± 1.9 % (1σ), beyond learning.extend_uncertainty (0.5 %): the window grows to 2400 s, and
    the gains released on it carry ± 0.4 %. Measured: learned L 0.288 % (identified 0.287 %). Without run-time
    assurance it docked at 5,329 s of the run's 6,118 s; with it (approach's default) it ends 0.22 m from the port,
    not docked: the filter bent its drift off the chief from 4,051 to 4,399 s."""
    from deploy.analysis.montecarlo import Wide, dispersion

    s = load_scenario("approach")
    r = fly_mission(derive(s, dispersion(s, 1, 38, Wide())), duration_s=2420.0)  # to just past the release
    grown = [e for e in r["events"] if "grows to steps" in e]
    assert len(grown) == 1 and "uncertain by 1.9 % (1σ), beyond learning.extend_uncertainty 0.5 %" in grown[0]
    assert "grows to steps 200..48200 (2400 s of data)" in grown[0]
    published = [e for e in r["events"] if "gains v1 published" in e]
    assert len(published) == 1 and "L uncertain by 0.4 % (1σ)" in published[0]
    assert r["release"]["window_s"] == 2400.0 and 0.0038 < r["release"]["L_uncertainty"] < 0.0042  # measured 0.402 %
    learned = r["fidelity"]["learned"]
    assert learned["L_rel_fro"] < 0.0033
    assert learned["L_rel_fro"] < 1.02 * r["fidelity"]["identified"]["L_rel_fro"]
