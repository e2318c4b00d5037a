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

import math
import queue
import sys
import time
from typing import NoReturn

import numpy as np

from bus_schema.messages import (
    TRACE_MAX,
    CommandResult,
    EventCode,
    Exostate,
    InvalidMessageError,
    LearnerStatus,
    OperatorCommand,
    RelearnRequest,
    Severity,
    SmoothedTrajectory,
    SmoothRequest,
    ViTrace,
)
from bus_schema.runtime import NoAnswerError, Node, QueryRefusedError, bus_config, load_config, log, service_main
from services.common.params import ParamsFollower
from services.common.persist import reload_gains, save_gains
from services.learner.core import LearningError, Trajectory, ValueTrace, bellman_residual
from services.learner.spec import ROLE, SERVICE, LearnerConfig, gains_message, learn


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


class Learner:
    """The node's state: the open window, the exostates that may still belong to one, the releases so far."""

    def __init__(self, node: Node, cfg: LearnerConfig) -> None:
        self.node, self.cfg = node, cfg
        self.window = (cfg.k0, cfg.k1)
        self.done = False  # the open window has been answered
        self.version = 0  # gains releases so far
        self.v: dict[int, list[float]] = {}
        self.latest_k = -1
        self.last_report = -1.0
        self.watch: tuple[np.ndarray, np.ndarray] | None = None  # (P, its prediction) of the release in flight
        self.next_check = 0  # the step at which the next fresh window closes
        self.beyond = 0  # checks in a row beyond relearn_residual

    def reload(self) -> str | None:
        """A restart: the persisted release answers the window it was learned on; nothing is learned again.
        Returns what to tell the operator (None on a first start)."""
        g, ignored = reload_gains(self.cfg.gains_path)
        if g is None:
            return ignored
        self.version = g.version
        self.window, self.done = (g.window_k0, g.window_k1), True
        return (f"restarted: gains v{g.version} (window {g.window_k0}..{g.window_k1}) reloaded from "
                f"{self.cfg.gains_path}; not learning again")

    def apply_params(self, values: dict[str, float]) -> None:
        self.cfg.threshold = values.get("LRN_THRESHOLD", self.cfg.threshold)  # read when a window is learned

    def on_request(self, req: RelearnRequest) -> None:
        """An operator's re-learn: a new window replaces the open one."""
        self.window, self.done, self.last_report = (req.window_k0, req.window_k1), False, -1.0
        self.node.event(Severity.INFO, f"re-learning over steps {req.window_k0}..{req.window_k1}")
        if self.latest_k >= req.window_k1:
            self.learn(self.latest_k, self.node.sim_t)

    def on_exostate(self, msg: Exostate) -> None:
        if msg.k <= self.latest_k:  # the lockstep plant sent a step again, or a delayed message came late
            self.node.note("duplicates" if msg.k == self.latest_k else "late", "exostate")
            return
        self.node.last_k, self.node.sim_t, self.latest_k = msg.k, msg.t, msg.k
        self.v[msg.k] = msg.v
        if len(self.v) > 2 * self.cfg.history:  # amortised pruning: keep what a window may still ask for
            self.v = {k: x for k, x in self.v.items() if k > msg.k - self.cfg.history}
        k0, k1 = self.window
        if self.done:
            if self.watch is not None and msg.k >= self.next_check:
                self.check(msg.k, msg.t)
            return
        if msg.t - self.last_report >= 1.0:
            self.last_report = msg.t
            self.status(msg.k, msg.t, "waiting" if msg.k < k0 else "collecting",
                        progress=min(1.0, max(0.0, (msg.k - k0) / (k1 - k0))))
        if msg.k >= k1:  # ≥: if the window's last exostate was lost, the first after it closes the window
            self.learn(msg.k, msg.t)

    def status(self, k: int, t: float, state: str, *, progress: float = 1.0, evaluations: int = 0,
               residual: float = 0.0, message: str = "") -> None:
        self.node.publish("learner/status", LearnerStatus(
            k=k, t=t, state=state, progress=progress, evaluations=evaluations, message=message[:2000],
            window_k0=self.window[0], window_k1=self.window[1],
            residual=min(residual, 1e15) if math.isfinite(residual) else 1e15))  # a diverged VI is still reported

    def learn(self, k: int, t: float) -> None:
        """Algorithm 2 on the open window: publish gains, or a refusal saying why."""
        self.done = True
        k0, k1 = self.window
        self.status(k, t, "learning", message=f"window {k0}..{k1}")
        self.node.event(Severity.INFO, f"learning started on steps {k0}..{k1} ({(k1 - k0) * self.cfg.dt:g} s of data)")
        reported = [0.0]
        trace = ValueTrace(TRACE_MAX)

        def progress(evaluations: int, P: np.ndarray, residual: float) -> None:
            trace(evaluations, P, residual)
            if time.monotonic() - reported[0] >= 0.2:  # the ground sees iterations; the bus is not flooded
                reported[0] = time.monotonic()
                self.status(k, t, "learning", evaluations=evaluations, residual=residual,
                            message=f"window {k0}..{k1}")

        try:
            missing = [j for j in range(k0, k1 + 1) if j not in self.v]
            if missing:
                raise LearningError(f"{len(missing)} exostate samples of the window are missing "
                                    f"(first: step {missing[0]})")
            window = fetch_window(self.node, self.cfg, self.window)
            lc = learn(self.cfg, window, np.array([self.v[j] for j in range(k0, k1 + 1)]), callback=progress)
        except (LearningError, InvalidMessageError) as exc:
            text = f"learning refused: {exc}"
            log(SERVICE, "error", text)
            self.status(k, t, "refused", message=text)
            self.node.event(Severity.ERROR, text)
            return
        self.version += 1
        release = gains_message(lc, self.cfg, self.window, self.version, k, t)
        if self.cfg.gains_path:
            try:
                save_gains(self.cfg.gains_path, release)  # before publishing: what is flown is on disk
            except OSError as exc:
                self.node.event(Severity.WARNING, f"gains v{self.version} not persisted: {exc.strerror}")
        self.node.publish("gains", release)
        # The iterates, for the |P_k − P*| figure; a diverging iterate is clipped to what the bus carries.
        self.node.publish("learner/trace", ViTrace(
            k=k, t=t, version=self.version, evaluations=trace.evaluations,
            P=np.clip(np.nan_to_num(np.array(trace.P).reshape(-1), nan=1e15), -1e15, 1e15).tolist()))
        self.status(k, t, "published", evaluations=lc.vi.evaluations, residual=lc.vi.residual,
                    message=lc.vi.stop_reason)
        self.node.event(Severity.INFO if lc.vi.converged else Severity.WARNING,
                        f"gains v{self.version} published: {lc.vi.stop_reason}")
        if self.cfg.monitor_steps > 0 and lc.prediction is not None:
            self.watch, self.beyond = (lc.P, lc.prediction), 0
            self.next_check = k + self.cfg.monitor_steps

    def check(self, k: int, t: float) -> None:
        """The Bellman residual of the release in flight on the last monitor_steps steps; past the threshold twice
        in a row, ask to re-learn."""
        assert self.watch is not None
        hold, n = self.cfg.hold, self.cfg.monitor_steps
        k1 = k - k % hold
        k0 = k1 - n
        self.next_check = k + n
        missing = [j for j in range(k0, k1 + 1) if j not in self.v]
        if missing:  # a lost exostate: this window cannot be checked, the next one will be
            self.node.note("value checks", "skipped")
            return
        try:
            window = fetch_window(self.node, self.cfg, (k0, k1))
        except (LearningError, InvalidMessageError) as exc:
            self.node.event(Severity.WARNING, f"value function not checked at t = {t:.2f} s: {exc}")
            return
        steps = k1 - k0
        traj = Trajectory(t=(k0 + np.arange(steps + 1)) * self.cfg.dt, x=np.array(window.x).reshape(steps + 1, 6),
                          u=np.array(window.u).reshape(steps, 3), v=np.array([self.v[j] for j in range(k0, k1 + 1)]),
                          hold=hold)
        P, prediction = self.watch
        residual = bellman_residual(traj, P, prediction, np.array(self.cfg.R), self.cfg.interval_steps)
        self.node.note("value checks", "beyond" if residual > self.cfg.relearn_residual else "within")
        log(SERVICE, "info", "value function checked", k=k, t=round(t, 3), residual=residual)
        self.beyond = self.beyond + 1 if residual > self.cfg.relearn_residual else 0
        if self.beyond < 2:
            return
        self.node.event(Severity.WARNING,
                        f"plant change detected at t = {t:.2f} s: fresh data miss the value function of gains "
                        f"v{self.version} by {100 * residual:.1f} % (limit {100 * self.cfg.relearn_residual:g} %) "
                        "twice in a row; asking to re-learn", EventCode.PLANT_CHANGE, self.version)
        try:
            answer: CommandResult = self.node.query("controller/command",
                                                    OperatorCommand(command="relearn", source=SERVICE), timeout_s=5.0)
        except (QueryRefusedError, NoAnswerError, InvalidMessageError) as exc:
            self.node.event(Severity.WARNING, f"re-learn not asked: {exc}")
            return
        if answer.result == "accepted":
            self.watch = None  # the next release is watched instead
        else:
            self.node.event(Severity.WARNING, f"re-learn {answer.result}: {answer.reason}")


def run(args) -> int:
    cfg: LearnerConfig = load_config(args.config, LearnerConfig)
    inbox: queue.Queue = queue.Queue()
    with Node(SERVICE, args.vehicle, bus_config(args), role=ROLE) as node:
        learner = Learner(node, cfg)
        reloaded = learner.reload()
        node.subscribe_queue("exostate", Exostate, inbox)  # the only per-step input: every delivery costs CPU
        node.subscribe_queue("learner/request", RelearnRequest, inbox)
        ParamsFollower(node, lambda values: inbox.put(("params", values)))  # applied between windows
        node.ready()
        if reloaded:
            node.announce(reloaded)
        handlers = {"exostate": learner.on_exostate, "learner/request": learner.on_request,
                    "params": learner.apply_params}
        while not node.stop.is_set():
            try:
                stream, msg = inbox.get(timeout=0.2)
            except queue.Empty:
                continue
            handlers[stream](msg)
    return 0


def main(argv: list[str] | None = None) -> NoReturn:
    service_main(SERVICE, run, argv, __doc__.splitlines()[0])


if __name__ == "__main__":
    sys.exit(main())
