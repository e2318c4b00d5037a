"""The nonlinear truth: two bodies about an oblate Earth. Its invariants hold to the integrator's tolerance, its
Hill-frame state agrees with the linear model where that model is valid, and the model-free learner docks on it."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from deploy.analysis.closed_loop import fly_mission
from deploy.scenario import ScenarioError, derive, load_scenario, orbit_of
from sim_bridge.model import OutputRegulationModel
from sim_bridge.nonlinear import Orbit, TwoBodyPlant, energy, from_hill, rhs, to_hill
from sim_bridge.plant.core import Plant

pytestmark = pytest.mark.xdist_group("nonlinear")  # make test: one worker builds its module-scoped fixture once


@pytest.fixture(scope="module")
def docking():
    s = load_scenario("docking")
    return s, Orbit(*orbit_of(s))


def test_energy_and_polar_angular_momentum_are_conserved_without_thrust(docking):
    """J2 is axisymmetric and static: each body's energy (with the J2 potential) and h_z stay constant. Over a
    third of an orbit of 1 s steps, both to 1e-12 relative, for the chief and for the deputy 30 m away."""
    s, orbit = docking
    m = s.model()
    quiet = OutputRegulationModel(A=m.A, B=m.B, C=m.C, D=np.zeros_like(m.D), E=m.E, F=m.F)
    plant = TwoBodyPlant(quiet, orbit, 1.0, s.x0, s.v0)

    def invariants():
        deputy = plant.chief + plant.offset
        return [(energy(b, orbit), np.cross(b[:3], b[3:])[2]) for b in (plant.chief, deputy)]

    start = invariants()
    for _ in range(1800):
        plant.step(np.zeros(3))
    for (e0, h0), (e1, h1) in zip(start, invariants(), strict=True):
        assert abs(e1 - e0) <= 1e-12 * abs(e0) and abs(h1 - h0) <= 1e-12 * abs(h0)
    assert np.linalg.norm(plant.chief[:3]) == pytest.approx(orbit.radius, rel=2e-3)  # J2 keeps it near-circular


def test_the_fixed_step_follows_a_tight_adaptive_solver(docking):
    """Ten seconds of thrusting at 100 Hz: the RK4 truth against scipy's DOP853 at rtol 1e-13 on the same
    equations, step by step: measured here 3.6e-14 m apart on the 30 m offset (the chief 1e-18 of its radius),
    asserted at 1e-12 m and 1e-15."""
    import scipy.integrate

    s, orbit = docking
    plant = TwoBodyPlant(s.model(), orbit, s.dt, s.x0, s.v0)
    y = np.concatenate([plant.chief, plant.offset])
    D, E = s.model().D[3:], s.model().E
    for k in range(1000):
        u = 0.01 * np.sin([0.1 * k * s.dt, 0.2 * k * s.dt, 0.3 * k * s.dt])
        push0, push1 = (u + D @ plant.v).tolist(), (D @ (E @ plant.v)).tolist()
        sol = scipy.integrate.solve_ivp(lambda t, z, p0=push0, p1=push1: rhs(list(z), t, p0, p1, orbit),
                                        (0.0, s.dt), y, method="DOP853", rtol=1e-13,
                                        atol=np.concatenate([np.full(6, orbit.radius * 1e-14), np.full(6, 1e-14)]))
        y = sol.y[:, -1]
        plant.step(u)
    assert np.abs(plant.offset[:3] - y[6:9]).max() < 1e-12
    assert np.abs(plant.chief[:3] - y[:3]).max() < 1e-15 * orbit.radius


def test_the_hill_frame_round_trip_is_exact(docking):
    s, orbit = docking
    plant = TwoBodyPlant(s.model(), orbit, s.dt, s.x0, s.v0)
    x = np.array([1.5, -20.0, 0.3, 0.01, -0.02, 0.005])
    np.testing.assert_allclose(to_hill(plant.chief, from_hill(plant.chief, x)), x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(plant.x, s.x0, rtol=0, atol=1e-12)


def test_near_the_chief_the_truth_follows_the_linear_model(docking):
    """30 m from the chief the CW+J2 model is accurate: over 60 s of thrusting the two plants part by < 0.1 % of the
    distance flown, while a plant without the orbit's dynamics (A = 0) parts by far more."""
    s, orbit = docking
    m = s.model()
    truth, linear = TwoBodyPlant(m, orbit, s.dt, s.x0, s.v0), Plant(m, s.dt, s.x0, s.v0)
    drift = Plant(replace(m, A=np.block([[np.zeros((3, 3)), np.eye(3)], [np.zeros((3, 6))]])), s.dt, s.x0, s.v0)
    for k in range(6000):
        u = 0.01 * np.sin([0.1 * k * s.dt, 0.2 * k * s.dt, 0.3 * k * s.dt])
        for p in (truth, linear, drift):
            p.step(u)
    flown = np.linalg.norm(truth.x[:3] - s.x0[:3])
    assert np.linalg.norm(truth.x[:3] - linear.x[:3]) < 1e-3 * flown
    assert np.linalg.norm(truth.x[:3] - drift.x[:3]) > 20 * np.linalg.norm(truth.x[:3] - linear.x[:3])


def test_the_model_free_learner_docks_on_the_nonlinear_truth():
    """docking-nonlinear in-process (the bus run is the same cores): learned from the two-body flight's smoothed
    estimates, within 1 % of the linear oracle, docked, and costing what the oracle's gains cost."""
    r = fly_mission(load_scenario("docking-nonlinear"))
    assert r["passed"] and r["docked"], r["expectations"]
    nl = r["nonlinear"]
    assert nl["truth"] == "nonlinear" and nl["relative_errors"]["K"] < 0.01 and nl["relative_errors"]["L"] < 0.01
    assert nl["costs"]["learned"]["cost"] == pytest.approx(nl["costs"]["linear_oracle"]["cost"], rel=1e-3)


def test_a_mean_motion_error_needs_the_linear_plant():
    with pytest.raises(ScenarioError, match="nonlinear truth's dynamics are its orbit's"):
        derive(load_scenario("docking-nonlinear"), {"faults": [{"kind": "mean_motion_error", "at": 0.0,
                                                                "ratio": 1.1}]})
