"""The guidance/controller process: ``python -m services.controller``.

Consumes estimate, exostate, gains, learner/status, abort/verdict and params; publishes cmd/thrust every plant
step (a new command every ``hold`` steps, the held one between), controller/mode on every change, telemetry at
a downlink rate, learner/request when an operator commands re-learn, and events. Serves controller/command
(abort, resume, relearn) for ground tools. Lockstep also waits, each abort-monitor period, for the monitor's
verdict of the step two periods back.

Lockstep barrier: at the learning window's last step the learner's answer (gains or a refusal) must be
known before the command of that step is computed, so that the same seed gives the same run. In real time
there is no barrier: gains take effect when they arrive. All of that is the core's
(:class:`services.controller.core.Controller`); this node only feeds it and publishes what it says.
"""

from __future__ import annotations

import sys
import threading
import time
from typing import NoReturn

from bus_schema.messages import (
    AbortVerdict,
    CommandResult,
    Exostate,
    GainSet,
    LearnerStatus,
    OperatorCommand,
    Outputs,
    StateEstimate,
)
from bus_schema.runtime import Node, bus_config, load_config, service_main
from services.common.params import ParamsFollower
from services.common.persist import reload_gains
from services.controller.core import Controller
from services.controller.spec import ROLE, SERVICE, ControllerConfig, build

INPUTS = (("estimate", StateEstimate), ("exostate", Exostate), ("gains", GainSet), ("learner/status", LearnerStatus),
          ("abort/verdict", AbortVerdict))


class ControllerNode:
    """The core behind a lock (inputs arrive on several Zenoh threads), its outputs onto the bus."""

    def __init__(self, node: Node, cfg: ControllerConfig) -> None:
        self.node, self.cfg = node, cfg
        self.lock = threading.Lock()
        self.core: Controller = build(cfg)

    def reload(self) -> str | None:
        """A restart: take the persisted gains (validated like any others). What to tell the operator, or None
        on a first start."""
        g, ignored = reload_gains(self.cfg.gains_path)
        if g is None:
            return ignored
        events = self.core.restore(g)
        return f"restarted: {'; '.join(e.text for e in events)} (reloaded from {self.cfg.gains_path})"

    def emit(self, out: Outputs) -> None:
        self.node.emit(out, clock="cmd/thrust")

    def on(self, stream: str):
        def callback(msg) -> None:
            with self.lock:
                self.emit(self.core.on_message(stream, msg, time.monotonic()))
        return callback

    def apply_params(self, values: dict[str, float]) -> None:
        with self.lock:
            self.emit(self.core.apply_params(values))

    def on_command(self, req: OperatorCommand) -> CommandResult:
        with self.lock:
            result, out = self.core.operator(req)
            self.emit(out)
        return result

    def tick(self) -> None:
        with self.lock:
            self.emit(self.core.tick(time.monotonic()))


def run(args) -> int:
    cfg: ControllerConfig = load_config(args.config, ControllerConfig)
    with Node(SERVICE, args.vehicle, bus_config(args), role=ROLE) as node:
        ctl = ControllerNode(node, cfg)
        reloaded = ctl.reload()
        for stream, kind in INPUTS:
            node.subscribe(stream, kind, ctl.on(stream))
        ParamsFollower(node, ctl.apply_params)
        node.serve("controller/command", ctl.on_command)
        node.ready()
        if reloaded:
            node.announce(reloaded)
        while not node.stop.wait(0.2):
            ctl.tick()  # lets a barrier that waited too long time out; real time: notices a stale estimate
    return 0


def main(argv: list[str] | None = None) -> NoReturn:
    service_main(SERVICE, run, argv, __doc__.splitlines()[0])


if __name__ == "__main__":
    sys.exit(main())
