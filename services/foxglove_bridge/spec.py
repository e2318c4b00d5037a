"""The Foxglove bridge's face: its configuration and what it hears on the bus (everything, publishing nothing: a
read-only role, never in the control loop)."""

from __future__ import annotations

from typing import Annotated

import msgspec
from msgspec import Meta

from bus_schema.messages import STREAMS, Role
from services.scene.spec import SceneSettings

SERVICE = "foxglove_bridge"
HEARTBEATS = "heartbeat/<service>"  # STREAMS names every service's heartbeat so; on the bus it is heartbeat/*
ROLE = Role(subscribes=tuple("heartbeat/*" if s == HEARTBEATS else s for s in STREAMS))


class FoxgloveBridgeConfig(msgspec.Struct, forbid_unknown_fields=True):
    host: str
    port: Annotated[int, Meta(ge=0, le=65535)]  # 0: a free port, said in the log
    scene: SceneSettings
    scene_hz: Annotated[float, Meta(gt=0, le=100)] = 20.0  # scene updates per wall-clock second, at most
    stream_hz: Annotated[float, Meta(gt=0, le=1000)] = 50.0  # messages per stream per wall-clock second, at most
