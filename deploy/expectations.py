"""Expected responses to faults, asserted in simulated time on a run's per-step record.

A scenario's ``[[expect]]`` entries, each one of:

    mode_within           the controller is in ``mode`` within ``within_s`` of the fault's start or end (``after``),
                          or, with ``from_mode``, of first being in ``from_mode`` after that (SAFE, then back)
    tracking_error_below  |position − reference| stays below ``bound`` from ``after_s`` past the fault's start or
                          end (``after``, default end; a fault without an end has only a start)
    thrust_within         no commanded thrust component beyond ``limit`` (default: controller.thrust_limit)
    docked                docked (the scenario's success criterion) by the end of the run

Pure: :func:`evaluate` takes the record (t, x, v, u, mode) and returns, per expectation, whether it held and
what was observed, so that a failure says which and by how much.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from bus_schema.messages import MODES
from numerics.kron import Array
from sim_bridge.faults import FaultSpec

EXPECTATIONS = ("mode_within", "tracking_error_below", "thrust_within", "docked")


@dataclass(frozen=True)
class Expectation:
    kind: str
    name: str
    mode: str = "SAFE"
    within_s: float = 0.0
    after: str = "start"  # of the fault: "start" or "end"
    from_mode: str | None = None
    fault: int = 0  # which [[faults]] entry the times refer to
    bound: float = 0.0
    after_s: float = 0.0
    limit: float | None = None


@dataclass(frozen=True)
class Outcome:
    name: str
    passed: bool
    observed: str

    def as_json(self) -> dict[str, Any]:
        return {"name": self.name, "passed": self.passed, "observed": self.observed}


def evaluate(expectations: tuple[Expectation, ...], faults: tuple[FaultSpec, ...], record: dict[str, Array],
             *, reference_F: Array, thrust_limit: float, docked_at_s: float | None) -> list[Outcome]:
    """Each expectation against the record: t (N,), x (N, 6), v (N, q), u (N, 3), mode (N,)."""
    t, x, v, u, mode = record["t"], record["x"], record["v"], record["u"], record["mode"]
    end_t = float(t[-1]) if len(t) else 0.0
    out = []
    for e in expectations:
        if e.kind == "mode_within":
            f = faults[e.fault]
            ref, since = (f.at if e.after == "start" else min(f.at + f.duration, end_t)), f"the fault's {e.after}"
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
        elif e.kind == "tracking_error_below":
            f = faults[e.fault] if faults else None
            ref = 0.0 if f is None else f.at if e.after == "start" else min(f.at + f.duration, end_t)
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
    return out
