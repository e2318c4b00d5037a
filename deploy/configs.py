"""Per-service configurations from a scenario: each service is told only what it needs.

The plant gets the model; no flight service does. The learner gets C and F (what tracking means) and the
costs, never A, B or D. The multi-process launcher writes these as JSON files; the in-process runner
builds the same cores from the same objects, so the two compute the same numbers.
"""

from __future__ import annotations

from dataclasses import dataclass

import msgspec

from deploy.scenario import Scenario
from services.common.exploration import ExplorationSignal
from services.controller.node import ControllerConfig
from services.estimator.node import EstimatorConfig
from services.learner.node import LearnerConfig
from sim_bridge.plant.node import PlantConfig

FLIGHT_SERVICES = ("estimator", "controller", "learner")


@dataclass(frozen=True)
class ServiceConfigs:
    plant: PlantConfig
    estimator: EstimatorConfig
    controller: ControllerConfig
    learner: LearnerConfig

    def as_dict(self) -> dict[str, msgspec.Struct]:
        return {"plant": self.plant, "estimator": self.estimator, "controller": self.controller,
                "learner": self.learner}


def exploration_signal(s: Scenario) -> ExplorationSignal:
    """The scenario's exploration η, drawn from its seed."""
    return ExplorationSignal.sum_of_sines(axes=3, tones=s.exploration_tones, band=s.exploration_band,
                                          peak=s.exploration_amplitude, seed=s.seed)


def service_configs(s: Scenario, *, steps: int, realtime: bool = False) -> ServiceConfigs:
    model = s.model()
    k0, k1 = s.window_steps()
    eta = exploration_signal(s)
    plant = PlantConfig(
        A=model.A.tolist(), B=model.B.tolist(), C=model.C.tolist(), D=model.D.tolist(), E=model.E.tolist(),
        F=model.F.tolist(), dt=s.dt, x0=s.x0.tolist(), v0=s.v0.tolist(), sensor_sigma=s.sensor_sigma,
        sensor_every=s.sensor_every, sensor_seed=s.sensor_seed, steps=steps, realtime=realtime,
        wait_for=list(FLIGHT_SERVICES))
    estimator = EstimatorConfig(
        dt=s.dt, model=s.estimator_model, mean_motion=s.mean_motion, sigma=s.sensor_sigma, accel_noise=s.accel_noise,
        initial_position_sigma=s.initial_position_sigma, initial_velocity_sigma=s.initial_velocity_sigma,
        history=k1 + 1)
    controller = ControllerConfig(
        dt=s.dt, hold=s.samples_per_command, q=model.E.shape[0], thrust_limit=s.thrust_limit, stale_s=s.stale_s,
        max_position_sigma=s.max_position_sigma, recover_s=s.recover_s, max_gain=s.max_gain,
        K0=s.initial_gain.tolist(), exploration_amplitudes=eta.amplitudes.tolist(),
        exploration_frequencies=eta.frequencies.tolist(), exploration_phases=eta.phases.tolist(),
        barrier_k=k1, lockstep=not realtime)
    learner = LearnerConfig(
        dt=s.dt, hold=s.samples_per_command, k0=k0, k1=k1, C=model.C.tolist(), F=model.F.tolist(), Q=s.Q.tolist(),
        R=s.R.tolist(), Qbar=s.Qbar.tolist(), Rbar=s.Rbar.tolist(), P0=s.P0.tolist(), interval_steps=s.interval_steps,
        threshold=s.threshold, step=s.step, reset_bound=s.reset_bound, max_evaluations=s.max_evaluations,
        algorithm=s.algorithm, pi_max_iterations=s.pi_max_iterations)
    return ServiceConfigs(plant, estimator, controller, learner)
