"""The controller's mode machine: pure, with time passed in.

    STANDBY ──first healthy estimate──► EXPLORE: u = −K0 x̂ + η(t)   (−K x̂ + L v + η(t) when re-learning)
            (a controller restarted holding validated gains goes straight to TRACK)
    EXPLORE ──validated gains──────────► TRACK:   u = −K x̂ + L v
    any     ──stale or uncertain estimate, or invalid gains──► SAFE: u = 0 (free drift, passively safe)
    SAFE    ──healthy for recover_s────► TRACK if validated gains are held, else EXPLORE

Operator commands: ``abort`` enters SAFE and holds it until ``resume`` (then healthy for recover_s hands
back as above); ``relearn`` from TRACK explores again on the held gains until the learner's next gains.

Every command is saturated per axis at the thrust limit and, with run-time assurance on (the scenario's
[safety]), passes the safety filter (services/safety/core.py) whenever an estimate is at hand, SAFE's zero
thrust included. What must never happen: TRACK on gains that were not validated, a command beyond the limit,
and leaving an operator's abort without a resume.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Annotated

import msgspec
import numpy as np
from msgspec import Meta

from bus_schema.messages import (
    AbortVerdict,
    CommandResult,
    ControllerMode,
    ControllerTelemetry,
    EventCode,
    EventRecord,
    Exostate,
    GainSet,
    Message,
    Mode,
    OperatorCommand,
    Outputs,
    RelearnRequest,
    StateEstimate,
    ThrustCommand,
)
from numerics.kron import Array
from services.safety.core import Retreat, SafetyFilter

__all__ = ["Controller", "ControllerLimits", "Gains", "Mode", "ModeMachine", "Timing",
           "validate_gains"]


@dataclass(frozen=True)
class Gains:
    """A learned controller as the learner publishes it."""

    version: int
    K: Array  # (3, 6)
    L: Array  # (3, q)
    converged: bool
    rank: int
    rank_required: int


class ControllerLimits(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The scenario's [controller] section: what the mode machine enforces (bounds and meaning of each key)."""

    thrust_limit: Annotated[float, Meta(gt=0, description="per-axis saturation of the thrust acceleration")]
    stale_s: Annotated[float, Meta(gt=0, description="SAFE when the estimate has fused no measurement for this "
                                                     "long, s")]
    max_position_sigma: Annotated[float, Meta(gt=0, description="SAFE when the estimate's position σ exceeds this")]
    recover_s: Annotated[float, Meta(ge=0, description="healthy this long before SAFE hands back, s")]
    max_gain: Annotated[float, Meta(gt=0, description="gains with any entry larger than this are refused")]
    max_velocity_sigma: Annotated[float, Meta(ge=0, description="SAFE when the estimate's velocity σ exceeds this "
                                                                "(a filter just re-initialised at a measurement "
                                                                "knows where, not how fast); 0: no limit")] = 0.0
    transfer_s: Annotated[float, Meta(ge=0, description="bumpless transfer: when new gains replace held ones, the "
                                                        "command's jump fades out linearly over this long, s (0: at "
                                                        "once)")] = 0.0


RELEASE_COMMANDS = 50  # commands passed unchanged before an episode of the safety filter is said to end


@dataclass(frozen=True)
class CommandOutcome:
    """An operator command's answer: accepted, denied (never in this state) or temporarily_rejected (not now)."""

    result: str
    reason: str
    events: list[EventRecord] = field(default_factory=list)


@dataclass
class StepResult:
    u: Array
    mode: Mode
    events: list[EventRecord] = field(default_factory=list)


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

    def __init__(self, limits: ControllerLimits, K0: Array, exploration: Callable[[float], Array], q: int,
                 safety: SafetyFilter | None = None, retreat: Retreat | None = None) -> None:
        self.limits = limits
        self.safety = safety  # run-time assurance: every command with an estimate passes it (None: off)
        self.retreat = retreat  # what an abort flies before SAFE is held (None: SAFE at once)
        self.retreat_line: Array | None = None  # the open retreat's direction, fixed at its first step
        self.retreat_until = math.inf  # when it ends at the latest, whatever the estimate says
        self.aborts = 0  # retreats ordered (the monitor's, operators' and faults' near the chief)
        # the last healthy estimate's position: a fault near the chief escapes from it. An unhealthy estimate's is
        # not where the deputy is (a restarted estimator's first, uninitialised, says 0: at the chief's centre)
        self.last_r: Array | None = None
        self.interventions = 0  # commands the filter changed
        self.assuring = False  # an episode of interventions is open (said when it starts and when it ends)
        self.intervened = False  # whether the last command was changed by it
        self.clean = 0  # commands in a row it passed unchanged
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
            events = self.abort("operator abort", t)
            return CommandOutcome("accepted", "SAFE, held until resume" if self.retreat is None
                                  else "retreating, then SAFE held until resume", events)
        if name == "resume":
            if self.mode is Mode.ABORT:
                return CommandOutcome("temporarily_rejected", "the retreat is under way: resume once it ends")
            if not self.operator_hold:
                if self.mode is Mode.SAFE:
                    return CommandOutcome("temporarily_rejected", "SAFE on a fault, not an abort: it hands back "
                                          f"by itself after {self.limits.recover_s:g} s healthy")
                return CommandOutcome("denied", f"nothing to resume: mode {self.mode.name}, no abort held")
            self.operator_hold = False
            self.healthy_since = None  # recovery counts from the resume
            return CommandOutcome("accepted", f"hands back after {self.limits.recover_s:g} s healthy",
                                  [EventRecord.info(f"operator resume at t = {t:.2f} s")])
        if name == "relearn":
            if self.mode in (Mode.SAFE, Mode.ABORT):
                return CommandOutcome("denied", f"in {self.mode.name}: resume first")
            if self.mode is Mode.STANDBY:
                return CommandOutcome("temporarily_rejected", "no healthy estimate yet")
            if self.awaiting_gains:
                return CommandOutcome("temporarily_rejected", "a learning window is already open")
            self.awaiting_gains = True
            self.explore_from = t
            events = self._enter(Mode.EXPLORE, "re-learn", t)
            return CommandOutcome("accepted", "exploring on the held gains until new ones are validated", events)
        raise ValueError(f"unknown operator command {name!r}")

    def abort(self, why: str, t: float) -> list[EventRecord]:
        """The collision-avoidance manoeuvre (an operator's or the abort monitor's): the retreat, then SAFE held
        until an operator resumes. Without a retreat declared, SAFE held at once. A retreat under way goes on."""
        if self.mode is Mode.ABORT:
            return []
        self.operator_hold = True
        if self.retreat is None:
            return self._enter(Mode.SAFE, why, t)
        self.aborts += 1
        self.retreat_line, self.retreat_until = None, math.inf  # the line is taken from the next estimate
        return self._enter(Mode.ABORT, why, t)

    def _escapes(self) -> bool:
        """A fault inside the escape range: near the chief, SAFE and a later hand-back would resume an approach
        on what just failed (a sensor that jumped, a stale estimate); the retreat goes out and holds instead."""
        r = self.retreat
        return (r is not None and r.escape_range > 0 and self.last_r is not None
                and float(np.linalg.norm(self.last_r)) < r.escape_range)

    def _retreat(self, t: float, x_hat: Array | None, healthy: bool) -> tuple[Array, list[EventRecord]]:
        """One step of the open retreat: its thrust, and SAFE (held) once it is done. The line is fixed at the
        first estimate; the burn ends when the estimate moves away at the retreat's speed, or at the latest
        twice the burn needed at the start (a lost estimate does not make it burn for ever)."""
        assert self.retreat is not None
        limit = self.limits.thrust_limit
        if self.retreat_line is None:
            if x_hat is None:
                return np.zeros(3), self._enter(Mode.SAFE, "no estimate to retreat from", t)
            self.retreat_line = self.retreat.direction(x_hat[:3])
            self.retreat_until = t + 2 * self.retreat.burn_s(self.retreat_line, x_hat[3:6], limit)
        d = self.retreat_line
        if t >= self.retreat_until or (healthy and x_hat is not None and d @ x_hat[3:6] >= self.retreat.speed):
            return np.zeros(3), self._enter(Mode.SAFE, f"retreat done, held until resume ({self.retreat.speed:g}/s "
                                                         "away from the chief)", t)
        return self.retreat.thrust(d, limit), []

    def learner_refused(self, why: str) -> list[EventRecord]:
        """The open window gave no gains: keep flying as now, and accept a new re-learn command."""
        self.awaiting_gains = False
        return [EventRecord.error(f"learner gave no gains: {why}", EventCode.LEARNER_REFUSED)]

    def offer_gains(self, g: Gains, t: float) -> list[EventRecord]:
        """Take newly published gains: kept only if valid; invalid gains in TRACK send the vehicle to SAFE."""
        reason = validate_gains(g, self.q, self.limits.max_gain)
        self.awaiting_gains = False  # the learner answered the open window
        if reason is not None:
            events = [EventRecord.error(f"gains v{g.version} refused: {reason}", EventCode.GAINS_REFUSED, g.version)]
            if self.mode is Mode.TRACK:
                events += self._enter(Mode.SAFE, "invalid gains while tracking", t)
            return events
        if self.gains is not None and g.version <= self.gains.version:
            return [EventRecord.info(f"gains v{g.version} ignored: not newer than v{self.gains.version}")]
        if self.gains is not None and self.limits.transfer_s > 0:
            self.transfer = (None, None)  # the next command starts the fade from the last one given
        self.gains = g
        events = [EventRecord.info(f"gains v{g.version} accepted", EventCode.GAINS_ACCEPTED, g.version)]
        if self.mode is Mode.EXPLORE:
            events += self._enter(Mode.TRACK, f"gains v{g.version} validated", t)
        return events

    def step(self, t: float, x_hat: Array | None, P: Array | None, estimate_t: float | None,
             v: Array | None) -> StepResult:
        """One control step at time t from the latest estimate (x̂, P), the time of the last measurement it fused,
        and exostate v."""
        events: list[EventRecord] = []
        problem = self._health_problem(t, x_hat, P, estimate_t, v)
        if x_hat is not None and problem is None:
            self.last_r = np.asarray(x_hat[:3], dtype=float)
        if problem is not None:
            self.healthy_since = None
            if self.mode in (Mode.EXPLORE, Mode.TRACK) and self._escapes():
                events += self.abort(f"{problem}, {np.linalg.norm(self.last_r):.3g} from the chief", t)
            elif self.mode in (Mode.EXPLORE, Mode.TRACK):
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
        if self.mode is Mode.ABORT:
            u, said = self._retreat(t, x_hat, problem is None)
            events += said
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
        self.intervened = False
        if self.safety is not None and x_hat is not None:
            u = self._assure(t, x_hat, P, u, events)
        self.last_u = u
        return StepResult(u=u, mode=self.mode, events=events)

    def _assure(self, t: float, x_hat: Array, P: Array | None, u: Array, events: list[EventRecord]) -> Array:
        """The command through the run-time assurance filter, in every mode (SAFE's zero thrust too: a free drift
        may close on the chief). An episode of interventions is said when it starts and once RELEASE_COMMANDS
        commands in a row have passed unchanged (a filter riding a limit would otherwise say so every step)."""
        assert self.safety is not None
        speed_sigma = math.sqrt(max(0.0, float(P[3, 3] + P[4, 4] + P[5, 5]))) if P is not None else 0.0
        out = self.safety.filter(x_hat, u, self.limits.thrust_limit, speed_sigma)
        self.intervened = out.intervened
        self.interventions += out.intervened
        self.clean = 0 if out.intervened else self.clean + 1
        if out.active and not self.assuring:
            unkept = f"; beyond the thrust limit: {', '.join(out.unkept)}" if out.unkept else ""
            events.append(EventRecord.warning(f"safety filter engaged at t = {t:.2f} s: {', '.join(out.active)} "
                                              f"(command changed by {np.max(np.abs(out.u - u)):.3g}){unkept}",
                                              EventCode.SAFETY))
            self.assuring = True
        elif self.assuring and self.clean >= RELEASE_COMMANDS:
            events.append(EventRecord.info(f"safety filter released at t = {t:.2f} s "
                                           f"({self.interventions} commands changed so far)", EventCode.SAFETY))
            self.assuring = False
        return out.u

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
        variances = P.diagonal()  # ndarray methods, not np.max(np.diag(…)): this runs every command step
        sigma = float(np.sqrt(variances[:3].max()))
        if not np.isfinite(sigma) or sigma > self.limits.max_position_sigma:
            return f"position σ {sigma:.3g} exceeds {self.limits.max_position_sigma:g}"
        speed_sigma = float(np.sqrt(variances[3:6].max()))
        if self.limits.max_velocity_sigma > 0 and not speed_sigma <= self.limits.max_velocity_sigma:
            return f"velocity σ {speed_sigma:.3g} exceeds {self.limits.max_velocity_sigma:g}"
        return None

    def _enter(self, mode: Mode, why: str, t: float) -> list[EventRecord]:
        if mode is self.mode:
            return []
        old, self.mode = self.mode, mode
        if mode is Mode.SAFE:
            self.healthy_since = None  # recovery counts from health after entering SAFE, not before
        # SAFE and ABORT: what an operator must not miss
        say = EventRecord.error if mode in (Mode.SAFE, Mode.ABORT) else EventRecord.info
        return [say(f"mode {old.name} -> {mode.name} at t = {t:.2f} s: {why}", EventCode.MODE)]


@dataclass(frozen=True)
class Timing:
    """When the controller acts: the plant's sample time, a new command every ``hold`` steps, the lockstep
    barrier at the learning window's last step, telemetry every ``telemetry_every`` steps."""

    dt: float
    hold: int
    barrier_k: int
    lockstep: bool
    relearn_window_s: float
    barrier_timeout_s: float
    telemetry_every: int
    abort_every: int = 0  # the abort monitor's period in steps (0: no monitor)
    abort_lag: int = 0  # steps from a step the monitor judged to the step its verdict is heeded at (lockstep waits)


VERDICT_TIMEOUT_S = 2.0  # lockstep: how long a step waits for the abort monitor's verdict before flying on


class Controller:
    """The controller's whole per-step logic, pure: wall time comes in as ``now`` (the node's monotonic clock).

    Estimates and exostates are aligned by step; on a step that has both, the mode machine runs on command steps
    (every ``hold``) and the held command is published between them. Lockstep: the command of the learning
    window's last step waits until the learner has answered (gains or a refusal), and the step at which the learner
    checks its release on fresh data (``check_k`` of its status) until it has checked, each at most
    barrier_timeout_s: a re-learn it asks for then opens from the same step on the bus as in one process. Real
    time: with no estimate for the stale limit (SAFE_STALE_S, as tuned now), it flies SAFE on the exostate. A
    repeated estimate of the step last commanded is answered with that command again (the plant sent the step
    again); older ones are late. The node and the in-process runner feed it the same messages.
    """

    def __init__(self, machine: ModeMachine, timing: Timing, limit_params: dict[str, str]) -> None:
        self.machine, self.timing = machine, timing
        self.limit_params = limit_params  # parameter name -> the ControllerLimits field it tunes (spec.LIMIT_PARAMS)
        self.estimates: dict[int, StateEstimate] = {}
        self.exostates: dict[int, Exostate] = {}
        self.command = np.zeros(3)
        self.barrier_k = timing.barrier_k  # the open learning window's last step
        self.check_k = 0  # the step of the learner's next value check (0: none announced)
        self.barrier_since: float | None = None
        self.window_s = timing.relearn_window_s
        self.last_mode: Mode | None = None
        self.last_estimate_at: float | None = None  # wall time of the last estimate heard (None: none yet)
        self.measured_t = 0.0  # time of the last estimate that fused a measurement: its age is the staleness
        self.acted_k = -1  # the last step commanded
        self.heard_k, self.heard_at = -1, 0.0  # the newest step whose estimate or exostate came in, and when
        self.ahead_k = -1  # a step commanded SAFE before its inputs came (a stalled clock): they are absorbed
        self.last_k, self.sim_t = 0, 0.0  # the step and time of the last command: what events are stamped with
        self.verdicts: dict[int, AbortVerdict] = {}  # the abort monitor's, by the step judged, until heeded
        self.first_k: int | None = None  # the first step this process commanded (a restart waits for no older verdict)
        self.verdict_since: float | None = None  # lockstep: when the wait for a verdict began

    # -- inputs ----------------------------------------------------------------------------------------------
    def on_message(self, stream: str, msg: Message, now: float) -> Outputs:
        """One input (estimate, exostate, gains, learner/status), then every step that is ready is commanded."""
        out = Outputs()
        if self.last_estimate_at is None:
            self.last_estimate_at = now  # staleness counts from the first input heard
        self._take(stream, msg, now, out)
        self._pump(now, out)
        return out

    def tick(self, now: float) -> Outputs:
        """Time passing with no input: a barrier that waited too long gives way, a stale estimate sends SAFE."""
        out = Outputs()
        self._pump(now, out)
        return out

    def restore(self, msg: GainSet) -> list[EventRecord]:
        """A restart: the persisted release, validated like any gains."""
        return self.machine.offer_gains(to_gains(msg), msg.t)

    def apply_params(self, values: dict[str, float]) -> Outputs:
        """A new parameter table (name -> value): what differs from the values flown takes effect at the next
        command step.

        "Differs" is beyond a relative 1e-9: the table's starting values equal the configuration's but may not
        round-trip bit for bit (the exploration peak is a sum), and lockstep runs must stay exact.
        """
        out = Outputs()
        now = self.settings()
        changed = {n: v for n, v in values.items() if n in now and not math.isclose(v, now[n], rel_tol=1e-9)}
        if not changed:
            return out
        limits = {field: changed[name] for name, field in self.limit_params.items() if name in changed}
        self.machine.limits = msgspec.structs.replace(self.machine.limits, **limits)
        if "EXP_AMP" in changed:
            self.machine.exploration = self.machine.exploration.with_peak(changed["EXP_AMP"])
        self.window_s = changed.get("LRN_WIN_S", self.window_s)
        k_next = self.next_command_step()
        out.events.append(EventRecord.info(f"parameters in effect from step {k_next} "
                                           f"(t = {k_next * self.timing.dt:.2f} s): "
                                           + ", ".join(f"{n} {v:g}" for n, v in changed.items())))
        return out

    def settings(self) -> dict[str, float]:
        """The parameter values the controller flies with now."""
        limits = self.machine.limits
        return {**{name: getattr(limits, field) for name, field in self.limit_params.items()},
                "EXP_AMP": self.machine.exploration.peak, "LRN_WIN_S": self.window_s}

    def operator(self, req: OperatorCommand) -> tuple[CommandResult, Outputs]:
        """controller/command: an operator's (or the learner's) abort, resume or relearn, answered with what the
        machine did; an accepted relearn opens a window from the next command step and asks the learner."""
        out = Outputs()
        t = self.sim_t
        outcome = self.machine.command(req.command, t)
        self._report(outcome.events, self.last_k, t, out)
        if req.command == "relearn" and outcome.result == "accepted":
            k0 = self.next_command_step()
            steps = round(self.window_s / self.timing.dt)
            self.barrier_k = k0 + steps - steps % self.timing.hold
            self.barrier_since = None
            out.messages.append(("learner/request", RelearnRequest(k=self.last_k, t=t, window_k0=k0,
                                                                  window_k1=self.barrier_k)))
        say = EventRecord.info if outcome.result == "accepted" else EventRecord.warning
        out.events.append(say(f"operator {req.command} from {req.source}: {outcome.result} ({outcome.reason})"))
        return CommandResult(command=req.command, result=outcome.result, reason=outcome.reason[:2000]), out

    def next_command_step(self) -> int:
        """The first step after the last one commanded at which a new command is computed (every ``hold``)."""
        return (self.last_k // self.timing.hold + 1) * self.timing.hold

    # -- the step ----------------------------------------------------------------------------------------------
    def _take(self, stream: str, msg: Message, now: float, out: Outputs) -> None:
        if stream == "estimate":
            self.last_estimate_at = now  # any estimate, even one already answered: the path is alive
        if stream in ("estimate", "exostate"):
            self.heard_k, self.heard_at = max(self.heard_k, msg.k), now
        if stream in ("estimate", "exostate") and msg.k == self.ahead_k:
            return  # commanded SAFE while the clock stood still; the plant has that command
        if stream in ("estimate", "exostate") and msg.k <= self.acted_k:
            # Already commanded. The plant sends a step again when its command is late (lost on the way, or
            # this controller restarted): the answer is the command it was given, again. Older ones are late.
            if stream == "estimate" and msg.k == self.acted_k:
                out.notes.append(("duplicates", stream))
                self._publish_command(msg.k, msg.t, out)
            elif msg.k < self.acted_k:
                out.notes.append(("late", stream))
            return
        if stream == "estimate":
            self.estimates[msg.k] = msg
        elif stream == "exostate":
            self.exostates[msg.k] = msg
        elif stream == "abort/verdict":
            self.verdicts[msg.k] = msg
        elif stream == "gains":
            self._report(self.machine.offer_gains(to_gains(msg), msg.t), msg.k, msg.t, out)
        elif stream == "learner/status":
            self.check_k = msg.check_k  # every status names the next check (0: none, e.g. a new window is open)
            if msg.state in ("published", "checked"):
                self.barrier_since = None
            elif msg.state == "refused" and msg.window_k1 == self.barrier_k:
                self._report(self.machine.learner_refused(msg.message), msg.k, msg.t, out)
            elif msg.state == "extended" and self.machine.awaiting_gains and msg.window_k1 > self.barrier_k:
                self.barrier_k, self.barrier_since = msg.window_k1, None  # the window grew: explore on to its end

    def _pump(self, now: float, out: Outputs) -> None:
        """Command every step whose estimate and exostate are in, unless the lockstep barrier holds it."""
        if not self.timing.lockstep:
            self._check_stale(now, out)
        while (k := self._ready_step()) is not None:
            if self.timing.lockstep and k == self.barrier_k and self.machine.awaiting_gains:
                self.barrier_since = self.barrier_since if self.barrier_since is not None else now
                if now - self.barrier_since < self.timing.barrier_timeout_s:
                    return  # wait for the learner before commanding this step
                self._report(self.machine.learner_refused(
                    f"no answer within {self.timing.barrier_timeout_s:g} s; flying on"), k, self.sim_t, out)
            if self.timing.lockstep and self.check_k and k == self.check_k:  # 0: no check announced
                self.barrier_since = self.barrier_since if self.barrier_since is not None else now
                if now - self.barrier_since < self.timing.barrier_timeout_s:
                    return  # wait for the learner's value check of this step
                self.check_k, self.barrier_since = 0, None
                self._report([EventRecord.warning(f"the learner's value check of step {k} gave no word within "
                                                  f"{self.timing.barrier_timeout_s:g} s; flying on")],
                             k, self.sim_t, out)
            if self.timing.lockstep and self._awaits_verdict(k):
                self.verdict_since = self.verdict_since if self.verdict_since is not None else now
                if now - self.verdict_since < VERDICT_TIMEOUT_S:
                    return  # wait for the abort monitor's verdict of the step two periods back
                j = k - self.timing.abort_lag
                self._report([EventRecord.warning(f"no verdict from the abort monitor on step {j} within "
                                                  f"{VERDICT_TIMEOUT_S:g} s; flying on")], k, self.sim_t, out)
            self.verdict_since = None
            self._act(k, out)

    def _awaits_verdict(self, k: int) -> bool:
        """Lockstep: step k is heeded with the verdict of step k − lag, which has not come yet."""
        every, lag = self.timing.abort_every, self.timing.abort_lag
        if not every or k % every or self.first_k is None or k - lag < self.first_k:
            return False
        return k - lag not in self.verdicts

    def _heed_verdicts(self, k: int, t: float, out: Outputs) -> None:
        """Every verdict due by step k (of k − lag or before), oldest first; an abort starts the retreat."""
        due = sorted(j for j in self.verdicts if j + self.timing.abort_lag <= k)
        for j in due:
            verdict = self.verdicts.pop(j)
            if verdict.abort:
                why = verdict.reason or (f"a retreat after step {j} would come {verdict.closest:.3g} from the "
                                         "keep-out sphere")
                self._report(self.machine.abort(f"abort monitor: {why}", t), k, t, out)

    def _check_stale(self, now: float, out: Outputs) -> None:
        """Real time: with no estimate for the stale limit, fly SAFE. The exostate still stepping (a dead sensor
        path) gives the step; with nothing at all (a stalled clock) the step the plant sends next is commanded
        now, once, so the plant finds SAFE waiting when its clock runs on."""
        if self.last_estimate_at is None or now - self.last_estimate_at <= self.machine.limits.stale_s:
            return
        if self.exostates:
            k = max(self.exostates)
            t, v = self.exostates[k].t, np.array(self.exostates[k].v)
        elif self.acted_k == self.heard_k >= 0 and now - self.heard_at > self.machine.limits.stale_s:
            k, t, v = self.acted_k + 1, self.sim_t + self.timing.dt, None
            self.ahead_k = k
        else:
            return
        self._drop_through(k)
        result = self.machine.step(t, None, None, None, v)  # no estimate: SAFE, zero thrust
        self.command = result.u
        self._report(result.events, k, t, out)
        self._publish_command(k, t, out)

    def _ready_step(self) -> int | None:
        """The oldest step with both its estimate and its exostate, else None."""
        for k in sorted(self.estimates):
            if k in self.exostates:
                return k
        return None

    def _act(self, k: int, out: Outputs) -> None:
        est, exo = self.estimates[k], self.exostates[k]
        self._drop_through(k)
        if est.measured:
            self.measured_t = est.t
        self.first_k = k if self.first_k is None else self.first_k
        if self.verdicts and k % self.timing.hold == 0:
            self._heed_verdicts(k, est.t, out)
        # a new command; between them the held one is sent again (in real time; in lockstep no estimate comes
        # between command steps, configs.command_steps)
        if k % self.timing.hold == 0:
            P = np.array(est.P).reshape(6, 6)
            result = self.machine.step(est.t, np.array(est.x), P, self.measured_t, np.array(exo.v))
            self.command = result.u
            self._report(result.events, k, est.t, out)
        self._publish_command(k, est.t, out)
        if k % self.timing.telemetry_every == 0:
            g = self.machine.gains
            out.messages.append(("telemetry", ControllerTelemetry(
                k=k, t=est.t, x=est.x, sigma=np.sqrt(est.variances()).tolist(), v=exo.v, u=self.command.tolist(),
                mode=int(self.machine.mode), gains_version=0 if g is None else g.version,
                interventions=self.machine.interventions, aborts=self.machine.aborts)))

    def _drop_through(self, k: int) -> None:
        """Forget the inputs of step k and of every step before it: they have been acted on."""
        self.estimates = {j: m for j, m in self.estimates.items() if j > k}
        self.exostates = {j: m for j, m in self.exostates.items() if j > k}

    def _publish_command(self, k: int, t: float, out: Outputs) -> None:
        self.acted_k = max(self.acted_k, k)
        self.last_k, self.sim_t = k, t
        cmd = ThrustCommand(k=k, t=t, u=self.command.tolist(), mode=int(self.machine.mode),
                            intervened=self.machine.intervened)
        out.messages.append(("cmd/thrust", cmd))
        every = self.timing.abort_every
        if every and k % every == 0:  # the abort monitor's own feed: the one step in ``every`` it judges
            out.messages.append(("abort/command", cmd))

    def _report(self, events: list[EventRecord], k: int, t: float, out: Outputs) -> None:
        out.events.extend(events)
        if self.machine.mode is not self.last_mode:
            self.last_mode = self.machine.mode
            reason = events[-1].text if events else ""
            out.messages.append(("controller/mode", ControllerMode(k=k, t=t, mode=int(self.machine.mode),
                                                                   reason=reason[:2000])))


def to_gains(msg: GainSet) -> Gains:
    """A gains release as the mode machine takes it."""
    return Gains(version=msg.version, K=np.array(msg.K).reshape(3, 6), L=np.array(msg.L).reshape(3, msg.q),
                 converged=msg.converged, rank=msg.rank, rank_required=msg.rank_required)
