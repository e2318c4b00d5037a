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

# the parameters each kind takes in a scenario's [[faults]] entry, beyond kind, at and duration
PARAMS: dict[str, tuple[str, ...]] = {"service_kill": ("service",), "service_hang": ("service",)}
PROCESS_FAULTS = tuple(PARAMS)
# What the launcher may kill and restart: every service but the plant, which is the world itself.
RESTARTABLE = ("params", "estimator", "controller", "learner", "mavlink_bridge", "recorder")


class ProcessFault(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    kind: str
    service: Literal[RESTARTABLE]
    at: Annotated[float, Meta(ge=0)]  # simulated s
    # wall s (service_hang); None: until the supervisor replaces it
    duration: Annotated[float, Meta(gt=0)] | None = None
