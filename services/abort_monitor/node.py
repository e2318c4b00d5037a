"""The abort monitor process: ``python -m services.abort_monitor``.

Consumes abort/estimate and abort/command (the estimate and the command of each period's step); publishes
abort/verdict, its judgement of that step (the controller heeds it two periods later; lockstep waits for it), and
an event when it orders the retreat. It runs on its own process with its own liveliness and access-control
role: on a vehicle, its own computer. The judging is the core's (:class:`services.abort_monitor.core.AbortMonitor`);
this node only feeds it.
"""

from __future__ import annotations

import sys
import threading
from typing import NoReturn

from bus_schema.messages import Range, StateEstimate, ThrustCommand
from bus_schema.runtime import Node, bus_config, load_config, service_main
from services.abort_monitor.spec import ROLE, SERVICE, AbortMonitorConfig, build


def run(args) -> int:
    cfg: AbortMonitorConfig = load_config(args.config, AbortMonitorConfig)
    monitor = build(cfg)
    lock = threading.Lock()  # the estimate and the command may arrive on two Zenoh threads at once
    with Node(SERVICE, args.vehicle, bus_config(args), role=ROLE) as node:
        def on(stream: str):
            def handler(msg) -> None:
                with lock:
                    out = monitor.on_message(stream, msg)
                    for _stream, verdict in out.messages:
                        node.note("verdicts", "abort" if verdict.abort else "clear")
                    node.emit(out, clock="abort/verdict")
            return handler

        # Its inputs come one a period, so a callback each: judged as soon as both are in, and nothing to poll.
        # Measured on docking's 330 s in lockstep: when it took every step's estimate and command (drained here
        # every millisecond) and judged a tenth, the monitor's flight cost 5.4 s of CPU; its own feed drained so,
        # 2.5-2.9 s (the polling); as callbacks, 1.9 s, and the flight's wall time 28 s where it was 30-33 s.
        node.subscribe("abort/estimate", StateEstimate, on("abort/estimate"))
        node.subscribe("abort/command", ThrustCommand, on("abort/command"))
        if cfg.range_sigma > 0:
            node.subscribe("range", Range, on("range"))
        node.ready()
        node.stop.wait()
    return 0


def main(argv: list[str] | None = None) -> NoReturn:
    service_main(SERVICE, run, argv, __doc__.splitlines()[0])


if __name__ == "__main__":
    sys.exit(main())
