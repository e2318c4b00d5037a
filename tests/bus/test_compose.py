"""Composed vehicles (``adpdock run --compose``): the flight services hosted in one process, each still its own
Zenoh node, fly the same lockstep record as separate processes, bit for bit, and every service keeps its own
heartbeat, counts and liveliness."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from deploy.commands.flight import print_run_summary
from deploy.run.launcher import run_mission
from deploy.scenario import load_scenario
from tests.support import alive

pytestmark = pytest.mark.xdist_group("compose")


def test_composed_and_separate_services_fly_the_same_record(tmp_path, capsys):
    """docking: the abort monitor stays a process of its own beside the host (on a vehicle, its own
    computer), and lockstep waits for its verdicts in both runs."""
    s = load_scenario("docking")
    separate = run_mission(s, duration_s=20.0, runs_dir=tmp_path / "separate")
    composed = run_mission(s, duration_s=20.0, runs_dir=tmp_path / "composed", compose=True)
    a, b = (np.load(Path(r["run_dir"]) / "record.npz") for r in (separate, composed))
    for name in ("x", "u", "v", "mode"):
        np.testing.assert_array_equal(a[name], b[name])
    assert set(composed["pids"]) == {"plant", "flight", "abort_monitor"}  # one host for the four flight services
    assert composed["exit_codes"] == {"plant": 0, "flight": 0, "abort_monitor": 0}
    assert composed["abort_verdicts"] == separate["abort_verdicts"] == {"clear": 200}
    assert not [name for name, pid in composed["pids"].items() if alive(pid)]
    # each hosted service counted its own traffic, as it does in a process of its own
    for service in ("estimator", "controller", "learner"):
        assert composed["received"][service] == separate["received"][service]
        assert composed["messages"][service] == separate["messages"][service]
    # CPU is the host's: the services' own counts leave it out
    assert composed["cpu_s"]["flight"] > 0 and composed["cpu_s"]["estimator"] is None
    print_run_summary(composed)  # `adpdock run --compose` says it: the hosted services have no pid of their own
    said = capsys.readouterr().out
    assert "  estimator       pid hosted " in said and f"  flight          pid {composed['pids']['flight']}" in said
