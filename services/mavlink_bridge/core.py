"""What the bridge says in MAVLink 2 and what it makes of what it hears: pure, no sockets, no clock.

Frames. The bus speaks the Hill frame (x radial out, y along-track, z orbit normal) in scenario length units;
LOCAL_POSITION_NED is metres in a right-handed frame that ground tools draw with "up" away from Earth:

    north = y (along-track),  east = −z (against the orbit normal),  down = −x (towards Earth)

so a map view shows the approach along V-bar as north and the altitude readout is the radial offset.

Modes. HEARTBEAT carries the controller's mode in custom_mode (STANDBY 0, EXPLORE 1, TRACK 2, SAFE 3, ABORT 4),
base_mode CUSTOM_MODE_ENABLED plus SAFETY_ARMED while the thrusters act (EXPLORE, TRACK, ABORT's retreat), and
system_status STANDBY, ACTIVE (EXPLORE, TRACK), CRITICAL (SAFE) or EMERGENCY (ABORT); BOOT until the controller
has reported a mode.

Commands (COMMAND_LONG MAV_CMD_DO_SET_MODE, param1 = CUSTOM_MODE_ENABLED, param2 = custom mode):
SAFE or ABORT = abort (the scenario's retreat if it declares one, then SAFE held until resume), TRACK = resume
(hands back to TRACK with gains, else EXPLORE), EXPLORE = re-learn. MAV_CMD_REQUEST_MESSAGE for
AUTOPILOT_VERSION (and the older REQUEST_AUTOPILOT_CAPABILITIES) is answered; every other command is
MAV_RESULT_UNSUPPORTED.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from bus_schema.messages import MODES

STATUSTEXT_LEN = 50  # bytes of text per STATUSTEXT; longer texts go in chunks sharing an id
SOFTWARE_VERSION = (0, 1, 0)

# Hill [x, y, z] -> NED [north, east, down]: a proper rotation (determinant +1).
HILL_TO_NED = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])

# SYS_STATUS: which services each bit needs. No MAVLink bit names a learner or a parameter store; PREARM_CHECK
# ("what arming needs") is the nearest: without them the vehicle cannot get to TRACK.
SERVICE_BITS: dict[int, tuple[str, ...]] = {
    mavlink.MAV_SYS_STATUS_SENSOR_LASER_POSITION: ("plant",),  # the relative-position sensor (rendezvous lidar)
    mavlink.MAV_SYS_STATUS_AHRS: ("estimator",),  # the state estimator
    mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL: ("controller",),
    mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL: ("controller",),
    mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS: ("controller", "plant"),  # commands reach the thrusters
    mavlink.MAV_SYS_STATUS_PREARM_CHECK: ("learner", "params"),
    mavlink.MAV_SYS_STATUS_OBSTACLE_AVOIDANCE: ("abort_monitor",),  # present only where a scenario runs it
}
ALL_STATUS_BITS = mavlink.MAV_SYS_STATUS_EXTENSION_USED - 1  # every subsystem bit below the extension flag
THRUSTING = {"EXPLORE", "TRACK", "ABORT"}
SYSTEM_STATUS = {"STANDBY": mavlink.MAV_STATE_STANDBY, "EXPLORE": mavlink.MAV_STATE_ACTIVE,
                 "TRACK": mavlink.MAV_STATE_ACTIVE, "SAFE": mavlink.MAV_STATE_CRITICAL,
                 "ABORT": mavlink.MAV_STATE_EMERGENCY}
MAV_SEVERITY = {"info": mavlink.MAV_SEVERITY_INFO, "warning": mavlink.MAV_SEVERITY_WARNING,
                "error": mavlink.MAV_SEVERITY_ERROR}
MODE_COMMANDS = {"SAFE": "abort", "ABORT": "abort", "TRACK": "resume", "EXPLORE": "relearn"}
COMMAND_RESULT = {"accepted": mavlink.MAV_RESULT_ACCEPTED,
                  "temporarily_rejected": mavlink.MAV_RESULT_TEMPORARILY_REJECTED,
                  "denied": mavlink.MAV_RESULT_DENIED}
# Reading is open to anyone on the link; with signing on, these are the only messages taken unsigned.
UNSIGNED_ALLOWED = {mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST,
                    mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ, mavlink.MAVLINK_MSG_ID_TIMESYNC,
                    mavlink.MAVLINK_MSG_ID_MISSION_REQUEST_LIST, mavlink.MAVLINK_MSG_ID_SYSTEM_TIME,
                    mavlink.MAVLINK_MSG_ID_RADIO_STATUS, mavlink.MAVLINK_MSG_ID_REQUEST_DATA_STREAM}
# Unicode in event texts that STATUSTEXT (ASCII in practice) cannot carry.
ASCII = str.maketrans({"σ": "sigma", "ε": "eps", "Θ": "Theta", "Δ": "d", "→": "->", "≤": "<=", "≥": ">=",
                       "×": "x", "…": "...", "−": "-", "–": "-", "—": "-", "²": "^2", "√": "sqrt", "η": "eta",
                       "\u0302": "_hat", "‖": "|"})


@dataclass
class TokenBucket:
    """At most ``rate`` a second, in bursts of up to ``rate``: what a flood from the ground may make the bridge do
    (each request is a query on the bus and an answer on the link). ``said_at``: when a flood was last said."""

    rate: float
    tokens: float = -1.0  # full at the first take
    refilled: float = 0.0
    said_at: float = -math.inf

    def take(self, now: float) -> bool:
        self.tokens = self.rate if self.tokens < 0 else min(self.rate,
                                                              self.tokens + (now - self.refilled) * self.rate)
        self.refilled = now
        if self.tokens < 1:
            return False
        self.tokens -= 1
        return True

    def say_now(self, now: float) -> bool:
        """Whether to say the flood (once a second)."""
        if now < self.said_at + 1.0:
            return False
        self.said_at = now
        return True


def hill_to_ned(x: np.ndarray, length_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Position and velocity in metres (per s), NED, from a Hill-frame state [x, y, z, ẋ, ẏ, ż]."""
    x = np.asarray(x, dtype=float)
    return HILL_TO_NED @ x[:3] * length_m, HILL_TO_NED @ x[3:6] * length_m


def heartbeat(mode: str | None) -> mavlink.MAVLink_heartbeat_message:
    """The vehicle's HEARTBEAT; ``mode`` is the controller's (None before it has reported one)."""
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if mode in THRUSTING:
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    return mavlink.MAVLink_heartbeat_message(
        type=mavlink.MAV_TYPE_SPACECRAFT_ORBITER, autopilot=mavlink.MAV_AUTOPILOT_GENERIC, base_mode=base,
        custom_mode=0 if mode is None else MODES.index(mode),
        system_status=mavlink.MAV_STATE_BOOT if mode is None else SYSTEM_STATUS[mode], mavlink_version=3)


def sys_status(services: tuple[str, ...], healthy: set[str], mode: str | None, invalid_messages: int,
               link_errors: int) -> mavlink.MAVLink_sys_status_message:
    """SYS_STATUS: a bit is present when a service it needs runs in this deployment, and unhealthy when one of
    its services is not (live, heartbeat fresh). Bits of absent subsystems read healthy, as ArduPilot sends
    them (MAVProxy announces "fence breach" for an absent geofence otherwise). errors_comm counts link
    messages dropped (bad or unsigned), errors_count1 the bus messages the services dropped as invalid."""
    present = enabled = 0
    health = ALL_STATUS_BITS
    for bit, needs in SERVICE_BITS.items():
        if not set(needs) & set(services):
            continue
        present |= bit
        if bit != mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS or mode in THRUSTING:
            enabled |= bit
        if not all(s in healthy for s in needs if s in services):
            health &= ~bit
    return mavlink.MAVLink_sys_status_message(
        onboard_control_sensors_present=present, onboard_control_sensors_enabled=enabled,
        onboard_control_sensors_health=health, load=0, voltage_battery=65535, current_battery=-1,
        battery_remaining=-1, drop_rate_comm=0, errors_comm=min(link_errors, 65535),
        errors_count1=min(invalid_messages, 65535), errors_count2=0, errors_count3=0, errors_count4=0)


def local_position(t: float, x: np.ndarray, length_m: float) -> mavlink.MAVLink_local_position_ned_message:
    """LOCAL_POSITION_NED of the estimate; time_boot_ms is simulated (plant) time."""
    p, v = hill_to_ned(x, length_m)
    return mavlink.MAVLink_local_position_ned_message(time_boot_ms=int(t * 1000) & 0xFFFFFFFF, x=p[0], y=p[1],
                                                      z=p[2], vx=v[0], vy=v[1], vz=v[2])


def named_value(t: float, name: str, value: float) -> mavlink.MAVLink_named_value_float_message:
    return mavlink.MAVLink_named_value_float_message(time_boot_ms=int(t * 1000) & 0xFFFFFFFF,
                                                     name=name.encode()[:10], value=float(value))


def debug_vect(t: float, name: str, vec: np.ndarray) -> mavlink.MAVLink_debug_vect_message:
    return mavlink.MAVLink_debug_vect_message(name=name.encode()[:10], time_usec=int(t * 1e6), x=float(vec[0]),
                                              y=float(vec[1]), z=float(vec[2]))


def statustext(severity: str, text: str, chunk_id: int) -> list[mavlink.MAVLink_statustext_message]:
    """STATUSTEXT for an event: one message, or chunks of 50 bytes sharing ``chunk_id`` (1…65535) when longer;
    a text filling its last chunk exactly gets an empty chunk so receivers know it ended."""
    raw = text.translate(ASCII).encode("ascii", "replace")
    sev = MAV_SEVERITY[severity]
    if len(raw) <= STATUSTEXT_LEN:
        return [mavlink.MAVLink_statustext_message(severity=sev, text=raw, id=0, chunk_seq=0)]
    chunks = [raw[i:i + STATUSTEXT_LEN] for i in range(0, len(raw), STATUSTEXT_LEN)]
    if len(chunks[-1]) == STATUSTEXT_LEN:
        chunks.append(b"")
    return [mavlink.MAVLink_statustext_message(severity=sev, text=c, id=chunk_id, chunk_seq=i)
            for i, c in enumerate(chunks)]


def param_value(name: str, value: float, index: int, count: int) -> mavlink.MAVLink_param_value_message:
    return mavlink.MAVLink_param_value_message(param_id=name.encode(), param_value=float(value),
                                               param_type=mavlink.MAV_PARAM_TYPE_REAL32, param_count=count,
                                               param_index=index)


def param_name(raw: bytes | str) -> str:
    """A param_id as received: 16 bytes, NUL-padded unless all 16 are used."""
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return raw.split("\x00", 1)[0]


def autopilot_version(system_id: int) -> mavlink.MAVLink_autopilot_version_message:
    major, minor, patch = SOFTWARE_VERSION
    return mavlink.MAVLink_autopilot_version_message(
        capabilities=mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT,
        flight_sw_version=(major << 24) | (minor << 16) | (patch << 8) | mavlink.FIRMWARE_VERSION_TYPE_DEV,
        middleware_sw_version=0, os_sw_version=0, board_version=0, flight_custom_version=[0] * 8,
        middleware_custom_version=[0] * 8, os_custom_version=[0] * 8, vendor_id=0, product_id=0, uid=system_id)


@dataclass(frozen=True)
class CommandAction:
    """What a COMMAND_LONG asks of the bridge: an operator command for the controller, a message, or nothing."""

    kind: str  # "operator", "autopilot_version", "unsupported", "denied"
    operator: str = ""  # abort, resume or relearn when kind is "operator"
    reason: str = ""


def interpret_command(command: int, param1: float, param2: float) -> CommandAction:
    """The meaning of a COMMAND_LONG (see the module docstring for the mapping). A parameter that is not a finite
    number is denied before it is read (int(NaN) raised, and ended the bridge)."""
    if not (math.isfinite(param1) and math.isfinite(param2)):
        return CommandAction("denied", reason="command parameters must be finite numbers")
    if command == mavlink.MAV_CMD_DO_SET_MODE:
        if not int(param1) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return CommandAction("denied", reason="set a custom mode: param1 = 1 (CUSTOM_MODE_ENABLED)")
        mode = int(param2)
        name = MODES[mode] if 0 <= mode < len(MODES) else None
        if name not in MODE_COMMANDS:
            return CommandAction("denied", reason=f"custom mode {param2:g} cannot be commanded; "
                                                  "SAFE 3 or ABORT 4 = abort, TRACK 2 = resume, EXPLORE 1 = re-learn")
        return CommandAction("operator", operator=MODE_COMMANDS[name])
    if command == mavlink.MAV_CMD_REQUEST_MESSAGE and int(param1) == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
        return CommandAction("autopilot_version")
    if command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES and int(param1) == 1:
        return CommandAction("autopilot_version")
    return CommandAction("unsupported")
