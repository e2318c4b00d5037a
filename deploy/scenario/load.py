"""Scenarios: TOML files that hold every parameter of a run.

A scenario is a built-in name (``deploy/scenario/builtin/<name>.toml``) or a path. A file may begin with
``extends = "<built-in name>"`` and then names only the keys it changes. Each section decodes into the Struct
that declares it (:data:`deploy.scenario.sections.SECTIONS`: bounds and meaning beside the code that uses the
value); the checks here are the ones that span sections. Errors a user can make end in :class:`ScenarioError`,
one sentence naming the key and what to change.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from deploy.scenario import dispersion, entries
from deploy.scenario.decode import ScenarioError, array, decode, fields, matrix, vector
from deploy.scenario.dispersion import Dispersion
from deploy.scenario.expectations import Expectation
from deploy.scenario.sections import KEYS, REQUIRED, SECTIONS, Exosystem, Model, Orbit, Run, Success, Units
from numerics.kron import Array
from services.common.exploration import ExplorationSettings
from services.controller.core import ControllerLimits
from services.estimator.core import disturbance_model
from services.estimator.spec import EstimatorSettings
from services.learner.spec import LearningSettings
from services.mavlink_bridge.spec import MavlinkSettings
from services.safety.core import SafetyLimits
from sim_bridge.faults import DYNAMICS_FAULTS
from sim_bridge.model import (
    ModelError,
    OutputRegulationModel,
    cw_j2_matrices,
    exosystem_matrix,
    paper_disturbance_matrix,
    paper_tracking_matrix,
    position_output_matrix,
)
from sim_bridge.plant.spec import PlantSettings, SensorSettings

N, M, P_OUT = 6, 3, 3  # CW state, thrust axes, position outputs
BUILTIN = "builtin"  # the folder of deploy/scenario that holds the shipped scenarios


@dataclass(frozen=True)
class Scenario:
    """A validated scenario: its sections as decoded, and the matrices (the exosystem's, the model's, the costs)
    read with the shapes they imply."""

    name: str
    description: str
    orbit: Orbit
    plant: PlantSettings
    exploration: ExplorationSettings
    learning: LearningSettings  # relearn_duration_s resolved (its default is learning.duration_s)
    sensor: SensorSettings
    estimator: EstimatorSettings
    controller: ControllerLimits
    safety: SafetyLimits
    units: Units
    mavlink: MavlinkSettings
    run: Run
    success: Success
    E: Array
    v0: Array
    D: Array
    F: Array
    x0: Array
    Q: Array
    R: Array
    Qbar: Array
    Rbar: Array
    initial_gain: Array
    P0: Array
    faults: tuple[entries.Fault, ...] = ()
    expectations: tuple[Expectation, ...] = ()
    dispersion: tuple[Dispersion, ...] = ()  # how adpdock montecarlo varies it ([[dispersion]])
    # The flat table (extends resolved) this scenario was validated from: a run folder or a recording keeps it,
    # so a report rebuilds the same scenario. Make variants with derive(), which validates them again.
    table: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)

    @property
    def dt(self) -> float:
        return 1.0 / self.learning.sample_rate_hz

    @property
    def sensor_every(self) -> int:
        """Plant steps per measurement."""
        return round(self.learning.sample_rate_hz / self.sensor.rate_hz)

    @property
    def steps(self) -> int:
        """Samples in the learning window, rounded down to whole commands."""
        total = round(self.learning.duration_s * self.learning.sample_rate_hz)
        return total - total % self.learning.samples_per_command

    def window_steps(self) -> tuple[int, int]:
        """adpdock run: the learning window's first and last step, both on command boundaries."""
        hold = self.learning.samples_per_command
        k0 = round(self.learning.start_s * self.learning.sample_rate_hz)
        k0 += -k0 % hold
        return k0, k0 + self.steps

    def value(self, key: str) -> Any:
        """The decoded value of a dotted key (``controller.stale_s``)."""
        section, name = key.split(".", 1)
        return getattr(getattr(self, section), name)

    def model(self, mean_motion_ratio: float = 1.0) -> OutputRegulationModel:
        """The plant of this scenario (the oracle's and the simulator's; never the learner's); with a ratio, the
        plant whose true mean motion is that multiple of the nominal one (a mean_motion_error fault)."""
        o = self.orbit
        A, B = cw_j2_matrices(o.mean_motion * mean_motion_ratio, o.reference_radius_km, o.inclination_deg, j2=o.j2,
                              earth_radius=o.earth_radius_km)
        try:
            return OutputRegulationModel(A=A, B=B, C=position_output_matrix(), D=self.D, E=self.E, F=self.F)
        except ModelError as exc:
            raise ScenarioError(f"the scenario's matrices do not fit together: {exc}") from exc


def changed_model(s: Scenario) -> OutputRegulationModel:
    """The plant at the end of the run: the scenario's, changed by every plant-changing fault that lasts to the
    end (thrust_efficiency, mass_change, mean_motion_error): what re-learned gains are judged against."""
    ratio = math.prod(f.ratio for f in s.faults if f.kind == "mean_motion_error")
    m = s.model(ratio)
    thrust = np.ones(M)
    for f in s.faults:
        if f.kind == "thrust_efficiency" and f.duration is None:
            thrust[f.axis] *= f.efficiency
        elif f.kind == "mass_change" and f.duration is None:
            thrust /= f.ratio
    return OutputRegulationModel(A=m.A, B=m.B * thrust, C=m.C, D=m.D, E=m.E, F=m.F)


def orbit_of(s: Scenario) -> tuple[float, float, float, float, float]:
    """The nonlinear truth's orbit in scenario length units: (radius, inclination rad, μ = n²r³, J2, Earth radius)."""
    o, per_km = s.orbit, 1000.0 / s.units.length_m
    r = o.reference_radius_km * per_km
    return (r, math.radians(o.inclination_deg), o.mean_motion**2 * r**3, o.j2, o.earth_radius_km * per_km)


def builtin_names() -> list[str]:
    """Names of the scenarios shipped in deploy/scenario/builtin."""
    folder = resources.files("deploy.scenario") / BUILTIN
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
    text = (resources.files("deploy.scenario") / BUILTIN / f"{name}.toml").read_text(encoding="utf-8")
    return _read_toml(text, f"built-in scenario {name!r}")


def _flatten(table: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in table.items():
        if isinstance(value, dict):
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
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
        table, name = _read_toml(text, f"scenario file {spec}"), path.stem
    else:
        table, name = _builtin_table(spec), spec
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


def _sections(flat: dict[str, Any]) -> dict[str, Any]:
    """Every section decoded into its Struct, after the keys are known and the required ones present."""
    for key in flat:
        if key not in KEYS:
            close = difflib.get_close_matches(key, list(KEYS), n=1)
            hint = (f"; did you mean {close[0]}?" if close
                    else f"; see the keys documented in deploy/scenario/{BUILTIN}/paper.toml")
            raise ScenarioError(f"unknown scenario key {key}{hint}")
    for key in REQUIRED:
        if key not in flat:
            raise ScenarioError(f"scenario is missing key {key} ({KEYS[key]}); add it or begin the file with "
                                f"extends = \"{builtin_names()[0]}\"")
    tables: dict[str, dict[str, Any]] = {name: {} for name in SECTIONS}
    for key, value in flat.items():
        if "." in key:
            section, name = key.split(".", 1)
            tables[section][name] = value
    return {name: decode(f"{name}.", tables[name], cls) for name, cls in SECTIONS.items()}


def _exosystem(x: Exosystem, o: Orbit, m: Model) -> tuple[Array, Array, Array]:
    """E (given whole or from the frequencies), D and F, shaped by q."""
    if x.E is not None:
        E = matrix("exosystem.E", x.E, KEYS["exosystem.E"])
        if E.shape[0] != E.shape[1]:
            raise ScenarioError(f"exosystem.E must be square; got {E.shape[0]}×{E.shape[1]}")
    else:
        if not x.frequencies:
            raise ScenarioError("exosystem.frequencies is empty; give at least one frequency in rad/s")
        E = exosystem_matrix(np.array(x.frequencies))
    q = E.shape[0]
    if m.D == "paper":
        if q != 8:
            raise ScenarioError(f"model.D = \"paper\" needs the paper's 8 exostates but the exosystem has {q}; "
                                f"give model.D as a 6×{q} matrix")
        D = paper_disturbance_matrix(o.mean_motion, o.reference_radius_km, j2=o.j2, earth_radius=o.earth_radius_km)
    else:
        D = matrix("model.D", m.D, KEYS["model.D"], shape=(N, q))
    if m.F == "paper":
        if q < P_OUT:
            raise ScenarioError(f"model.F = \"paper\" (F = [I3 0]) needs at least 3 exostates; the exosystem has {q}")
        F = paper_tracking_matrix(q)
    else:
        F = matrix("model.F", m.F, KEYS["model.F"], shape=(P_OUT, q))
    return E, D, F


def _validate(name: str, flat: dict[str, Any]) -> Scenario:
    sec = _sections(flat)
    lrn: LearningSettings = sec["learning"]
    if lrn.relearn_duration_s is None:
        sec["learning"] = lrn = msgspec.structs.replace(lrn, relearn_duration_s=lrn.duration_s)
    exo, cost = sec.pop("exosystem"), sec.pop("cost")
    E, D, F = _exosystem(exo, sec["orbit"], sec.pop("model"))
    scenario = Scenario(
        name=name, description=str(flat.get("description", "")), **sec, E=E, D=D, F=F,
        v0=vector("exosystem.initial_state", exo.initial_state, KEYS["exosystem.initial_state"], length=E.shape[0]),
        x0=np.array(sec["plant"].initial_state),
        **{w: _array("cost", cost, w) for w in ("Q", "R", "Qbar", "Rbar")},
        initial_gain=_array("exploration", sec["exploration"], "initial_gain"), P0=_array("learning", lrn, "P0"),
        faults=entries.faults(flat.get("faults", [])),
        table=flat,
    )
    _check_across_sections(scenario)
    return dataclasses.replace(scenario, expectations=entries.expectations(flat.get("expect", []), scenario.faults),
                               dispersion=dispersion.read(flat.get("dispersion", []), scenario))


def _array(section: str, struct: Any, name: str) -> Array:
    return array(f"{section}.{name}", getattr(struct, name), fields(type(struct))[name])


def _check_across_sections(s: Scenario) -> None:
    lrn = s.learning
    if (why := s.safety.check()) is not None:
        raise ScenarioError(why)
    if s.sensor.range_sigma > 0 and not s.safety.abort:
        raise ScenarioError(f"sensor.range_sigma = {s.sensor.range_sigma:g} needs safety.abort = true: the "
                            "rangefinder's distances go to the abort monitor alone")
    low, high = s.exploration.band_rad_s
    if not 0.0 < low < high:
        raise ScenarioError(f"exploration.band_rad_s = {[low, high]} must be [low, high] with 0 < low < high")
    if lrn.interval_steps % lrn.samples_per_command:
        raise ScenarioError(f"learning.interval_steps = {lrn.interval_steps} must be a multiple of "
                            f"learning.samples_per_command = {lrn.samples_per_command}")
    every = lrn.sample_rate_hz / s.sensor.rate_hz
    if abs(every - round(every)) > 1e-9 or round(every) < 1:
        raise ScenarioError(f"sensor.rate_hz = {s.sensor.rate_hz:g} must divide learning.sample_rate_hz = "
                            f"{lrn.sample_rate_hz:g} (the sensor measures every whole number of plant steps)")
    if s.controller.stale_s <= 1.0 / s.sensor.rate_hz:
        raise ScenarioError(f"controller.stale_s = {s.controller.stale_s:g} s is no longer than the sensor's period, "
                            f"{1.0 / s.sensor.rate_hz:g} s (sensor.rate_hz = {s.sensor.rate_hz:g}): the controller "
                            "would go SAFE between two measurements; set it to a few periods")
    if s.steps < lrn.interval_steps:
        raise ScenarioError(f"learning.duration_s = {lrn.duration_s:g} s holds fewer samples than one interval "
                            f"of {lrn.interval_steps}; lengthen the window or shorten learning.interval_steps")
    if s.window_steps()[1] * s.dt > s.run.duration_s:
        raise ScenarioError(f"run.duration_s = {s.run.duration_s:g} s ends before the learning window "
                            f"(learning.start_s + learning.duration_s); lengthen the run")
    if not 0.25 * lrn.duration_s <= lrn.relearn_duration_s <= 2.0 * lrn.duration_s:
        raise ScenarioError(f"learning.relearn_duration_s = {lrn.relearn_duration_s:g} s must lie within 0.25 to "
                            f"2 times learning.duration_s = {lrn.duration_s:g} s")
    if s.plant.truth == "nonlinear" and any(f.kind in DYNAMICS_FAULTS for f in s.faults):
        raise ScenarioError("a mean_motion_error changes the linear plant's A; the nonlinear truth's dynamics are its "
                            "orbit's: set plant.truth = \"linear\" or drop the fault")
    if any(f.kind == "clock_stall" for f in s.faults) and not s.run.realtime:
        raise ScenarioError("a clock_stall fault stalls the real-time clock; set run.realtime = true")
    if s.estimator.disturbance_sigma > 0:
        try:
            disturbance_model(s.E)
        except ValueError as exc:
            raise ScenarioError(f"estimator.disturbance_sigma = {s.estimator.disturbance_sigma:g}: {exc}") from exc
    if float(np.linalg.norm(s.P0, 2)) > lrn.reset_bound:
        raise ScenarioError(f"learning.P0 lies outside B_0 (|P0| > learning.reset_bound = {lrn.reset_bound:g}); "
                            "shrink P0 or raise the bound")
