"""The parameter store's face: its configuration and what it says on the bus."""

from __future__ import annotations

import msgspec

from bus_schema.messages import Role

ROLE = Role(publishes=("params",), serves=("params/get", "params/set"))
SERVICE = "params"


class ParamsConfig(msgspec.Struct, forbid_unknown_fields=True):
    params: list[tuple[str, float, float, float]]  # name, value, minimum, maximum
    persist_path: str = ""  # where the table is kept across restarts; "" keeps it in memory only
