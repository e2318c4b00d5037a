"""Scenarios: the TOML files that hold every parameter of a run, decoded into the sections the services declare
(:mod:`.load`, :mod:`.sections`, :mod:`.decode`), their faults and expectations (:mod:`.entries`,
:mod:`.expectations`), and the per-service configurations built from them (:mod:`.configs`)."""

from deploy.scenario.decode import ScenarioError
from deploy.scenario.entries import FAULT_PARAMS
from deploy.scenario.load import (
    Scenario,
    builtin_names,
    changed_model,
    derive,
    load_scenario,
    orbit_of,
    scenario_from_json,
    scenario_json,
)
from deploy.scenario.sections import KEYS

__all__ = ["FAULT_PARAMS", "KEYS", "Scenario", "ScenarioError", "builtin_names", "changed_model", "derive",
           "load_scenario", "orbit_of", "scenario_from_json", "scenario_json"]
