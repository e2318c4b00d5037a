"""A node on a real Zenoh session refuses to declare what its ROLE (its spec.py) does not name."""

from __future__ import annotations

import pytest

from bus_schema.messages import Role
from bus_schema.runtime import BusConfig, Node
from deploy.run.processes import free_port


def test_a_node_declares_only_what_its_role_names():
    role = Role(publishes=("estimate",), subscribes=("sensor",))
    with Node("estimator", "deputy", BusConfig(listen=(f"tcp/127.0.0.1:{free_port()}",)), role=role,
              quiet=True) as node:
        node.subscribe("sensor", object, lambda _m: None)  # declared: fine
        with pytest.raises(ValueError, match="subscribes 'gains', which its ROLE"):
            node.subscribe("gains", object, lambda _m: None)
        with pytest.raises(ValueError, match="serves 'estimator/smoothed'"):
            node.serve("estimator/smoothed", lambda _r: None)
        with pytest.raises(ValueError, match="asks 'params/get'"):
            node.query("params/get", None, 0.1)
        with pytest.raises(ValueError, match="publishes 'cmd/thrust'"):
            node._put("cmd/thrust", b"")
        node._put("events", b"")  # every node reports
