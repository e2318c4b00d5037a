"""The ground's view of a run: what the launcher's own session hears (:class:`Telemetry`), the files the report
reads beside the plant's record, the live progress line, and the run's summary."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from bus_schema.messages import MODES, Event, GainSet, Heartbeat, LearnerStatus, Truth, ViTrace
from deploy.analysis.closed_loop import (
    docking_summary,
    expectations_report,
    gains_report,
    relearn_report,
    relearn_times,
    release_gains,
    release_report,
    safety_report,
    truth_report,
    within_3sigma,
)
from deploy.analysis.fidelity import fidelity
from deploy.run.processes import ProcessGroup, counts_file, service_counts
from deploy.scenario import Scenario
from deploy.scenario.expectations import RunFacts
from services.estimator.spec import ESTIMATES_COLUMNS
from services.learner.spec import load_window
from services.recorder.spec import recording_files
from sim_bridge.oracle import optimum

BUS_FATES = ("lost", "delayed", "garbled", "corrupted")  # what a bus fault did to a publish (Delivery.fault)


@dataclass
class Telemetry:
    """What the ground session hears, for the live line and the summary."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    truth: Truth | None = None
    mode: int = 0
    gains: GainSet | None = None
    learner: LearnerStatus | None = None
    events: list[Event] = field(default_factory=list)
    beats: dict[str, tuple[int, float]] = field(default_factory=dict)  # service -> (seq, when it last advanced)
    releases: dict[int, GainSet] = field(default_factory=dict)  # every gains release, by version
    traces: list[ViTrace] = field(default_factory=list)

    def sim_t(self) -> float:
        with self.lock:
            return -1.0 if self.truth is None else self.truth.t

    def forget(self, service: str, grace_s: float) -> None:
        """A replaced process: its successor's beats count from zero, and it has ``grace_s`` to send one."""
        with self.lock:
            self.beats[service] = (-1, time.monotonic() + grace_s)

    def on_beat(self, beat: Heartbeat) -> None:
        with self.lock:
            last = self.beats.get(beat.service)
            if last is None or beat.seq != last[0]:  # a repeated beat is no sign of life
                self.beats[beat.service] = (beat.seq, time.monotonic())

    def stale(self, services: tuple[str, ...], limit_s: float) -> dict[str, float]:
        """Services whose heartbeat has not advanced for longer than ``limit_s`` seconds."""
        now = time.monotonic()
        with self.lock:
            return {s: now - self.beats[s][1] for s in services if s in self.beats and now - self.beats[s][1] > limit_s}

    def on(self, attr: str) -> Callable[[Any], None]:
        def store(msg: Any) -> None:
            with self.lock:
                if attr == "events":
                    self.events.append(msg)
                elif attr == "traces":
                    self.traces.append(msg)
                elif attr == "gains":
                    self.gains = msg
                    self.releases[msg.version] = msg
                elif attr == "mode":
                    self.mode = msg.mode
                else:
                    setattr(self, attr, msg)
        return store


def merge_estimates(run_dir: Path) -> None:
    """run_dir/estimates.npz from the files the estimator processes wrote (estimates.<pid>.npz, one per process: a
    restart starts a new one), in the order of their first step; a step two of them hold is kept once, the first
    time (a restarted estimator starts at a later step). An estimator that was killed never wrote its file (its
    blocks stay in estimates.<pid>.npz.parts): its steps are not in the merge."""
    parts = list(run_dir.glob("estimates.*.npz"))
    logs = sorted((dict(np.load(f)) for f in parts), key=lambda e: e["k"][0] if len(e["k"]) else np.inf)
    kept = {c: [np.zeros((0, *shape), dtype=int if c == "k" else float)] for c, shape in ESTIMATES_COLUMNS.items()}
    last = -1
    for est in logs:
        later = est["k"] > last  # each file's steps rise (its estimator writes a step once)
        for c, column in kept.items():
            column.append(est[c][later])
        if len(est["k"]):
            last = max(last, int(est["k"][-1]))
    np.savez(run_dir / "estimates.npz", **{c: np.concatenate(column) for c, column in kept.items()})
    for f in parts:
        f.unlink()


def save_telemetry(run_dir: Path, tm: Telemetry) -> None:
    """What the report needs beside the plant's record: every step's estimate (x̂ and √diag P) in estimates.npz,
    merged from what the estimator processes wrote; and what the ground heard: every learning's value iterates in
    vi_trace.json, every gains release in releases.json and every event (with its time) in events.json."""
    merge_estimates(run_dir)
    with tm.lock:
        traces, events = list(tm.traces), list(tm.events)
        releases = [tm.releases[v] for v in sorted(tm.releases)]
    for name, items in (("vi_trace", traces), ("releases", releases), ("events", events)):
        (run_dir / f"{name}.json").write_bytes(msgspec.json.encode(items))


def _recording(run_dir: Path) -> dict[str, Any] | None:
    """Where the recording is and how often it was flushed, None without the recorder."""
    try:
        cfg = json.loads((run_dir / "recorder.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return {"path": cfg["path"], "files": recording_files(cfg["path"]),
            "flush_interval_s": cfg.get("flush_interval_s", 0.2)}


def _final_params(run_dir: Path) -> dict[str, float] | None:
    """The parameter values at the end: the store's persisted table once anything was tuned, else the starting
    values of its configuration (None if neither can be read)."""
    path = run_dir / "params-table.json"
    if not path.exists():
        try:
            cfg = json.loads((run_dir / "params.json").read_text())
        except (OSError, json.JSONDecodeError):
            return None
        return {name: value for name, value, _lo, _hi in cfg["params"]}
    try:
        table = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return dict(zip(table["names"], table["values"], strict=True))


def progress_line(tm: Telemetry, s: Scenario, steps: int) -> str:
    with tm.lock:
        truth, mode, learner = tm.truth, tm.mode, tm.learner
    if truth is None:
        return "waiting for the first step"
    line = f"t = {truth.t:7.1f} / {steps * s.dt:g} s  mode {MODES[mode]:<7}  |e| {np.linalg.norm(truth.e):8.3f}"
    if learner is not None:
        line += f"  learner {learner.state} {100 * learner.progress:3.0f}%"
    return line


def _relearn(s: Scenario, tm: Telemetry) -> dict[str, Any]:
    """The re-learning a watching learner did: every release, when it saw the plant change, when the controller
    took new gains."""
    detected, swapped = relearn_times(tm.events)
    releases = [release_gains(r) for r in tm.releases.values()]
    return relearn_report(s, releases, detected_at_s=detected, swapped_at_s=swapped)


def _within_3sigma(run_dir: Path, record: dict[str, Any]) -> float | None:
    """The estimator's consistency over the steps it wrote an estimate of (merge_estimates's estimates.npz)."""
    est = np.load(run_dir / "estimates.npz")
    keep = est["k"] < len(record["x"])
    k = est["k"][keep]
    return within_3sigma(est["x"][keep] - record["x"][k], est["sigma"][keep]) if k.size else None


def summary(s: Scenario, run_dir: Path, group: ProcessGroup, tm: Telemetry, codes: dict[str, int], *,
             wall_s: float, live_s: float, restarts: dict[str, list[dict[str, Any]]],
             injected: list[dict[str, Any]]) -> dict[str, Any]:
    best = optimum(s.model(), s.Q, s.R, s.Qbar, s.Rbar)
    record = dict(np.load(run_dir / "record.npz"))
    g = tm.gains
    K, L = (np.array(g.K).reshape(3, 6), np.array(g.L).reshape(3, g.q)) if g is not None else (None, None)
    counts = {name: service_counts(counts_file(run_dir, name)) for name in group.services()}
    docking = docking_summary(s, record)
    facts = RunFacts(events=[(e.source, e.text) for e in tm.events], restarts={n: len(r) for n, r in restarts.items()},
                     counts={name: {t: v for t, v in c.items() if isinstance(v, dict)} for name, c in counts.items()})
    return {
        "scenario": s.name,
        **gains_report(K, L, best),
        "fidelity": fidelity(s, K, L, load_window(str(run_dir / "window.npz"))),
        "release": release_report(s, g),
        **({"relearn": _relearn(s, tm)} if s.learning.monitor_s > 0 else {}),
        **({"nonlinear": truth_report(s, K, L)} if s.plant.truth == "nonlinear" else {}),
        "reference": {"K": best.K.tolist(), "L": best.L.tolist()},
        **docking,
        "safety": safety_report(s, record),
        "estimator": {"within_3sigma": _within_3sigma(run_dir, record)},
        **expectations_report(s, record, docking["docked_at_s"], facts),
        "restarts": restarts,  # service -> [{at_s (simulated), reason, pid}]
        "process_faults": injected,
        "mode": MODES[tm.mode],
        "messages": {name: c.get("published", {}) for name, c in counts.items()},
        "received": {name: c.get("received", {}) for name, c in counts.items()},
        "invalid": {name: c.get("invalid", {}) for name, c in counts.items()},
        # lockstep steps whose messages the plant sent again (a late command), and how the services took them
        "resent": counts.get("plant", {}).get("resent", {}),
        "duplicates": {name: c["duplicates"] for name, c in counts.items() if "duplicates" in c},
        "late": {name: c["late"] for name, c in counts.items() if "late" in c},
        # what the run's bus faults did to each service's publishes
        "bus_faults": {name: {f: c[f] for f in BUS_FATES if f in c}
                       for name, c in counts.items() if any(f in c for f in BUS_FATES)},
        "mavlink": counts.get("mavlink_bridge", {}).get("mavlink"),
        "abort_verdicts": counts.get("abort_monitor", {}).get("verdicts"),  # clear / abort; None without the monitor
        "recorded": counts.get("recorder", {}).get("recorded"),  # per stream, None without the recorder
        # the Foxglove bridge: scene updates served, estimate steps it never took in, messages it did not send on
        "foxglove": {t: counts["foxglove_bridge"].get(t, {}) for t in ("scene", "skipped", "thinned")}
        if "foxglove_bridge" in counts else None,
        # a recorder killed mid-run loses at most what arrived within one flush interval
        "recording": _recording(run_dir),
        "cpu_s": {name: c.get("cpu_s") for name, c in counts.items()},  # each service's CPU time, as it stopped
        # the same without its start-up (imports, session, subscriptions): what flying cost
        "cpu_flight_s": {name: round(c["cpu_s"] - c["cpu_ready_s"], 3) for name, c in counts.items()
                         if c.get("cpu_s") is not None and c.get("cpu_ready_s") is not None},
        "params": _final_params(run_dir),
        "events": [f"[{e.source}] {e.text}" for e in tm.events],
        "pids": {name: p.pid for name, p in group.procs.items()},
        "exit_codes": codes,
        "stop_s": group.stop_s,  # seconds from SIGTERM to exit, per process still running at the stop
        "killed_at_stop": group.killed,
        "wall_s": wall_s,
        "startup_s": live_s,
        "sim_s": len(record["t"]) * s.dt,  # the steps flown
        "run_dir": str(run_dir),
    }


def latency_figures(record_path: Path, deadline: float) -> dict[str, Any]:
    """A run's measurement → command latency per step (the plant's record; NaN where a deadline was missed), a
    step's deadline being its period."""
    return latency_stats(np.load(record_path)["latency"], deadline)


def latency_stats(lat: np.ndarray, deadline: float) -> dict[str, Any]:
    """p50, p99 and max over every step, a missed deadline counted as the deadline itself: a lower bound on
    what that step took, so a percentile that falls on a miss is one too (``p99_is_miss``). Leaving the misses
    out would report a fleet that missed 13 % of its deadlines with a p99 inside them."""
    missed = ~np.isfinite(lat)
    stats: dict[str, Any] = {"steps": int(lat.size), "deadline_misses": int(missed.sum()),
                             "deadline_ms": 1e3 * deadline}
    if lat.size:
        counted = np.where(missed, deadline, lat)
        p50, p99 = np.percentile(counted, [50, 99], method="inverted_cdf")  # a step's own value, never between two
        stats.update(latency_ms_p50=1e3 * float(p50), latency_ms_p99=1e3 * float(p99),
                     latency_ms_max=1e3 * float(counted.max()),
                     p50_is_miss=bool(missed.any() and p50 >= deadline),
                     p99_is_miss=bool(missed.any() and p99 >= deadline))
    return stats


def latency_ms_text(stats: dict[str, Any], which: str, spec: str = ".3f") -> str:
    """``stats``' p50 or p99 in ms; "≥" where it falls on a missed deadline (what that step took is unknown)."""
    value = stats.get(f"latency_ms_{which}")
    if value is None:
        return "–"
    return f"{'≥ ' if stats.get(f'{which}_is_miss') else ''}{format(value, spec)} ms"
