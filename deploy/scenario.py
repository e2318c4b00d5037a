"""Scenarios: TOML files that hold every parameter of a run.

A scenario is a built-in name (``deploy/scenarios/<name>.toml``) or a path. A file may begin with
``extends = "<built-in name>"`` and then names only the keys it changes. The built-in files are the one
place defaults live; every key is documented in them and in :data:`KEYS`. Errors a user can make end in
:class:`ScenarioError`, one sentence naming the key and what to change.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from bus_schema.faults import BusFault
from bus_schema.messages import MODES, STREAMS
from deploy.expectations import Expectation
from deploy.process_faults import RESTARTABLE, ProcessFault
from numerics.kron import Array
from sim_bridge.faults import DYNAMICS_FAULTS, FaultSpec
from sim_bridge.model import (
    ModelError,
    OutputRegulationModel,
    cw_j2_matrices,
    exosystem_matrix,
    paper_disturbance_matrix,
    paper_tracking_matrix,
    position_output_matrix,
)


class ScenarioError(ValueError):
    """A scenario that cannot be run as written; the message names the key and the fix."""


# Every key a scenario may hold, with what it means. The built-in files give every required one a value.
KEYS: dict[str, str] = {
    "description": "one line saying what the scenario is for",
    "extends": "a built-in scenario whose keys this file starts from",
    "orbit.mean_motion": "mean motion n̄ of the chief's reference orbit, 1/s",
    "orbit.reference_radius_km": "reference orbit radius r_ref, km",
    "orbit.inclination_deg": "inclination i of the reference orbit, degrees (enters s and c)",
    "orbit.earth_radius_km": "Earth's radius R_e, km",
    "orbit.j2": "Earth's J2 coefficient",
    "exosystem.frequencies": "rad/s; E = bdiag([[0, ω], [−ω, 0]]) with one block per frequency",
    "exosystem.E": "optional q×q matrix given whole; replaces exosystem.frequencies",
    "exosystem.initial_state": "v(0), q numbers",
    "model.D": "\"paper\" (the paper's J2 columns, needs q = 8) or a 6×q matrix",
    "model.F": "\"paper\" (F = [I3 0]) or a 3×q matrix; the tracking error is e = Cx + Fv",
    "plant.initial_state": "x(0) = [x, y, z, ẋ, ẏ, ż] in the Hill frame, scenario units",
    "plant.truth": "\"linear\" (the CW+J2 model, exactly) or \"nonlinear\" (chief and deputy as two bodies with J2, "
                   "sim_bridge/nonlinear.py)",
    "cost.Q": "state weight: a number (that multiple of I6) or a 6×6 matrix",
    "cost.R": "input weight: a number (that multiple of I3) or a 3×3 matrix",
    "cost.Qbar": "Problem 1 weight on X: a number or a 6×6 matrix",
    "cost.Rbar": "Problem 1 weight on U: a number or a 3×3 matrix",
    "exploration.amplitude": "peak exploration input per axis (sum of sines), scenario units of acceleration",
    "exploration.tones": "sinusoids per axis, all frequencies distinct",
    "exploration.band_rad_s": "[low, high] frequency band of the tones, rad/s",
    "exploration.initial_gain": "K0 during exploration: 0 or a 3×6 matrix; need not stabilise",
    "learning.duration_s": "length of the learning window, s",
    "learning.sample_rate_hz": "state samples per second seen by the learner",
    "learning.samples_per_command": "samples per held thrust command (2 lets the learner integrate by Simpson)",
    "learning.interval_steps": "samples per data interval [t_l, t_l+1]; a multiple of samples_per_command",
    "learning.algorithm": "\"vi\" (Algorithm 2) or \"pi\" (VI, then off-policy policy iteration from its K)",
    "learning.step": "\"adaptive\" (step control on the Riccati residual) or \"paper\" (ε_k = 1/k)",
    "learning.threshold": "ε in the stop rule |P_k − P_k−1|/ε_k < ε",
    "learning.seed": "seed of the exploration signal",
    "learning.P0": "initial value matrix: a positive number (that multiple of I6) or a 6×6 matrix",
    "learning.reset_bound": "b in B_r = {P ⪰ 0, |P| ≤ b(r+1)} (the paper: 10)",
    "learning.max_evaluations": "cap on evaluations of the VI map; reaching it is reported",
    "learning.pi_max_iterations": "cap on policy-iteration steps for algorithm = \"pi\"",
    "learning.start_s": "adpdock run: the learning window starts this long into the run (the filter settles)",
    "learning.relearn_duration_s": "length of a re-learning window (operator's or the learner's own), s: the "
                                   "LRN_WIN_S parameter's starting value, 0.25 to 2 times learning.duration_s "
                                   "(default: learning.duration_s)",
    "learning.monitor_s": "after a release the learner checks its value function on each this many seconds of fresh "
                          "data (the Bellman residual); 0: never",
    "learning.relearn_residual": "relative Bellman residual on fresh data beyond which (twice in a row) the learner "
                                 "asks the controller to re-learn",
    "sensor.sigma": "position noise σ per axis, scenario length units",
    "sensor.rate_hz": "position measurements per second; must divide learning.sample_rate_hz",
    "sensor.seed": "seed of the measurement noise",
    "estimator.model": "\"cw\" (nominal Clohessy–Wiltshire, this mean motion) or \"kinematic\" (double integrator)",
    "estimator.accel_noise": "process noise: white acceleration density, scenario units/s²·√s",
    "estimator.initial_position_sigma": "prior σ of the position at the first measurement",
    "estimator.initial_velocity_sigma": "prior σ of the velocity at the first measurement",
    "estimator.innovation_gate": "a measurement with χ² innovation d² (3 dof) beyond this is an outlier, not fused",
    "estimator.max_rejections": "outliers in a row after which the filter re-initialises at the measurement",
    "estimator.efficiency_sigma": "prior σ of each thruster axis's efficiency (delivered / commanded thrust), "
                                  "estimated by the filter; 0: assumed 1, not estimated",
    "estimator.efficiency_noise": "how fast the efficiencies may change: random-walk density, 1/√s",
    "controller.thrust_limit": "per-axis saturation of the thrust acceleration",
    "controller.stale_s": "SAFE when the estimate has fused no measurement for this long, s",
    "controller.max_position_sigma": "SAFE when the estimate's position σ exceeds this",
    "controller.recover_s": "healthy this long before SAFE hands back, s",
    "controller.max_gain": "gains with any entry larger than this are refused",
    "controller.transfer_s": "bumpless transfer: when new gains replace held ones, the command's jump fades out "
                             "linearly over this long, s (0: at once)",
    "units.length_m": "metres per scenario length unit (1000 for km); ground tools are given metres",
    "mavlink.system_id": "the vehicle's MAVLink system id, 1…255 (its component id is 1)",
    "mavlink.position_rate_hz": "LOCAL_POSITION_NED and telemetry messages per wall-clock second",
    "run.duration_s": "adpdock run: simulated length of the whole run, s",
    "run.realtime": "adpdock run / faults: pace the plant to the wall clock (true) or fly in lockstep (false)",
    "success.position_tolerance": "docked: |position − reference| below this ...",
    "success.speed_tolerance": "... and |velocity − reference velocity| below this ...",
    "success.dwell_s": "... held for this long, s",
    "faults": "[[faults]] tables: kind (world: sim_bridge/faults.py, bus: bus_schema/faults.py, process: "
              "deploy/process_faults.py), at (s), duration (s, default: to the end), and the kind's parameters",
    "expect": "[[expect]] tables: kind (see deploy/expectations.py), an optional name, and the kind's parameters",
}
OPTIONAL = {"description", "extends", "exosystem.E", "faults", "expect", "learning.relearn_duration_s"}

# [[faults]] and [[expect]]: the parameters each kind takes (beyond kind, at, duration / name)
FAULT_PARAMS: dict[str, tuple[str, ...]] = {
    "sensor_dropout": (), "sensor_bias": ("bias",), "sensor_outliers": ("rate", "magnitude"),
    "sensor_noise": ("factor",), "thruster_stuck": ("axis", "value"), "thruster_dead": ("axis",),
    "thrust_efficiency": ("axis", "efficiency"), "mass_change": ("ratio",), "mean_motion_error": ("ratio",),
    "clock_stall": ("duration",),
    "message_loss": ("key", "fraction"), "message_delay": ("key", "delay_s", "jitter_s"),
    "message_garbage": ("key", "fraction"), "service_kill": ("service",), "service_hang": ("service",),
}
TRUTHS = ("linear", "nonlinear")
BUS_KINDS = ("message_loss", "message_delay", "message_garbage")
PROCESS_KINDS = ("service_kill", "service_hang")
EXPECT_PARAMS: dict[str, tuple[str, ...]] = {
    "mode_within": ("mode", "within_s", "after", "fault", "from_mode"),
    "mode_never": ("mode", "fault", "after_s"),
    "tracking_error_below": ("bound", "after", "after_s", "fault"),
    "thrust_within": ("limit",), "docked": (), "deadlines_met": ("count",),
    "restarted": ("service", "count"), "event": ("contains", "source"), "rejections_counted": ("fault",),
}
N, M, P_OUT = 6, 3, 3  # CW state, thrust axes, position outputs


@dataclass(frozen=True)
class Scenario:
    """A validated scenario: plain values and arrays, ready to build the model and the learner from."""

    name: str
    description: str
    mean_motion: float
    reference_radius_km: float
    inclination_deg: float
    earth_radius_km: float
    j2: float
    E: Array
    v0: Array
    D: Array
    F: Array
    x0: Array
    truth: str
    Q: Array
    R: Array
    Qbar: Array
    Rbar: Array
    exploration_amplitude: float
    exploration_tones: int
    exploration_band: tuple[float, float]
    initial_gain: Array
    duration_s: float
    sample_rate_hz: float
    samples_per_command: int
    interval_steps: int
    algorithm: str
    step: str
    threshold: float
    seed: int
    P0: Array
    reset_bound: float
    max_evaluations: int
    pi_max_iterations: int
    relearn_duration_s: float
    monitor_s: float
    relearn_residual: float
    learning_start_s: float
    sensor_sigma: float
    sensor_every: int
    sensor_seed: int
    estimator_model: str
    accel_noise: float
    initial_position_sigma: float
    initial_velocity_sigma: float
    innovation_gate: float
    max_rejections: int
    efficiency_sigma: float
    efficiency_noise: float
    thrust_limit: float
    stale_s: float
    max_position_sigma: float
    recover_s: float
    max_gain: float
    transfer_s: float
    length_m: float
    mavlink_system_id: int
    mavlink_position_rate_hz: float
    run_duration_s: float
    position_tolerance: float
    speed_tolerance: float
    dwell_s: float
    realtime: bool = False
    faults: tuple[FaultSpec | BusFault | ProcessFault, ...] = ()
    expectations: tuple[Expectation, ...] = ()
    # The flat table (extends resolved) this scenario was validated from: a run folder or a recording keeps it,
    # so a report rebuilds the same scenario. A dataclasses.replace()d scenario no longer matches it; make
    # variants that fly with derive().
    table: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)

    @property
    def dt(self) -> float:
        return 1.0 / self.sample_rate_hz

    def window_steps(self) -> tuple[int, int]:
        """adpdock run: the learning window's first and last step, both on command boundaries."""
        hold = self.samples_per_command
        k0 = round(self.learning_start_s * self.sample_rate_hz)
        k0 += -k0 % hold
        return k0, k0 + self.steps

    @property
    def steps(self) -> int:
        """Samples in the learning window, rounded down to whole commands."""
        total = round(self.duration_s * self.sample_rate_hz)
        return total - total % self.samples_per_command

    def model(self, mean_motion_ratio: float = 1.0) -> OutputRegulationModel:
        """The plant of this scenario (the oracle's and the simulator's; never the learner's); with a ratio, the
        plant whose true mean motion is that multiple of the nominal one (a mean_motion_error fault)."""
        A, B = cw_j2_matrices(self.mean_motion * mean_motion_ratio, self.reference_radius_km, self.inclination_deg,
                              j2=self.j2, earth_radius=self.earth_radius_km)
        try:
            return OutputRegulationModel(A=A, B=B, C=position_output_matrix(), D=self.D, E=self.E, F=self.F)
        except ModelError as exc:
            raise ScenarioError(f"the scenario's matrices do not fit together: {exc}") from exc


def changed_model(s: Scenario) -> OutputRegulationModel:
    """The plant at the end of the run: the scenario's, changed by every plant-changing fault that lasts to the
    end (thrust_efficiency, mass_change, mean_motion_error): what re-learned gains are judged against."""
    ratio = math.prod(f.ratio for f in s.faults if f.kind == "mean_motion_error")
    m = s.model(ratio)
    gain = np.ones(M)
    for f in s.faults:
        if f.kind == "thrust_efficiency" and f.duration is None:
            gain[f.axis] *= f.efficiency
        elif f.kind == "mass_change" and f.duration is None:
            gain /= f.ratio
    return OutputRegulationModel(A=m.A, B=m.B * gain, C=m.C, D=m.D, E=m.E, F=m.F)


def orbit_of(s: Scenario) -> tuple[float, float, float, float, float]:
    """The nonlinear truth's orbit in scenario length units: (radius, inclination rad, μ = n²r³, J2, Earth radius)."""
    per_km = 1000.0 / s.length_m
    r = s.reference_radius_km * per_km
    return (r, math.radians(s.inclination_deg), s.mean_motion**2 * r**3, s.j2, s.earth_radius_km * per_km)


def builtin_names() -> list[str]:
    """Names of the scenarios shipped in deploy/scenarios."""
    folder = resources.files("deploy") / "scenarios"
    return sorted(p.name.removesuffix(".toml") for p in folder.iterdir() if p.name.endswith(".toml"))


def _read_toml(text: str, origin: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{origin} is not valid TOML ({exc}); fix the syntax at that line") from exc


def _builtin_table(name: str) -> dict[str, Any]:
    if name not in builtin_names():
        raise ScenarioError(f"no built-in scenario named {name!r}; choose one of {', '.join(builtin_names())} "
                            "or give a path to a .toml file")
    text = (resources.files("deploy") / "scenarios" / f"{name}.toml").read_text(encoding="utf-8")
    return _read_toml(text, f"built-in scenario {name!r}")


def _flatten(table: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in table.items():
        dotted = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(_flatten(value, dotted + "."))
        else:
            flat[dotted] = value
    return flat


def _resolve_extends(flat: dict[str, Any], chain: tuple[str, ...] = ()) -> dict[str, Any]:
    """Merge ``flat`` over the built-in it extends (which may extend another), keys of ``flat`` winning."""
    base = flat.get("extends")
    if base is None:
        return flat
    if not isinstance(base, str):
        raise ScenarioError("extends must be the name of a built-in scenario, in quotes")
    if base in chain:
        raise ScenarioError(f"extends forms a cycle: {' -> '.join((*chain, base))}; break it")
    merged = {**_resolve_extends(_flatten(_builtin_table(base)), (*chain, base)), **flat}
    merged.pop("extends")
    return merged


def load_scenario(spec: str) -> Scenario:
    """A built-in name or a path to a TOML file, validated; raises ScenarioError naming what is wrong."""
    path = Path(spec)
    if spec.endswith(".toml") or path.exists():
        if not path.is_file():
            raise ScenarioError(f"scenario file {spec} does not exist; give a built-in name "
                                f"({', '.join(builtin_names())}) or an existing .toml path")
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ScenarioError(f"cannot read scenario file {spec} ({exc})") from exc
        table = _read_toml(text, f"scenario file {spec}")
        name = path.stem
    else:
        table = _builtin_table(spec)
        name = spec
    return _validate(name, _resolve_extends(_flatten(table), (name,)))


def scenario_json(s: Scenario) -> str:
    """What a run folder (scenario.json) and a recording keep of the scenario: its name and table."""
    return json.dumps({"name": s.name, "table": s.table})


def scenario_from_json(text: str, origin: str) -> Scenario:
    """The scenario :func:`scenario_json` saved, validated again; ScenarioError names ``origin`` if it is not one."""
    try:
        saved = json.loads(text)
        name, table = saved["name"], saved["table"]
    except (json.JSONDecodeError, TypeError, KeyError) as exc:
        raise ScenarioError(f"{origin} holds no saved scenario ({exc}); it was not written by adpdock run") from None
    return _validate(str(name), dict(table))


def derive(s: Scenario, changes: dict[str, Any]) -> Scenario:
    """``s`` with some dotted keys changed (e.g. {"sensor.sigma": 0.02}), validated like a file."""
    return _validate(s.name, {**s.table, **changes})


def _unknown_key_message(key: str) -> str:
    close = difflib.get_close_matches(key, list(KEYS), n=1)
    hint = f"; did you mean {close[0]}?" if close else "; see the keys documented in deploy/scenarios/paper.toml"
    return f"unknown scenario key {key}{hint}"


def _validate(name: str, flat: dict[str, Any]) -> Scenario:
    for key in flat:
        if key not in KEYS:
            raise ScenarioError(_unknown_key_message(key))
    for key in KEYS:
        if key not in flat and key not in OPTIONAL:
            raise ScenarioError(f"scenario is missing key {key} ({KEYS[key]}); add it or begin the file with "
                                f"extends = \"{builtin_names()[0]}\"")
    r = _Reader(flat)
    if "exosystem.E" in flat:
        E = r.matrix("exosystem.E")
        if E.shape[0] != E.shape[1]:
            raise ScenarioError(f"exosystem.E must be square; got {E.shape[0]}×{E.shape[1]}")
    else:
        freqs = r.vector("exosystem.frequencies", minimum=0.0)
        if freqs.size == 0:
            raise ScenarioError("exosystem.frequencies is empty; give at least one frequency in rad/s")
        E = exosystem_matrix(freqs)
    q = E.shape[0]
    mean_motion = r.number("orbit.mean_motion", exclusive_minimum=0.0)
    radius = r.number("orbit.reference_radius_km", exclusive_minimum=0.0)
    j2 = r.number("orbit.j2", minimum=0.0)
    earth_radius = r.number("orbit.earth_radius_km", exclusive_minimum=0.0)
    if flat["model.D"] == "paper":
        if q != 8:
            raise ScenarioError(f"model.D = \"paper\" needs the paper's 8 exostates but the exosystem has {q}; "
                                f"give model.D as a 6×{q} matrix")
        D = paper_disturbance_matrix(mean_motion, radius, j2=j2, earth_radius=earth_radius)
    else:
        D = r.matrix("model.D", shape=(N, q))
    if flat["model.F"] == "paper":
        if q < P_OUT:
            raise ScenarioError(f"model.F = \"paper\" (F = [I3 0]) needs at least 3 exostates; the exosystem has {q}")
        F = paper_tracking_matrix(q)
    else:
        F = r.matrix("model.F", shape=(P_OUT, q))
    band = r.vector("exploration.band_rad_s", length=2, minimum=0.0)
    if not 0.0 < band[0] < band[1]:
        raise ScenarioError(f"exploration.band_rad_s = {band.tolist()} must be [low, high] with 0 < low < high")
    samples_per_command = r.integer("learning.samples_per_command", minimum=1)
    interval_steps = r.integer("learning.interval_steps", minimum=1)
    if interval_steps % samples_per_command:
        raise ScenarioError(f"learning.interval_steps = {interval_steps} must be a multiple of "
                            f"learning.samples_per_command = {samples_per_command}")
    sample_rate = r.number("learning.sample_rate_hz", exclusive_minimum=0.0)
    sensor_rate = r.number("sensor.rate_hz", exclusive_minimum=0.0)
    sensor_every = sample_rate / sensor_rate
    if abs(sensor_every - round(sensor_every)) > 1e-9 or round(sensor_every) < 1:
        raise ScenarioError(f"sensor.rate_hz = {sensor_rate:g} must divide learning.sample_rate_hz = {sample_rate:g} "
                            "(the sensor measures every whole number of plant steps)")
    scenario = Scenario(
        name=name,
        description=str(flat.get("description", "")),
        mean_motion=mean_motion,
        reference_radius_km=radius,
        inclination_deg=r.number("orbit.inclination_deg", minimum=0.0, maximum=180.0),
        earth_radius_km=earth_radius,
        j2=j2,
        E=E,
        v0=r.vector("exosystem.initial_state", length=q),
        D=D,
        F=F,
        x0=r.vector("plant.initial_state", length=N),
        truth=r.choice("plant.truth", TRUTHS),
        Q=r.weight("cost.Q", N, definite=False),
        R=r.weight("cost.R", M),
        Qbar=r.weight("cost.Qbar", N),
        Rbar=r.weight("cost.Rbar", M),
        exploration_amplitude=r.number("exploration.amplitude", exclusive_minimum=0.0),
        exploration_tones=r.integer("exploration.tones", minimum=1),
        exploration_band=(float(band[0]), float(band[1])),
        initial_gain=r.gain("exploration.initial_gain"),
        duration_s=r.number("learning.duration_s", exclusive_minimum=0.0),
        sample_rate_hz=sample_rate,
        samples_per_command=samples_per_command,
        interval_steps=interval_steps,
        algorithm=r.choice("learning.algorithm", ("vi", "pi")),
        step=r.choice("learning.step", ("adaptive", "paper")),
        threshold=r.number("learning.threshold", exclusive_minimum=0.0),
        seed=r.integer("learning.seed", minimum=0),
        P0=r.weight("learning.P0", N),
        reset_bound=r.number("learning.reset_bound", exclusive_minimum=0.0),
        max_evaluations=r.integer("learning.max_evaluations", minimum=1),
        pi_max_iterations=r.integer("learning.pi_max_iterations", minimum=1),
        relearn_duration_s=(r.number("learning.relearn_duration_s", exclusive_minimum=0.0)
                            if "learning.relearn_duration_s" in flat else r.number("learning.duration_s")),
        monitor_s=r.number("learning.monitor_s", minimum=0.0),
        relearn_residual=r.number("learning.relearn_residual", exclusive_minimum=0.0),
        learning_start_s=r.number("learning.start_s", minimum=0.0),
        sensor_sigma=r.number("sensor.sigma", minimum=0.0),
        sensor_every=round(sensor_every),
        sensor_seed=r.integer("sensor.seed", minimum=0),
        estimator_model=r.choice("estimator.model", ("cw", "kinematic")),
        accel_noise=r.number("estimator.accel_noise", minimum=0.0),
        initial_position_sigma=r.number("estimator.initial_position_sigma", exclusive_minimum=0.0),
        initial_velocity_sigma=r.number("estimator.initial_velocity_sigma", exclusive_minimum=0.0),
        innovation_gate=r.number("estimator.innovation_gate", exclusive_minimum=0.0),
        max_rejections=r.integer("estimator.max_rejections", minimum=0),
        efficiency_sigma=r.number("estimator.efficiency_sigma", minimum=0.0),
        efficiency_noise=r.number("estimator.efficiency_noise", minimum=0.0),
        thrust_limit=r.number("controller.thrust_limit", exclusive_minimum=0.0),
        stale_s=r.number("controller.stale_s", exclusive_minimum=0.0),
        max_position_sigma=r.number("controller.max_position_sigma", exclusive_minimum=0.0),
        recover_s=r.number("controller.recover_s", minimum=0.0),
        max_gain=r.number("controller.max_gain", exclusive_minimum=0.0),
        transfer_s=r.number("controller.transfer_s", minimum=0.0),
        length_m=r.number("units.length_m", exclusive_minimum=0.0),
        mavlink_system_id=r.integer("mavlink.system_id", minimum=1, maximum=255),
        mavlink_position_rate_hz=r.number("mavlink.position_rate_hz", minimum=0.1, maximum=50.0),
        run_duration_s=r.number("run.duration_s", exclusive_minimum=0.0),
        position_tolerance=r.number("success.position_tolerance", exclusive_minimum=0.0),
        speed_tolerance=r.number("success.speed_tolerance", exclusive_minimum=0.0),
        dwell_s=r.number("success.dwell_s", minimum=0.0),
        realtime=r.boolean("run.realtime"),
        faults=_faults(flat.get("faults", [])),
    )
    scenario = dataclasses.replace(scenario, expectations=_expectations(flat.get("expect", []), scenario),
                                   table=flat)
    if scenario.steps < scenario.interval_steps:
        raise ScenarioError(f"learning.duration_s = {scenario.duration_s:g} s holds fewer samples than one interval "
                            f"of {interval_steps}; lengthen the window or shorten learning.interval_steps")
    if scenario.window_steps()[1] * scenario.dt > scenario.run_duration_s:
        raise ScenarioError(f"run.duration_s = {scenario.run_duration_s:g} s ends before the learning window "
                            f"(learning.start_s + learning.duration_s); lengthen the run")
    if not 0.25 * scenario.duration_s <= scenario.relearn_duration_s <= 2.0 * scenario.duration_s:
        raise ScenarioError(f"learning.relearn_duration_s = {scenario.relearn_duration_s:g} s must lie within 0.25 to "
                            f"2 times learning.duration_s = {scenario.duration_s:g} s")
    if scenario.truth == "nonlinear" and any(f.kind in DYNAMICS_FAULTS for f in scenario.faults):
        raise ScenarioError("a mean_motion_error changes the linear plant's A; the nonlinear truth's dynamics are its "
                            "orbit's: set plant.truth = \"linear\" or drop the fault")
    if any(f.kind == "clock_stall" for f in scenario.faults) and not scenario.realtime:
        raise ScenarioError("a clock_stall fault stalls the real-time clock; set run.realtime = true")
    if float(np.linalg.norm(scenario.P0, 2)) > scenario.reset_bound:
        raise ScenarioError(f"learning.P0 lies outside B_0 (|P0| > learning.reset_bound = {scenario.reset_bound:g}); "
                            "shrink P0 or raise the bound")
    return scenario


def _table_list(value: Any, key: str) -> list[dict[str, Any]]:
    if not isinstance(value, list) or not all(isinstance(e, dict) for e in value):
        raise ScenarioError(f"{key} must be written as [[{key}]] tables, one per entry")
    return value


def _entry(key: str, i: int, entry: dict[str, Any], allowed: tuple[str, ...], kinds: dict[str, tuple[str, ...]]):
    """The kind of the i-th [[key]] entry, after checking that it names only keys its kind takes."""
    kind = entry.get("kind")
    if kind not in kinds:
        raise ScenarioError(f"{key}[{i}].kind = {kind!r} is not one of {', '.join(kinds)}")
    extra = set(entry) - {"kind", *allowed, *kinds[kind]}
    if extra:
        raise ScenarioError(f"{key}[{i}] ({kind}) has no key {sorted(extra)[0]}; it takes "
                            f"{', '.join((*allowed, *kinds[kind]))}")
    return kind


# how each [[faults]] parameter is read and bounded
FAULT_READERS: dict[str, Callable[[_Reader, str], Any]] = {
    "at": lambda r, k: r.number(k, minimum=0.0),
    "duration": lambda r, k: r.number(k, exclusive_minimum=0.0),
    "bias": lambda r, k: tuple(r.vector(k, length=3).tolist()),
    "rate": lambda r, k: r.number(k, minimum=0.0, maximum=1.0),
    "magnitude": lambda r, k: r.number(k, minimum=0.0),
    "factor": lambda r, k: r.number(k, minimum=1.0),
    "axis": lambda r, k: r.integer(k, minimum=0, maximum=2),
    "value": lambda r, k: r.number(k),
    "efficiency": lambda r, k: r.number(k, minimum=0.0, maximum=1.0),
    "ratio": lambda r, k: r.number(k, minimum=0.1, maximum=10.0),
    "key": lambda r, k: r.choice(k, tuple(s for s in STREAMS if "<" not in s)),
    "fraction": lambda r, k: r.number(k, minimum=0.0, maximum=1.0),
    "delay_s": lambda r, k: r.number(k, minimum=0.0, maximum=10.0),
    "jitter_s": lambda r, k: r.number(k, minimum=0.0, maximum=10.0),
    "service": lambda r, k: r.choice(k, RESTARTABLE),
}


def _faults(value: Any) -> tuple[FaultSpec | BusFault | ProcessFault, ...]:
    faults = []
    for i, entry in enumerate(_table_list(value, "faults")):
        kind = _entry("faults", i, entry, ("at", "duration"), FAULT_PARAMS)
        missing = [p for p in ("at", *FAULT_PARAMS[kind]) if p not in entry]
        if missing:
            raise ScenarioError(f"faults[{i}] ({kind}) needs {missing[0]}")
        r = _Reader({f"faults[{i}].{k}": v for k, v in entry.items()}, docs=f"a {kind} fault")
        fields: dict[str, Any] = {"kind": kind}
        for param in (p for p in entry if p != "kind"):  # in the order written
            fields[param] = FAULT_READERS[param](r, f"faults[{i}].{param}")
        if kind in DYNAMICS_FAULTS and "duration" in entry:
            raise ScenarioError(f"faults[{i}]: {kind} changes the spacecraft from at on; remove duration")
        spec = BusFault if kind in BUS_KINDS else ProcessFault if kind in PROCESS_KINDS else FaultSpec
        faults.append(spec(**fields))
    return tuple(faults)


# how each [[expect]] parameter is read and bounded; what a kind needs, and its defaults
EXPECT_READERS: dict[str, Callable[[_Reader, str], Any]] = {
    "mode": lambda r, k: r.choice(k, MODES),
    "from_mode": lambda r, k: r.choice(k, MODES),
    "within_s": lambda r, k: r.number(k, minimum=0.0),
    "after": lambda r, k: r.choice(k, ("start", "end")),
    "fault": lambda r, k: r.integer(k, minimum=0),
    "bound": lambda r, k: r.number(k, exclusive_minimum=0.0),
    "after_s": lambda r, k: r.number(k, minimum=0.0),
    "limit": lambda r, k: r.number(k, exclusive_minimum=0.0),
    "service": lambda r, k: r.choice(k, RESTARTABLE),
    "count": lambda r, k: r.integer(k, minimum=0),
    "contains": lambda r, k: r.text(k),
    "source": lambda r, k: r.choice(k, ("plant", *RESTARTABLE)),
}
EXPECT_NEEDS = {"mode_within": ("mode", "within_s"), "mode_never": ("mode",), "tracking_error_below": ("bound",),
                "event": ("contains",)}
EXPECT_DEFAULTS: dict[str, dict[str, Any]] = {"tracking_error_below": {"after": "end"}, "deadlines_met": {"count": 0}}


def _expectations(value: Any, s: Scenario) -> tuple[Expectation, ...]:
    out = []
    for i, entry in enumerate(_table_list(value, "expect")):
        kind = _entry("expect", i, entry, ("name",), EXPECT_PARAMS)
        missing = [p for p in EXPECT_NEEDS.get(kind, ()) if p not in entry]
        if missing:
            raise ScenarioError(f"expect[{i}] ({kind}) needs {missing[0]}")
        r = _Reader({f"expect[{i}].{k}": v for k, v in entry.items()}, docs=f"a {kind} expectation")
        fields: dict[str, Any] = {"kind": kind, "name": str(entry.get("name", f"{kind} #{i}")),
                                  **EXPECT_DEFAULTS.get(kind, {})}
        for param in (p for p in entry if p not in ("kind", "name")):
            fields[param] = EXPECT_READERS[param](r, f"expect[{i}].{param}")
        if "fault" in EXPECT_PARAMS[kind]:  # the times refer to a declared fault, the first by default
            fields.setdefault("fault", 0)
            if fields["fault"] >= len(s.faults):
                raise ScenarioError(f"expect[{i}] refers to fault {fields['fault']} but the scenario declares "
                                    f"{len(s.faults)} [[faults]]")
        if kind == "rejections_counted" and s.faults[fields["fault"]].kind != "message_garbage":
            raise ScenarioError(f"expect[{i}] (rejections_counted) refers to fault {fields['fault']}, a "
                                f"{s.faults[fields['fault']].kind}; it needs a message_garbage fault")
        out.append(Expectation(**fields))
    return tuple(out)


class _Reader:
    """Typed access to the flat key table; every failure is a ScenarioError naming the key."""

    def __init__(self, flat: dict[str, Any], docs: str | None = None) -> None:
        self.flat = flat
        self.docs = docs  # what the keys are, when they are not KEYS (entries of [[faults]], [[expect]])

    def _fail(self, key: str, expected: str) -> ScenarioError:
        return ScenarioError(f"{key} must be {expected}; got {self.flat[key]!r} ({self.docs or KEYS[key]})")

    @staticmethod
    def _is_number(x: Any) -> bool:
        return isinstance(x, int | float) and not isinstance(x, bool)

    def number(self, key: str, *, minimum: float | None = None, maximum: float | None = None,
               exclusive_minimum: float | None = None) -> float:
        x = self.flat[key]
        if not self._is_number(x) or not math.isfinite(x):
            raise self._fail(key, "a finite number")
        if minimum is not None and x < minimum:
            raise self._fail(key, f"at least {minimum:g}")
        if exclusive_minimum is not None and x <= exclusive_minimum:
            raise self._fail(key, f"greater than {exclusive_minimum:g}")
        if maximum is not None and x > maximum:
            raise self._fail(key, f"at most {maximum:g}")
        return float(x)

    def text(self, key: str) -> str:
        x = self.flat[key]
        if not isinstance(x, str) or not x:
            raise self._fail(key, "a text (in quotes), not empty")
        return x

    def boolean(self, key: str) -> bool:
        x = self.flat[key]
        if not isinstance(x, bool):
            raise self._fail(key, "true or false")
        return x

    def integer(self, key: str, *, minimum: int, maximum: int | None = None) -> int:
        x = self.flat[key]
        if not isinstance(x, int) or isinstance(x, bool) or x < minimum:
            raise self._fail(key, f"a whole number of at least {minimum}")
        if maximum is not None and x > maximum:
            raise self._fail(key, f"a whole number from {minimum} to {maximum}")
        return x

    def choice(self, key: str, options: tuple[str, ...]) -> str:
        x = self.flat[key]
        if x not in options:
            raise self._fail(key, "one of " + ", ".join(f'"{o}"' for o in options))
        return str(x)

    def vector(self, key: str, *, length: int | None = None, minimum: float | None = None) -> Array:
        x = self.flat[key]
        what = f"a list of {length} finite numbers" if length is not None else "a list of finite numbers"
        if not isinstance(x, list) or not all(self._is_number(e) and math.isfinite(e) for e in x):
            raise self._fail(key, what)
        if length is not None and len(x) != length:
            raise self._fail(key, what)
        if minimum is not None and any(e < minimum for e in x):
            raise self._fail(key, f"{what}, each at least {minimum:g}")
        return np.array(x, dtype=float)

    def matrix(self, key: str, *, shape: tuple[int, int] | None = None) -> Array:
        x = self.flat[key]
        what = f"a {shape[0]}×{shape[1]} matrix (a list of {shape[0]} rows of {shape[1]} finite numbers)" if shape \
            else "a matrix (a list of equal-length rows of finite numbers)"
        rows_ok = isinstance(x, list) and len(x) > 0 and all(isinstance(row, list) and row for row in x)
        if not rows_ok or len({len(row) for row in x}) != 1 or not all(
                self._is_number(e) and math.isfinite(e) for row in x for e in row):
            raise self._fail(key, what)
        A = np.array(x, dtype=float)
        if shape is not None and A.shape != shape:
            raise self._fail(key, what)
        return A

    def weight(self, key: str, size: int, *, definite: bool = True) -> Array:
        """A number c (meaning c·I) or a size×size symmetric matrix; positive definite unless semidefinite allowed."""
        x = self.flat[key]
        kind = "positive definite" if definite else "positive semidefinite"
        what = f"a positive number or a {size}×{size} symmetric {kind} matrix"
        if self._is_number(x):
            if not math.isfinite(x) or x <= 0:
                raise self._fail(key, what)
            return float(x) * np.eye(size)
        if not isinstance(x, list):
            raise self._fail(key, what)
        try:
            W = self.matrix(key, shape=(size, size))
        except ScenarioError:
            raise self._fail(key, what) from None
        eig = np.linalg.eigvalsh(0.5 * (W + W.T))
        if not np.allclose(W, W.T) or (eig[0] <= 0 if definite else eig[0] < -1e-12 * max(1.0, eig[-1])):
            raise self._fail(key, what)
        return W

    def gain(self, key: str) -> Array:
        x = self.flat[key]
        if self._is_number(x) and x == 0:
            return np.zeros((M, N))
        if not isinstance(x, list):
            raise self._fail(key, f"0 or a {M}×{N} matrix")
        return self.matrix(key, shape=(M, N))
