"""World faults, pure: the fault models, the estimator's innovation gate, and scenario declarations with
one-sentence errors. Whole fault scenarios are flown in tests/flight/test_fault_scenarios.py, on the bus in
tests/bus/test_bus_faults.py and tests/bus/test_fault_command.py."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from deploy.scenario import ScenarioError, load_scenario
from services.estimator.core import RelativeStateEstimator
from sim_bridge.faults import (
    AnyWorldFault,
    MassChange,
    MeanMotionError,
    SensorBias,
    SensorDrift,
    SensorDropout,
    SensorNoise,
    SensorOutliers,
    ThrustEfficiency,
    ThrusterDead,
    ThrusterStuck,
    WorldFaults,
)


def test_sensor_faults_act_only_while_active():
    z = np.array([1.0, 2.0, 3.0])
    w = WorldFaults([SensorDropout(at=1.0, duration=2.0),
                     SensorBias(at=5.0, bias=(0.5, 0.0, -0.5))], sigma=0.01, seed=1)
    np.testing.assert_array_equal(w.measure(0.9, z), z)
    assert w.measure(1.0, z) is None and w.measure(2.99, z) is None
    np.testing.assert_array_equal(w.measure(3.0, z), z)
    np.testing.assert_allclose(w.measure(1e6, z), [1.5, 2.0, 2.5])  # no duration: to the end
    assert w.measure(1.5, None) is None  # between sensor samples nothing is invented


def test_a_drift_creeps_in_from_its_start_at_its_rate():
    z = np.array([1.0, 2.0, 3.0])
    w = WorldFaults([SensorDrift(at=10.0, duration=5.0, rate=(0.0, -0.01, 0.02))], sigma=0.01, seed=1)
    np.testing.assert_array_equal(w.measure(9.99, z), z)
    np.testing.assert_allclose(w.measure(10.0, z), z)
    np.testing.assert_allclose(w.measure(14.0, z), [1.0, 1.96, 3.08])
    np.testing.assert_array_equal(w.measure(15.0, z), z)  # over: the sensor is its own again


def test_a_fault_to_the_end_of_the_run_survives_the_configuration_file():
    """JSON has no infinity: "to the end" is no duration at all, and a service's configuration keeps it."""
    import msgspec

    spec = SensorBias(at=5.0, bias=(0.5, 0.0, 0.0))
    back = msgspec.json.decode(msgspec.json.encode(spec), type=AnyWorldFault)
    assert back == spec and back.duration is None and back.active(1e9)


def test_outliers_and_noise_have_their_rate_and_size():
    z = np.zeros(3)
    w = WorldFaults([SensorOutliers(at=0.0, rate=0.1, magnitude=2.0)], sigma=0.01, seed=3)
    offsets = np.array([np.linalg.norm(w.measure(1.0, z)) for _ in range(20000)])
    hits = offsets > 0
    assert abs(hits.mean() - 0.1) < 0.01 and np.allclose(offsets[hits], 2.0)
    noisy = WorldFaults([SensorNoise(at=0.0, factor=3.0)], sigma=0.01, seed=4)
    extra = np.array([noisy.measure(1.0, z) for _ in range(20000)])
    # the sensor's own σ plus this: the total is factor·σ, so the added part has σ·√(factor² − 1)
    assert extra.std() == pytest.approx(0.01 * math.sqrt(8.0), rel=0.03)


def test_thruster_faults_change_what_is_applied():
    u = np.array([0.01, -0.02, 0.03])
    w = WorldFaults([ThrusterStuck(at=0.0, duration=1.0, axis=1, value=0.05),
                     ThrusterDead(at=2.0, duration=1.0, axis=2),
                     ThrustEfficiency(at=4.0, axis=0, efficiency=0.7)], sigma=0.0, seed=0)
    np.testing.assert_allclose(w.actuate(0.5, u), [0.01, 0.05, 0.03])
    np.testing.assert_allclose(w.actuate(2.5, u), [0.01, -0.02, 0.0])
    np.testing.assert_allclose(w.actuate(4.5, u), [0.007, -0.02, 0.03])
    np.testing.assert_array_equal(w.actuate(1.5, u), u)
    heavier = WorldFaults([MassChange(at=1.0, ratio=1.25)], sigma=0.0, seed=0)
    np.testing.assert_array_equal(heavier.actuate(0.5, u), u)
    np.testing.assert_allclose(heavier.actuate(1.5, u), u / 1.25)


def test_a_mean_motion_error_changes_the_plant_s_dynamics_from_its_time_on():
    """The plant propagates the true orbit's A from ``at`` on; what came before is the nominal plant's, exactly."""
    from dataclasses import replace

    from deploy.scenario.configs import service_configs
    from sim_bridge.plant.spec import build as build_plant
    from sim_bridge.plant.spec import change_dynamics

    s = load_scenario("docking")
    shifted = replace(s, faults=(MeanMotionError(at=1.0, ratio=1.2),))
    cfg = service_configs(shifted, steps=300).plant
    assert cfg.dynamics_changes == [(1.0, s.model(1.2).A.tolist())]
    nominal, _, _ = build_plant(service_configs(s, steps=300).plant)
    changed, _, _ = build_plant(cfg)
    for _ in range(300):
        change_dynamics(changed, cfg.dynamics_changes)
        nominal.step(np.full(3, 0.01))
        changed.step(np.full(3, 0.01))
        if changed.k == 100:
            np.testing.assert_array_equal(changed.x, nominal.x)  # t = 1 s: not yet changed
    assert not np.allclose(changed.x, nominal.x, rtol=0, atol=1e-9)


def estimator(max_rejections: int = 3) -> RelativeStateEstimator:
    return RelativeStateEstimator(dt=0.1, model="kinematic", mean_motion=0.0, sigma=0.01, accel_noise=1e-6,
                                  initial_position_sigma=0.05, initial_velocity_sigma=0.05, history=100,
                                  gate=30.7, max_rejections=max_rejections)


def test_the_innovation_gate_drops_an_outlier_and_says_why():
    est = estimator()
    rng = np.random.default_rng(0)
    for k in range(50):
        e = est.step(k, np.zeros(3), 0.01 * rng.standard_normal(3))
        assert e.measured and not e.rejected  # nominal noise is never gated
    e = est.step(50, np.zeros(3), np.array([1.0, 0.0, 0.0]))
    assert not e.measured and "beyond the gate 30.7" in e.rejected
    assert abs(e.x[0]) < 0.01  # the outlier left the estimate alone
    assert est.step(51, np.zeros(3), 0.01 * rng.standard_normal(3)).measured


def test_the_covariance_grows_through_a_dropout_and_shrinks_when_measurements_return():
    est = estimator()
    rng = np.random.default_rng(1)
    for k in range(50):
        est.step(k, np.zeros(3), 0.01 * rng.standard_normal(3))
    sigma = [float(np.sqrt(est.step(50 + i, np.zeros(3), None).P[0, 0])) for i in range(30)]  # 3 s, no sensor
    assert all(b > a for a, b in itertools.pairwise(sigma)) and sigma[-1] > 1.5 * sigma[0]
    back = float(np.sqrt(est.step(80, np.zeros(3), 0.01 * rng.standard_normal(3)).P[0, 0]))
    assert back < sigma[-1]


def test_a_jump_that_persists_re_initialises_the_filter():
    est = estimator(max_rejections=3)
    for k in range(20):
        est.step(k, np.zeros(3), np.zeros(3))
    jumped = np.array([0.5, 0.0, 0.0])
    outcomes = [est.step(20 + i, np.zeros(3), jumped) for i in range(4)]
    assert [o.measured for o in outcomes] == [False, False, False, True]
    assert "re-initialised" in outcomes[-1].rejected and outcomes[-1].x[0] == pytest.approx(0.5, abs=1e-3)


@pytest.mark.parametrize(("toml", "message"), [
    ('[[faults]]\nkind = "meteor"\nat = 1.0\n', "faults[0].kind = 'meteor' is not one of sensor_dropout"),
    ('[[faults]]\nkind = "sensor_bias"\nat = 1.0\n', "faults[0] (sensor_bias) needs bias"),
    ('[[faults]]\nkind = "sensor_dropout"\nat = 1.0\nbias = [1, 2, 3]\n', "faults[0] (sensor_dropout) has no key bias"),
    ('[[faults]]\nkind = "thruster_dead"\nat = 1.0\naxis = 3\n', "faults[0].axis must be a whole number from 0 to 2"),
    ('[[faults]]\nkind = "sensor_dropout"\nat = -1.0\n', "faults[0].at must be at least 0"),
    ('faults = 3\n', "faults must be written as [[faults]] tables"),
    ('[[expect]]\nkind = "mode_within"\nmode = "SAFE"\nwithin_s = 1.0\n',
     "expect[0] refers to fault 0 but the scenario declares 0 [[faults]]"),
    ('[[faults]]\nkind = "sensor_dropout"\nat = 1.0\n[[expect]]\nkind = "mode_within"\nmode = "PANIC"\nwithin_s = 1\n',
     "expect[0].mode must be one of"),
    ('[[expect]]\nkind = "tracking_error_below"\n', "expect[0] (tracking_error_below) needs bound"),
    ('[[faults]]\nkind = "message_loss"\nat = 1.0\nkey = "nowhere"\nfraction = 0.1\n',
     "faults[0].key must be one of \"abort/command\", \"abort/estimate\", \"abort/verdict\""),
    ('[[faults]]\nkind = "message_garbage"\nat = 1.0\nkey = "sensor"\nfraction = 2\n',
     "faults[0].fraction must be at most 1"),
    ('[[faults]]\nkind = "service_kill"\nat = 1.0\nservice = "plant"\n',
     "faults[0].service must be one of \"abort_monitor\", \"controller\""),
    ('[[faults]]\nkind = "clock_stall"\nat = 1.0\nduration = 1.0\n', "set run.realtime = true"),
    ('[[faults]]\nkind = "sensor_dropout"\nat = 1.0\n[[expect]]\nkind = "rejections_counted"\n',
     "it needs a message_garbage fault"),
    ('[[expect]]\nkind = "event"\n', "expect[0] (event) needs contains"),
    ('[run]\nrealtime = "yes"\n', "run.realtime must be true or false"),
])
def test_bad_fault_declarations_are_one_sentence(tmp_path, toml, message):
    path = tmp_path / "bad.toml"
    path.write_text(f'extends = "docking"\n{toml}')
    with pytest.raises(ScenarioError) as err:
        load_scenario(str(path))
    assert message in str(err.value) and "\n" not in str(err.value)
