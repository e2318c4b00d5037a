"""The bridge's configuration, apart from the node so that the launcher need not import pymavlink."""

from __future__ import annotations

import msgspec


class BridgeConfig(msgspec.Struct, forbid_unknown_fields=True):
    url: str  # the MAVLink link: udpout:HOST:PORT (the ground tool listens), udpin:..., tcp:..., a serial port
    system_id: int
    length_m: float  # metres per scenario length unit
    C: list[list[float]]  # the tracking error is ê = C x̂ + F v
    F: list[list[float]]
    services: list[str]  # the services of this deployment, for SYS_STATUS
    position_rate_hz: float
    tlog_path: str
    signing_passphrase_file: str = ""  # MAVProxy-compatible: the key is sha256(passphrase)
    reference_K: list[list[float]] | None = None  # the model-based optimum when it is known (simulation)
    reference_L: list[list[float]] | None = None
