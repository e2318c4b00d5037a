"""Expected responses to faults, asserted in simulated time on a run's per-step record.

A scenario's ``[[expect]]`` entries: one Struct per kind below (its fields what the entry names, its docstring
what it asserts), each judging itself on the run's per-step record (t, x, v, u, mode) and, for the kinds that
only a run on the bus can show (restarted, event, rejections_counted), on the run's facts. A failure says which
expectation and by how much.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

import msgspec
import numpy as np
from msgspec import Meta

from bus_schema.messages import MODES
from deploy.run.process_faults import RESTARTABLE
from numerics.kron import Array
from services.safety.core import CONSTRAINTS, SafetyLimits, judged

Mode = Literal[MODES]
NonNegative = Annotated[float, Meta(ge=0)]
Positive = Annotated[float, Meta(gt=0)]
FaultIndex = Annotated[int, Meta(ge=0)]  # which [[faults]] entry the times refer to


@dataclass(frozen=True)
class RunFacts:
    """What a run showed beyond its per-step record."""

    events: list[tuple[str, str]]  # (source, text)
    restarts: dict[str, int] = field(default_factory=dict)  # service -> times the supervisor restarted it
    counts: dict[str, dict[str, dict[str, int]]] | None = None  # service -> table -> stream -> n; None in-process


@dataclass(frozen=True)
class Outcome:
    name: str
    passed: bool
    observed: str

    def as_json(self) -> dict[str, Any]:
        return {"name": self.name, "passed": self.passed, "observed": self.observed}


@dataclass(frozen=True)
class Judged:
    """What an expectation is judged on: the run's per-step record (t (N,), x (N, 6), v (N, q), u (N, 3),
    mode (N,), latency (N,) in real time), the declared faults and what the run showed beyond its record."""

    record: dict[str, Array]
    faults: tuple[Any, ...]
    reference_F: Array
    thrust_limit: float
    docked_at_s: float | None
    facts: RunFacts
    safety: SafetyLimits
    mean_motion: float

    @property
    def end_t(self) -> float:
        t = self.record["t"]
        return float(t[-1]) if len(t) else 0.0

    def since(self, fault: int, after: str) -> float:
        """The start or the end of a declared fault, in simulated time; with none declared, the run's start."""
        if not self.faults:
            return 0.0
        f = self.faults[fault]
        return f.at if after == "start" else fault_end(f, self.end_t)

    def since_text(self, after: str) -> str:
        return f"the fault's {after}" if self.faults else "the run's start"


class Expectation(msgspec.Struct, forbid_unknown_fields=True, frozen=True, kw_only=True, tag_field="kind"):
    """One [[expect]] entry: one Struct per kind, its ``kind`` the tag, its ``judge`` what it means."""

    name: str

    @property
    def kind(self) -> str:
        return self.__struct_config__.tag

    def judge(self, run: Judged) -> Outcome:
        raise NotImplementedError


class ModeWithin(Expectation, tag="mode_within"):
    """The controller is in ``mode`` within ``within_s`` of the fault's start or end (``after``), or, with
    ``from_mode``, of first being in ``from_mode`` after that (SAFE, then back)."""

    mode: Mode
    within_s: NonNegative
    after: Literal["start", "end"] = "start"
    fault: FaultIndex = 0
    from_mode: Mode | None = None

    def judge(self, run: Judged) -> Outcome:
        t, mode = run.record["t"], run.record["mode"]
        ref, since = run.since(self.fault, self.after), run.since_text(self.after)
        if self.from_mode is not None:
            entered = np.nonzero((t >= ref) & (mode == MODES.index(self.from_mode)))[0]
            if not entered.size:
                return Outcome(self.name, False, f"never {self.from_mode} after {since}")
            ref, since = float(t[entered[0]]), f"entering {self.from_mode}"
        hits = np.nonzero((t >= ref) & (mode == MODES.index(self.mode)))[0]
        when = float(t[hits[0]]) - ref if hits.size else math.inf
        seen = f"{self.mode} {when:.2f} s after {since}" if hits.size else f"never {self.mode} after {since}"
        return Outcome(self.name, when <= self.within_s, seen)


class ModeNever(Expectation, tag="mode_never"):
    """The controller is never in ``mode`` from ``after_s`` past the fault's start (with no [[faults]], the run's)
    to the end."""

    mode: Mode
    fault: FaultIndex = 0
    after_s: NonNegative = 0.0

    def judge(self, run: Judged) -> Outcome:
        t, mode = run.record["t"], run.record["mode"]
        start = run.since(self.fault, "start") + self.after_s
        hits = np.nonzero((t >= start) & (mode == MODES.index(self.mode)))[0]
        seen = (f"{self.mode} at t = {float(t[hits[0]]):.2f} s" if hits.size
                else f"never {self.mode} from t = {start:.1f} s")
        return Outcome(self.name, not hits.size, seen)


class TrackingErrorBelow(Expectation, tag="tracking_error_below"):
    """|position − reference| stays below ``bound`` from ``after_s`` past the fault's start or end (``after``,
    default end; a fault without an end has only a start)."""

    bound: Positive
    after: Literal["start", "end"] = "end"
    after_s: NonNegative = 0.0
    fault: FaultIndex = 0

    def judge(self, run: Judged) -> Outcome:
        t, x, v = run.record["t"], run.record["x"], run.record["v"]
        start = run.since(self.fault, self.after) + self.after_s
        window = np.linalg.norm(x[:, :3] + v @ run.reference_F.T, axis=1)[t >= start]
        worst = float(window.max()) if window.size else math.inf
        return Outcome(self.name, worst < self.bound, f"largest error {worst:.4g} from t = {start:.1f} s")


class ThrustWithin(Expectation, tag="thrust_within"):
    """No commanded thrust component beyond ``limit`` (default: controller.thrust_limit)."""

    limit: Positive | None = None

    def judge(self, run: Judged) -> Outcome:
        u = run.record["u"]
        limit = run.thrust_limit if self.limit is None else self.limit
        biggest = float(np.abs(u).max()) if len(u) else 0.0
        return Outcome(self.name, biggest <= limit * (1 + 1e-12), f"largest command {biggest:.4g}")


class Docked(Expectation, tag="docked"):
    """Docked (the scenario's success criterion) by the end of the run."""

    def judge(self, run: Judged) -> Outcome:
        seen = f"docked at t = {run.docked_at_s:.1f} s" if run.docked_at_s is not None else "not docked"
        return Outcome(self.name, run.docked_at_s is not None, seen)


class DeadlinesMet(Expectation, tag="deadlines_met"):
    """Real time: at most ``count`` steps whose command missed its deadline."""

    count: Annotated[int, Meta(ge=0)] = 0

    def judge(self, run: Judged) -> Outcome:
        late = run.record.get("latency")
        if late is None:
            return Outcome(self.name, False, "no latencies: deadlines exist only in a real-time run on the bus")
        misses = int(np.isnan(late).sum())
        return Outcome(self.name, misses <= self.count, f"{misses} deadline misses in {len(late)} steps")


class Restarted(Expectation, tag="restarted"):
    """On the bus: the supervisor restarted ``service`` (any service, without one) exactly ``count`` times."""

    service: Literal[RESTARTABLE] | None = None
    count: Annotated[int, Meta(ge=0)] = 1

    def judge(self, run: Judged) -> Outcome:
        restarts = run.facts.restarts
        n = restarts.get(self.service, 0) if self.service else sum(restarts.values())
        who = self.service or "any service"
        return Outcome(self.name, n == self.count, f"{who} restarted {n} time{'s' * (n != 1)}")


class EventSeen(Expectation, tag="event"):
    """On the bus: an event (from ``source``, if given) whose text contains ``contains``."""

    contains: str
    source: Literal[("plant", *RESTARTABLE)] | None = None

    def judge(self, run: Judged) -> Outcome:
        hits = [f"[{src}] {text}" for src, text in run.facts.events
                if self.contains in text and (self.source is None or src == self.source)]
        return Outcome(self.name, bool(hits), hits[0][:200] if hits else f"no event with {self.contains!r}")


class RejectionsCounted(Expectation, tag="rejections_counted"):
    """On the bus: every message a ``message_garbage`` fault (``fault``) garbled was counted as invalid by every
    service that takes the key."""

    fault: FaultIndex = 0

    def judge(self, run: Judged) -> Outcome:
        counts = run.facts.counts
        if counts is None:
            return Outcome(self.name, False, "counts are kept only on the bus: run it without --in-process")
        stream = run.faults[self.fault].key
        garbled = sum(c.get("garbled", {}).get(stream, 0) for c in counts.values())
        takers = {name: c.get("invalid", {}).get(stream, 0) for name, c in counts.items()
                  if c.get("received", {}).get(stream) or c.get("invalid", {}).get(stream)}
        seen = f"{garbled} garbled on {stream}; invalid counted: " + (
            ", ".join(f"{name} {n}" for name, n in sorted(takers.items())) or "by nobody")
        return Outcome(self.name, garbled > 0 and bool(takers) and all(n == garbled for n in takers.values()), seen)


class ConstraintNeverViolated(Expectation, tag="constraint_never_violated"):
    """The [safety] ``constraint`` (keep_out, corridor, speed, passive_safety) held at every step, judged on the
    truth (the plant's record), whether or not the filter enforced it."""

    constraint: Literal[CONSTRAINTS]

    def judge(self, run: Judged) -> Outcome:
        c = judged(run.safety, run.record["t"], run.record["x"], run.mean_motion).get(self.constraint)
        if c is None:
            return Outcome(self.name, False, f"the scenario's [safety] declares no {self.constraint} constraint")
        if c["min_margin"] is None:
            return Outcome(self.name, True, f"{self.constraint} never applied (outside its range throughout)")
        seen = (f"violated at {c['violated_steps']} steps, first at t = {c['first_violation_s']:.2f} s "
                f"(margin down to {c['min_margin']:.4g})" if c["violated_steps"]
                else f"held; smallest margin {c['min_margin']:.4g}")
        return Outcome(self.name, not c["violated_steps"], seen)


class InterventionsBelow(Expectation, tag="interventions_below"):
    """The run-time assurance filter changed fewer than ``count`` commands (steps of the record)."""

    count: Annotated[int, Meta(ge=1)]

    def judge(self, run: Judged) -> Outcome:
        flags = run.record.get("intervened")
        n = 0 if flags is None else int(np.sum(flags))
        return Outcome(self.name, n < self.count, f"{n} steps flown on a changed command")


class AbortWithin(ModeWithin, tag="abort_within", kw_only=True):  # kw_only: mode now has a default
    """``mode_within`` for the retreat: the controller enters ABORT (the abort monitor's order, an operator's or a
    fault's near the chief) within ``within_s`` of the fault's start (with no [[faults]], the run's)."""

    mode: Literal["ABORT"] = "ABORT"


KINDS: dict[str, type[Expectation]] = {c.__struct_config__.tag: c for c in (
    ModeWithin, ModeNever, TrackingErrorBelow, ThrustWithin, Docked, DeadlinesMet, Restarted, EventSeen,
    RejectionsCounted, ConstraintNeverViolated, InterventionsBelow, AbortWithin)}
EXPECTATIONS = tuple(KINDS)


def evaluate(expectations: tuple[Expectation, ...], faults: tuple[Any, ...], record: dict[str, Array],
             *, reference_F: Array, thrust_limit: float, docked_at_s: float | None, facts: RunFacts,
             safety: SafetyLimits | None = None, mean_motion: float = 0.0) -> list[Outcome]:
    """Each expectation judged on the record, so that a failure says which and by how much."""
    run = Judged(record, faults, reference_F, thrust_limit, docked_at_s, facts, safety or SafetyLimits(), mean_motion)
    return [e.judge(run) for e in expectations]


WALL_CLOCK_FAULTS = ("clock_stall", "service_hang")  # their duration is wall time: simulated time stands still


def fault_end(f: Any, end_t: float) -> float:
    """When a fault ends in simulated time (at most the run's end)."""
    if f.kind in WALL_CLOCK_FAULTS:
        return f.at
    return end_t if f.duration is None else min(f.at + f.duration, end_t)
