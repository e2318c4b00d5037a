"""The parameter store process on real Zenoh: get, set, the table published on change, refusals, garbage, a
restart that keeps what was tuned."""

from __future__ import annotations

import pytest

from bus_schema.messages import ParamSet, ParamTable
from bus_schema.runtime import BusConfig, Node, QueryRefusedError
from deploy.run.processes import free_port
from deploy.scenario import load_scenario
from deploy.scenario.configs import PARAMS, parameter_specs
from services.params.spec import ParamsConfig
from tests.support import ServiceProcess, wait_until

PARAMETERS = [p.name for p in PARAMS]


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
