"""Bus, process and clock faults on real processes over real Zenoh: each built-in scenario meets its expectations,
and each has a negative case that shows its expectations can fail. Also the pure bus-fault core, the supervisor's
crash-loop guard, and a lockstep run with message loss equal to the nominal run bit for bit."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import msgspec
import numpy as np
import pytest

from bus_schema.faults import BusFaultPlan, BusFaults, MessageDelay, MessageGarbage, MessageLoss
from bus_schema.messages import InvalidMessageError, Measurement, decode, encode
from deploy.analysis.closed_loop import fly_mission, needs_bus
from deploy.run.launcher import run_mission
from deploy.run.processes import LaunchError
from deploy.scenario import builtin_names, load_scenario
from deploy.scenario.configs import command_steps, service_configs
from tests.conftest import ROOT
from tests.support import alive

BUS_SCENARIOS = [n for n in builtin_names() if n.startswith("fault-") and needs_bus(load_scenario(n))]


def test_bus_faults_act_on_their_key_while_active_and_are_seeded():
    plan = BusFaultPlan(faults=[MessageLoss(key="sensor", at=1.0, duration=1.0, fraction=0.25),
                                MessageGarbage(key="estimate", at=0.0, fraction=1.0),
                                MessageDelay(key="exostate", at=0.0, delay_s=0.01, jitter_s=0.02)],
                        seed=3)
    payload = encode(Measurement(k=1, t=0.1, position=[1.0, 2.0, 3.0], thrust_prev=[0.0, 0.0, 0.0]))
    faults = BusFaults(plan, "plant")
    assert faults.apply("sensor", 0.5, payload).payload == payload  # before the loss
    fates = [faults.apply("sensor", 1.5, payload).fault for _ in range(20000)]
    assert abs(fates.count("lost") / 20000 - 0.25) < 0.01 and set(fates) == {"lost", None}
    assert faults.apply("sensor", 2.0, payload).payload == payload  # over again
    garbled = faults.apply("estimate", 0.5, payload)
    assert garbled.fault == "garbled" and len(garbled.payload) == len(payload)
    with pytest.raises(InvalidMessageError):
        decode(garbled.payload, Measurement, "adpdock/deputy/estimate")
    delays = [faults.apply("exostate", 5.0, payload).delay_s for _ in range(2000)]
    assert 0.01 <= min(delays) < 0.011 and 0.029 < max(delays) <= 0.03
    again = BusFaults(plan, "plant")
    assert [again.apply("sensor", 1.5, payload).fault for _ in range(20000)] == fates  # same seed, same faults
    other = BusFaults(plan, "controller")
    assert [other.apply("sensor", 1.5, payload).fault for _ in range(20000)] != fates  # its own stream


@pytest.fixture(scope="module", params=[n for n in BUS_SCENARIOS if not load_scenario(n).run.realtime])
def bus_run(request, tmp_path_factory):
    s = load_scenario(request.param)
    return s, run_mission(s, runs_dir=tmp_path_factory.mktemp("runs"))


def test_each_bus_and_process_fault_scenario_meets_its_expectations(bus_run, request):
    s, r = bus_run
    assert r["faults"] and r["expectations"]
    assert r["passed"], [e for e in r["expectations"] if not e["passed"]]
    assert not [pid for pid in r["pids"].values() if alive(pid)]
    fault = s.faults[0]
    if fault.kind == "message_loss":
        # lockstep: each lost command step was sent again, each lost step between them (no position, the held
        # thrust: configs.command_steps) predicted through, and the run is the nominal one, bit for bit
        lost = r["bus_faults"]["plant"]["lost"]["sensor"]
        through = [e for e in r["events"] if e.startswith("[estimator] no sensor message for steps")]
        gaps = [[int(j) for j in e.split("steps ")[1].split(":")[0].split("..")] for e in through]
        predicted = sum(b - a + 1 for a, b in gaps)
        assert all(a % command_steps(s) and b % command_steps(s) for a, b in gaps)  # never a command step
        assert r["resent"]["sensor"] > 0 and predicted > 0 and r["resent"]["sensor"] + predicted >= lost > 0
        record = np.load(Path(r["run_dir"]) / "record.npz")
        steps = round(s.run.duration_s / s.dt)
        assert len(record["x"]) == steps
        # docking flown whole in one process: a shorter flight is its first steps (tests/conftest.py flown)
        baseline = request.getfixturevalue("docking_flight")["log"]
        np.testing.assert_array_equal(record["x"], baseline["x"][:steps])
        np.testing.assert_array_equal(record["u"], baseline["u"][:steps])
    elif fault.kind == "message_delay":
        # 5 s of command steps (50 Hz), every one, and any estimate answered again in those 5 s (a step the plant
        # sent again)
        delayed = r["bus_faults"]["estimator"]["delayed"]["estimate"]
        published = round(5.0 / s.dt) // command_steps(s)
        assert published <= delayed <= published + r["duplicates"].get("estimator", {}).get("sensor", 0), delayed
    elif fault.kind == "message_garbage":
        garbled = r["bus_faults"]["plant"]["garbled"]["sensor"]
        assert garbled > 0 and r["invalid"]["estimator"]["sensor"] == garbled
    elif fault.kind == "service_kill":
        assert [x["reason"] for x in r["restarts"]["learner"]] == ["exited with code -9"]
        assert [x["reason"] for x in r["restarts"]["controller"]] == ["exited with code -9"]
        assert [f["service"] for f in r["process_faults"]] == ["learner", "controller"]
        assert r["relative_errors"]["K"] < 0.01  # flown on the gains learned before the crashes
    elif fault.kind == "service_hang":
        (restart,) = r["restarts"]["estimator"]
        assert restart["reason"].startswith("hung: no heartbeat for")
        assert restart["pid"] != r["process_faults"][0]["pid"]  # a new process


@pytest.mark.realtime
def test_a_real_time_clock_stall_goes_safe_hands_back_and_restarts_nothing(tmp_path):
    """8 s of the real-time scenario (its stall is at 3 s; the whole scenario flies 121 s of wall time)."""
    r = run_mission(load_scenario("fault-clock-stall"), duration_s=8.0, runs_dir=tmp_path)
    assert not _failed(r), _failed(r)
    assert [e for e in r["events"] if "clock stalled" in e] == ["[plant] clock stalled at t = 3.00 s for 2 s (fault)"]
    record = np.load(Path(r["run_dir"]) / "record.npz")
    assert len(record["t"]) == 800  # no step skipped
    assert 8.0 + 2.0 <= r["wall_s"] - r["startup_s"] < 8.0 + 2.0 + 3.0  # the stall, no more: no catch-up burst
    assert not [pid for pid in r["pids"].values() if alive(pid)]


@pytest.mark.realtime
def test_negative_a_controller_that_tolerates_long_silences_does_not_go_safe_on_a_stall(tmp_path):
    """stale_s = 10 s: a 2 s stall of the real-time clock passes unnoticed, and the expectation says so."""
    s = _variant(tmp_path, "fault-clock-stall", "[controller]\nstale_s = 10.0\n")
    r = run_mission(s, duration_s=4.0, runs_dir=tmp_path)  # to 1 s past the stall; SAFE is looked for 0.1 s past it
    assert _failed(r)["SAFE from the first step after the stall"] == "never SAFE after the fault's start"


def _variant(tmp_path: Path, name: str, toml: str):
    path = tmp_path / f"negative-{name}.toml"
    path.write_text(f'extends = "{name}"\n{toml}')
    return load_scenario(str(path))


def _failed(r: dict) -> dict[str, str]:
    return {e["name"]: e["observed"] for e in r["expectations"] if not e["passed"]}


def test_negative_a_hang_shorter_than_the_heartbeat_limit_is_not_a_restart(tmp_path):
    """SIGCONT after 0.5 s: the process was never replaced, and the expectation says so. (At 15 s, not the
    scenario's 180 s: whether a process is replaced does not depend on the phase of the flight; CI time.)"""
    s = _variant(tmp_path, "fault-service-hang",
                 '[[faults]]\nkind = "service_hang"\nservice = "estimator"\nat = 15.0\nduration = 0.5\n')
    r = run_mission(s, duration_s=25.0, runs_dir=tmp_path)
    assert _failed(r)["the estimator restarted once"] == "estimator restarted 0 times"


def test_negative_a_learner_killed_before_its_window_closes_has_nothing_to_reload(tmp_path):
    """Killed at 10 s, mid-window: the restarted learner lacks the window's first 9 s of exostates and refuses;
    nothing was persisted, so neither service reloads gains and the vehicle never tracks. (A 20 s window from 1 s,
    not docking's 120 s from 10 s: what a restart finds does not depend on the window's length; CI time.)"""
    s = _variant(tmp_path, "fault-service-kill",
                 '[learning]\nduration_s = 20.0\nstart_s = 1.0\n'
                 '[[faults]]\nkind = "service_kill"\nservice = "learner"\nat = 10.0\n'
                 '[[faults]]\nkind = "service_kill"\nservice = "controller"\nat = 25.0\n')
    r = run_mission(s, duration_s=30.0, runs_dir=tmp_path)
    failed = _failed(r)
    assert "no event with 'reloaded'" in failed["the restarted learner reloaded its gains"]
    assert failed["docked by the end"] == "not docked"
    assert any("exostate samples of the window are missing" in e for e in r["events"])


def test_negative_garbage_on_a_key_no_service_takes_is_counted_by_nobody(tmp_path):
    s = _variant(tmp_path, "fault-message-garbage",
                 '[[faults]]\nkind = "message_garbage"\nkey = "truth"\nfraction = 0.5\nat = 1.0\nduration = 2.0\n')
    r = run_mission(s, duration_s=5.0, runs_dir=tmp_path)
    observed = _failed(r)["every garbled message counted as invalid"]
    assert observed.startswith(f"{r['bus_faults']['plant']['garbled']['truth']} garbled on truth")
    assert observed.endswith("invalid counted: by nobody")


def test_negative_every_sensor_message_lost_stops_a_lockstep_run_with_the_reason(tmp_path):
    """Nothing the plant sends again can get through: after its command timeout (30 s by default, 3 s here)
    the plant gives up, and the run fails naming the step."""
    s = _variant(tmp_path, "fault-message-loss",
                 '[[faults]]\nkind = "message_loss"\nkey = "sensor"\nfraction = 1.0\nat = 1.0\nduration = 1.0\n')
    with pytest.raises(LaunchError, match=r"the plant exited with code 1 \(no command arrived \(k 100, timeout_s 3"):
        run_mission(s, duration_s=5.0, runs_dir=tmp_path, command_timeout_s=3.0)


@pytest.mark.realtime
def test_negative_a_delay_beyond_the_period_misses_deadlines_in_real_time(tmp_path):
    """In lockstep a late message costs wall time only; in real time a 30 ms delay on a 10 ms loop misses
    deadlines, and the plant holds the newest (late) command."""
    s = _variant(tmp_path, "fault-message-delay",
                 '[run]\nrealtime = true\n'
                 '[[faults]]\nkind = "message_delay"\nkey = "estimate"\ndelay_s = 0.03\njitter_s = 0.0\nat = 3.0\n'
                 'duration = 2.0\n'
                 '[[expect]]\nname = "every deadline met"\nkind = "deadlines_met"\n')
    r = run_mission(s, duration_s=6.0, runs_dir=tmp_path)
    misses = int(_failed(r)["every deadline met"].split()[0])
    assert 150 <= misses <= 210, misses  # the 200 steps of the delay (3 at each edge)
    record = np.load(Path(r["run_dir"]) / "record.npz")
    during = (record["t"] >= 3.1) & (record["t"] < 4.9)
    assert np.all(np.isnan(record["latency"][during]))
    assert np.count_nonzero(np.any(np.diff(record["u"][during], axis=0) != 0, axis=1)) > 50  # late commands flown


def test_a_crash_loop_is_given_up_with_the_reason(tmp_path):
    """Five kills of the controller: four restarts with backoff (0.5, 1, 2, 4 s), then the launcher gives up."""
    kills = "".join(f'[[faults]]\nkind = "service_kill"\nservice = "controller"\nat = {t:.1f}\n'
                    for t in (1, 2, 3, 4, 5))
    s = _variant(tmp_path, "docking", kills)
    with pytest.raises(LaunchError, match=r"service controller exited with code -9 after 4 restarts; giving up"):
        run_mission(s, duration_s=10.0, runs_dir=tmp_path)


def test_the_in_process_run_refuses_what_needs_the_bus():
    for name in BUS_SCENARIOS:
        with pytest.raises(ValueError, match="needs the services on the bus"):
            fly_mission(load_scenario(name))
    assert load_scenario("fault-service-kill").faults[0].duration is None


@pytest.mark.parametrize(("content", "message"), [
    ('{"faults": [{"kind": "message_loss"}]}', "is invalid: Object missing required field `fraction`"),
    ('{"faults": [{"kind": "meteor", "key": "sensor", "at": 0}]}', "Invalid value 'meteor'"),
])
def test_a_bad_bus_fault_file_ends_a_service_in_one_line_with_exit_2(tmp_path, content, message):
    cfg = tmp_path / "estimator.json"
    cfg.write_bytes(msgspec.json.encode(service_configs(load_scenario("docking"), steps=10).estimator))
    faults = tmp_path / "bus-faults.json"
    faults.write_text(content)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-m", "services.estimator", "--config", str(cfg), "--bus-faults",
                           str(faults), "--listen", "tcp/127.0.0.1:0"], capture_output=True, text=True, env=env,
                          cwd=ROOT, timeout=60, check=False)
    assert proc.returncode == 2 and message in proc.stderr, proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr
