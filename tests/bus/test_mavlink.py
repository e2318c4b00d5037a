"""The MAVLink bridge against real ground tools: MAVProxy (headless, driven through its command line) and a raw
pymavlink ground station, with the flight software as real processes on real Zenoh on loopback.

Every wait is on what the ground tool printed or received, with a deadline; every process is ended.
"""

from __future__ import annotations

import json
import math
import os
import re
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from bus_schema.messages import Truth
from bus_schema.runtime import BusConfig, Node
from deploy.run.processes import free_port
from deploy.scenario import derive, load_scenario
from deploy.scenario.configs import PARAMS, service_configs
from tests.support import ServiceProcess, alive, fly, wait_until

pytestmark = pytest.mark.realtime  # MAVProxy and the bridge on wall-clock time: make test runs these apart

MAVPROXY = Path(sys.executable).parent / "mavproxy.py"


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class MAVProxy:
    """MAVProxy listening on udpin:127.0.0.1:PORT, fed commands on stdin; what it prints is kept line by line."""

    def __init__(self, port: int, folder: Path) -> None:
        self.folder = folder
        self.lines: list[str] = []
        self.proc = subprocess.Popen(
            [sys.executable, str(MAVPROXY), f"--master=udpin:127.0.0.1:{port}", f"--state-basedir={folder}",
             "--aircraft=adpdock", "--cmd=set param_ftp 0"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=folder)
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))

    def send(self, command: str) -> int:
        """Type a command; returns the line count before it, to wait for what follows."""
        mark = len(self.lines)
        assert self.proc.stdin is not None
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()
        return mark

    def printed(self, pattern: str, since: int = 0) -> list[str]:
        return [line for line in self.lines[since:] if re.search(pattern, line)]

    def wait_for(self, pattern: str, since: int = 0, timeout_s: float = 20.0) -> str:
        wait_until(lambda: self.printed(pattern, since), timeout_s, f"MAVProxy to print {pattern!r}; it printed "
                   f"{self.lines[since:][-15:]}")
        return self.printed(pattern, since)[0]

    def received(self) -> list:
        """Every message MAVProxy logged as received (its own .tlog)."""
        out = []
        for path in sorted(self.folder.glob("adpdock/logs/*/flight*/flight.tlog")):
            log = mavutil.mavlink_connection(str(path))
            while (m := log.recv_match()) is not None:
                out.append(m)
        return out

    def close(self) -> None:
        if self.proc.poll() is None:
            self.send("exit")
            try:  # measured: MAVProxy was still there 10 s after "exit", and 3 s after SIGTERM, every time
                self.proc.wait(timeout=1)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.reader.join(timeout=5)


@pytest.fixture
def mavproxy(tmp_path):
    port = free_udp_port()
    gcs = MAVProxy(port, tmp_path)
    # listening before the vehicle starts: a run is live within ~0.4 s, its first events sooner than MAVProxy
    # starts (measured: the bridge's first STATUSTEXT 0.35 s before MAVProxy logged its first message)
    gcs.wait_for(r"Waiting for heartbeat", timeout_s=60)
    yield port, gcs
    gcs.close()


def event_step(events: list[str], pattern: str) -> int:
    """The step an event names ("... from step N ...")."""
    return int(re.search(r"from step (\d+)", next(e for e in events if re.search(pattern, e))).group(1))


def event_time(events: list[str], pattern: str) -> float:
    return float(re.search(r"at t = ([\d.]+) s", next(e for e in events if re.search(pattern, e))).group(1))


# Docking with no retreat (and so no abort monitor, which orders one): an operator's abort holds SAFE at once, so
# these tests can resume at once. With docking's retreat the abort flies it first and a resume is refused while it
# burns (tests/unit/test_abort_monitor.py; the retreat on the bus: tests/bus/test_safety.py).
NO_RETREAT = {"safety.retreat_speed": 0.0, "safety.escape_range": 0.0, "safety.abort": False}


def test_mavproxy_sees_the_vehicle_its_telemetry_parameters_and_commands(mavproxy, tmp_path):
    """MAVProxy detects the vehicle, gets the parameter list and every event as STATUSTEXT; a PARAM_SET
    changes the controller's thrust limit from the step it names, an out-of-range one is refused with the reason,
    an abort is acknowledged and holds SAFE (zero thrust) until resume, anything else is UNSUPPORTED."""
    port, gcs = mavproxy
    s = derive(load_scenario("docking"), NO_RETREAT)
    hub, done = free_port(), threading.Event()
    thread, result = fly(s, duration_s=200.0, realtime=True, runs_dir=tmp_path / "runs", hub_port=hub,
                         mavlink=f"udpout:127.0.0.1:{port}", stop=done)
    truth: list[Truth] = []
    try:
        gcs.wait_for(r"Detected vehicle 1:1", timeout_s=60)
        gcs.wait_for(rf"Received {len(PARAMS)} parameters")
        gcs.wait_for(r"AP: \[controller\] mode STANDBY -> EXPLORE")
        with Node("clock", "deputy", BusConfig(connect=(f"tcp/127.0.0.1:{hub}",)), quiet=True) as clock:
            clock.subscribe("truth", Truth, truth.append)
            wait_until(lambda: truth and truth[-1].t > 3.0, 30, "3 s of exploration before tuning")
        mark = gcs.send("param set CTL_THR_LIM 0.01")
        gcs.wait_for(r"AP: \[controller\] parameters in effect from step \d+ .*CTL_THR_LIM 0.01", mark)
        mark = gcs.send("param set CTL_THR_LIM 5")
        gcs.wait_for(r"Failed to set CTL_THR_LIM", mark)
        gcs.wait_for(r"AP: PARAM_SET CTL_THR_LIM refused: CTL_THR_LIM = 5 is outside \[5e-05, 0.5\]", mark)
        mark = gcs.send("long DO_SET_MODE 1 3")
        gcs.wait_for(r"Got COMMAND_ACK: DO_SET_MODE: ACCEPTED", mark)
        gcs.wait_for(r"AP: \[controller\] mode EXPLORE -> SAFE at t = [\d.]+ s: operator abort", mark)
        mark = gcs.send("long DO_SET_MODE 1 1")  # re-learn while aborted: refused, and the reason is said
        gcs.wait_for(r"Got COMMAND_ACK: DO_SET_MODE: DENIED", mark)
        gcs.wait_for(r"AP: \[controller\] operator relearn from mavlink: denied \(in SAFE: resume first\)", mark)
        mark = gcs.send("long NAV_LAND")
        gcs.wait_for(r"Got COMMAND_ACK: NAV_LAND: UNSUPPORTED", mark)
        gcs.send("long REQUEST_MESSAGE 148")  # MAVProxy does not print this ACK; its log shows it below
        mark = gcs.send("wp list")  # not last: MAVProxy's log may lose what arrives just before it exits
        gcs.wait_for(r"Requesting 0 waypoints", mark)
        mark = gcs.send("long DO_SET_MODE 1 2")
        gcs.wait_for(r"Got COMMAND_ACK: DO_SET_MODE: ACCEPTED", mark)
        gcs.wait_for(r"AP: \[controller\] mode SAFE -> EXPLORE at t = [\d.]+ s: healthy for 1 s", mark)
    finally:
        done.set()  # the run ends here, whatever its duration: the test never races the clock
        thread.join(timeout=90)
    assert not thread.is_alive() and result["exit_codes"]["plant"] == 0 and result["stopped_early"]
    assert not [pid for pid in result["pids"].values() if alive(pid)]

    # The parameter took effect on board: from the step the controller named, no axis exceeds 0.01 m/s²;
    # in the 3 s of exploration before it, thrust went beyond.
    record = np.load(Path(result["run_dir"]) / "record.npz")
    u, t = np.abs(record["u"]), record["t"]
    events = result["events"]
    k_set = event_step(events, r"CTL_THR_LIM 0.01")
    assert u[:k_set].max() > 0.012 and u[k_set:].max() <= 0.01 + 1e-12
    # The abort held SAFE, thrust off, until the resume handed back (1 s healthy after it).
    t_abort = event_time(events, r"-> SAFE at t = .*operator abort")
    t_back = event_time(events, r"SAFE -> EXPLORE at t")
    held = (t > t_abort + 0.02) & (t < t_back - 0.02)
    assert t_back - t_abort > 1.0 and held.any() and not u[held].any()

    # What MAVProxy received, from its own log: its writer thread lags the link, so wait for it (MAVProxy is
    # still running) rather than read it once.
    expected = {"HEARTBEAT", "SYS_STATUS", "LOCAL_POSITION_NED", "NAMED_VALUE_FLOAT", "DEBUG_VECT", "STATUSTEXT",
                "PARAM_VALUE", "COMMAND_ACK", "AUTOPILOT_VERSION", "MISSION_COUNT"}
    wait_until(lambda: expected <= {m.get_type() for m in gcs.received()}, 30,
               "every kind of message in MAVProxy's log")
    got = gcs.received()
    beats = [m for m in got if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1]
    assert {m.custom_mode for m in beats} >= {1, 3}  # EXPLORE and SAFE were both reported
    assert any(m.system_status == mavlink.MAV_STATE_CRITICAL for m in beats if m.custom_mode == 3)
    acks = {(m.command, m.result) for m in got if m.get_type() == "COMMAND_ACK"}
    assert (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_RESULT_ACCEPTED) in acks
    positions = [m for m in got if m.get_type() == "LOCAL_POSITION_NED"]
    assert positions and abs(positions[0].x - (-30.0)) < 1.0  # north = along-track: 30 m behind
    values = {m.name for m in got if m.get_type() == "NAMED_VALUE_FLOAT"}
    assert {"trk_err", "thrust", "gains_ver", "rta_int", "lrn_evals", "lrn_resid"} <= values

    # The bridge's own .tlog holds what it sent, as many as it counted.
    sent = result["mavlink"]
    tlog = mavutil.mavlink_connection(str(Path(result["run_dir"]) / "mavlink.tlog"))
    heartbeats = 0
    while (m := tlog.recv_match()) is not None:
        heartbeats += m.get_type() == "HEARTBEAT"
    assert heartbeats == sent["sent_HEARTBEAT"] >= 5
    # one set taken; MAVProxy tries a refused set again until it gives up, each try refused
    assert sent["received_PARAM_SET"] >= 2 and sent["param_refused"] == sent["received_PARAM_SET"] - 1
    assert result["params"]["CTL_THR_LIM"] == pytest.approx(0.01) and result["params"]["EXP_AMP"] == 0.04


def test_with_signing_only_signed_commands_are_taken(tmp_path):
    """Signing on (MAVProxy's key derivation): an unsigned command and one signed with another key are dropped,
    counted and said; the same command signed with the vehicle's key is acknowledged and acted on. MAVProxy
    joins a run already under way and still gets the parameter list."""
    port, hub, done = free_udp_port(), free_port(), threading.Event()
    secret = tmp_path / "passphrase"
    secret.write_text("adpdock-signing-test\n")  # MAVProxy takes a passphrase of one word
    thread, result = fly(derive(load_scenario("docking"), NO_RETREAT), duration_s=200.0, realtime=True,
                         runs_dir=tmp_path / "runs", hub_port=hub, mavlink=f"udpout:127.0.0.1:{port}",
                         signing_passphrase_file=str(secret),
                         stop=done)
    truth: list[Truth] = []
    gcs = None
    try:
        with Node("clock", "deputy", BusConfig(connect=(f"tcp/127.0.0.1:{hub}",)), quiet=True) as clock:
            clock.subscribe("truth", Truth, truth.append)
            wait_until(lambda: truth and truth[-1].t > 1.0, 60, "the run under way")
        gcs = MAVProxy(port, tmp_path)
        gcs.wait_for(r"Detected vehicle 1:1", timeout_s=30)
        gcs.wait_for(rf"Received {len(PARAMS)} parameters")
        mark = gcs.send("long DO_SET_MODE 1 3")
        gcs.wait_for(r"AP: dropped COMMAND_LONG without a valid signature", mark)
        gcs.send("signing key another-passphrase")
        gcs.send("long DO_SET_MODE 1 3")
        mark = gcs.send("signing key adpdock-signing-test")
        gcs.send("long DO_SET_MODE 1 3")
        gcs.wait_for(r"Got COMMAND_ACK: DO_SET_MODE: ACCEPTED", mark)
        gcs.wait_for(r"AP: \[controller\] mode EXPLORE -> SAFE at t = [\d.]+ s: operator abort", mark)
    finally:
        if gcs is not None:
            gcs.close()
        done.set()
        thread.join(timeout=90)
    assert not thread.is_alive()
    # MAVProxy's own unsigned requests at start are dropped too; the wrongly signed command shows as a bad signature
    assert result["mavlink"]["dropped_unauthenticated"] >= 2 and result["mavlink"]["bad_signatures"] >= 1
    assert sum("operator abort from mavlink" in e for e in result["events"]) == 1


class Ground:
    """A raw pymavlink ground station on udpin:127.0.0.1:PORT; what arrives waits in an inbox until looked for."""

    def __init__(self, port: int) -> None:
        self.link = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
        self.inbox: list = []

    def _take(self, kind: str, condition) -> object | None:
        for i, m in enumerate(self.inbox):
            if m.get_type() == kind and (condition is None or condition(m)):
                return self.inbox.pop(i)
        return None

    def _pump(self, timeout_s: float) -> None:
        m = self.link.recv_match(blocking=True, timeout=timeout_s)
        if m is not None:
            self.inbox.append(m)

    def expect(self, kind: str, timeout_s: float = 10.0, condition=None):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if (m := self._take(kind, condition)) is not None:
                return m
            self._pump(0.1)
        raise AssertionError(f"no {kind} within {timeout_s:g} s")

    def drain(self, kind: str, quiet_s: float = 0.5) -> list:
        """Every message of a kind until none has arrived for ``quiet_s``."""
        out, last = [], time.monotonic()
        while time.monotonic() - last < quiet_s:
            if (m := self._take(kind, None)) is not None:
                out.append(m)
                last = time.monotonic()
            else:
                self._pump(0.05)
        return out


def test_protocol_details_with_a_raw_ground_station(tmp_path):
    """Bridge and parameter store alone (no controller, no plant): TIMESYNC is answered, the mission list is
    empty, parameters are read by name and index and set through the store, AUTOPILOT_VERSION is served,
    a command finds no controller and FAILS with the reason, SYS_STATUS says which services are missing, and
    garbage on the link is dropped and counted while the bridge keeps answering."""
    port = free_udp_port()
    ground = Ground(port)
    hub = f"tcp/127.0.0.1:{free_port()}"
    cfgs = service_configs(load_scenario("docking"), steps=100, mavlink_url=f"udpout:127.0.0.1:{port}")
    cfgs.mavlink_bridge.tlog_path = str(tmp_path / "bridge.tlog")
    cfgs.mavlink_bridge.settings = msgspec.structs.replace(cfgs.mavlink_bridge.settings, system_id=42)
    store = ServiceProcess("services.params", cfgs.params, tmp_path, hub)
    bridge = ServiceProcess("services.mavlink_bridge", cfgs.mavlink_bridge, tmp_path, hub)

    with Node("hub", "deputy", BusConfig(listen=(hub,)), quiet=True), store, bridge:
        hb = ground.expect("HEARTBEAT", timeout_s=30)
        assert hb.get_srcSystem() == 42 and hb.system_status == mavlink.MAV_STATE_BOOT  # no controller yet
        # an onlooker: below the flight services, and on one core (the last), the others the control loop's
        assert os.getpriority(os.PRIO_PROCESS, bridge.proc.pid) == os.getpriority(os.PRIO_PROCESS, 0) + 10
        assert os.sched_getaffinity(bridge.proc.pid) == {max(os.sched_getaffinity(0))}
        mav = ground.link.mav
        ground.link.target_system, ground.link.target_component = 42, 1

        mav.timesync_send(0, 123456789)
        ts = ground.expect("TIMESYNC", condition=lambda m: m.ts1 == 123456789)
        assert abs(ts.tc1 - time.time_ns()) < 5e9

        mav.mission_request_list_send(42, 1)
        assert ground.expect("MISSION_COUNT").count == 0

        def params() -> dict:
            mav.param_request_list_send(42, 1)
            return {m.param_id: m for m in ground.drain("PARAM_VALUE")}

        wait_until(lambda: len(params()) == len(PARAMS), 20,
                   "the parameter list (the store may start after the bridge)")
        table = params()
        assert {m.param_count for m in table.values()} == {len(PARAMS)}
        assert sorted(m.param_index for m in table.values()) == list(range(len(PARAMS)))
        mav.param_request_read_send(42, 1, b"EXP_AMP", -1)
        m = ground.expect("PARAM_VALUE", condition=lambda m: m.param_id == "EXP_AMP")
        assert m.param_value == pytest.approx(0.04) and m.param_index == table["EXP_AMP"].param_index
        mav.param_request_read_send(42, 1, b"", table["MAV_POS_HZ"].param_index)
        assert ground.expect("PARAM_VALUE").param_id == "MAV_POS_HZ"

        mav.param_set_send(42, 1, b"EXP_AMP", 0.02, mavlink.MAV_PARAM_TYPE_REAL32)
        assert ground.expect("PARAM_VALUE", condition=lambda m: m.param_id == "EXP_AMP").param_value == \
            pytest.approx(0.02)
        mav.param_set_send(42, 1, b"EXP_AMP", 9.0, mavlink.MAV_PARAM_TYPE_REAL32)
        refused = ground.expect("PARAM_VALUE", condition=lambda m: m.param_id == "EXP_AMP")
        assert refused.param_value == pytest.approx(0.02)  # the old value comes back ...
        text = ground.expect("STATUSTEXT", condition=lambda m: "refused" in m.text)
        assert "EXP_AMP" in text.text and text.severity == mavlink.MAV_SEVERITY_WARNING  # ... with the reason

        mav.command_long_send(42, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
        ack = ground.expect("COMMAND_ACK")
        assert ack.command == mavlink.MAV_CMD_REQUEST_MESSAGE and ack.result == mavlink.MAV_RESULT_ACCEPTED
        assert ground.expect("AUTOPILOT_VERSION").capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2

        ground.link.write(b"\xfd\x09garbage that is not MAVLink\xfe\x01")
        for _attempt in range(3):  # the parser may take the next packet to resynchronise after garbage
            mav.command_long_send(42, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 3, 0, 0, 0, 0, 0)
            acks = ground.drain("COMMAND_ACK", quiet_s=2.0)  # the controller query times out after 1 s
            if acks:
                break
        assert acks and acks[0].command == mavlink.MAV_CMD_DO_SET_MODE and acks[0].result == mavlink.MAV_RESULT_FAILED
        assert "controller unreachable" in ground.expect(
            "STATUSTEXT", condition=lambda m: "unreachable" in m.text).text

        status = ground.expect("SYS_STATUS", condition=lambda m: m.errors_comm >= 1)  # the garbage, counted
        assert not status.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_AHRS  # no estimator
        assert status.onboard_control_sensors_present & mavlink.MAV_SYS_STATUS_AHRS
        mav.command_long_send(7, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 3, 0, 0, 0, 0, 0)  # another vehicle's
        assert ground.expect("HEARTBEAT").get_srcSystem() == 42  # still answering
        assert not ground.drain("COMMAND_ACK", quiet_s=1.0)
    ground.link.close()
    assert bridge.proc.returncode == 0 and store.proc.returncode == 0
    assert '"dropped_bad"' in bridge.log_path.read_text()


def test_a_link_that_cannot_open_ends_the_bridge_with_one_line(tmp_path):
    cfgs = service_configs(load_scenario("docking"), steps=10, mavlink_url="udpout:no-such-host.invalid:14550")
    cfgs.mavlink_bridge.tlog_path = str(tmp_path / "bridge.tlog")
    bridge = ServiceProcess("services.mavlink_bridge", cfgs.mavlink_bridge, tmp_path,
                            f"tcp/127.0.0.1:{free_port()}")
    with bridge:
        bridge.proc.wait(timeout=30)
    assert bridge.proc.returncode == 2
    last = bridge.log_path.read_text().strip().splitlines()[-1]
    assert last.startswith("mavlink_bridge: cannot open the MAVLink link 'udpout:no-such-host.invalid:14550'")
    assert "Traceback" not in bridge.log_path.read_text()


def test_hostile_values_from_the_ground_are_refused_counted_and_leave_every_parameter_in_range(tmp_path):
    """Well-formed MAVLink with hostile values: NaN, ±inf, huge and negative PARAM_SET values on every parameter,
    odd and unknown param ids, COMMAND_LONG with NaN and inf parameters, unknown command ids, then a flood of
    10,000 PARAM_SETs as fast as the socket takes them. The bridge keeps answering, every parameter stays in its
    range, and what it refused or dropped is counted."""
    port = free_udp_port()
    ground = Ground(port)
    hub = f"tcp/127.0.0.1:{free_port()}"
    cfgs = service_configs(load_scenario("docking"), steps=100, mavlink_url=f"udpout:127.0.0.1:{port}")
    cfgs.mavlink_bridge.tlog_path = str(tmp_path / "bridge.tlog")
    store = ServiceProcess("services.params", cfgs.params, tmp_path, hub)
    bridge = ServiceProcess("services.mavlink_bridge", cfgs.mavlink_bridge, tmp_path, hub)
    ranges = {name: (lo, hi) for name, _value, lo, hi in cfgs.params.params}
    with Node("hub", "deputy", BusConfig(listen=(hub,)), quiet=True), store, bridge:
        ground.expect("HEARTBEAT", timeout_s=30)
        mav = ground.link.mav
        sysid = cfgs.mavlink_bridge.settings.system_id

        def params() -> dict:
            mav.param_request_list_send(sysid, 1)
            return {m.param_id: m.param_value for m in ground.drain("PARAM_VALUE")}

        wait_until(lambda: len(params()) == len(ranges), 20, "the parameter list")
        before = params()
        hostile = [math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, -1.0, 0.0]
        for name in ranges:
            for value in hostile:
                mav.param_set_send(sysid, 1, name.encode(), value, mavlink.MAV_PARAM_TYPE_REAL32)
                time.sleep(0.06)  # pacing, not waiting: under the bridge's 20 PARAM_SETs a second
        for odd in (b"", b"\xff\xfe\xfd", b"A" * 16, b"EXP_AMP\x00junk", b"NO_SUCH_PARAM"):
            mav.param_set_send(sysid, 1, odd, 1.0, mavlink.MAV_PARAM_TYPE_REAL32)
        for p1, p2 in ((math.nan, 3.0), (1.0, math.nan), (math.inf, math.inf)):
            mav.command_long_send(sysid, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, p1, p2, 0, 0, 0, 0, 0)
        mav.command_long_send(sysid, 1, 65000, 0, math.nan, 0, 0, 0, 0, 0, 0)  # no such command
        flood_from = time.monotonic()
        for i in range(10_000):
            mav.param_set_send(sysid, 1, b"EXP_AMP", 0.01 + 1e-6 * i, mavlink.MAV_PARAM_TYPE_REAL32)
        acks = ground.drain("COMMAND_ACK", quiet_s=1.0)
        assert len(acks) == 4 and all(a.result == mavlink.MAV_RESULT_DENIED for a in acks)  # NaN: not even read
        after = params()  # still answering, and every value inside its range
        # the bridge reads its link in order: the list it answered came after the flood, so the flood was taken
        # within this long, and at most the bucket's 20 a second (and its 20 at the start) went through
        flood_s = time.monotonic() - flood_from
        assert set(after) == set(before)
        for name, value in after.items():
            lo, hi = ranges[name]
            assert lo <= value <= hi, (name, value)
    ground.link.close()
    assert bridge.proc.returncode == 0 and store.proc.returncode == 0
    counts = json.loads(re.findall(r'"mavlink": (\{[^}]*\})', bridge.log_path.read_text())[-1])
    tlog = mavutil.mavlink_connection(str(tmp_path / "bridge.tlog"))  # what the bridge said (UDP may drop some)
    said = []
    while (m := tlog.recv_match(type="STATUSTEXT")) is not None:
        said.append(m.text)
    assert any(t.startswith("PARAM_SET flood: more than 20 a second") for t in said)
    paced = len(hostile) * len(ranges) + 5  # every parameter's hostile values and the odd ids, before the flood
    flooded = counts["received_PARAM_SET"] - paced  # what of the 10,000 reached it (UDP drops what it cannot hold)
    assert counts["command_denied"] == 4 and flooded > 2000
    assert counts["param_rate_limited"] >= flooded - 20 * (flood_s + 1)
    # NaN, ±inf and ±3.4e38 at least, on every parameter: refused, or dropped if a loaded bridge read them in a burst
    assert counts["param_refused"] + counts["param_rate_limited"] >= 5 * len(ranges) + flooded - 20 * (flood_s + 1)
