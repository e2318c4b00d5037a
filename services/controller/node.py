"""The guidance/controller process: ``python -m services.controller``.

Consumes estimate, exostate, gains, learner/status and params; publishes cmd/thrust every plant step (a new
command every ``hold`` steps, the held one between), controller/mode on every change, telemetry at a downlink
rate, learner/request when an operator commands re-learn, and events. Serves controller/command (abort,
resume, relearn) for ground tools.

Lockstep barrier: at the learning window's last step the learner's answer (gains or a refusal) must be
known before the command of that step is computed, so that the same seed gives the same run. In real time
there is no barrier: gains take effect when they arrive.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import threading
import time
from typing import NoReturn

import numpy as np

from bus_schema.messages import (
    CommandResult,
    ControllerMode,
    ControllerTelemetry,
    Exostate,
    GainSet,
    LearnerStatus,
    OperatorCommand,
    RelearnRequest,
    StateEstimate,
    ThrustCommand,
)
from bus_schema.runtime import Node, bus_config, load_config, service_main
from services.common.params import ParamsFollower
from services.common.persist import reload_gains
from services.controller.core import Mode
from services.controller.spec import (
    LIMIT_PARAMS,
    ROLE,
    SERVICE,
    TELEMETRY_PERIOD_S,
    ControllerConfig,
    build,
    to_gains,
)


class Controller:
    """The node's state: messages aligned by step, the mode machine, the held command."""

    def __init__(self, node: Node, cfg: ControllerConfig) -> None:
        self.node, self.cfg = node, cfg
        self.lock = threading.Lock()  # inputs arrive on several Zenoh threads
        self.barrier_since: float | None = None
        self.last_estimate_wall = time.monotonic()
        self.machine = build(cfg)
        self.estimates: dict[int, StateEstimate] = {}
        self.exostates: dict[int, Exostate] = {}
        self.command = np.zeros(3)
        self.barrier_k = cfg.barrier_k  # the open learning window's last step
        self.window_s = cfg.relearn_window_s
        self.last_mode: Mode | None = None
        self.telemetry_every = max(1, round(TELEMETRY_PERIOD_S / cfg.dt))
        self.measured_t = 0.0  # time of the last estimate that fused a measurement: its age is the staleness
        self.acted_k = -1  # the last step commanded

    def reload(self) -> str | None:
        """A restart: take the persisted gains (validated like any others). What to tell the operator, or None
        on a first start."""
        g, ignored = reload_gains(self.cfg.gains_path)
        if g is None:
            return ignored
        events = self.machine.offer_gains(to_gains(g), g.t)
        return f"restarted: {'; '.join(events)} (reloaded from {self.cfg.gains_path})"

    def apply_params(self, values: dict[str, float]) -> None:
        """A new parameter table: what differs from the values flown takes effect at the next step.

        "Differs" is beyond a relative 1e-9: the table's starting values equal the configuration's but may not
        round-trip bit for bit (the exploration peak is a sum), and lockstep runs must stay exact.
        """
        with self.lock:
            now = self.settings()
            changed = {n: v for n, v in values.items() if n in now and not math.isclose(v, now[n], rel_tol=1e-9)}
            if not changed:
                return
            limits = {field: changed[name] for name, field in LIMIT_PARAMS.items() if name in changed}
            self.machine.limits = dataclasses.replace(self.machine.limits, **limits)
            if "EXP_AMP" in changed:
                self.machine.exploration = self.machine.exploration.with_peak(changed["EXP_AMP"])
            self.window_s = changed.get("LRN_WIN_S", self.window_s)
            k_next = self.next_command_step()
            self.node.event(0, f"parameters in effect from step {k_next} (t = {k_next * self.cfg.dt:.2f} s): "
                               + ", ".join(f"{n} {v:g}" for n, v in changed.items()))

    def next_command_step(self) -> int:
        """The first step after the last one commanded at which a new command is computed (every ``hold``)."""
        return (self.node.last_k // self.cfg.hold + 1) * self.cfg.hold

    def settings(self) -> dict[str, float]:
        """The parameter values the controller flies with now."""
        limits = self.machine.limits
        return {**{name: getattr(limits, field) for name, field in LIMIT_PARAMS.items()},
                "EXP_AMP": self.machine.exploration.peak, "LRN_WIN_S": self.window_s}

    def on_command(self, req: OperatorCommand) -> CommandResult:
        """controller/command: an operator's abort, resume or relearn, answered with what the machine did."""
        with self.lock:
            t = self.node.sim_t
            outcome = self.machine.command(req.command, t)
            self.report(outcome.events, self.node.last_k, t)
            if req.command == "relearn" and outcome.result == "accepted":
                k0 = self.next_command_step()
                steps = round(self.window_s / self.cfg.dt)
                self.barrier_k = k0 + steps - steps % self.cfg.hold
                self.barrier_since = None
                self.node.publish("learner/request", RelearnRequest(k=self.node.last_k, t=t, window_k0=k0,
                                                                    window_k1=self.barrier_k))
            self.node.event(0 if outcome.result == "accepted" else 1,
                            f"operator {req.command} from {req.source}: {outcome.result} ({outcome.reason})")
        return CommandResult(command=req.command, result=outcome.result, reason=outcome.reason[:2000])

    def on(self, stream: str):
        """The subscription callback for a stream: store the input, then act on every step that is ready."""
        def callback(msg) -> None:
            with self.lock:
                self.handle(stream, msg)
                self.pump()
        return callback

    def pump(self) -> None:
        """Command every step whose estimate and exostate are in, unless the lockstep barrier holds it."""
        if not self.cfg.lockstep:
            self.check_stale()
        while (k := self.ready_step()) is not None:
            if self.cfg.lockstep and k == self.barrier_k and self.machine.awaiting_gains:
                self.barrier_since = self.barrier_since or time.monotonic()
                if time.monotonic() - self.barrier_since < self.cfg.barrier_timeout_s:
                    return  # wait for the learner before commanding this step
                self.report(self.machine.learner_refused(
                    f"no answer within {self.cfg.barrier_timeout_s:g} s; flying on"), k, self.node.sim_t)
            self.act(k)

    def check_stale(self) -> None:
        """Real time: the plant's exostate keeps stepping; with no estimate for stale_s, fly SAFE on it."""
        if not self.exostates or time.monotonic() - self.last_estimate_wall <= self.cfg.stale_s:
            return
        k = max(self.exostates)
        exo = self.exostates[k]
        self.drop_through(k)
        result = self.machine.step(exo.t, None, None, None, np.array(exo.v))  # no estimate: SAFE, zero thrust
        self.command = result.u
        self.report(result.events, k, exo.t)
        self.publish_command(k, exo.t)

    def handle(self, stream: str, msg) -> None:
        if stream in ("estimate", "exostate") and msg.k <= self.acted_k:
            # Already commanded. The plant sends a step again when its command is late (lost on the way, or
            # this controller restarted): the answer is the command it was given, again. Older ones are late.
            if stream == "estimate" and msg.k == self.acted_k:
                self.node.note("duplicates", stream)
                self.publish_command(msg.k, msg.t)
            elif msg.k < self.acted_k:
                self.node.note("late", stream)
            return
        if stream == "estimate":
            self.last_estimate_wall = time.monotonic()
            self.estimates[msg.k] = msg
        elif stream == "exostate":
            self.exostates[msg.k] = msg
        elif stream == "gains":
            self.report(self.machine.offer_gains(to_gains(msg), msg.t), msg.k, msg.t)
        elif stream == "learner/status" and msg.state == "refused" and msg.window_k1 == self.barrier_k:
            self.report(self.machine.learner_refused(msg.message), msg.k, msg.t)

    def ready_step(self) -> int | None:
        """The oldest step with both its estimate and its exostate (lockstep), else None."""
        for k in sorted(self.estimates):
            if k in self.exostates:
                return k
        return None

    def act(self, k: int) -> None:
        est, exo = self.estimates[k], self.exostates[k]
        self.drop_through(k)
        if est.measured:
            self.measured_t = est.t
        if k % self.cfg.hold == 0:
            result = self.machine.step(est.t, np.array(est.x), np.array(est.P).reshape(6, 6), self.measured_t,
                                       np.array(exo.v))
            self.command = result.u
            self.report(result.events, k, est.t)
        self.publish_command(k, est.t)
        if k % self.telemetry_every == 0:
            g = self.machine.gains
            self.node.publish("telemetry", ControllerTelemetry(
                k=k, t=est.t, x=est.x, sigma=np.sqrt(np.diag(np.array(est.P).reshape(6, 6))).tolist(), v=exo.v,
                u=self.command.tolist(), mode=int(self.machine.mode), gains_version=0 if g is None else g.version))

    def drop_through(self, k: int) -> None:
        """Forget the inputs of step k and of every step before it: they have been acted on."""
        self.estimates = {j: m for j, m in self.estimates.items() if j > k}
        self.exostates = {j: m for j, m in self.exostates.items() if j > k}

    def publish_command(self, k: int, t: float) -> None:
        self.acted_k = max(self.acted_k, k)
        self.node.last_k, self.node.sim_t = k, t
        self.node.publish("cmd/thrust", ThrustCommand(k=k, t=t, u=self.command.tolist(), mode=int(self.machine.mode)))

    def report(self, events: list[str], k: int, t: float) -> None:
        for text in events:
            self.node.event(2 if "refused" in text or "-> SAFE" in text or "no gains" in text else 0, text)
        if self.machine.mode is not self.last_mode:
            self.last_mode = self.machine.mode
            reason = events[-1] if events else ""
            self.node.publish("controller/mode", ControllerMode(k=k, t=t, mode=int(self.machine.mode),
                                                                reason=reason[:2000]))


def run(args) -> int:
    cfg: ControllerConfig = load_config(args.config, ControllerConfig)
    with Node(SERVICE, args.vehicle, bus_config(args), role=ROLE) as node:
        ctl = Controller(node, cfg)
        reloaded = ctl.reload()
        for stream, kind in (("estimate", StateEstimate), ("exostate", Exostate), ("gains", GainSet),
                             ("learner/status", LearnerStatus)):
            node.subscribe(stream, kind, ctl.on(stream))
        ParamsFollower(node, ctl.apply_params)
        node.serve("controller/command", ctl.on_command)
        node.ready()
        if reloaded:
            node.announce(reloaded)
        while not node.stop.wait(0.2):
            with ctl.lock:
                ctl.pump()  # lets a barrier that waited too long time out
    return 0


def main(argv: list[str] | None = None) -> NoReturn:
    service_main(SERVICE, run, argv, __doc__.splitlines()[0])


if __name__ == "__main__":
    sys.exit(main())
