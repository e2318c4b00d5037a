"""Run-time assurance on the bus: the controller process filters every command as the in-process cores do, bit
for bit, and says so on the bus (the command's flag, the events); a corrupt gains release made by the learner's
node is the one the in-process run makes where the release reaches the controller."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from deploy.analysis.closed_loop import fly_mission
from deploy.run.launcher import run_mission
from deploy.scenario import load_scenario
from tests.support import alive, why_no_counts


def bus_and_in_process(name: str, duration_s: float, tmp_path: Path) -> tuple[dict, dict]:
    """The scenario flown on the bus and in one process; their records equal bit for bit in every column."""
    s = load_scenario(name)
    r = run_mission(s, duration_s=duration_s, runs_dir=tmp_path)
    baseline = fly_mission(s, duration_s=duration_s)
    record = np.load(Path(r["run_dir"]) / "record.npz")
    for column in ("x", "u", "mode", "intervened"):
        np.testing.assert_array_equal(record[column], baseline["log"][column])
    return r, baseline


def test_the_assured_flight_with_a_corrupt_release_on_the_bus_is_the_in_process_one_bit_for_bit(tmp_path):
    """fault-gains-corrupt for 150 s: the release (L halved) at ~130 s, the filter engaged from ~131 s."""
    r, baseline = bus_and_in_process("fault-gains-corrupt", 150.0, tmp_path)
    assert r["safety"] == baseline["safety"] and r["safety"]["intervened_steps"] > 0
    assert r["bus_faults"] == {"learner": {"corrupted": {"gains": 1}}} and r["L"] == baseline["L"]
    assert any("[controller] safety filter engaged" in e for e in r["events"])
    assert not [pid for pid in r["pids"].values() if alive(pid)]


def test_the_abort_monitor_process_orders_the_retreat_on_the_bus_as_in_process_bit_for_bit(tmp_path):
    """fault-gains-corrupt-abort for 185 s (the filter off): the monitor, its own process, orders the retreat at
    177.4 s; the controller heeds it two periods later, retreats and holds SAFE. Lockstep waits for every verdict,
    so the record is the in-process one."""
    r, baseline = bus_and_in_process("fault-gains-corrupt-abort", 185.0, tmp_path)
    assert r["passed"], [e for e in r["expectations"] if not e["passed"]]
    assert [e for e in r["events"] if e.startswith("[abort_monitor] abort ordered")] == \
        [e for e in baseline["events"] if e.startswith("[abort_monitor] abort ordered")] != []
    verdicts = r["abort_verdicts"]
    # None: the monitor wrote no counts as it stopped (once in a fresh clone's make test, not again in three runs)
    assert verdicts is not None, why_no_counts(r, "abort_monitor")
    assert verdicts["clear"] + verdicts["abort"] == 1850 and verdicts["abort"] > 0  # one every 0.1 s
    assert "abort_monitor" in r["pids"] and not [pid for pid in r["pids"].values() if alive(pid)]


def test_the_rangefinder_reaches_the_abort_monitor_alone_and_its_disagreement_orders_the_retreat_on_the_bus(tmp_path):
    """fault-sensor-drift-chief for 165 s: the plant sends the rangefinder's distance on range every monitor period,
    only the monitor takes it in, and the drift toward the chief from 150 s is caught by the two disagreeing: the
    retreat ordered 6.9 s in (in-process, measured), the record the in-process one bit for bit."""
    r, baseline = bus_and_in_process("fault-sensor-drift-chief", 165.0, tmp_path)
    ordered = [e for e in r["events"] if e.startswith("[abort_monitor] abort ordered")]
    assert ordered == [e for e in baseline["events"] if e.startswith("[abort_monitor] abort ordered")]
    assert len(ordered) == 1 and "the rangefinder says" in ordered[0], ordered
    sent = r["messages"]["plant"]["range"]  # one every 0.1 s, and again with its step's resends (measured 1,657)
    assert 1650 <= sent < 1700 and r["received"]["abort_monitor"]["range"] == sent
    assert "range" not in r["received"]["estimator"] and "range" not in r["received"]["controller"]
    assert not [pid for pid in r["pids"].values() if alive(pid)]
