"""Process faults: what the launcher does to a running service, at a moment of simulated time.

    service_kill   SIGKILL ``service`` (a crash)
    service_hang   SIGSTOP ``service`` (a hang: its liveliness token stays, its heartbeat stops); SIGCONT after
                   ``duration`` wall seconds if the supervisor has not replaced it by then

The supervisor's answer to both is the same as to any crash or hang: restart the service, with backoff.
"""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec
from msgspec import Meta

# What the launcher may kill and restart: every service but the plant, which is the world itself.
RESTARTABLE = ("params", "estimator", "controller", "learner", "abort_monitor", "mavlink_bridge", "recorder")


class ProcessFault(msgspec.Struct, forbid_unknown_fields=True, frozen=True, kw_only=True, tag_field="kind"):
    """One declared process fault: one Struct per kind, its ``kind`` the tag."""

    service: Literal[RESTARTABLE]
    at: Annotated[float, Meta(ge=0)]  # simulated s
    # service_hang: wall s until SIGCONT; None: until the supervisor replaces it
    duration: Annotated[float, Meta(gt=0)] | None = None

    @property
    def kind(self) -> str:
        return self.__struct_config__.tag


class ServiceKill(ProcessFault, tag="service_kill"):
    pass


class ServiceHang(ProcessFault, tag="service_hang"):
    pass


KINDS: dict[str, type[ProcessFault]] = {c.__struct_config__.tag: c for c in (ServiceKill, ServiceHang)}
PROCESS_FAULTS = tuple(KINDS)
