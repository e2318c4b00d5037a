"""The parameter store: ranges enforced in its pure core, and the store process on real Zenoh (get, set,
the table published on change, refusals, garbage, a restart that keeps what was tuned)."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

from bus_schema.messages import ParamSet, ParamTable
from bus_schema.runtime import BusConfig, Node, QueryRefusedError
from deploy.launcher import free_port
from deploy.scenario import builtin_names, load_scenario
from deploy.scenario.configs import PARAMS, parameter_specs
from services.common.params import ParameterStore, ParamSpec
from services.params.spec import ParamsConfig
from tests.support import ServiceProcess, wait_until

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
    readme = (Path(__file__).parents[1] / "README.md").read_text(encoding="utf-8")
    rows = re.findall(r"^\| `([A-Z_]+)` \| (.+?) \| (.+?) \|$", readme, flags=re.MULTILINE)
    assert rows == [(p.name, p.text, p.range_text) for p in PARAMS]


def test_the_store_refuses_a_configuration_outside_its_ranges():
    with pytest.raises(ValueError, match="CTL_THR_LIM = 1 lies outside its range"):
        ParameterStore([ParamSpec("CTL_THR_LIM", 1.0, 0.0, 0.5)])


def test_the_store_process_serves_sets_publishes_and_keeps_its_table_across_a_restart(tmp_path):
    """Real process, real Zenoh: a set is answered, published as a new table, refused outside its range,
    garbage is dropped and counted, and a restarted store still holds the tuned value."""
    hub = f"tcp/127.0.0.1:{free_port()}"
    specs = parameter_specs(load_scenario("docking"))
    cfg = ParamsConfig(params=[(p.name, p.value, p.minimum, p.maximum) for p in specs],
                       persist_path=str(tmp_path / "params-table.json"))
    tables: list[ParamTable] = []
    with Node("tester", "deputy", BusConfig(listen=(hub,)), quiet=True) as tester:
        tester.subscribe("params", ParamTable, tables.append)
        tester.ready()
        service = ServiceProcess("services.params", cfg, tmp_path, hub)
        with service:
            wait_until(lambda: not tester.wait_for(["params"], 0.2), 30, "the store live")
            table = tester.query("params/get", None, 5.0)
            assert table.names == list(PARAMETERS) and table.values[0] == 0.05
            ok = tester.query("params/set", ParamSet(name="CTL_THR_LIM", value=0.02, source="test"), 5.0)
            assert ok.accepted and ok.value == 0.02
            wait_until(lambda: any(t.values[0] == 0.02 for t in tables), 10, "the new table published")
            no = tester.query("params/set", ParamSet(name="CTL_THR_LIM", value=9.0, source="test"), 5.0)
            assert not no.accepted and no.value == 0.02 and "outside" in no.reason
            with pytest.raises(QueryRefusedError, match="invalid ParamSet"):
                list(tester.session.get(tester.key("params/set"), payload=b"junk", timeout=5.0))
                tester.query("params/set", None, 5.0)
        with service:  # a restart: the persisted table wins over the configuration
            wait_until(lambda: not tester.wait_for(["params"], 0.2), 30, "the store live again")
            assert tester.query("params/get", None, 5.0).values[0] == 0.02
    assert '"invalid": {"params/set": 2}' in service.log_path.read_text()  # garbage and an empty request
