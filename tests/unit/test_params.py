"""The parameter store's pure core: ranges enforced, every built-in scenario's values inside them, and the
README's table equal to the services' declared PARAMS."""

from __future__ import annotations

import math
import re

import pytest

from deploy.scenario import builtin_names, load_scenario
from deploy.scenario.configs import PARAMS, parameter_specs
from services.common.params import ParameterStore, ParamSpec
from tests.support import ROOT

PARAMETERS = [p.name for p in PARAMS]


def store() -> ParameterStore:
    return ParameterStore([ParamSpec("CTL_THR_LIM", 0.05, 5e-5, 0.5), ParamSpec("EXP_AMP", 0.04, 0.0, 0.4)])


def test_a_value_inside_its_range_is_taken_and_counted_once():
    s = store()
    r = s.set("CTL_THR_LIM", 0.02)
    assert r.accepted and r.value == 0.02 and r.seq == 1
    assert s.set("CTL_THR_LIM", 0.02).seq == 1  # no change, no new table
    assert s.table().values == [0.02, 0.04]


@pytest.mark.parametrize(("name", "value", "why"), [
    ("CTL_THR_LIM", 5.0, "CTL_THR_LIM = 5 is outside [5e-05, 0.5]; kept 0.05"),
    ("CTL_THR_LIM", -1.0, "outside"),
    ("CTL_THR_LIM", math.nan, "outside"),
    ("NO_SUCH", 1.0, "no parameter named NO_SUCH"),
])
def test_a_value_outside_its_range_is_refused_and_the_old_one_kept(name, value, why):
    s = store()
    r = s.set(name, value)
    assert not r.accepted and why in r.reason and s.seq == 0
    assert s.table().values == [0.05, 0.04]


def test_every_built_in_scenario_gives_every_parameter_inside_its_range():
    for name in builtin_names():
        specs = parameter_specs(load_scenario(name))
        assert [p.name for p in specs] == list(PARAMETERS)
        ParameterStore(specs)  # raises on a value outside its range


def test_the_readme_table_is_the_declared_parameters():
    """The README's parameter table derives from the services' PARAMS (name, what it sets, range), in order."""
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    rows = re.findall(r"^\| `([A-Z_]+)` \| (.+?) \| (.+?) \|$", readme, flags=re.MULTILINE)
    assert rows == [(p.name, p.text, p.range_text) for p in PARAMS]


def test_the_store_refuses_a_configuration_outside_its_ranges():
    with pytest.raises(ValueError, match="CTL_THR_LIM = 1 lies outside its range"):
        ParameterStore([ParamSpec("CTL_THR_LIM", 1.0, 0.0, 0.5)])
