"""The controller's mode machine: pure, with time passed in.

    STANDBY ──first healthy estimate──► EXPLORE: u = −K0 x̂ + η(t)   (−K x̂ + L v + η(t) when re-learning)
            (a controller restarted holding validated gains goes straight to TRACK)
    EXPLORE ──validated gains──────────► TRACK:   u = −K x̂ + L v
    any     ──stale or uncertain estimate, or invalid gains──► SAFE: u = 0 (free drift, passively safe)
    SAFE    ──healthy for recover_s────► TRACK if validated gains are held, else EXPLORE

Operator commands: ``abort`` enters SAFE and holds it until ``resume`` (then healthy for recover_s hands
back as above); ``relearn`` from TRACK explores again on the held gains until the learner's next gains.

Every command is saturated per axis at the thrust limit. What must never happen: TRACK on gains that were
not validated, a command beyond the limit, and leaving an operator's abort without a resume.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from numerics.kron import Array


class Mode(IntEnum):
    STANDBY = 0
    EXPLORE = 1
    TRACK = 2
    SAFE = 3


@dataclass(frozen=True)
class Gains:
    """A learned controller as the learner publishes it."""

    version: int
    K: Array  # (3, 6)
    L: Array  # (3, q)
    converged: bool
    rank: int
    rank_required: int


@dataclass(frozen=True)
class ControllerLimits:
    thrust_limit: float  # per-axis saturation, scenario units of acceleration
    stale_s: float  # an estimate that has fused no measurement for this long is stale (prediction only)
    max_position_sigma: float  # SAFE when the estimate's position σ (largest axis) exceeds this
    recover_s: float  # healthy this long before leaving SAFE
    max_gain: float  # gains with any |entry| above this are refused
    transfer_s: float = 0.0  # new gains replacing held ones: the command's jump fades out over this long


@dataclass(frozen=True)
class CommandOutcome:
    """An operator command's answer: accepted, denied (never in this state) or temporarily_rejected (not now)."""

    result: str
    reason: str
    events: list[str] = field(default_factory=list)


@dataclass
class StepResult:
    u: Array
    mode: Mode
    events: list[str] = field(default_factory=list)


def validate_gains(g: Gains, q: int, max_gain: float) -> str | None:
    """Why the gains must not be flown, or None. Shapes and finiteness first, then the learner's own verdict."""
    if g.K.shape != (3, 6) or g.L.shape != (3, q):
        return f"gains have shapes K {g.K.shape}, L {g.L.shape}; expected (3, 6) and (3, {q})"
    if not (np.all(np.isfinite(g.K)) and np.all(np.isfinite(g.L))):
        return "gains hold a non-finite entry"
    if not g.converged:
        return "the learner did not converge"
    if g.rank < g.rank_required:
        return f"the learner's rank condition failed ({g.rank} < {g.rank_required})"
    biggest = max(np.abs(g.K).max(), np.abs(g.L).max())
    if biggest > max_gain:
        return f"a gain entry of {biggest:.3g} exceeds the limit {max_gain:g}"
    return None


class ModeMachine:
    """Feed it one estimate (or None when none is fresh) per step; it returns the thrust command."""

    def __init__(self, limits: ControllerLimits, K0: Array, exploration: Callable[[float], Array], q: int) -> None:
        self.limits = limits
        self.K0 = np.asarray(K0, dtype=float)
        self.exploration = exploration
        self.q = q
        self.mode = Mode.STANDBY
        self.gains: Gains | None = None  # only ever validated gains
        self.healthy_since: float | None = None
        self.operator_hold = False  # an abort holds SAFE until resume
        self.awaiting_gains = True  # a learning window is open: the first one from the start
        self.last_u: Array | None = None  # the last command given (the bumpless transfer starts from it)
        self.explore_from = 0.0  # when the open re-learn began: its exploration fades in from there
        self.transfer: tuple[float | None, Array | None] | None = None  # (start t, u_old − u_new) of a swap

    def command(self, name: str, t: float) -> CommandOutcome:
        """An operator command at time t: "abort", "resume" or "relearn"."""
        if name == "abort":
            self.operator_hold = True
            events = self._enter(Mode.SAFE, "operator abort", t)
            return CommandOutcome("accepted", "SAFE, held until resume", events)
        if name == "resume":
            if not self.operator_hold:
                if self.mode is Mode.SAFE:
                    return CommandOutcome("temporarily_rejected", "SAFE on a fault, not an abort: it hands back "
                                          f"by itself after {self.limits.recover_s:g} s healthy")
                return CommandOutcome("denied", f"nothing to resume: mode {self.mode.name}, no abort held")
            self.operator_hold = False
            self.healthy_since = None  # recovery counts from the resume
            return CommandOutcome("accepted", f"hands back after {self.limits.recover_s:g} s healthy",
                                  [f"operator resume at t = {t:.2f} s"])
        if name == "relearn":
            if self.mode is Mode.SAFE:
                return CommandOutcome("denied", "in SAFE: resume first")
            if self.mode is Mode.STANDBY:
                return CommandOutcome("temporarily_rejected", "no healthy estimate yet")
            if self.awaiting_gains:
                return CommandOutcome("temporarily_rejected", "a learning window is already open")
            self.awaiting_gains = True
            self.explore_from = t
            events = self._enter(Mode.EXPLORE, "re-learn", t)
            return CommandOutcome("accepted", "exploring on the held gains until new ones are validated", events)
        raise ValueError(f"unknown operator command {name!r}")

    def learner_refused(self, why: str) -> list[str]:
        """The open window gave no gains: keep flying as now, and accept a new re-learn command."""
        self.awaiting_gains = False
        return [f"learner gave no gains: {why}"]

    def offer_gains(self, g: Gains, t: float) -> list[str]:
        """Take newly published gains: kept only if valid; invalid gains in TRACK send the vehicle to SAFE."""
        reason = validate_gains(g, self.q, self.limits.max_gain)
        self.awaiting_gains = False  # the learner answered the open window
        if reason is not None:
            events = [f"gains v{g.version} refused: {reason}"]
            if self.mode is Mode.TRACK:
                events += self._enter(Mode.SAFE, "invalid gains while tracking", t)
            return events
        if self.gains is not None and g.version <= self.gains.version:
            return [f"gains v{g.version} ignored: not newer than v{self.gains.version}"]
        if self.gains is not None and self.limits.transfer_s > 0:
            self.transfer = (None, None)  # the next command starts the fade from the last one given
        self.gains = g
        events = [f"gains v{g.version} accepted"]
        if self.mode is Mode.EXPLORE:
            events += self._enter(Mode.TRACK, f"gains v{g.version} validated", t)
        return events

    def step(self, t: float, x_hat: Array | None, P: Array | None, estimate_t: float | None,
             v: Array | None) -> StepResult:
        """One control step at time t from the latest estimate (x̂, P), the time of the last measurement it fused,
        and exostate v."""
        events: list[str] = []
        problem = self._health_problem(t, x_hat, P, estimate_t, v)
        if problem is not None:
            self.healthy_since = None
            if self.mode in (Mode.EXPLORE, Mode.TRACK):
                events += self._enter(Mode.SAFE, problem, t)
        elif self.healthy_since is None:
            self.healthy_since = t
        if problem is None:
            if self.mode is Mode.STANDBY and self.gains is not None:  # restarted with the persisted gains
                events += self._enter(Mode.TRACK, f"estimate healthy, gains v{self.gains.version} held", t)
            elif self.mode is Mode.STANDBY:
                events += self._enter(Mode.EXPLORE, "estimate healthy", t)
            elif (self.mode is Mode.SAFE and not self.operator_hold
                  and t - self.healthy_since >= self.limits.recover_s):
                target = Mode.TRACK if self.gains is not None else Mode.EXPLORE
                events += self._enter(target, f"healthy for {self.limits.recover_s:g} s", t)
        u = np.zeros(3)
        if self.mode is Mode.EXPLORE and self.gains is not None:  # re-learning: explore around the held gains
            # bumpless too: the exploration fades in over transfer_s instead of starting at its full value
            ramp = min(1.0, (t - self.explore_from) / self.limits.transfer_s) if self.limits.transfer_s > 0 else 1.0
            u = -self.gains.K @ x_hat + self.gains.L @ v + ramp * self.exploration(t)
        elif self.mode is Mode.EXPLORE:
            u = -self.K0 @ x_hat + self.exploration(t)
        elif self.mode is Mode.TRACK:
            assert self.gains is not None  # TRACK is entered only with validated gains
            u = -self.gains.K @ x_hat + self.gains.L @ v
            u = self._bumpless(t, u)
        if self.mode is not Mode.TRACK:
            self.transfer = None  # SAFE or exploring again: nothing left to fade
        u = np.clip(u, -self.limits.thrust_limit, self.limits.thrust_limit)
        self.last_u = u
        return StepResult(u=u, mode=self.mode, events=events)

    def _bumpless(self, t: float, u: Array) -> Array:
        """Bumpless transfer: at the first command of new gains, the difference to the last command (the old
        gains', exploration included) is added and then faded out linearly over transfer_s."""
        if self.transfer is None:
            return u
        start, offset = self.transfer
        if start is None:
            start, offset = t, (np.zeros_like(u) if self.last_u is None else self.last_u - u)
            self.transfer = (start, offset)
        fade = 1.0 - (t - start) / self.limits.transfer_s
        if fade <= 0:
            self.transfer = None
            return u
        return u + fade * offset

    def _health_problem(self, t, x_hat, P, estimate_t, v) -> str | None:
        if x_hat is None or estimate_t is None:
            return "no estimate"
        if v is None:
            return "no exostate"
        if t - estimate_t > self.limits.stale_s:
            return f"no measurement for {t - estimate_t:.3g} s (limit {self.limits.stale_s:g} s)"
        sigma = float(np.sqrt(np.max(np.diag(P)[:3])))
        if not np.isfinite(sigma) or sigma > self.limits.max_position_sigma:
            return f"position σ {sigma:.3g} exceeds {self.limits.max_position_sigma:g}"
        return None

    def _enter(self, mode: Mode, why: str, t: float) -> list[str]:
        if mode is self.mode:
            return []
        old, self.mode = self.mode, mode
        if mode is Mode.SAFE:
            self.healthy_since = None  # recovery counts from health after entering SAFE, not before
        return [f"mode {old.name} -> {mode.name} at t = {t:.2f} s: {why}"]
