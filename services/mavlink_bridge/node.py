"""The MAVLink bridge process: ``python -m services.mavlink_bridge``.

Consumes telemetry, controller/mode, learner/status, events, heartbeats and params; speaks MAVLink 2
to ground tools on one link (``udpout:HOST:PORT`` by default, anything pymavlink's mavutil opens). It only
listens to the bus and asks the parameter store and the controller's command queryable: it publishes nothing
the control loop waits for, so a missing or slow ground station changes nothing on board.

Sends HEARTBEAT and SYS_STATUS at 1 Hz (a HEARTBEAT at once on a mode change); LOCAL_POSITION_NED,
NAMED_VALUE_FLOAT and DEBUG_VECT at MAV_POS_HZ (wall clock) from the latest telemetry; a STATUSTEXT per event;
PARAM_VALUE on request and after every change.
Answers TIMESYNC, PARAM_REQUEST_LIST/READ, PARAM_SET (through params/set), COMMAND_LONG (see core) and
MISSION_REQUEST_LIST (MISSION_COUNT 0). With a signing key, messages that write (commands, parameter sets)
must be signed with it; the rest may come unsigned. Every message sent is written to a .tlog.
"""

from __future__ import annotations

import hashlib
import os
import socket
import struct
import sys
import threading
import time
from collections import deque
from typing import Any, NoReturn

os.environ["MAVLINK20"] = "1"  # before mavutil is imported, or it speaks MAVLink 1 and signing does nothing

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from bus_schema.messages import (
    FINITE_LIMIT,
    MODES,
    SEVERITIES,
    ControllerMode,
    ControllerTelemetry,
    Event,
    Heartbeat,
    LearnerStatus,
    OperatorCommand,
    ParamSet,
)
from bus_schema.runtime import (
    ConfigError,
    Node,
    QueryRefusedError,
    become_onlooker,
    bus_config,
    load_config,
    service_main,
)
from services.common.params import ParamsFollower
from services.mavlink_bridge import core
from services.mavlink_bridge.spec import ROLE, SERVICE, BridgeConfig

HEALTH_STALE_S = 2.0  # a service whose heartbeat has not advanced for this long is unhealthy
QUERY_TIMEOUT_S = 1.0
MAX_EVENTS = 512  # events waiting for the link; beyond this the oldest are dropped and counted
PARAM_SETS_PER_S = 20  # PARAM_SETs passed to the store per second at most (a ground tool sets a few at a time)
COMMANDS_PER_S = 20  # COMMAND_LONGs taken per second at most (each may be a query to the controller and an answer)


def signing_key(passphrase: str) -> bytes:
    """The 32-byte MAVLink 2 signing key MAVProxy derives from a passphrase (``signing setup``)."""
    return hashlib.sha256(passphrase.encode()).digest()


def resolve(url: str) -> None:
    """Fail now on a network link whose host does not resolve: mavutil would open it and send into nothing."""
    parts = url.split(":")
    if len(parts) == 3 and parts[0] in ("udpout", "udpin", "udp", "tcp", "tcpin"):
        socket.getaddrinfo(parts[1], int(parts[2]))


class BusView:
    """What the bridge has heard on the bus; written by Zenoh callbacks, read by the link loop."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.telemetry: ControllerTelemetry | None = None
        self.mode: str | None = None
        self.learner: LearnerStatus | None = None
        self.events: deque[Event] = deque()
        self.events_dropped = 0
        self.beats: dict[str, tuple[int, float, int]] = {}  # service -> (seq, when it advanced, invalid count)
        self.params: dict[str, float] = {}
        self.params_changed: set[str] = set()

    def on(self, attr: str):
        def store(msg: Any) -> None:
            with self.lock:
                if attr == "mode":
                    self.mode = MODES[msg.mode]
                elif attr == "events":
                    if len(self.events) >= MAX_EVENTS:
                        self.events.popleft()
                        self.events_dropped += 1
                    self.events.append(msg)
                else:
                    setattr(self, attr, msg)
        return store

    def on_beat(self, beat: Heartbeat) -> None:
        with self.lock:
            last = self.beats.get(beat.service)
            if last is None or beat.seq != last[0]:
                self.beats[beat.service] = (beat.seq, time.monotonic(), beat.invalid)

    def on_params(self, values: dict[str, float]) -> None:
        with self.lock:
            self.params_changed |= {n for n, v in values.items() if self.params.get(n) != v}
            self.params = dict(values)

    def healthy(self) -> set[str]:
        now = time.monotonic()
        with self.lock:
            return {s for s, (_seq, when, _inv) in self.beats.items() if now - when <= HEALTH_STALE_S}

    def invalid_total(self) -> int:
        with self.lock:
            return sum(inv for _seq, _when, inv in self.beats.values())


class Bridge:
    """The link loop: periodic telemetry out, requests in."""

    def __init__(self, node: Node, cfg: BridgeConfig, view: BusView, follower: ParamsFollower) -> None:
        self.node, self.cfg, self.view, self.follower = node, cfg, view, follower
        self.C, self.F = np.array(cfg.C), np.array(cfg.F)
        try:
            resolve(cfg.url)
            self.link = mavutil.mavlink_connection(cfg.url, source_system=cfg.settings.system_id, source_component=1,
                                                   autoreconnect=True)
            key = None
            if cfg.signing_passphrase_file:
                with open(cfg.signing_passphrase_file, encoding="utf-8") as fh:
                    key = signing_key(fh.read().strip())
        except (OSError, ValueError) as exc:  # a link that cannot open, a passphrase file that cannot be read
            raise ConfigError(f"cannot open the MAVLink link {cfg.url!r} or its passphrase file: {exc}") from None
        self.mav = self.link.mav
        self.counts: dict[str, int] = {}
        self.param_sets, self.commands = core.TokenBucket(PARAM_SETS_PER_S), core.TokenBucket(COMMANDS_PER_S)
        self.tlog = open(cfg.tlog_path, "ab")  # noqa: SIM115  (closed in close())
        self.mav.set_send_callback(self.on_sent)
        if key is not None:
            self.link.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=self.allow_unsigned)
        self.chunk_id = 0
        self.notes: list[str] = []  # said on the link after parsing (pymavlink calls allow_unsigned mid-parse)
        self.next_beat = self.next_position = 0.0
        self.beat_mode: str | None = None  # the mode the last HEARTBEAT said

    # -- bookkeeping -------------------------------------------------------------------------------------
    def bump(self, name: str) -> None:
        self.counts[name] = self.counts.get(name, 0) + 1

    def on_sent(self, msg: Any) -> None:
        """pymavlink's send callback: every packet sent goes to the .tlog (MAVProxy's format: µs, then bytes)."""
        self.tlog.write(struct.pack(">Q", int(time.time() * 1e6)) + msg.get_msgbuf())
        self.bump(f"sent_{msg.get_type()}")

    def allow_unsigned(self, _mav: Any, msg_id: int) -> bool:
        """pymavlink asks for every message without a valid signature (unsigned, or signed with another key)."""
        allowed = msg_id in core.UNSIGNED_ALLOWED
        if not allowed:
            self.bump("dropped_unauthenticated")
            name = mavlink.mavlink_map[msg_id].msgname if msg_id in mavlink.mavlink_map else f"message {msg_id}"
            self.notes.append(f"dropped {name} without a valid signature: sign it with this vehicle's key")
        return allowed

    def send(self, msg: Any) -> None:
        self.mav.send(msg)

    def say(self, severity: str, text: str) -> None:
        self.chunk_id = self.chunk_id % 65535 + 1
        for chunk in core.statustext(severity, text, self.chunk_id):
            self.send(chunk)

    # -- periodic ----------------------------------------------------------------------------------------
    def tick(self, now: float) -> None:
        view = self.view
        with view.lock:
            mode = view.mode
        if now >= self.next_beat or mode != self.beat_mode:  # a mode change is shown at once, not within 1 s
            self.next_beat, self.beat_mode = now + 1.0, mode
            self.send(core.heartbeat(mode))
            link_errors = self.counts.get("dropped_unauthenticated", 0) + self.counts.get("dropped_bad", 0)
            self.send(core.sys_status(tuple(self.cfg.services), view.healthy(), mode, view.invalid_total(),
                                      link_errors))
        with view.lock:
            rate = view.params.get("MAV_POS_HZ", self.cfg.settings.position_rate_hz)
        if now >= self.next_position:
            self.next_position = now + 1.0 / rate
            self.send_telemetry()
        with view.lock:
            events = list(view.events)
            view.events.clear()
            changed, view.params_changed = view.params_changed, set()
            params = dict(view.params)
        for e in events:
            self.say(SEVERITIES[e.severity], f"[{e.source}] {e.text}")
        notes, self.notes = self.notes, []
        for note in notes:
            self.say("warning", note)
        for name in sorted(changed):  # ground tools expect PARAM_VALUE whenever a value changes
            self.send_value(params, name)

    def send_telemetry(self) -> None:
        with self.view.lock:
            tm, learner = self.view.telemetry, self.view.learner
        if tm is not None:
            x, u, v = np.array(tm.x), np.array(tm.u), np.array(tm.v)
            e_hat = self.C @ x + self.F @ v
            self.send(core.local_position(tm.t, x, self.cfg.length_m))
            self.send(core.named_value(tm.t, "trk_err", float(np.linalg.norm(e_hat)) * self.cfg.length_m))
            self.send(core.named_value(tm.t, "thrust", float(np.linalg.norm(u)) * self.cfg.length_m))
            self.send(core.named_value(tm.t, "gains_ver", tm.gains_version))
            self.send(core.named_value(tm.t, "rta_int", tm.interventions))  # commands the safety filter changed
            self.send(core.named_value(tm.t, "rta_abt", tm.aborts))  # retreats, whoever ordered them
            self.send(core.debug_vect(tm.t, "err_ned", core.HILL_TO_NED @ e_hat * self.cfg.length_m))
            self.send(core.debug_vect(tm.t, "thrust_ned", core.HILL_TO_NED @ u * self.cfg.length_m))
        if learner is not None:
            self.send(core.named_value(learner.t, "lrn_evals", learner.evaluations))
            self.send(core.named_value(learner.t, "lrn_resid", learner.residual))

    # -- requests ----------------------------------------------------------------------------------------
    def handle(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.bump("dropped_bad")
            return
        self.bump(f"received_{kind}")
        target = getattr(msg, "target_system", None)
        if target not in (None, 0, self.cfg.settings.system_id):
            return  # for another vehicle on the same link
        if kind == "TIMESYNC" and msg.tc1 == 0:
            self.send(mavlink.MAVLink_timesync_message(tc1=time.time_ns(), ts1=msg.ts1))
        elif kind == "PARAM_REQUEST_LIST":
            self.send_all_params()
        elif kind == "PARAM_REQUEST_READ":
            self.send_param(core.param_name(msg.param_id), msg.param_index)
        elif kind == "PARAM_SET":
            self.set_param(core.param_name(msg.param_id), msg.param_value)
        elif kind == "COMMAND_LONG":
            self.command(msg)
        elif kind == "MISSION_REQUEST_LIST":
            self.send(mavlink.MAVLink_mission_count_message(
                target_system=msg.get_srcSystem(), target_component=msg.get_srcComponent(), count=0,
                mission_type=msg.mission_type))

    def params(self) -> dict[str, float]:
        self.follower.refresh()  # the store may have come up after the bridge
        with self.view.lock:
            return dict(self.view.params)

    def send_value(self, params: dict[str, float], name: str, value: float | None = None) -> None:
        """PARAM_VALUE of one parameter, indexed as in the store's table (``value``: what to say it holds)."""
        names = list(params)
        self.send(core.param_value(name, params[name] if value is None else value, names.index(name), len(names)))

    def send_all_params(self) -> None:
        params = self.params()
        for name in params:
            self.send_value(params, name)

    def send_param(self, name: str, index: int) -> None:
        params = self.params()
        names = list(params)
        if 0 <= index < len(names):
            name = names[index]
        if name in params:
            self.send_value(params, name)

    def set_param(self, name: str, value: float) -> None:
        """PARAM_SET through the store; PARAM_VALUE with the value now held (the old one when refused). At most
        PARAM_SETS_PER_S reach the store (a token bucket): a flood is dropped, counted and said once a second,
        so what the controller is told to change stays at a rate it can take."""
        if not self.admitted(self.param_sets, "PARAM_SET", "param_rate_limited"):
            return
        params = self.params()
        # a value no message may carry is refused here: sent on, the store would drop the query as invalid and
        # the bridge wait out the query's timeout (measured: 1 s a PARAM_SET of 3.4e38, the link stalled)
        sendable = bool(np.isfinite(value)) and abs(value) <= FINITE_LIMIT
        try:
            result = self.node.query("params/set", ParamSet(name=name, value=value, source="mavlink"),
                                     QUERY_TIMEOUT_S) if sendable else None
        except QueryRefusedError as exc:
            self.say("error", f"PARAM_SET {name}: parameter store unreachable ({exc})")
            return
        if result is None or not result.accepted:
            reason = f"{value:g} is not a finite number within ±{FINITE_LIMIT:g}" if result is None else result.reason
            self.say("warning", f"PARAM_SET {name} refused: {reason}")
            self.bump("param_refused")
        if name in params:
            self.send_value(params, name, None if result is None else result.value)

    def admitted(self, bucket: core.TokenBucket, kind: str, dropped: str) -> bool:
        """Whether the bucket lets one more request of a kind through; a flood is dropped, counted and said once
        a second."""
        now = time.monotonic()
        if bucket.take(now):
            return True
        self.bump(dropped)
        if bucket.say_now(now):
            self.say("warning", f"{kind} flood: more than {bucket.rate:g} a second; "
                                f"{self.counts[dropped]} dropped so far")
        return False

    def command(self, msg: Any) -> None:
        """COMMAND_LONG: at most COMMANDS_PER_S a second are taken (a flood is dropped unanswered, counted and said
        once a second: the ground retries a command it needs)."""
        if not self.admitted(self.commands, "COMMAND_LONG", "command_rate_limited"):
            return
        action = core.interpret_command(msg.command, msg.param1, msg.param2)
        result = mavlink.MAV_RESULT_UNSUPPORTED
        if action.kind == "autopilot_version":
            result = mavlink.MAV_RESULT_ACCEPTED
        elif action.kind == "denied":
            result = mavlink.MAV_RESULT_DENIED
            self.bump("command_denied")
            self.say("warning", f"command {msg.command} denied: {action.reason}")
        elif action.kind == "operator":
            try:
                answer = self.node.query("controller/command",
                                         OperatorCommand(command=action.operator, source="mavlink"), QUERY_TIMEOUT_S)
                result = core.COMMAND_RESULT[answer.result]  # the controller's event says why
            except QueryRefusedError as exc:
                result = mavlink.MAV_RESULT_FAILED
                self.say("error", f"{action.operator}: controller unreachable ({exc})")
        self.send(mavlink.MAVLink_command_ack_message(command=msg.command, result=result,
                                                      target_system=msg.get_srcSystem(),
                                                      target_component=msg.get_srcComponent()))
        if action.kind == "autopilot_version":
            self.send(core.autopilot_version(self.cfg.settings.system_id))

    # -- the loop ----------------------------------------------------------------------------------------
    def serve(self) -> None:
        while not self.node.stop.is_set():
            now = time.monotonic()
            self.tick(now)
            deadline = min(self.next_beat, self.next_position, now + 0.05)  # events go out within 50 ms
            self.link.select(max(0.0, deadline - time.monotonic()))
            while (msg := self.link.recv_msg()) is not None:
                self.handle(msg)

    def close(self) -> None:
        self.tlog.close()
        self.link.close()


def run(args) -> int:
    cfg: BridgeConfig = load_config(args.config, BridgeConfig)
    become_onlooker()
    view = BusView()
    with Node(SERVICE, args.vehicle, bus_config(args), role=ROLE) as node:
        for stream, kind, attr in (("telemetry", ControllerTelemetry, "telemetry"),
                                   ("controller/mode", ControllerMode, "mode"),
                                   ("learner/status", LearnerStatus, "learner"),
                                   ("events", Event, "events")):
            node.subscribe(stream, kind, view.on(attr))
        node.subscribe("heartbeat/*", Heartbeat, view.on_beat)
        bridge = Bridge(node, cfg, view, ParamsFollower(node, view.on_params))
        node.ready()
        try:
            bridge.serve()
        finally:
            node.counters.extra["mavlink"] = {**bridge.counts, "events_dropped": view.events_dropped,
                                              "bad_signatures": bridge.mav.signing.badsig_count}
            bridge.close()
    return 0


def main(argv: list[str] | None = None) -> NoReturn:
    service_main(SERVICE, run, argv, __doc__.splitlines()[0])


if __name__ == "__main__":
    sys.exit(main())
