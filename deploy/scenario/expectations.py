"""Expected responses to faults, asserted in simulated time on a run's per-step record.

A scenario's ``[[expect]]`` entries, each one of:

    mode_within           the controller is in ``mode`` within ``within_s`` of the fault's start or end (``after``),
                          or, with ``from_mode``, of first being in ``from_mode`` after that (SAFE, then back)
    mode_never            the controller is never in ``mode`` from ``after_s`` past the fault's start to the end
    tracking_error_below  |position − reference| stays below ``bound`` from ``after_s`` past the fault's start or
                          end (``after``, default end; a fault without an end has only a start)
    thrust_within         no commanded thrust component beyond ``limit`` (default: controller.thrust_limit)
    docked                docked (the scenario's success criterion) by the end of the run
    deadlines_met         real time: at most ``count`` (default 0) steps whose command missed its deadline
What only a run on the bus shows (:class:`RunFacts`):
    restarted             the supervisor restarted ``service`` (any service, without one) exactly ``count`` times
    event                 an event (from ``source``, if given) whose text contains ``contains``
    rejections_counted    every message a ``message_garbage`` fault (``fault``) garbled was counted as invalid by
                          every service that takes the key

Pure: :func:`evaluate` takes the record (t, x, v, u, mode) and the run's facts and returns, per expectation,
whether it held and what was observed, so that a failure says which and by how much.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal

import numpy as np
from msgspec import Meta

from bus_schema.messages import MODES
from deploy.run.process_faults import RESTARTABLE
from numerics.kron import Array


@dataclass(frozen=True)
class Kind:
    """What an expectation kind takes in a scenario's [[expect]] entry, beyond kind and name."""

    params: tuple[str, ...]
    needs: tuple[str, ...] = ()
    defaults: dict[str, Any] = field(default_factory=dict)


KINDS = {
    "mode_within": Kind(("mode", "within_s", "after", "fault", "from_mode"), needs=("mode", "within_s")),
    "mode_never": Kind(("mode", "fault", "after_s"), needs=("mode",)),
    "tracking_error_below": Kind(("bound", "after", "after_s", "fault"), needs=("bound",), defaults={"after": "end"}),
    "thrust_within": Kind(("limit",)),
    "docked": Kind(()),
    "deadlines_met": Kind(("count",), defaults={"count": 0}),
    "restarted": Kind(("service", "count")),
    "event": Kind(("contains", "source"), needs=("contains",)),
    "rejections_counted": Kind(("fault",)),
}
EXPECTATIONS = tuple(KINDS)
Mode = Literal[MODES]
NonNegative = Annotated[float, Meta(ge=0)]
Positive = Annotated[float, Meta(gt=0)]


@dataclass(frozen=True)
class Expectation:
    kind: str
    name: str
    mode: Mode = "SAFE"
    within_s: NonNegative = 0.0
    after: Literal["start", "end"] = "start"  # of the fault
    from_mode: Mode | None = None
    fault: Annotated[int, Meta(ge=0)] = 0  # which [[faults]] entry the times refer to
    bound: Positive = 0.0
    after_s: NonNegative = 0.0
    limit: Positive | None = None
    service: Literal[RESTARTABLE] | None = None
    count: Annotated[int, Meta(ge=0)] = 1
    contains: str = ""
    source: Literal[("plant", *RESTARTABLE)] | None = None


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


def evaluate(expectations: tuple[Expectation, ...], faults: tuple[Any, ...], record: dict[str, Array],
             *, reference_F: Array, thrust_limit: float, docked_at_s: float | None, facts: RunFacts) -> list[Outcome]:
    """Each expectation against the record: t (N,), x (N, 6), v (N, q), u (N, 3), mode (N,)."""
    t, x, v, u, mode = record["t"], record["x"], record["v"], record["u"], record["mode"]
    end_t = float(t[-1]) if len(t) else 0.0
    out = []
    for e in expectations:
        if e.kind == "mode_within":
            f = faults[e.fault]
            ref, since = (f.at if e.after == "start" else fault_end(f, end_t)), f"the fault's {e.after}"
            if e.from_mode is not None:
                entered = np.nonzero((t >= ref) & (mode == MODES.index(e.from_mode)))[0]
                if not entered.size:
                    out.append(Outcome(e.name, False, f"never {e.from_mode} after {since}"))
                    continue
                ref, since = float(t[entered[0]]), f"entering {e.from_mode}"
            hits = np.nonzero((t >= ref) & (mode == MODES.index(e.mode)))[0]
            when = float(t[hits[0]]) - ref if hits.size else math.inf
            seen = f"{e.mode} {when:.2f} s after {since}" if hits.size else f"never {e.mode} after {since}"
            out.append(Outcome(e.name, when <= e.within_s, seen))
        elif e.kind == "mode_never":
            start = faults[e.fault].at + e.after_s
            hits = np.nonzero((t >= start) & (mode == MODES.index(e.mode)))[0]
            seen = (f"{e.mode} at t = {float(t[hits[0]]):.2f} s" if hits.size
                    else f"never {e.mode} from t = {start:.1f} s")
            out.append(Outcome(e.name, not hits.size, seen))
        elif e.kind == "tracking_error_below":
            f = faults[e.fault] if faults else None
            ref = 0.0 if f is None else f.at if e.after == "start" else fault_end(f, end_t)
            start = ref + e.after_s
            pos_err = np.linalg.norm(x[:, :3] + v @ reference_F.T, axis=1)
            window = pos_err[t >= start]
            worst = float(window.max()) if window.size else math.inf
            out.append(Outcome(e.name, worst < e.bound, f"largest error {worst:.4g} from t = {start:.1f} s"))
        elif e.kind == "thrust_within":
            limit = thrust_limit if e.limit is None else e.limit
            biggest = float(np.abs(u).max()) if len(u) else 0.0
            out.append(Outcome(e.name, biggest <= limit * (1 + 1e-12), f"largest command {biggest:.4g}"))
        elif e.kind == "docked":
            seen = f"docked at t = {docked_at_s:.1f} s" if docked_at_s is not None else "not docked"
            out.append(Outcome(e.name, docked_at_s is not None, seen))
        elif e.kind == "deadlines_met":
            late = record.get("latency")
            if late is None:
                out.append(Outcome(e.name, False, "no latencies: deadlines exist only in a real-time run on the bus"))
                continue
            misses = int(np.isnan(late).sum())
            out.append(Outcome(e.name, misses <= e.count, f"{misses} deadline misses in {len(late)} steps"))
        elif e.kind == "restarted":
            n = facts.restarts.get(e.service, 0) if e.service else sum(facts.restarts.values())
            who = e.service or "any service"
            out.append(Outcome(e.name, n == e.count, f"{who} restarted {n} time{'s' * (n != 1)}"))
        elif e.kind == "event":
            hits = [f"[{src}] {text}" for src, text in facts.events
                    if e.contains in text and (e.source is None or src == e.source)]
            out.append(Outcome(e.name, bool(hits), hits[0][:200] if hits else f"no event with {e.contains!r}"))
        elif e.kind == "rejections_counted":
            out.append(_rejections(e, faults[e.fault], facts))
    return out


WALL_CLOCK_FAULTS = ("clock_stall", "service_hang")  # their duration is wall time: simulated time stands still


def fault_end(f: Any, end_t: float) -> float:
    """When a fault ends in simulated time (at most the run's end)."""
    if f.kind in WALL_CLOCK_FAULTS:
        return f.at
    return end_t if f.duration is None else min(f.at + f.duration, end_t)


def _rejections(e: Expectation, f: Any, facts: RunFacts) -> Outcome:
    if facts.counts is None:
        return Outcome(e.name, False, "counts are kept only on the bus: run it without --in-process")
    stream = f.key
    garbled = sum(c.get("garbled", {}).get(stream, 0) for c in facts.counts.values())
    takers = {name: c.get("invalid", {}).get(stream, 0) for name, c in facts.counts.items()
              if c.get("received", {}).get(stream) or c.get("invalid", {}).get(stream)}
    seen = f"{garbled} garbled on {stream}; invalid counted: " + (
        ", ".join(f"{name} {n}" for name, n in sorted(takers.items())) or "by nobody")
    return Outcome(e.name, garbled > 0 and bool(takers) and all(n == garbled for n in takers.values()), seen)
