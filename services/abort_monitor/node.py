"""The abort monitor process: ``python -m services.abort_monitor``.

Consumes estimate and cmd/thrust; every period publishes abort/verdict, its judgement of that step (the
controller heeds it two periods later; lockstep waits for it), and an event when it orders the retreat. It runs on
its own process with its own liveliness and access-control role: on a vehicle, its own computer. The judging
is the core's (:class:`services.abort_monitor.core.AbortMonitor`); this node only feeds it.
"""

from __future__ import annotations

import sys
from typing import NoReturn

from bus_schema.messages import StateEstimate, ThrustCommand
from bus_schema.runtime import Node, bus_config, load_config, service_main
from services.abort_monitor.spec import ROLE, SERVICE, AbortMonitorConfig, build

# How often the per-step inputs are taken in. Lockstep waits for each verdict two periods on, so at once; in real
# time a verdict is heeded two periods (0.2 s) after the step it judges, and a look every step (10 ms at 100 Hz)
# is in time for it without waking the process a thousand times a second
DRAIN_S = 0.001
REALTIME_DRAIN_S = 0.01


def run(args) -> int:
    cfg: AbortMonitorConfig = load_config(args.config, AbortMonitorConfig)
    monitor = build(cfg)
    with Node(SERVICE, args.vehicle, bus_config(args), role=ROLE) as node:
        def on(stream: str):
            def handler(msg) -> None:
                out = monitor.on_message(stream, msg)
                for _stream, verdict in out.messages:
                    node.note("verdicts", "abort" if verdict.abort else "clear")
                node.emit(out, clock="abort/verdict")
            return handler

        # Both inputs are per-step streams of which a tenth is judged: drained in batches on this thread, not a
        # Python callback per sample on Zenoh's (each wakes the process and takes the GIL, every step)
        node.subscribe_drained("estimate", StateEstimate, on("estimate"))
        node.subscribe_drained("cmd/thrust", ThrustCommand, on("cmd/thrust"))
        node.ready()
        period = DRAIN_S if cfg.lockstep else REALTIME_DRAIN_S
        while not node.stop.is_set():
            if not node.drain():
                node.stop.wait(period)
    return 0


def main(argv: list[str] | None = None) -> NoReturn:
    service_main(SERVICE, run, argv, __doc__.splitlines()[0])


if __name__ == "__main__":
    sys.exit(main())
