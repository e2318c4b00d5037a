"""Run-time assurance on the bus: the controller process filters every command as the in-process cores do, bit
for bit, and says so on the bus (the command's flag, the telemetry's count, the events)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from deploy.analysis.closed_loop import fly_mission
from deploy.run.launcher import run_mission
from deploy.scenario import load_scenario
from tests.support import alive


def test_the_assured_flight_on_the_bus_is_the_in_process_one_bit_for_bit(tmp_path):
    """150 s: the filter engages at ~131 s, once tracking begins."""
    s = load_scenario("docking-assured")
    r = run_mission(s, duration_s=150.0, runs_dir=tmp_path)
    baseline = fly_mission(s, duration_s=150.0)
    record = np.load(Path(r["run_dir"]) / "record.npz")
    np.testing.assert_array_equal(record["x"], baseline["log"]["x"])
    np.testing.assert_array_equal(record["u"], baseline["log"]["u"])
    np.testing.assert_array_equal(record["intervened"], baseline["log"]["intervened"])
    assert r["safety"] == baseline["safety"] and r["safety"]["intervened_steps"] > 0
    assert any("[controller] safety filter engaged" in e for e in r["events"])
    assert not [pid for pid in r["pids"].values() if alive(pid)]
