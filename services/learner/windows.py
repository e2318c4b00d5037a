"""The learner's per-step logic, pure: which window is open, when it closes, learning it, watching the release.

The node (``services/learner/node.py``) and the in-process runner (``deploy/analysis/closed_loop.py``) feed it the same
exostates and requests; what needs the bus is passed in as two functions: ``fetch(k0, k1)`` returns the
estimator's smoothed window (or raises LearningError) and ``ask_relearn()`` asks the controller to re-learn
(returns its CommandResult, or raises LearningError). Wall time enters only through ``clock``, which paces the
progress reports while it learns.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import msgspec
import numpy as np

from bus_schema.messages import (
    TRACE_MAX,
    CommandResult,
    EventCode,
    EventRecord,
    Exostate,
    GainSet,
    InvalidMessageError,
    LearnerStatus,
    Outputs,
    RelearnRequest,
    Severity,
    SmoothedTrajectory,
    ViTrace,
)
from services.learner.core import LearningError, Trajectory, ValueTrace, bellman_residual, model_mismatch
from services.learner.spec import LearnerConfig, WindowTooShortError, gains_message, learn_window, trajectory

PROGRESS_PERIOD_S = 0.2  # wall seconds between progress reports while learning: the bus is not flooded
# A value check whose observed change of the value is under this share of the largest this release has seen is too
# quiet to say anything (scale-free: relative to the same release's own checks).
QUIET_SHARE = 0.01


class WindowLearner:
    """The open window, the exostates that may still belong to one, the releases so far, the watch on the last."""

    def __init__(self, cfg: LearnerConfig, fetch: Callable[[int, int], SmoothedTrajectory],
                 ask_relearn: Callable[[], CommandResult], clock: Callable[[], float] = lambda: 0.0,
                 on_progress: Callable[[LearnerStatus], None] = lambda _status: None) -> None:
        self.cfg, self.fetch, self.ask_relearn, self.clock = cfg, fetch, ask_relearn, clock
        self.on_progress = on_progress  # progress reports while it learns go out at once, not with the outputs
        self.window = (cfg.k0, cfg.k1)
        self.done = False  # the open window has been answered
        self.version = 0  # gains releases so far
        self.v: dict[int, list[float]] = {}
        self.latest_k = -1
        self.sim_t = 0.0
        self.last_report = -1.0
        self.watch: tuple[np.ndarray, np.ndarray] | None = None  # (P, its prediction) of the release in flight
        self.learned_from: Trajectory | None = None  # the window of the last release (the ground judges it)
        self.next_check = 0  # the step at which the next fresh window closes
        self.beyond = 0  # checks in a row beyond relearn_residual
        self.observed_peak = 0.0  # the largest observed value change among the checks of the release in flight

    def restore(self, g: GainSet) -> Outputs:
        """A restart: the persisted release answers the window it was learned on; nothing is learned again, and
        it is not watched (its prediction is not persisted). The status says so (check_k 0), so that a lockstep
        controller waiting at a check the learner had announced before it died flies on."""
        self.version = g.version
        self.window, self.done = (g.window_k0, g.window_k1), True
        out = Outputs()
        out.messages.append(("learner/status", self._status(g.k, g.t, "published", message="restarted")))
        return out

    def apply_params(self, values: dict[str, float]) -> None:
        if "LRN_THRESHOLD" in values:  # read when a window is learned
            self.cfg.settings = msgspec.structs.replace(self.cfg.settings, threshold=values["LRN_THRESHOLD"])

    def on_request(self, req: RelearnRequest) -> Outputs:
        """A re-learn (the operator's, or its own through the controller): a new window replaces the open one."""
        out = Outputs()
        self.window, self.done, self.last_report = (req.window_k0, req.window_k1), False, -1.0
        self.watch = None  # the new window's release is watched instead (its next status says: no check due)
        out.events.append(EventRecord.info(f"re-learning over steps {req.window_k0}..{req.window_k1}"))
        if self.latest_k >= req.window_k1:
            self._learn(self.latest_k, self.sim_t, out)
        return out

    def on_exostate(self, msg: Exostate) -> Outputs:
        out = Outputs()
        if msg.k <= self.latest_k:  # the lockstep plant sent a step again, or a delayed message came late
            out.notes.append(("duplicates" if msg.k == self.latest_k else "late", "exostate"))
            return out
        self.latest_k, self.sim_t = msg.k, msg.t
        self.v[msg.k] = msg.v
        if len(self.v) > 2 * self.cfg.history:  # amortised pruning: keep what a window may still ask for
            self.v = {k: x for k, x in self.v.items() if k > msg.k - self.cfg.history}
        k0, k1 = self.window
        if self.done:
            if self.watch is not None and msg.k >= self.next_check:
                self._check(msg.k, msg.t, out)
            return out
        if msg.t - self.last_report >= 1.0:
            self.last_report = msg.t
            out.messages.append(("learner/status", self._status(
                msg.k, msg.t, "waiting" if msg.k < k0 else "collecting",
                progress=min(1.0, max(0.0, (msg.k - k0) / (k1 - k0))))))
        if msg.k >= k1:  # ≥: if the window's last exostate was lost, the first after it closes the window
            self._learn(msg.k, msg.t, out)
        return out

    def _status(self, k: int, t: float, state: str, *, progress: float = 1.0, evaluations: int = 0,
                residual: float = 0.0, message: str = "") -> LearnerStatus:
        return LearnerStatus(k=k, t=t, state=state, progress=progress, evaluations=evaluations, message=message[:2000],
                             window_k0=self.window[0], window_k1=self.window[1],
                             residual=min(residual, 1e15) if math.isfinite(residual) else 1e15,  # diverged: said
                             check_k=self.next_check if self.watch is not None else 0)

    def _missing(self, k0: int, k1: int) -> list[int]:
        """The steps of k0..k1 whose exostate it does not hold."""
        return [j for j in range(k0, k1 + 1) if j not in self.v]

    def _v(self, k0: int, k1: int) -> np.ndarray:
        return np.array([self.v[j] for j in range(k0, k1 + 1)])

    def _learn(self, k: int, t: float, out: Outputs) -> None:
        """Algorithm 2 on the open window: a gains release, or a refusal saying why."""
        self.done = True
        k0, k1 = self.window
        out.messages.append(("learner/status", self._status(k, t, "learning", message=f"window {k0}..{k1}")))
        out.events.append(EventRecord.info(f"learning started on steps {k0}..{k1} "
                                                     f"({(k1 - k0) * self.cfg.dt:g} s of data)"))
        reported = [0.0]
        trace = ValueTrace(TRACE_MAX)

        def progress(evaluations: int, P: np.ndarray, residual: float) -> None:
            trace(evaluations, P, residual)
            if self.clock() - reported[0] >= PROGRESS_PERIOD_S:  # the ground sees iterations while it learns
                reported[0] = self.clock()
                self.on_progress(self._status(k, t, "learning", evaluations=evaluations, residual=residual,
                                                message=f"window {k0}..{k1}"))

        try:
            missing = self._missing(k0, k1)
            if missing:
                raise LearningError(f"{len(missing)} exostate samples of the window are missing "
                                    f"(first: step {missing[0]})")
            smoothed = self.fetch(k0, k1)
            window = trajectory(self.cfg, smoothed, self._v(k0, k1))
            lc = learn_window(self.cfg, window, callback=progress,
                              can_grow=2 * (k1 - k0) <= self.cfg.max_window_steps)
        except WindowTooShortError as exc:
            self._grow(k, t, str(exc), out)
            return
        except (LearningError, InvalidMessageError) as exc:
            text = f"learning refused: {exc}"
            out.messages.append(("learner/status", self._status(k, t, "refused", message=text)))
            out.events.append(EventRecord.error(text, EventCode.LEARNER_REFUSED))
            return
        self.version += 1
        self.learned_from = window
        out.messages.append(("gains", gains_message(lc, self.cfg, self.window, self.version, k, t)))
        # The iterates, for the |P_k − P*| figure; a diverging iterate is clipped to what the bus carries.
        out.messages.append(("learner/trace", ViTrace(
            k=k, t=t, version=self.version, evaluations=trace.evaluations,
            P=np.clip(np.nan_to_num(np.array(trace.P).reshape(-1), nan=1e15), -1e15, 1e15).tolist())))
        if self.cfg.monitor_steps > 0 and lc.prediction is not None:
            self.watch, self.beyond, self.observed_peak = (lc.P, lc.prediction), 0, 0.0
            self.next_check = k + self.cfg.monitor_steps
        out.messages.append(("learner/status", self._status(k, t, "published", evaluations=lc.vi.evaluations,
                                                            residual=lc.vi.residual, message=lc.vi.stop_reason)))
        out.events.append(EventRecord(Severity.INFO if lc.vi.converged else Severity.WARNING,
                                      f"gains v{self.version} published: {lc.vi.stop_reason}"
                                      + (f"; least squares whitened for residuals correlated {lc.phi:.3g} from one "
                                         "interval to the next" if lc.phi else "")
                                      + (f"; L uncertain by {100 * lc.L_uncertainty:.2g} % (1σ) from the estimator's "
                                         "uncertainty of the window's disturbance" if lc.L_uncertainty is not None
                                         else "")))
        if smoothed.refitted:  # the data moved the estimator's model: what the gains rest on
            out.events.append(EventRecord.warning(
                f"gains v{self.version} learned from a window the estimator smoothed at the mean motion it fitted to "
                f"its data, {smoothed.mean_motion:.6g} (its nominal model's failed the χ² test of the innovations)",
                EventCode.MODEL_MISMATCH, self.version))
        mismatch = model_mismatch(smoothed.nis, smoothed.fused)
        if mismatch:  # released all the same (the controller may still need them), but never silently
            out.events.append(EventRecord(Severity.WARNING, f"gains v{self.version}: {mismatch}",
                                          EventCode.MODEL_MISMATCH, self.version))

    def _grow(self, k: int, t: float, why: str, out: Outputs) -> None:
        """Gains too uncertain to release from a window that may grow: it grows by its own length from the same
        start, and is learned again on the whole when that closes. The status says so ("extended", the new window),
        so that a lockstep controller moves its barrier there and explores on."""
        k0, k1 = self.window
        self.window, self.done = (k0, k0 + 2 * (k1 - k0)), False
        out.messages.append(("learner/status", self._status(k, t, "extended", progress=0.5,
                                                            message=f"window {k0}..{self.window[1]}")))
        out.events.append(EventRecord.warning(
            f"{why}; the window grows to steps {k0}..{self.window[1]} ({2 * (k1 - k0) * self.cfg.dt:g} s of data), "
            "exploring on"))

    def _check(self, k: int, t: float, out: Outputs) -> None:
        """One check of the release in flight, then a "checked" status naming the next (what a lockstep controller
        waits for at this step)."""
        said = self._check_value(k, t, out)
        out.messages.append(("learner/status", self._status(k, t, "checked", message=said)))

    def _check_value(self, k: int, t: float, out: Outputs) -> str:
        """The Bellman residual of the release in flight on the last monitor_steps steps; past the threshold twice
        in a row, ask to re-learn. Returns what it found, in a few words."""
        assert self.watch is not None
        hold, n = self.cfg.hold, self.cfg.monitor_steps
        k1 = k - k % hold
        k0 = k1 - n
        self.next_check = k + n
        if self._missing(k0, k1):  # a lost exostate: this window cannot be checked, the next one will be
            out.notes.append(("value checks", "skipped"))
            return "skipped: an exostate of the window is missing"
        try:
            window = self.fetch(k0, k1)
        except (LearningError, InvalidMessageError) as exc:
            out.events.append(EventRecord.warning(f"value function not checked at t = {t:.2f} s: {exc}"))
            return "not checked: the estimator did not serve the window"
        P, prediction = self.watch
        check = bellman_residual(trajectory(self.cfg, window, self._v(k0, k1)), P, prediction,
                                 np.array(self.cfg.R), self.cfg.settings.interval_steps)
        residual = check.residual
        self.observed_peak = max(self.observed_peak, check.observed)
        if check.observed < QUIET_SHARE * self.observed_peak:
            # Held at the port, the value hardly changes and the ratio measures the sensor's noise: measured on
            # thrust-loss, 0.3–16 % at rest after docking against 7e-6–2e-4 while it flew, and a re-learn there would
            # explore next to the chief. Not a check, and no evidence either way.
            out.notes.append(("value checks", "quiet"))
            return (f"not checked: the value changed by {check.observed:.3g} on steps {k0}..{k1}, under "
                    f"{100 * QUIET_SHARE:g} % of the {self.observed_peak:.3g} this release has seen")
        out.notes.append(("value checks", "beyond" if residual > self.cfg.settings.relearn_residual else "within"))
        self.beyond = self.beyond + 1 if residual > self.cfg.settings.relearn_residual else 0
        said = f"relative Bellman residual {residual:.3g} on steps {k0}..{k1}"
        if self.beyond < 2:
            return said
        limit = self.cfg.settings.relearn_residual
        out.events.append(EventRecord.warning(
            f"plant change detected at t = {t:.2f} s: fresh data miss the value function of gains v{self.version} by "
            f"{100 * residual:.1f} % (limit {100 * limit:g} %) twice in a row; asking to re-learn",
            EventCode.PLANT_CHANGE, self.version))
        try:
            answer = self.ask_relearn()
        except (LearningError, InvalidMessageError) as exc:
            out.events.append(EventRecord.warning(f"re-learn not asked: {exc}"))
            return f"{said}; re-learn not asked"
        if answer.result == "accepted":
            self.watch = None  # the next release is watched instead
        else:
            out.events.append(EventRecord.warning(f"re-learn {answer.result}: {answer.reason}"))
        return f"{said}; re-learn {answer.result}"
