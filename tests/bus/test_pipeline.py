"""The flight software as separate processes on real Zenoh on loopback (unique ports), started and ended here.

Every wait is on a predicate with a deadline; every process a test starts is gone when it ends.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import msgspec
import numpy as np
import pytest

from bus_schema.messages import Event, ThrustCommand
from bus_schema.runtime import BusConfig, Node
from deploy.run import launcher
from deploy.run.launcher import run_mission
from deploy.run.processes import LaunchError, free_port
from deploy.scenario import load_scenario
from services.controller.core import Mode
from tests.support import ROOT, alive, cmdline, cpu_s, descendants_of, fly, wait_until

pytestmark = pytest.mark.xdist_group("docking_run")  # make test: one worker flies docking_run once


def test_docks_with_gains_within_1_percent_of_the_oracle(docking_run):
    """The product: noisy lidar-class measurements, a filter and smoother, learned gains, docking."""
    _, r = docking_run
    assert r["relative_errors"]["K"] < 0.01 and r["relative_errors"]["L"] < 0.01
    assert r["docked"] is True
    assert r["final_tracking_error"] < 0.05 and r["final_relative_speed"] < 0.01
    assert r["max_thrust"] <= 0.05 + 1e-12
    assert r["mode"] == "TRACK"
    assert set(r["pids"]) == {"plant", "params", "estimator", "controller", "learner", "abort_monitor",
                              "mavlink_bridge", "recorder"}
    # the plant sends a step again while the learner's barrier holds its command; each repeat is answered again
    resent = r["resent"].get("sensor", 0)
    assert r["messages"]["plant"]["sensor"] == r["received"]["estimator"]["sensor"] == 33000 + resent
    assert r["duplicates"].get("estimator", {}).get("sensor", 0) == resent
    # an estimate repeated after its step was commanded (the original was just late) is answered with the command
    again = r["duplicates"].get("controller", {}).get("estimate", 0)
    assert again <= resent
    # a command only on command steps (every 2nd: configs.command_steps), and so an estimate: the rest are held
    assert r["messages"]["controller"]["cmd/thrust"] == r["received"]["plant"]["cmd/thrust"] == 16500 + again
    assert r["messages"]["estimator"]["estimate"] == 16500 + resent
    assert all(not sum(v.values()) for v in r["invalid"].values())


def test_every_process_has_ended(docking_run):
    _, r = docking_run
    assert not [name for name, pid in r["pids"].items() if alive(pid)]
    assert all(code == 0 for code in r["exit_codes"].values())


def test_lockstep_run_equals_the_in_process_run_bit_for_bit(docking_run, docking_flight):
    """Same seed, same run: the multi-process lockstep record is the in-process baseline's, exactly — with the
    MAVLink bridge running and no ground station there: the bridge changes nothing on board."""
    _s, r = docking_run
    record = np.load(Path(r["run_dir"]) / "record.npz")
    baseline = docking_flight
    np.testing.assert_array_equal(record["x"], baseline["log"]["x"])
    np.testing.assert_array_equal(record["u"], baseline["log"]["u"])
    assert r["K"] == baseline["K"] and r["L"] == baseline["L"]
    # what learning bought, judged on the window the bus learner kept (window.npz): the in-process run's exactly
    assert r["fidelity"] == baseline["fidelity"] and r["fidelity"]["identified"] is not None
    # the estimator's consistency from the estimates it wrote: the in-process run's (measured 99.68 %)
    assert r["estimator"] == baseline["estimator"] and r["estimator"]["within_3sigma"] > 0.99


def test_the_bridge_kept_sending_with_nobody_listening(docking_run):
    _, r = docking_run
    assert r["mavlink"]["sent_HEARTBEAT"] >= 20 and r["mavlink"]["sent_LOCAL_POSITION_NED"] > 0
    assert sum(r["messages"]["mavlink_bridge"].values()) == 0  # it publishes nothing on the bus


def test_a_second_lockstep_run_repeats_the_first(docking_run, tmp_path):
    """Without the bridge this time: the same steps, bit for bit."""
    s, first = docking_run
    second = run_mission(s, duration_s=20.0, runs_dir=tmp_path)
    a = np.load(Path(first["run_dir"]) / "record.npz")
    b = np.load(Path(second["run_dir"]) / "record.npz")
    np.testing.assert_array_equal(b["x"], a["x"][: len(b["x"])])
    np.testing.assert_array_equal(b["u"], a["u"][: len(b["u"])])


def test_invalid_messages_on_every_subscribed_key_are_dropped_counted_and_reported(tmp_path):
    """Garbage and well-formed-but-wrong messages on each key a service subscribes to; all keep running."""
    s = load_scenario("docking")
    port = free_port()
    thread, result = fly(s, duration_s=40.0, runs_dir=tmp_path, hub_port=port)
    events: list[Event] = []
    targets = {"sensor": "estimator", "cmd/thrust": "plant", "estimate": "controller", "exostate": "learner",
               "gains": "controller", "learner/status": "controller", "learner/request": "learner",
               "params": "controller"}
    queries = {"estimator/smoothed": "estimator", "controller/command": "controller", "params/set": "params"}
    with Node("tester", "deputy", BusConfig(connect=(f"tcp/127.0.0.1:{port}",)), quiet=True) as tester:
        tester.subscribe("events", Event, events.append)
        wait_until(lambda: not tester.wait_for(["plant", "params", "estimator", "controller", "learner"], 0.2), 60,
                   "every service live")
        for stream in targets:
            pub = tester.session.declare_publisher(tester.key(stream))
            pub.put(b"\x00 not msgpack at all")
            pub.put(msgspec.msgpack.encode({"k": 1, "t": float("nan")}))
            pub.undeclare()
        for query in queries:
            replies = list(tester.session.get(tester.key(query), payload=b"junk", timeout=5.0))
            assert replies and replies[0].err is not None, query
        wait_until(lambda: all(any(f"on adpdock/deputy/{k}" in e.text for e in events) for k in targets), 30,
                   "an event naming every key")
    thread.join(timeout=120)
    assert not thread.is_alive()
    for stream, service in targets.items():
        assert result["invalid"][service].get(stream, 0) >= 2, (stream, service, result["invalid"])
    for query, service in queries.items():
        assert result["invalid"][service].get(query, 0) >= 1, (query, service, result["invalid"])
    assert result["sim_s"] == 40.0 and result["exit_codes"]["plant"] == 0  # the run carried on to its end
    assert not [pid for pid in result["pids"].values() if alive(pid)]


def test_a_service_that_dies_at_start_stops_the_run_and_leaves_nothing(tmp_path, monkeypatch):
    monkeypatch.setitem(launcher.MODULES, "learner", "services.no_such_module")
    started: list[int] = []
    real_start = launcher.ProcessGroup.start

    def spy(self, name, argv, log_path):
        real_start(self, name, argv, log_path)
        started.append(self.procs[name].pid)

    monkeypatch.setattr(launcher.ProcessGroup, "start", spy)
    with pytest.raises(LaunchError, match=r"service learner exited with code 1 during start-up"):
        run_mission(load_scenario("docking"), duration_s=20.0, runs_dir=tmp_path)
    assert len(started) == 6 and not [pid for pid in started if alive(pid)]


def test_ctrl_c_ends_every_process(tmp_path):
    """SIGINT to `adpdock run` mid-flight: it stops all six processes (five services and the plant) and exits."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", "run", "docking", "--runs-dir", str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=ROOT)
    def services() -> list[int]:  # below the fork server, which is the launcher's child
        return [pid for pid in descendants_of(proc.pid) if b"deploy.run.forked" not in cmdline(pid)]

    try:
        wait_until(lambda: len(services()) == 6 and any(tmp_path.glob("*/plant.log"))
                   and "finished" not in next(tmp_path.glob("*/plant.log")).read_text()
                   and '"started"' in next(tmp_path.glob("*/plant.log")).read_text(), 60, "six processes running")
        kids = descendants_of(proc.pid)  # the server too: it ends with the launcher
        assert len(kids) == 7
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)
        assert proc.returncode == 130
        wait_until(lambda: not [pid for pid in kids if alive(pid)], 15, "every service to end")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_a_hung_plant_ends_the_run_with_an_error_instead_of_holding_it_for_ever(tmp_path):
    """The plant is never restarted (it is the world); SIGSTOPped mid-flight, its heartbeat stops, and the run ends
    within seconds saying so, every process ended (it used to wait for the plant for ever)."""
    def plant() -> list[int]:
        return [pid for pid in descendants_of(os.getpid()) if b"sim_bridge.plant" in cmdline(pid)]

    thread, result = fly(load_scenario("docking"), duration_s=300.0, runs_dir=tmp_path)
    try:  # its own CPU time: ~0 when forked, ~0.1 s per 1,000 steps flown
        wait_until(lambda: plant() and cpu_s(plant()[0]) > 0.2, 60, "the plant flying")
        (pid,) = plant()
        kids = [k for k in descendants_of(os.getpid()) if b"deploy.run.forked" not in cmdline(k)]
        os.kill(pid, signal.SIGSTOP)
        thread.join(timeout=30)
        assert not thread.is_alive()
        assert isinstance(result.get("error"), LaunchError) and "the plant is hung: no heartbeat for" in str(
            result["error"])
        wait_until(lambda: not [k for k in kids if alive(k)], 15, "every process to end")
    finally:
        for pid in plant():
            os.kill(pid, signal.SIGKILL)
        thread.join(timeout=30)


def test_service_with_a_bad_configuration_exits_2_in_one_line(tmp_path):
    bad = tmp_path / "learner.json"
    bad.write_text('{"dt": "fast"}')
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-m", "services.learner", "--config", str(bad)], capture_output=True,
                          text=True, env=env, cwd=ROOT, timeout=60, check=False)
    assert proc.returncode == 2
    assert "configuration" in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1



@pytest.mark.realtime
def test_realtime_controller_enters_safe_when_estimates_stop_and_recovers(tmp_path):
    """Real time (HIL mode): the estimator hangs (SIGSTOP); the controller goes SAFE on the stale estimate,
    commands zero thrust, and hands back once estimates flow again (SIGCONT). The flight ends once it has."""
    s = load_scenario("docking")
    port = free_port()
    stop = threading.Event()
    thread, result = fly(s, duration_s=60.0, realtime=True, runs_dir=tmp_path, hub_port=port, stop=stop)
    events: list[Event] = []
    modes: list[int] = []  # every command carries the mode it was flown in: a stream no test can miss
    try:
        with Node("tester", "deputy", BusConfig(connect=(f"tcp/127.0.0.1:{port}",)), quiet=True) as tester:
            tester.subscribe("events", Event, events.append)
            tester.subscribe("cmd/thrust", ThrustCommand, lambda c: modes.append(c.mode))
            wait_until(lambda: Mode.EXPLORE in modes, 60, "exploration to begin")
            estimator = next(pid for pid in descendants_of(os.getpid())
                             if b"services.estimator" in cmdline(pid))
            os.kill(estimator, signal.SIGSTOP)
            try:
                wait_until(lambda: Mode.SAFE in modes, 10, "SAFE on the stale estimate")
            finally:
                os.kill(estimator, signal.SIGCONT)
            wait_until(lambda: Mode.EXPLORE in modes[modes.index(Mode.SAFE):], 10, "recovery to EXPLORE")
            wait_until(lambda: any("-> SAFE" in e.text for e in events), 10, "the SAFE event")
    finally:
        stop.set()  # seen or not, the flight ends here
    thread.join(timeout=60)
    assert not thread.is_alive()
    safe = next(e.text for e in events if "-> SAFE" in e.text)
    assert "no estimate" in safe
    record = np.load(Path(result["run_dir"]) / "record.npz")
    zero = np.all(record["u"] == 0.0, axis=1)
    first_thrust = int(np.argmax(~zero))
    assert zero[first_thrust:].any()  # after exploration began, SAFE flew with zero thrust
    assert not [pid for pid in result["pids"].values() if alive(pid)]


def test_a_hung_service_is_caught_by_its_heartbeat_and_replaced(tmp_path):
    """SIGSTOP keeps a process's liveliness token for the lease; only the stalled heartbeat tells. The supervisor
    kills the hung learner, starts it again, and the run goes on to its end with nothing left behind."""
    s = load_scenario("docking")
    port = free_port()
    stop = threading.Event()  # the flight ends once the learner is replaced: its length is no race with the hang
    thread, result = fly(s, duration_s=300.0, runs_dir=tmp_path, hub_port=port, stop=stop)
    with Node("tester", "deputy", BusConfig(connect=(f"tcp/127.0.0.1:{port}",)), quiet=True) as tester:
        wait_until(lambda: not tester.wait_for(["plant", "estimator", "controller", "learner"], 0.2), 60,
                   "every service live")
    def learners() -> list[int]:
        return [pid for pid in descendants_of(os.getpid()) if b"services.learner" in cmdline(pid)]

    (learner,) = learners()
    os.kill(learner, signal.SIGSTOP)
    wait_until(lambda: learners() and learner not in learners(), 60, "the hung learner replaced")
    stop.set()
    thread.join(timeout=90)
    assert not thread.is_alive() and "error" not in result, result.get("error")
    (restart,) = result["restarts"]["learner"]
    assert restart["reason"].startswith("hung: no heartbeat for") and restart["pid"] != learner
    assert not alive(learner) and not [pid for pid in result["pids"].values() if alive(pid)]


def test_learner_refuses_a_window_too_short_for_the_rank_condition_and_says_how_to_fix_it(tmp_path):
    """The learner publishes no gains when the rank condition cannot hold; the controller keeps exploring."""
    path = tmp_path / "short.toml"
    path.write_text('extends = "docking"\n[learning]\nduration_s = 5.0\nstart_s = 1.0\n[run]\nduration_s = 8.0\n')
    r = run_mission(load_scenario(str(path)), runs_dir=tmp_path)
    refusal = [e for e in r["events"] if "learning refused" in e]
    assert refusal and "holds 25 intervals but the rank condition needs at least 57" in refusal[0]
    assert "lengthen learning.duration_s" in refusal[0]
    assert r["K"] is None and r["mode"] == "EXPLORE"
    assert r["exit_codes"]["plant"] == 0  # no gains, no barrier deadlock: the run flew to its end
