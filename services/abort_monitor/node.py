"""The abort monitor process: ``python -m services.abort_monitor``.

Consumes estimate and cmd/thrust; every period publishes abort/verdict, its judgement of that step (the
controller heeds it a period later; lockstep waits for it), and an event when it orders the retreat. It runs on
its own process with its own liveliness and access-control role: on a vehicle, its own computer. The judging
is the core's (:class:`services.abort_monitor.core.AbortMonitor`); this node only feeds it.
"""

from __future__ import annotations

import sys
import threading
from typing import NoReturn

from bus_schema.messages import StateEstimate, ThrustCommand
from bus_schema.runtime import Node, bus_config, load_config, service_main
from services.abort_monitor.spec import ROLE, SERVICE, AbortMonitorConfig, build


def run(args) -> int:
    cfg: AbortMonitorConfig = load_config(args.config, AbortMonitorConfig)
    monitor = build(cfg)
    lock = threading.Lock()  # inputs arrive on several Zenoh threads
    with Node(SERVICE, args.vehicle, bus_config(args), role=ROLE) as node:
        def on(stream: str):
            def callback(msg) -> None:
                with lock:
                    out = monitor.on_message(stream, msg)
                    for _stream, verdict in out.messages:
                        node.note("verdicts", "abort" if verdict.abort else "clear")
                    node.emit(out, clock="abort/verdict")
            return callback

        node.subscribe("estimate", StateEstimate, on("estimate"))
        node.subscribe("cmd/thrust", ThrustCommand, on("cmd/thrust"))
        node.ready()
        node.stop.wait()
    return 0


def main(argv: list[str] | None = None) -> NoReturn:
    service_main(SERVICE, run, argv, __doc__.splitlines()[0])


if __name__ == "__main__":
    sys.exit(main())
