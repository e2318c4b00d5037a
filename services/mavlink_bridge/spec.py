"""The bridge's face: its configuration and what it hears and asks on the bus, apart from the node so that the
launcher need not import pymavlink. Flight configuration carries no simulator answer: the gain error against
the model-based optimum is the ground's to compute (the run's summary)."""

from __future__ import annotations

from typing import Annotated

import msgspec
from msgspec import Meta

from bus_schema.messages import Role
from services.common.params import Param

SERVICE = "mavlink_bridge"
PARAMS = (Param("MAV_POS_HZ", "mavlink.position_rate_hz", "LOCAL_POSITION_NED and telemetry messages per wall-clock "
                "second", "0.1 to 50", lambda v, s: (0.1, 50.0)),)


class MavlinkSettings(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The scenario's [mavlink] section."""

    system_id: Annotated[int, Meta(ge=1, le=255, description="the vehicle's MAVLink system id, 1…255 (its component "
                                                             "id is 1)")]
    position_rate_hz: Annotated[float, Meta(ge=0.1, le=50.0, description="LOCAL_POSITION_NED and telemetry messages "
                                                                          "per wall-clock second")]
ROLE = Role(subscribes=("telemetry", "controller/mode", "learner/status", "events", "heartbeat/*", "params"),
            asks=("params/get", "params/set", "controller/command"))


class BridgeConfig(msgspec.Struct, forbid_unknown_fields=True):
    url: str  # the MAVLink link: udpout:HOST:PORT (the ground tool listens), udpin:..., tcp:..., a serial port
    settings: MavlinkSettings  # the scenario's [mavlink] section: system id, telemetry rate (MAV_POS_HZ)
    length_m: float  # metres per scenario length unit
    C: list[list[float]]  # the tracking error is ê = C x̂ + F v
    F: list[list[float]]
    services: list[str]  # the services of this deployment, for SYS_STATUS
    tlog_path: str
    signing_passphrase_file: str = ""  # MAVProxy-compatible: the key is sha256(passphrase)
