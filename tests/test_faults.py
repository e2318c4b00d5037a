"""World faults and the responses they must meet: the pure fault models, the estimator's innovation gate, scenario
declarations with one-sentence errors, every built-in world-fault scenario passing, each with a negative case that
shows its expectations can fail, and `adpdock faults` through the real command on real processes. Bus, process and
clock faults, which need the services on the bus, are in tests/test_bus_faults.py."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest

from deploy.closed_loop import fly_mission, needs_bus
from deploy.scenario import ScenarioError, builtin_names, load_scenario
from services.estimator.core import RelativeStateEstimator
from sim_bridge.faults import FaultSpec, WorldFaults
from tests.conftest import run_cli

FAULT_SCENARIOS = [n for n in builtin_names() if n.startswith("fault-") and not needs_bus(load_scenario(n))]


def test_sensor_faults_act_only_while_active():
    z = np.array([1.0, 2.0, 3.0])
    w = WorldFaults([FaultSpec("sensor_dropout", at=1.0, duration=2.0),
                     FaultSpec("sensor_bias", at=5.0, bias=(0.5, 0.0, -0.5))], sigma=0.01, seed=1)
    np.testing.assert_array_equal(w.measure(0.9, z), z)
    assert w.measure(1.0, z) is None and w.measure(2.99, z) is None
    np.testing.assert_array_equal(w.measure(3.0, z), z)
    np.testing.assert_allclose(w.measure(1e6, z), [1.5, 2.0, 2.5])  # no duration: to the end
    assert w.measure(1.5, None) is None  # between sensor samples nothing is invented


def test_a_fault_to_the_end_of_the_run_survives_the_configuration_file():
    """JSON has no infinity: "to the end" is no duration at all, and a service's configuration keeps it."""
    import msgspec

    spec = FaultSpec("sensor_bias", at=5.0, bias=(0.5, 0.0, 0.0))
    back = msgspec.json.decode(msgspec.json.encode(spec), type=FaultSpec)
    assert back == spec and back.duration is None and back.active(1e9)


def test_outliers_and_noise_have_their_rate_and_size():
    z = np.zeros(3)
    w = WorldFaults([FaultSpec("sensor_outliers", at=0.0, rate=0.1, magnitude=2.0)], sigma=0.01, seed=3)
    offsets = np.array([np.linalg.norm(w.measure(1.0, z)) for _ in range(20000)])
    hits = offsets > 0
    assert abs(hits.mean() - 0.1) < 0.01 and np.allclose(offsets[hits], 2.0)
    noisy = WorldFaults([FaultSpec("sensor_noise", at=0.0, factor=3.0)], sigma=0.01, seed=4)
    extra = np.array([noisy.measure(1.0, z) for _ in range(20000)])
    # the sensor's own σ plus this: the total is factor·σ, so the added part has σ·√(factor² − 1)
    assert extra.std() == pytest.approx(0.01 * math.sqrt(8.0), rel=0.03)


def test_thruster_faults_change_what_is_applied():
    u = np.array([0.01, -0.02, 0.03])
    w = WorldFaults([FaultSpec("thruster_stuck", at=0.0, duration=1.0, axis=1, value=0.05),
                     FaultSpec("thruster_dead", at=2.0, duration=1.0, axis=2),
                     FaultSpec("thrust_efficiency", at=4.0, axis=0, efficiency=0.7)], sigma=0.0, seed=0)
    np.testing.assert_allclose(w.actuate(0.5, u), [0.01, 0.05, 0.03])
    np.testing.assert_allclose(w.actuate(2.5, u), [0.01, -0.02, 0.0])
    np.testing.assert_allclose(w.actuate(4.5, u), [0.007, -0.02, 0.03])
    np.testing.assert_array_equal(w.actuate(1.5, u), u)
    heavier = WorldFaults([FaultSpec("mass_change", at=1.0, ratio=1.25)], sigma=0.0, seed=0)
    np.testing.assert_array_equal(heavier.actuate(0.5, u), u)
    np.testing.assert_allclose(heavier.actuate(1.5, u), u / 1.25)


def test_a_mean_motion_error_changes_the_plant_s_dynamics_from_its_time_on():
    """The plant propagates the true orbit's A from ``at`` on; what came before is the nominal plant's, exactly."""
    from dataclasses import replace

    from deploy.scenario.configs import service_configs
    from sim_bridge.plant.spec import build as build_plant
    from sim_bridge.plant.spec import change_dynamics

    s = load_scenario("docking")
    shifted = replace(s, faults=(FaultSpec("mean_motion_error", at=1.0, ratio=1.2),))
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


@pytest.mark.parametrize("name", FAULT_SCENARIOS)
def test_each_fault_scenario_meets_its_expectations(name):
    """In-process: the same cores as the bus run (which equals it bit for bit), 300× faster."""
    r = fly_mission(load_scenario(name))
    assert r["faults"] and r["expectations"]
    assert r["passed"], [e for e in r["expectations"] if not e["passed"]]


NEGATIVE = {
    # what is changed (appended to a scenario extending the fault scenario) -> the expectation that must fail
    "fault-sensor-dropout": ("[controller]\nstale_s = 10.0\n", "SAFE within 0.6 s of the dropout"),
    "fault-sensor-bias": ("[estimator]\ninnovation_gate = 1e12\n", "SAFE within 1 s of the bias step"),
    "fault-sensor-outliers": ("[estimator]\ninnovation_gate = 1e12\n", "tracking error under 1.5 cm"),
    "fault-sensor-noise": ('[[faults]]\nkind = "sensor_noise"\nat = 140.0\nfactor = 8.0\n', "docked by the end"),
    "fault-thruster-stuck": ('[[faults]]\nkind = "thruster_stuck"\nat = 160.0\nduration = 150.0\naxis = 1\n'
                             "value = 0.01\n", "docked by the end"),
    "fault-thruster-dead": ('[[faults]]\nkind = "thruster_dead"\nat = 140.0\naxis = 2\n', "docked by the end"),
    "fault-thrust-efficiency": ('[[faults]]\nkind = "thrust_efficiency"\nat = 140.0\naxis = 0\nefficiency = 0.0\n',
                                "docked by the end"),
    "fault-mass-change": ('[[faults]]\nkind = "mass_change"\nat = 140.0\nratio = 10.0\n', "docked by the end"),
    "fault-mean-motion-error": ('[[faults]]\nkind = "mean_motion_error"\nat = 0.0\nratio = 8.0\n', "docked by the end"),
}


@pytest.mark.parametrize("name", FAULT_SCENARIOS)
def test_each_fault_scenario_can_fail(name, tmp_path):
    """The negative case: without the response (SAFE disabled, no gate) or with a fault beyond what the vehicle
    can take, the expectation fails and says what it saw."""
    change, must_fail = NEGATIVE[name]
    path = tmp_path / "negative.toml"
    path.write_text(f'extends = "{name}"\n{change}')
    r = fly_mission(load_scenario(str(path)))
    failed = [e for e in r["expectations"] if not e["passed"]]
    assert not r["passed"] and any(e["name"].startswith(must_fail) for e in failed), r["expectations"]


def test_every_fault_kind_has_a_scenario():
    from bus_schema.faults import BUS_FAULTS
    from deploy.process_faults import PROCESS_FAULTS
    from deploy.scenario import FAULT_PARAMS
    from sim_bridge.faults import WORLD_FAULTS

    every = [n for n in builtin_names() if n.startswith("fault-")]
    kinds = {f.kind for n in every for f in load_scenario(n).faults}
    assert kinds == set(WORLD_FAULTS) | set(BUS_FAULTS) | set(PROCESS_FAULTS) == set(FAULT_PARAMS)
    assert set(NEGATIVE) == set(FAULT_SCENARIOS)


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
     "faults[0].key must be one of \"cmd/thrust\""),
    ('[[faults]]\nkind = "message_garbage"\nat = 1.0\nkey = "sensor"\nfraction = 2\n',
     "faults[0].fraction must be at most 1"),
    ('[[faults]]\nkind = "service_kill"\nat = 1.0\nservice = "plant"\n', "faults[0].service must be one of \"controller\""),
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


def test_adpdock_faults_flies_every_service_and_reports(tmp_path):
    """The real command on real processes: the bias scenario (a fault to the end of the run) passes, a dropout
    scenario whose SAFE is disabled fails, the table says which expectation and what was seen, and the exit
    code is 1."""
    bad = tmp_path / "no-safe.toml"
    bad.write_text('extends = "fault-sensor-dropout"\n[controller]\nstale_s = 10.0\n[run]\nduration_s = 170.0\n')
    bias = tmp_path / "bias-240.toml"  # 20 s past where its last expectation starts (CI time)
    bias.write_text('extends = "fault-sensor-bias"\n[run]\nduration_s = 240.0\n')
    proc = run_cli("faults", str(bias), str(bad), "--json", "--runs-dir", str(tmp_path / "runs"))
    assert proc.returncode == 1, proc.stderr
    results = json.loads(proc.stdout)
    assert [r["scenario"] for r in results] == ["bias-240", "no-safe"]
    assert results[0]["passed"] and results[0]["kind"] == "sensor_bias", results[0]
    assert results[0]["published"]["plant"]["sensor"] >= 24000 and results[0]["recorded"] is None
    assert not results[1]["passed"]
    failed = [e for e in results[1]["expectations"] if not e["passed"]]
    assert failed[0]["name"] == "SAFE within 0.6 s of the dropout" and "never SAFE" in failed[0]["observed"]


def test_adpdock_faults_usage_errors_exit_2():
    proc = run_cli("faults", "docking")
    assert proc.returncode == 2 and "declares no [[expect]]" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
