"""Per-service configurations from a scenario: each service is told only what it needs.

The plant gets the model; no flight service does. The learner gets C and F (what tracking means) and the
costs, never A, B or D. The multi-process launcher writes these as JSON files; the in-process runner
builds the same cores from the same objects, so the two compute the same numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import msgspec

from bus_schema.faults import BusFault, BusFaultPlan
from bus_schema.messages import downlink_every
from deploy.scenario.load import Scenario, orbit_of, scenario_json
from services.abort_monitor.spec import AbortMonitorConfig, period_steps
from services.common.exploration import ExplorationSignal
from services.common.params import ParamSpec
from services.controller import spec as controller
from services.controller.spec import RELEARN_WINDOW_MAX, ControllerConfig
from services.estimator.spec import EstimatorConfig
from services.foxglove_bridge.spec import FoxgloveBridgeConfig
from services.learner import spec as learner
from services.learner.spec import LearnerConfig
from services.mavlink_bridge import spec as mavlink_bridge
from services.mavlink_bridge.spec import BridgeConfig
from services.params.spec import ParamsConfig
from services.recorder.spec import RecorderConfig
from services.safety.core import ABORT_LAG_PERIODS
from services.scene.spec import SceneSettings
from sim_bridge.faults import DYNAMICS_FAULTS, WorldFault
from sim_bridge.model import j2_s
from sim_bridge.plant.spec import PlantConfig

FLIGHT_SERVICES = ("params", "estimator", "controller", "learner")
PARAMS = (*controller.PARAMS, *learner.PARAMS, *mavlink_bridge.PARAMS)  # every tunable parameter, in table order
HISTORY_SLACK_S = 10.0  # filtered steps kept beyond the longest window: the learner asks after it closes


@dataclass(frozen=True)
class ServiceConfigs:
    plant: PlantConfig
    params: ParamsConfig
    estimator: EstimatorConfig
    controller: ControllerConfig
    learner: LearnerConfig
    mavlink_bridge: BridgeConfig | None = None
    recorder: RecorderConfig | None = None
    abort_monitor: AbortMonitorConfig | None = None
    foxglove_bridge: FoxgloveBridgeConfig | None = None

    def as_dict(self) -> dict[str, msgspec.Struct]:
        configs = {"recorder": self.recorder, "params": self.params, "estimator": self.estimator,
                   "controller": self.controller, "learner": self.learner, "abort_monitor": self.abort_monitor,
                   "mavlink_bridge": self.mavlink_bridge, "foxglove_bridge": self.foxglove_bridge,
                   "plant": self.plant}
        return {name: cfg for name, cfg in configs.items() if cfg is not None}


def parameter_specs(s: Scenario) -> list[ParamSpec]:
    """The store's table: every declared parameter at the scenario's value, each with a range wide enough to tune
    and narrow enough to catch a slip of a decimal point (ranges of unit-bearing values are multiples of the
    scenario's)."""
    specs = []
    for p in PARAMS:
        value = float(s.value(p.key))
        lo, hi = p.bounds(value, s)
        specs.append(ParamSpec(p.name, value, float(lo), float(hi)))
    return specs


def bus_fault_plan(s: Scenario) -> BusFaultPlan | None:
    """The scenario's bus faults for every node (None without any)."""
    faults = [f for f in s.faults if isinstance(f, BusFault)]
    return BusFaultPlan(faults=faults, seed=s.sensor.seed + 2) if faults else None


def exploration_signal(s: Scenario) -> ExplorationSignal:
    """The scenario's exploration η, drawn from its seed."""
    return ExplorationSignal.sum_of_sines(axes=3, tones=s.exploration.tones, band=s.exploration.band_rad_s,
                                          peak=s.exploration.amplitude, seed=s.learning.seed)


def scene_settings(s: Scenario) -> SceneSettings:
    """What the 3-D scene (the Foxglove bridge's and the recording's) draws with."""
    c = s.safety
    return SceneSettings(length_m=s.units.length_m, F=s.F.tolist(), thrust_limit=s.controller.thrust_limit,
                         keep_out_radius=c.keep_out_radius, docking_axis=list(c.docking_axis),
                         corridor_half_angle_deg=c.corridor_half_angle_deg, corridor_range=c.corridor_range)


def command_steps(s: Scenario, realtime: bool = False) -> int:
    """Every how many steps a lockstep plant waits for its command and the estimator publishes (1: every step).

    The controller computes a command every ``samples_per_command`` steps and only sends the held one again in
    between; in lockstep nothing else happens there, so those steps need neither an estimate nor a command on
    the bus: two of a step's deliveries out of five. Exact only when nothing lost on such a step changes a number:
    no measurement (the estimator predicts through a step whose message is lost, with the same held thrust), no
    controller telemetry, and no bus fault on the exostate (each step's is the learner's data). Otherwise, and in
    real time (a plant's every step has a deadline), every step, as before."""
    hold = s.learning.samples_per_command
    exostate_faults = any(isinstance(f, BusFault) and f.key == "exostate" for f in s.faults)
    exact = s.sensor_every % hold == 0 and downlink_every(s.dt) % hold == 0 and not exostate_faults
    return hold if exact and not realtime else 1


def service_configs(s: Scenario, *, steps: int, realtime: bool = False, mavlink_url: str | None = None,
                    signing_passphrase_file: str = "", recording_path: str | None = None,
                    foxglove: tuple[str, int] | None = None) -> ServiceConfigs:
    """Every service's configuration; the MAVLink bridge only when ``mavlink_url`` is given, the recorder only
    with a ``recording_path``, the Foxglove bridge only with ``foxglove`` (host, port)."""
    model = s.model()
    k0, k1 = s.window_steps()
    eta = exploration_signal(s)
    every = period_steps(s.dt, s.learning.samples_per_command) if s.safety.abort else 0
    awaited = command_steps(s, realtime)  # the plant's and the estimator's cadence
    monitor = AbortMonitorConfig(every=every, safety=s.safety, mean_motion=s.orbit.mean_motion,
                                 thrust_limit=s.controller.thrust_limit,
                                 range_sigma=s.sensor.range_sigma) if every else None
    flight = [*FLIGHT_SERVICES, *(["abort_monitor"] if monitor else [])]
    # An operator's re-learn may ask for any window up to the longest LRN_WIN_S that ends at the current step.
    history = max(k1 + 1, round(RELEARN_WINDOW_MAX * s.steps + HISTORY_SLACK_S * s.learning.sample_rate_hz))
    plant = PlantConfig(
        A=model.A.tolist(), B=model.B.tolist(), C=model.C.tolist(), D=model.D.tolist(), E=model.E.tolist(),
        F=model.F.tolist(), dt=s.dt, x0=s.x0.tolist(), v0=s.v0.tolist(), sensor=s.sensor,
        sensor_every=s.sensor_every, steps=steps, realtime=realtime, await_every=awaited,
        range_every=every if s.sensor.range_sigma > 0 else 0,
        faults=[f for f in s.faults if isinstance(f, WorldFault)], fault_seed=s.sensor.seed + 1,
        dynamics_changes=[(f.at, s.model(f.ratio).A.tolist()) for f in s.faults if f.kind in DYNAMICS_FAULTS],
        orbit=list(orbit_of(s)) if s.plant.truth == "nonlinear" else [],
        wait_for=[*flight, *(["mavlink_bridge"] if mavlink_url else []),
                  *(["recorder"] if recording_path else []), *(["foxglove_bridge"] if foxglove else [])])
    o = s.orbit
    s_j2 = float(j2_s(o.reference_radius_km, math.radians(o.inclination_deg), o.j2, o.earth_radius_km))
    estimator = EstimatorConfig(dt=s.dt, mean_motion=o.mean_motion, sigma=s.sensor.sigma, j2_s=s_j2,
                                exosystem=s.E.tolist(), history=history, settings=s.estimator, abort_every=every,
                                publish_every=awaited)
    controller = ControllerConfig(
        dt=s.dt, hold=s.learning.samples_per_command, q=model.E.shape[0], limits=s.controller,
        K0=s.initial_gain.tolist(), exploration_amplitudes=eta.amplitudes.tolist(),
        exploration_frequencies=eta.frequencies.tolist(), exploration_phases=eta.phases.tolist(),
        barrier_k=k1, lockstep=not realtime, relearn_window_s=s.learning.relearn_duration_s, safety=s.safety,
        mean_motion=s.orbit.mean_motion, abort_every=every, abort_lag=ABORT_LAG_PERIODS * every)
    lrn = s.learning
    learner = LearnerConfig(
        dt=s.dt, hold=lrn.samples_per_command, k0=k0, k1=k1, C=model.C.tolist(), F=model.F.tolist(), Q=s.Q.tolist(),
        R=s.R.tolist(), Qbar=s.Qbar.tolist(), Rbar=s.Rbar.tolist(), P0=s.P0.tolist(), history=history, settings=lrn,
        monitor_steps=round(lrn.monitor_s * lrn.sample_rate_hz) // lrn.samples_per_command * lrn.samples_per_command,
        max_window_steps=round(RELEARN_WINDOW_MAX * s.steps),  # the history holds that much (see above)
        lockstep=not realtime)
    params = ParamsConfig(params=[(p.name, p.value, p.minimum, p.maximum) for p in parameter_specs(s)])
    bridge = None
    if mavlink_url:
        bridge = BridgeConfig(url=mavlink_url, settings=s.mavlink, length_m=s.units.length_m,
                              C=model.C.tolist(), F=model.F.tolist(), services=["plant", *flight],
                              tlog_path="",
                              signing_passphrase_file=signing_passphrase_file)
    recorder = RecorderConfig(path=recording_path, scenario=scenario_json(s),
                              scene=scene_settings(s)) if recording_path else None
    viewer = FoxgloveBridgeConfig(host=foxglove[0], port=foxglove[1], scene=scene_settings(s)) if foxglove else None
    return ServiceConfigs(plant, params, estimator, controller, learner, bridge, recorder, monitor, viewer)
