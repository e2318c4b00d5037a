"""Every message the bridge sends, packed as MAVLink 2 and parsed back by pymavlink, field by field; the command
mapping; and signing: a signed message parses with the key, not without it."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from services.mavlink_bridge import core
from services.mavlink_bridge.node import signing_key


def wire(msg, *, key: bytes | None = None, parse_key: bytes | None = None, allow_unsigned=None):
    """Pack as system 7 component 1 (signed with ``key``), parse on a ground side (checking ``parse_key``)."""
    vehicle = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    if key is not None:
        vehicle.signing.secret_key, vehicle.signing.sign_outgoing, vehicle.signing.link_id = key, True, 1
        vehicle.signing.timestamp = 1
    buf = msg.pack(vehicle)
    ground = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    ground.robust_parsing = True
    if parse_key is not None:
        ground.signing.secret_key, ground.signing.allow_unsigned_callback = parse_key, allow_unsigned
    out = ground.parse_buffer(bytes(buf))
    assert out and len(out) == 1
    return out[0]


@pytest.mark.parametrize(("mode", "status", "armed"), [
    (None, mavlink.MAV_STATE_BOOT, False), ("STANDBY", mavlink.MAV_STATE_STANDBY, False),
    ("EXPLORE", mavlink.MAV_STATE_ACTIVE, True), ("TRACK", mavlink.MAV_STATE_ACTIVE, True),
    ("SAFE", mavlink.MAV_STATE_CRITICAL, False), ("ABORT", mavlink.MAV_STATE_EMERGENCY, True)])
def test_heartbeat_is_a_vehicle_with_the_controller_mode(mode, status, armed):
    m = wire(core.heartbeat(mode))
    assert m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 7 and m.get_srcComponent() == 1
    assert m.type == mavlink.MAV_TYPE_SPACECRAFT_ORBITER  # not GCS, ONBOARD_CONTROLLER, GIMBAL or ADSB
    assert m.custom_mode == (0 if mode is None else ["STANDBY", "EXPLORE", "TRACK", "SAFE", "ABORT"].index(mode))
    assert m.system_status == status and m.mavlink_version == 3
    assert m.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert bool(m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED) is armed


def test_sys_status_marks_the_bits_of_an_unhealthy_service():
    services = ("plant", "estimator", "controller", "learner", "params")
    m = wire(core.sys_status(services, {"plant", "controller", "learner", "params"}, "TRACK", 5, 2))
    ahrs, laser = mavlink.MAV_SYS_STATUS_AHRS, mavlink.MAV_SYS_STATUS_SENSOR_LASER_POSITION
    motors = mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    avoidance = mavlink.MAV_SYS_STATUS_OBSTACLE_AVOIDANCE  # the abort monitor: not in this deployment
    assert m.onboard_control_sensors_present == sum(core.SERVICE_BITS) - avoidance
    assert m.onboard_control_sensors_enabled & motors  # thrusting in TRACK
    assert not m.onboard_control_sensors_health & ahrs  # the estimator is down
    assert m.onboard_control_sensors_health & laser and m.onboard_control_sensors_health & motors
    assert m.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_GEOFENCE  # absent reads healthy
    assert m.errors_count1 == 5 and m.errors_comm == 2 and m.battery_remaining == -1
    guarded = wire(core.sys_status((*services, "abort_monitor"), set(services), "TRACK", 0, 0))
    assert guarded.onboard_control_sensors_present & avoidance  # present with the monitor, and it is down
    assert not guarded.onboard_control_sensors_health & avoidance
    idle = wire(core.sys_status(services, set(services), "SAFE", 0, 0))
    assert not idle.onboard_control_sensors_enabled & motors  # SAFE: the thrusters are off
    assert idle.onboard_control_sensors_health & sum(core.SERVICE_BITS) == sum(core.SERVICE_BITS)


def test_local_position_maps_hill_to_ned_in_metres():
    x = np.array([1.0, -30.0, 0.5, 0.1, 0.2, -0.3])  # km, km/s (the paper's units)
    m = wire(core.local_position(12.345, x, 1000.0))
    assert m.time_boot_ms == 12345
    np.testing.assert_allclose([m.x, m.y, m.z], [-30000.0, -500.0, -1000.0], rtol=1e-6)  # N = y, E = −z, D = −x
    np.testing.assert_allclose([m.vx, m.vy, m.vz], [200.0, 300.0, -100.0], rtol=1e-6)
    assert np.linalg.det(core.HILL_TO_NED) == pytest.approx(1.0)  # a rotation, not a reflection


def test_named_values_and_debug_vectors():
    m = wire(core.named_value(2.5, "trk_err", 0.125))
    assert (m.name, m.value, m.time_boot_ms) == ("trk_err", 0.125, 2500)
    d = wire(core.debug_vect(2.5, "thrust_ned", np.array([1.0, -2.0, 3.0])))
    assert (d.name, d.x, d.y, d.z, d.time_usec) == ("thrust_ned", 1.0, -2.0, 3.0, 2_500_000)


def test_statustext_chunks_a_long_event_and_keeps_it_ascii():
    text = "[learner] learning refused: the window holds 25 intervals but the rank condition needs 57; σ ≥ ε"
    ascii_text = text.replace("σ", "sigma").replace("≥", ">=").replace("ε", "eps")
    chunks = [wire(c) for c in core.statustext("error", text, 42)]
    assert len(ascii_text) == 103 and len(chunks) == 3 and {c.id for c in chunks} == {42}
    assert [c.chunk_seq for c in chunks] == [0, 1, 2]
    assert all(c.severity == mavlink.MAV_SEVERITY_ERROR for c in chunks)
    assert "".join(c.text for c in chunks) == ascii_text
    short = wire(core.statustext("info", "gains v1 accepted", 43)[0])
    assert (short.text, short.id, short.severity) == ("gains v1 accepted", 0, mavlink.MAV_SEVERITY_INFO)
    exact = core.statustext("warning", "x" * 100, 44)
    assert len(exact) == 3 and wire(exact[-1]).text == ""  # a full last chunk is followed by an empty one


def test_param_value_and_names():
    m = wire(core.param_value("SAFE_POS_SIGMA", 0.5, 3, 9))
    assert (m.param_id, m.param_value, m.param_index, m.param_count) == ("SAFE_POS_SIGMA", 0.5, 3, 9)
    assert m.param_type == mavlink.MAV_PARAM_TYPE_REAL32
    assert core.param_name(b"CTL_THR_LIM\x00\x00\x00\x00\x00") == "CTL_THR_LIM"
    assert core.param_name("LRN_THRESHOLDXYZ") == "LRN_THRESHOLDXYZ"  # all 16 bytes used: no terminator


def test_autopilot_version_says_mavlink2_and_the_version():
    m = wire(core.autopilot_version(7))
    assert m.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 and m.uid == 7
    assert m.flight_sw_version >> 24 == core.SOFTWARE_VERSION[0]
    assert (m.flight_sw_version >> 16) & 0xFF == core.SOFTWARE_VERSION[1]


@pytest.mark.parametrize(("command", "p1", "p2", "kind", "operator"), [
    (mavlink.MAV_CMD_DO_SET_MODE, 1, 3, "operator", "abort"),
    (mavlink.MAV_CMD_DO_SET_MODE, 1, 4, "operator", "abort"),  # ABORT: the same retreat
    (mavlink.MAV_CMD_DO_SET_MODE, 1, 2, "operator", "resume"),
    (mavlink.MAV_CMD_DO_SET_MODE, 1, 1, "operator", "relearn"),
    (mavlink.MAV_CMD_DO_SET_MODE, 1, 0, "denied", ""),
    (mavlink.MAV_CMD_DO_SET_MODE, 0, 3, "denied", ""),
    (mavlink.MAV_CMD_DO_SET_MODE, 1, 9, "denied", ""),
    (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, "autopilot_version", ""),
    (mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1, 0, "autopilot_version", ""),
    (mavlink.MAV_CMD_REQUEST_MESSAGE, 300, 0, "unsupported", ""),  # PROTOCOL_VERSION
    (mavlink.MAV_CMD_NAV_LAND, 0, 0, "unsupported", ""),
])
def test_command_mapping(command, p1, p2, kind, operator):
    action = core.interpret_command(command, p1, p2)
    assert (action.kind, action.operator) == (kind, operator)


def test_a_signed_message_parses_with_its_key_and_not_with_another():
    key = signing_key("adpdock test passphrase")
    assert len(key) == 32
    msg = mavlink.MAVLink_command_long_message(7, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 3, 0, 0, 0, 0, 0)
    assert wire(msg, key=key, parse_key=key).get_type() == "COMMAND_LONG"
    bad = wire(msg, key=signing_key("another"), parse_key=key, allow_unsigned=lambda *_: False)
    assert bad.get_type() == "BAD_DATA" and "signature" in bad.reason
    unsigned = wire(msg, parse_key=key, allow_unsigned=lambda _mav, i: i in core.UNSIGNED_ALLOWED)
    assert unsigned.get_type() == "BAD_DATA"  # a command must be signed
    heartbeat = mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3)
    assert wire(heartbeat, parse_key=key,
                allow_unsigned=lambda _mav, i: i in core.UNSIGNED_ALLOWED).get_type() == "HEARTBEAT"


@pytest.mark.parametrize("param1, param2", [(math.nan, 3.0), (1.0, math.nan), (math.inf, 3.0), (1.0, -math.inf)])
def test_a_command_with_a_parameter_that_is_no_finite_number_is_denied_not_read(param1, param2):
    action = core.interpret_command(mavlink.MAV_CMD_DO_SET_MODE, param1, param2)
    assert action.kind == "denied" and "finite" in action.reason


def test_a_huge_finite_parameter_is_read_and_denied_for_what_it_says():
    """1e300 is an even integer: CUSTOM_MODE_ENABLED (bit 0) is not set in it."""
    action = core.interpret_command(mavlink.MAV_CMD_DO_SET_MODE, 1e300, 3.0)
    assert action.kind == "denied" and "custom mode" in action.reason


def test_a_token_bucket_passes_its_rate_in_bursts_of_its_rate_and_says_a_flood_once_a_second():
    bucket = core.TokenBucket(20)
    assert sum(bucket.take(0.0) for _ in range(100)) == 20  # a burst: the first 20
    assert sum(bucket.take(0.5) for _ in range(100)) == 10  # half a second later, half the rate
    passed = sum(bucket.take(t / 1000) for t in range(501, 2501))  # 2 s of a flood from there: 20 a second
    assert 39 <= passed <= 40  # the last token still filling at the end
    assert bucket.say_now(3.0) and not bucket.say_now(3.9) and bucket.say_now(4.0)
