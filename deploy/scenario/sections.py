"""The sections of a scenario and where each is declared.

Each service declares the section it flies with beside its code (a msgspec Struct whose annotated fields carry
their bounds and one line of documentation); the sections below belong to the scenario itself: the orbit, the
exosystem and the model's matrices, the costs, units, the run and its success criterion. :data:`SECTIONS` is
the one list of them; :data:`KEYS` (every key and what it means) derives from it.
"""

from __future__ import annotations

from typing import Annotated

import msgspec
from msgspec import Meta

from deploy.scenario.decode import doc, fields
from services.common.exploration import ExplorationSettings
from services.controller.core import ControllerLimits
from services.estimator.spec import EstimatorSettings
from services.learner.spec import LearningSettings
from services.mavlink_bridge.spec import MavlinkSettings
from services.safety.core import SafetyLimits
from sim_bridge.plant.spec import PlantSettings, SensorSettings

MATRIX = {"kind": "matrix"}  # its shape depends on q: read by the scenario, which knows it
W6, W3 = {"kind": "weight", "size": 6}, {"kind": "weight", "size": 3}  # a number c (c·I) or a symmetric matrix


class Section(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    pass


class Orbit(Section):
    """The chief's reference orbit: the CW+J2 model's parameters."""

    mean_motion: Annotated[float, Meta(gt=0, description="mean motion n̄ of the chief's reference orbit, 1/s")]
    reference_radius_km: Annotated[float, Meta(gt=0, description="reference orbit radius r_ref, km")]
    inclination_deg: Annotated[float, Meta(ge=0, le=180, description="inclination i of the reference orbit, "
                                                                     "degrees (enters s and c)")]
    earth_radius_km: Annotated[float, Meta(gt=0, description="Earth's radius R_e, km")]
    j2: Annotated[float, Meta(ge=0, description="Earth's J2 coefficient")]


class Exosystem(Section):
    frequencies: Annotated[list[Annotated[float, Meta(ge=0)]], Meta(
        description="rad/s; E = bdiag([[0, ω], [−ω, 0]]) with one block per frequency")]
    initial_state: Annotated[list[float], Meta(description="v(0), q numbers", extra=MATRIX)]
    E: Annotated[list[list[float]] | None, Meta(description="a q×q matrix given whole (optional): it replaces "
                                                            "exosystem.frequencies", extra=MATRIX)] = None


class Model(Section):
    D: Annotated[str | list[list[float]], Meta(description="\"paper\" (the paper's J2 columns, needs q = 8) or a "
                                                           "6×q matrix", extra=MATRIX)]
    F: Annotated[str | list[list[float]], Meta(description="\"paper\" (F = [I3 0]) or a 3×q matrix; the tracking "
                                                           "error is e = Cx + Fv", extra=MATRIX)]


class Cost(Section):
    Q: Annotated[float | list[list[float]], Meta(description="state weight: a number (that multiple of I6) or a 6×6 "
                                                             "matrix", extra={**W6, "definite": False})]
    R: Annotated[float | list[list[float]], Meta(description="input weight: a number (that multiple of I3) or a 3×3 "
                                                             "matrix", extra=W3)]
    Qbar: Annotated[float | list[list[float]], Meta(description="Problem 1 weight on X: a number or a 6×6 matrix",
                                                    extra=W6)]
    Rbar: Annotated[float | list[list[float]], Meta(description="Problem 1 weight on U: a number or a 3×3 matrix",
                                                    extra=W3)]


class Units(Section):
    length_m: Annotated[float, Meta(gt=0, description="metres per scenario length unit (1000 for km); ground "
                                                      "tools are given metres")]


class Run(Section):
    duration_s: Annotated[float, Meta(gt=0, description="adpdock run: simulated length of the whole run, s")]
    realtime: Annotated[bool, Meta(description="adpdock run / faults: pace the plant to the wall clock (true) or "
                                               "fly in lockstep (false)")]


class Success(Section):
    position_tolerance: Annotated[float, Meta(gt=0, description="docked: |position − reference| below this ...")]
    speed_tolerance: Annotated[float, Meta(gt=0, description="... and |velocity − reference velocity| below this "
                                                             "...")]
    dwell_s: Annotated[float, Meta(ge=0, description="... held for this long, s")]


# section name -> the Struct it decodes into (the Scenario's attribute of the same name)
SECTIONS: dict[str, type] = {
    "orbit": Orbit, "exosystem": Exosystem, "model": Model, "plant": PlantSettings, "cost": Cost,
    "exploration": ExplorationSettings, "learning": LearningSettings, "sensor": SensorSettings,
    "estimator": EstimatorSettings, "controller": ControllerLimits, "safety": SafetyLimits, "units": Units,
    "mavlink": MavlinkSettings, "run": Run, "success": Success,
}
TOP_LEVEL = {
    "description": "one line saying what the scenario is for",
    "extends": "a built-in scenario whose keys this file starts from",
    "faults": "[[faults]] tables: kind (world: sim_bridge/faults.py, bus: bus_schema/faults.py, process: "
              "deploy/run/process_faults.py), at (s), duration (s, default: to the end), and the kind's parameters",
    "expect": "[[expect]] tables: kind (see deploy/scenario/expectations.py), an optional name, and the kind's "
              "parameters",
    "dispersion": "[[dispersion]] tables: how adpdock montecarlo varies the scenario run by run: key (dotted), "
                  "distribution, its bounds, apply (see deploy/scenario/dispersion.py)",
}
# Every key a scenario may hold, with what it means; the required ones are the fields without a default.
KEYS: dict[str, str] = {
    "description": TOP_LEVEL["description"], "extends": TOP_LEVEL["extends"],
    **{f"{name}.{f.name}": doc(f) for name, cls in SECTIONS.items() for f in fields(cls).values()},
    "faults": TOP_LEVEL["faults"], "expect": TOP_LEVEL["expect"], "dispersion": TOP_LEVEL["dispersion"],
}
REQUIRED = tuple(f"{name}.{f.name}" for name, cls in SECTIONS.items() for f in fields(cls).values() if f.required)
