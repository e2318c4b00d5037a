"""Process faults: what the launcher does to a running service, at a moment of simulated time.

    service_kill   SIGKILL ``service`` (a crash)
    service_hang   SIGSTOP ``service`` (a hang: its liveliness token stays, its heartbeat stops); SIGCONT after
                   ``duration`` wall seconds if the supervisor has not replaced it by then

The supervisor's answer to both is the same as to any crash or hang: restart the service, with backoff.
"""

from __future__ import annotations

import msgspec

PROCESS_FAULTS = ("service_kill", "service_hang")
# What the launcher may kill and restart: every service but the plant, which is the world itself.
RESTARTABLE = ("params", "estimator", "controller", "learner", "mavlink_bridge", "recorder")


class ProcessFault(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    kind: str
    service: str
    at: float  # simulated s
    duration: float | None = None  # wall s (service_hang); None: until the supervisor replaces it
