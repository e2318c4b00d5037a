"""The ADP learner process: ``python -m services.learner``.

Collects the exostate v over the learning window [k0, k1]; once it has v_k1 it asks the estimator for the
smoothed trajectory over the window (states and held inputs) — again shortly if the estimator has not yet
filtered step k1 — runs data-driven value iteration on it and publishes gains, version 1, 2, … per window.
When the data cannot give a controller (the rank condition, no convergence) it publishes learner/status
"refused" and an event saying why and what would fix it. A learner/request (an operator's re-learn, sent by
the controller) opens a new window; the exostates of the last ``history`` steps are kept for it.

Each release is written atomically to ``gains_path``: a restarted learner reads it back and does not learn the
answered window again (the controller, restarted, reads the same file).

With ``monitor_steps`` it watches its own prediction after each release: every ``monitor_steps`` it asks for
the smoothed window just flown and measures how far it misses the learned value function (the Bellman
residual, :func:`services.learner.core.bellman_residual`). Twice beyond ``relearn_residual`` in a row means the
spacecraft is no longer the one the gains were learned on: it says so in an event and asks the controller to
re-learn (``controller/command`` relearn), which explores around the held gains over a new window and swaps
the next release in without a jump in thrust.
"""

from __future__ import annotations

import queue
import sys
import time
from typing import NoReturn

from bus_schema.messages import (
    CommandResult,
    EventRecord,
    Exostate,
    OperatorCommand,
    Outputs,
    RelearnRequest,
    Severity,
    SmoothedTrajectory,
    SmoothRequest,
)
from bus_schema.runtime import Node, QueryRefusedError, bus_config, load_config, log, service_main
from services.common.params import ParamsFollower
from services.common.persist import reload_gains, save_gains
from services.learner.core import LearningError
from services.learner.spec import ROLE, SERVICE, LearnerConfig, save_window
from services.learner.windows import WindowLearner

# How long the main loop waits for a request before it looks at the exostates again. In lockstep the controller
# waits at a window's end for the learner's answer, so its last exostate must be seen at once. In real time nothing
# waits on it, and each wake cost the learner's process CPU: at 100 Hz real time, polling every 2 ms took 1.2 s of
# CPU per 30 s, every 50 ms 0.43-0.51 s (the exostates' own delivery most of the rest)
DRAIN_S = 0.002
REALTIME_DRAIN_S = 0.05


def fetch_window(node: Node, cfg: LearnerConfig, window: tuple[int, int]) -> SmoothedTrajectory:
    """Ask estimator/smoothed for the window; the estimator may still be filtering its last step, so ask again."""
    deadline = time.monotonic() + cfg.query_timeout_s
    refusal = "no answer"
    while time.monotonic() < deadline and not node.stop.is_set():
        try:
            return node.query("estimator/smoothed", SmoothRequest(k0=window[0], k1=window[1]),
                              timeout_s=max(0.1, deadline - time.monotonic()))
        except QueryRefusedError as exc:
            refusal = str(exc)
        node.stop.wait(0.002)
    raise LearningError(f"the estimator did not serve steps {window[0]}..{window[1]} within "
                        f"{cfg.query_timeout_s:g} s ({refusal})")


class LearnerNode:
    """The window learner on the bus: its fetches are queries, its outputs publishes, its releases persisted."""

    def __init__(self, node: Node, cfg: LearnerConfig) -> None:
        self.node, self.cfg = node, cfg
        self.core = WindowLearner(cfg, fetch=lambda k0, k1: fetch_window(node, cfg, (k0, k1)),
                                  ask_relearn=self.ask_relearn, clock=time.monotonic,
                                  on_progress=lambda status: node.publish("learner/status", status))

    def reload(self) -> tuple[str | None, Outputs]:
        """A restart: the persisted release answers the window it was learned on; nothing is learned again.
        Returns what to tell the operator (None on a first start) and what to publish once on the bus."""
        g, ignored = reload_gains(self.cfg.gains_path)
        if g is None:
            return ignored, Outputs()
        return (f"restarted: gains v{g.version} (window {g.window_k0}..{g.window_k1}) reloaded from "
                f"{self.cfg.gains_path}; not learning again"), self.core.restore(g)

    def ask_relearn(self) -> CommandResult:
        try:
            return self.node.query("controller/command", OperatorCommand(command="relearn", source=SERVICE),
                                   timeout_s=5.0)
        except QueryRefusedError as exc:  # NoAnswerError too
            raise LearningError(str(exc)) from None

    def emit(self, out: Outputs) -> None:
        """Persist a release (and the window it was learned on) before it is published: what is flown is on
        disk. Then log refusals and publish."""
        for stream, msg in out.messages:
            if stream == "gains" and self.cfg.gains_path:
                try:
                    save_gains(self.cfg.gains_path, msg)
                except OSError as exc:
                    out.events.append(EventRecord.warning(f"gains v{msg.version} not persisted: {exc.strerror}"))
            if stream == "gains" and self.cfg.window_path and self.core.learned_from is not None:
                try:
                    save_window(self.cfg.window_path, self.core.learned_from)
                except OSError as exc:
                    out.events.append(EventRecord.warning(f"window of v{msg.version} not kept: {exc.strerror}"))
        for e in out.events:
            if e.severity is Severity.ERROR:
                log(SERVICE, "error", e.text)
        self.node.emit(out)

    def on_exostate(self, msg: Exostate) -> None:
        self.node.last_k, self.node.sim_t = max(self.node.last_k, msg.k), max(self.node.sim_t, msg.t)
        self.emit(self.core.on_exostate(msg))

    def on_request(self, req: RelearnRequest) -> None:
        self.emit(self.core.on_request(req))


def run(args) -> int:
    cfg: LearnerConfig = load_config(args.config, LearnerConfig)
    inbox: queue.Queue = queue.Queue()
    with Node(SERVICE, args.vehicle, bus_config(args), role=ROLE) as node:
        learner = LearnerNode(node, cfg)
        reloaded, restored = learner.reload()
        # The only per-step input, drained here in batches: with a callback per exostate the learner took 1.85 s
        # of CPU over 10,000 lockstep steps, drained 1.4 s.
        node.subscribe_drained("exostate", Exostate, learner.on_exostate)
        node.subscribe_queue("learner/request", RelearnRequest, inbox)
        ParamsFollower(node, lambda values: inbox.put(("params", values)))  # applied between windows
        node.ready()
        if reloaded:
            node.announce(reloaded)  # once the plant is met: what it publishes now is heard
            node.emit(restored)
        handlers = {"learner/request": learner.on_request, "params": learner.core.apply_params}
        period = DRAIN_S if cfg.lockstep else REALTIME_DRAIN_S
        while not node.stop.is_set():
            drained = node.drain()
            try:  # a window's last exostate is seen within the period; in lockstep the controller waits for it
                stream, msg = inbox.get(timeout=0.0 if drained else period)
            except queue.Empty:
                continue
            handlers[stream](msg)
    return 0


def main(argv: list[str] | None = None) -> NoReturn:
    service_main(SERVICE, run, argv, __doc__.splitlines()[0])


if __name__ == "__main__":
    sys.exit(main())
