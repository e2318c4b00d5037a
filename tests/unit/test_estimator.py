"""The Kalman estimator and its smoother on a thrusting vehicle, against truth and against filterpy's smoother."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import rts_smoother

from deploy.analysis.closed_loop import within_3sigma
from deploy.scenario import derive, load_scenario
from deploy.scenario.configs import exploration_signal, service_configs
from services.estimator.spec import build
from sim_bridge.plant.core import Plant, PositionSensor

WITHIN_MEASURED = 1.0  # share of errors inside 3σ measured over 10–60 s of docking's exploration (96.6 % before
# the filter carried the unknown acceleration)


def make_estimator(s):
    return build(service_configs(s, steps=1).estimator)


def fly(s, steps=6000, *, mean_motion_ratio=1.0, sigma=None):
    """``steps`` of the scenario's exploration, measured by its sensor: (estimator, true states, estimates). The
    plant's orbit may differ from the estimator's (``mean_motion_ratio``), its sensor from the σ it declares."""
    plant = Plant(s.model(mean_motion_ratio), s.dt, s.x0, s.v0)
    sensor = PositionSensor(s.sensor.sigma if sigma is None else sigma, s.sensor_every, s.sensor.seed)
    est = make_estimator(s)
    eta = exploration_signal(s)
    xs, us, filtered = [], [], []
    u = np.zeros(3)
    for k in range(steps):
        e = est.step(k, u, sensor.measure(k, plant.x))
        xs.append(plant.x)
        filtered.append(e)
        u = eta(plant.t) if k % s.learning.samples_per_command == 0 else u
        us.append(u)
        plant.step(u)
    return est, np.array(xs), filtered


@pytest.fixture(scope="module")
def flight():
    """60 s of the docking scenario's exploration, measured by its lidar-class sensor."""
    s = load_scenario("docking")
    return (s, *fly(s))


def inside_3_sigma(x, filtered, start=1000):
    """The share of estimation errors (per state and step, from ``start``) inside the filter's own 3σ, and them."""
    err = (np.array([f.x for f in filtered]) - x)[start:]
    return within_3sigma(err, np.sqrt(np.array([np.diag(f.P) for f in filtered]))[start:]), err


def test_filter_tracks_truth_within_its_covariance(flight):
    _, _, x, filtered = flight
    within, err = inside_3_sigma(x, filtered)
    assert within > WITHIN_MEASURED - 0.01
    assert np.sqrt(np.mean(err[:, :3] ** 2)) < 0.01  # m, below the sensor's 1 cm


def test_estimating_the_unknown_acceleration_keeps_the_filter_consistent():
    """Docking's drag (2e-6 m/s² along-track) is absent from the nominal CW model. With the disturbance model (a
    copy of the exosystem per axis) the errors stay in their band; without it the process noise has to be raised to
    cover the drag (1e-6, what docking used before) and the along-track error still walks out of it; fading holds
    more of it, not all (and the learner's windows, smoothed without fading, would still miss the drag)."""
    s = load_scenario("docking")
    _, x, with_d = fly(derive(s, {"estimator.fading": False}), 20000)
    blind_s = derive(s, {"estimator.disturbance_sigma": 0.0, "estimator.accel_noise": 1e-6})
    _, x_blind, without = fly(derive(blind_s, {"estimator.fading": False}), 20000)
    _, x_faded, faded = fly(blind_s, 20000)
    consistent, _ = inside_3_sigma(x, with_d)
    blind, _ = inside_3_sigma(x_blind, without)
    blind_faded, _ = inside_3_sigma(x_faded, faded)
    # measured 99.5 %, 79.1 % and 92.1 % over 10–200 s
    assert consistent > 0.99 and blind < 0.85 and 0.9 < blind_faded < 0.95, (consistent, blind, blind_faded)


def test_smoother_with_input_beats_the_filter_and_filterpys_smoother(flight):
    """filterpy's rts_smoother predicts with F x only; on a thrusting vehicle the input matters."""
    _, est, x, filtered = flight
    k0, k1 = 1000, 5999
    window = est.smooth(k0, k1, covariance=True)
    ours = np.abs(window.x - x[k0 : k1 + 1])[:, 3:].max()
    filt = np.abs(np.array([f.x for f in filtered[k0 : k1 + 1]]) - x[k0 : k1 + 1])[:, 3:].max()
    n = k1 - k0 + 1
    # filterpy on the filter's own 6 states (the unknown acceleration is the filter's, not the vehicle's)
    fx, _, _, _ = rts_smoother(np.array([f.x for f in filtered[k0 : k1 + 1]]),
                               np.array([f.P for f in filtered[k0 : k1 + 1]]), [est.F] * n, [est.kf.Q[:6, :6]] * n)
    theirs = np.abs(fx - x[k0 : k1 + 1])[:, 3:].max()
    assert ours < filt < theirs
    assert theirs > 10 * ours
    # the smoothed covariance never exceeds the filtered one
    assert np.all(np.trace(window.P, axis1=1, axis2=2) <= np.trace(np.array([f.P for f in filtered[k0 : k1 + 1]]),
                                                                    axis1=1, axis2=2) + 1e-15)


def test_smoothing_outside_the_history_is_refused(flight):
    _, est, _, _ = flight
    with pytest.raises(ValueError, match="cannot smooth steps"):
        est.smooth(5000, 7000)


def test_kinematic_model_runs_without_orbital_knowledge():
    s = load_scenario("docking")

    est = make_estimator(derive(s, {"estimator.model": "kinematic"}))
    e = est.step(0, np.zeros(3), np.array([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(e.x[:3], [1.0, 2.0, 3.0], atol=0.01)
    with pytest.raises(ValueError, match="expected step 1"):
        est.step(5, np.zeros(3), None)


def test_the_filter_finds_a_thruster_that_lost_thrust_when_asked_to_estimate_efficiency():
    """A vehicle whose model the filter knows exactly (a double integrator per axis) loses 30 % of its radial thrust
    at 20 s. With efficiency_sigma the first gated measurement reopens the efficiencies and the filter finds 0.7
    there and 1 elsewhere, and tracks again; without it, the model stays wrong and so does the estimate."""
    from services.estimator.core import RelativeStateEstimator

    def fly(efficiency_sigma):
        est = RelativeStateEstimator(dt=0.01, model="kinematic", mean_motion=0.0, sigma=0.01, accel_noise=1e-6,
                                     initial_position_sigma=0.05, initial_velocity_sigma=0.05, history=10,
                                     gate=30.7, max_rejections=10, efficiency_sigma=efficiency_sigma)
        rng = np.random.default_rng(3)
        x, u, gated, errors, last = np.zeros(6), np.zeros(3), 0, [], None
        for k in range(9000):
            t = k * 0.01
            z = x[:3] + 0.01 * rng.standard_normal(3) if k % 10 == 0 else None
            last = est.step(k, u, z)
            gated += bool(last.rejected)
            if t >= 60.0:
                errors.append(np.linalg.norm(last.x[:3] - x[:3]))
            u = 0.02 * np.sin([0.5 * t, 0.9 * t + 1.0, 1.3 * t + 2.0])
            applied = u * np.array([0.7, 1.0, 1.0]) if t >= 20.0 else u
            x = est.F @ x + est.G @ applied
        return last, gated, max(errors)

    found, gated, err = fly(0.1)
    np.testing.assert_allclose(found.efficiency, [0.7, 1.0, 1.0], atol=0.05)  # σ_η ≈ 0.02 at this thrust
    assert err < 0.01 and gated < 20
    blind, gated_blind, err_blind = fly(0.0)
    assert blind.efficiency is None, (gated, err, gated_blind, err_blind)
    assert err_blind > 2 * err, (gated, err, gated_blind, err_blind)


def test_a_disturbance_model_needs_modes_that_do_not_repeat():
    """Two constants in E: a disturbance they drive cannot be told apart per mode, and the scenario says so."""
    from deploy.scenario import ScenarioError

    s = load_scenario("docking")
    with pytest.raises(ScenarioError, match=r"estimator\.disturbance_sigma = 1e-06: the exosystem's modes repeat"):
        derive(s, {"exosystem.E": [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]})
    derive(s, {"exosystem.E": [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]], "estimator.disturbance_sigma": 0.0})


def test_a_drifting_disturbance_gets_a_learning_smoother_of_its_own():
    """With disturbance_noise > 0 the estimates come from the navigation filter (modes drifting) and the learner's
    windows from a second filter fed the same measurements with the modes held; with none, one filter serves both."""
    from services.estimator.spec import build_stream

    s = load_scenario("approach")
    stream = build_stream(service_configs(s, steps=200).estimator)
    assert stream.smoother is not None
    assert stream.estimator.kf.Q[-1, -1] > 0 and stream.smoother.kf.Q[-1, -1] == 0
    from bus_schema.messages import Measurement

    rng = np.random.default_rng(1)
    for k in range(200):
        z = (np.array([10.0, -250.0, 3.0]) + 0.01 * rng.standard_normal(3)).tolist() if k % 2 == 0 else None
        stream.on_measurement(Measurement(k=k, t=k * s.dt, position=z, thrust_prev=[0.0, 0.0, 0.0]))
    window = stream.smoothed(10, 199)
    np.testing.assert_array_equal(np.array(window.x).reshape(-1, 6), stream.smoother.smooth(10, 199).x)
    assert build_stream(service_configs(load_scenario("docking"), steps=200).estimator).smoother is None


@pytest.mark.parametrize("name", ["approach", "paper"])
def test_the_smoothed_window_says_how_uncertain_its_disturbance_is(name):
    """The disturbance's error the whole window shares, handed to the learner: at each sampled step the factor F_s
    is (I3 ⊗ hᵀe^{E'(t_s − t_N)}) Σ_ξ^½ in ẋ's velocity rows, Σ_ξ the filter's covariance of the modes at the
    window's last step, so F_N F_Nᵀ is d's covariance there; positions get none. Between the first step and the
    last, F_0 F_Nᵀ is checked against the filter's own one-step transition of the modes run back N steps (not the
    factor's exponential): a wrong rate fails on paper's oscillating exosystem (measured: twice the step is 22 %
    off), where F_0 F_0ᵀ alone would not tell (its prior is the same for every phase). A reversed time passes: with
    that prior d's covariance is even in the lag, and so is what the learner takes from it. approach's drag is one
    constant mode."""
    from bus_schema.messages import Measurement
    from services.estimator.core import DISTURBANCE_SAMPLES
    from services.estimator.spec import build_stream

    s = load_scenario(name)
    stream = build_stream(service_configs(s, steps=400).estimator)
    f = stream.smoother or stream.estimator
    rng = np.random.default_rng(2)
    for k in range(400):
        z = (np.array([10.0, -250.0, 3.0]) + 0.01 * rng.standard_normal(3)).tolist()
        stream.on_measurement(Measurement(k=k, t=k * s.dt, position=z, thrust_prev=[0.0, 0.0, 0.0]))
    window = stream.smoothed(100, 399)
    steps, factor = np.array(window.d_steps), np.array(window.d_factor).reshape(len(window.d_steps), 6, -1)
    assert steps[0] == 100 and steps[-1] == 399 and len(steps) == max(DISTURBANCE_SAMPLES, 4 * f.modes.shape[0])
    assert not np.any(factor[:, :3])
    xi = slice(f.d_at, f.dim)
    Sigma = f.kf.P[xi, xi]
    readout = np.kron(np.eye(3), f.readout[None, :])
    last = readout @ Sigma @ readout.T
    np.testing.assert_allclose(factor[-1, 3:] @ factor[-1, 3:].T, last, rtol=0, atol=1e-9 * np.abs(last).max())
    back = readout @ np.linalg.matrix_power(np.linalg.inv(f.Phi_xi), 399 - steps[0])  # ξ_N back to ξ_first
    cross = back @ Sigma @ readout.T
    np.testing.assert_allclose(factor[0, 3:] @ factor[-1, 3:].T, cross, rtol=0, atol=1e-9 * np.abs(cross).max())


def test_a_wrong_model_fades_and_stays_in_its_band():
    """The orbit 20 % faster than the filter's model (fault-mean-motion-error's plant): without fading the velocity
    errors walk out of their band; with it the innovations' bias is found and the band holds them."""
    s = load_scenario("docking")
    blind, x, without = fly(derive(s, {"estimator.fading": False}), 12000, mean_motion_ratio=1.2)
    faded, x_f, with_fading = fly(s, 12000, mean_motion_ratio=1.2)
    assert not blind.faded and faded.faded
    inside, _ = inside_3_sigma(x, without)
    inside_faded, _ = inside_3_sigma(x_f, with_fading)
    assert inside < 0.5 and inside_faded > 0.985, (inside, inside_faded)  # measured 45.6 % and 98.9 % over 10–120 s


def test_a_sensor_noisier_than_declared_is_estimated_not_taken_for_a_model_error():
    """A sensor twice as noisy as declared leaves white innovations, larger than S says: the filter does not fade
    (the bias test is against the innovations' own spread) but estimates R from that spread, and its band holds
    the errors again. On paper, whose filter fits its plant (docking's fades on its own at 12 s)."""
    paper = load_scenario("paper")
    quiet, _, _ = fly(paper, 12000)
    assert not quiet.faded and not quiet.noisy
    noisy, x, est = fly(paper, 12000, sigma=2 * paper.sensor.sigma)
    _, x_d, est_d = fly(derive(paper, {"estimator.fading": False}), 12000, sigma=2 * paper.sensor.sigma)
    assert noisy.noisy and not noisy.faded
    ratio = np.sqrt(np.diag(noisy.kf.R)) / paper.sensor.sigma
    assert np.all((ratio > 1.6) & (ratio < 2.2)), ratio  # measured 1.95, 1.74, 2.07 (the truth 2)
    inside, _ = inside_3_sigma(x, est)
    inside_declared, _ = inside_3_sigma(x_d, est_d)
    assert inside > 0.99 and inside_declared < 0.9, (inside, inside_declared)  # measured 99.5 % and 87.5 %


def test_a_fading_filter_forks_the_learners_smoother_which_never_fades():
    """Once the navigation filter fades, the learner's windows come from its copy that does not: the same windows,
    bit for bit, as a filter that never fades fed the same measurements."""
    from bus_schema.messages import Measurement
    from services.estimator.core import FADED
    from services.estimator.spec import build_stream

    s = load_scenario("docking")
    cfg = service_configs(s, steps=3000).estimator
    stream = build_stream(cfg)
    plain = build_stream(service_configs(derive(s, {"estimator.fading": False}), steps=3000).estimator)
    plant = Plant(s.model(1.2), s.dt, s.x0, s.v0)
    sensor = PositionSensor(s.sensor.sigma, s.sensor_every, s.sensor.seed)
    faded_at = None
    for k in range(3000):
        z = sensor.measure(k, plant.x)
        msg = Measurement(k=k, t=k * s.dt, position=None if z is None else z.tolist(), thrust_prev=[0.0, 0.0, 0.0])
        out = stream.on_measurement(msg)
        plain.on_measurement(msg)
        plant.step(np.zeros(3))
        if any(FADED in e.text for e in out.events):
            faded_at = k
    assert stream.estimator.faded and stream.smoother is not None and plain.smoother is None
    assert faded_at is not None and 0 < faded_at < 3000
    np.testing.assert_array_equal(stream.smoothed(1000, 2999).x, plain.smoothed(1000, 2999).x)
    # the navigation filter's band is wider than the plain filter's, which the wrong model left too sure
    assert np.trace(np.reshape(stream.last.P, (6, 6))) > np.trace(np.reshape(plain.last.P, (6, 6)))


def _stream_flight(s, steps, bias_from, bias):
    """Docking's exploration through the estimator's stream with the sensor biased by ``bias`` from step
    ``bias_from`` on: (stream, true states, published estimates, the events' texts)."""
    from bus_schema.messages import Measurement
    from services.estimator.spec import build_stream

    stream = build_stream(service_configs(s, steps=steps).estimator)
    plant = Plant(s.model(), s.dt, s.x0, s.v0)
    sensor = PositionSensor(s.sensor.sigma, s.sensor_every, s.sensor.seed)
    eta = exploration_signal(s)
    u, xs, estimates, events = np.zeros(3), [], [], []
    for k in range(steps):
        z = sensor.measure(k, plant.x)
        if z is not None and k >= bias_from:
            z = z + bias
        msg = Measurement(k=k, t=k * s.dt, position=None if z is None else z.tolist(), thrust_prev=u.tolist())
        events += [e.text for e in stream.on_measurement(msg).events]
        xs.append(plant.x)
        estimates.append(stream.last)
        u = eta(plant.t) if k % s.learning.samples_per_command == 0 else u
        plant.step(u)
    return stream, np.array(xs), estimates, events


def test_a_sensor_step_is_taken_for_the_sensors_bias_not_flown_on():
    """The sensor jumps 0.5 m radially at 30 s and stays off (fault-sensor-bias's calibration step). The gated
    innovations are one constant offset, which no motion makes: the filter takes it for the sensor's bias, corrects
    every later measurement by it and its band holds the errors against the truth, its smoother (forked at the fade)
    correcting the same. Without, it re-initialises on the biased sensor and flies 0.5 m off."""
    from services.estimator.core import SENSOR_STEPPED

    s = load_scenario("docking")
    bias = np.array([0.5, 0.0, 0.0])
    stream, x, estimates, events = _stream_flight(s, 6000, 3000, bias)
    f = stream.estimator
    assert f.sensor_steps == 1 and sum(SENSOR_STEPPED in e for e in events) == 1, events
    b_sigma = np.sqrt(np.diag(f.offset_cov))
    assert np.all(np.abs(f.sensor_offset - bias) < 3 * b_sigma), (f.sensor_offset, b_sigma)
    assert np.all(b_sigma < 0.005), b_sigma  # measured 3.4 mm: the coast's prediction, and 1 cm σ over 11 measurements
    np.testing.assert_array_equal(stream.smoother.sensor_offset, f.sensor_offset)
    err = np.array([e.x for e in estimates]) - x
    sigma = np.sqrt(np.array([np.diag(np.reshape(e.P, (6, 6))) for e in estimates]))
    assert within_3sigma(err[3200:], sigma[3200:]) > 0.99  # measured 1.0 after the step
    assert np.sqrt(np.mean(err[3200:, :3] ** 2)) < 0.005

    blind, x_b, estimates_b, events_b = _stream_flight(derive(s, {"estimator.isolate_sensor_steps": False}),
                                                       6000, 3000, bias)
    assert blind.estimator.sensor_steps == 0 and any("re-initialised" in e for e in events_b)
    err_b = np.array([e.x for e in estimates_b]) - x_b
    assert np.all(np.abs(err_b[3200:, 0] - 0.5) < 0.02)  # on the biased sensor: 0.5 m off, all the time


def test_a_filter_that_lost_the_vehicle_is_restarted_not_taken_for_a_sensor_step():
    """A push the filter's model does not have (a leak's 2 mm/s² from 20 s on a double integrator): its innovations
    grow before they are gated (the last fused ones are not a held vehicle's), so after ten gated in a row the filter
    re-initialises at the measurement, as it did before sensor steps were told apart."""
    from services.estimator.core import RelativeStateEstimator

    est = RelativeStateEstimator(dt=0.01, model="kinematic", mean_motion=0.0, sigma=0.01, accel_noise=1e-6,
                                 initial_position_sigma=0.05, initial_velocity_sigma=0.05, history=10,
                                 gate=30.7, max_rejections=10, isolate_sensor_steps=True)
    rng = np.random.default_rng(3)
    x, restarts = np.zeros(6), 0
    for k in range(6000):
        z = x[:3] + 0.01 * rng.standard_normal(3) if k % 10 == 0 else None
        restarts += "re-initialised" in est.step(k, np.zeros(3), z).rejected
        x = est.F @ x + est.G @ (np.array([2e-3, 0.0, 0.0]) if k >= 2000 else np.zeros(3))
    # measured: twice, and never a step (with the look at the measurements before the gated ones removed, the
    # first of those was taken for a 0.68 m step)
    assert restarts == 2 and est.sensor_steps == 0, (restarts, est.sensor_offset)
