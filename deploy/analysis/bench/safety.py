"""The safety section: what run-time assurance costs. The filter's time per command and the abort monitor's per
verdict, timed on every call of a whole assured docking flight (in-process); the lockstep speed on the bus with
both and with neither (the monitor is one more process, fed the estimate and the command of each step it judges:
abort/estimate, abort/command), the same flight; and the cost of safety in flight: docking time and delta-v with
and without it, beside what each constraint's margin came to on the truth."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from deploy.analysis.bench.common import Say, Section, Sizes, fmt, table, target
from deploy.analysis.closed_loop import fly_mission
from deploy.run.launcher import run_mission
from deploy.scenario import load_scenario
from deploy.scenario.load import derive
from services.abort_monitor.core import AbortMonitor
from services.safety import core as safety

FILTER_P99_US = 200.0  # the issue's targets: the filter's p99 per command, and lockstep speed within 10 %
LOCKSTEP_LOSS = 0.10
SCENARIOS = ("docking", "approach", "thrust-loss", "exploration-near")  # flown with assurance and without it
BUS_S = 200.0  # simulated seconds of each lockstep flight on the bus: the filter engages at ~131 s


# no assurance at all: neither the filter nor the monitor, nor the escape from a fault near the chief
OFF = {"safety.enabled": False, "safety.abort": False, "safety.escape_range": 0.0}
LOCKSTEP_VARIANTS = {"off": "neither the filter nor the monitor", "on": "the filter", "monitor": "the filter and the "
                     "abort monitor"}


def _timed_flight(s: Any) -> tuple[dict[str, Any], np.ndarray, np.ndarray, np.ndarray]:
    """The flight in-process with every filter call and every abort-monitor verdict timed: (summary, µs per
    filter call, whether it intervened, µs per verdict)."""
    spent: list[float] = []
    changed: list[bool] = []
    judged: list[float] = []
    plain, judge = safety.SafetyFilter.filter, AbortMonitor.closest

    def timed(self: safety.SafetyFilter, x: Any, u: Any, limit: float, speed_sigma: float = 0.0) -> safety.Filtered:
        start = time.perf_counter()
        out = plain(self, x, u, limit, speed_sigma)
        spent.append(time.perf_counter() - start)
        changed.append(out.intervened)
        return out

    def timed_judge(self: AbortMonitor, x: Any, u: Any) -> float:
        start = time.perf_counter()
        out = judge(self, x, u)
        judged.append(time.perf_counter() - start)
        return out

    safety.SafetyFilter.filter = timed  # type: ignore[method-assign]
    AbortMonitor.closest = timed_judge  # type: ignore[method-assign]
    try:
        r = fly_mission(s)
    finally:
        safety.SafetyFilter.filter = plain  # type: ignore[method-assign]
        AbortMonitor.closest = judge  # type: ignore[method-assign]
    return r, 1e6 * np.array(spent), np.array(changed), 1e6 * np.array(judged)


def _per_constraint(summary: dict[str, Any], key: str) -> dict[str, Any]:
    """One figure of every constraint in a run's ``safety`` report."""
    return {c: v[key] for c, v in summary["safety"]["constraints"].items()}


def safety_bench(sz: Sizes, say: Say, runs_dir: Path) -> dict[str, Any]:
    rows = []
    timing: dict[str, Any] = {}
    for name in SCENARIOS:
        s = load_scenario(name)
        say(f"{name} in-process, the filter timed")
        on, us, changed, verdict_us = _timed_flight(s)
        off = fly_mission(derive(s, OFF))
        if not timing:
            timing = {"calls": len(us), "p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99)),
                      "max_us": float(us.max()), "intervening_calls": int(changed.sum()),
                      "intervening_p99_us": float(np.percentile(us[changed], 99)) if changed.any() else None,
                      "verdicts": len(verdict_us),
                      "verdict_p50_us": float(np.percentile(verdict_us, 50)) if len(verdict_us) else None,
                      "verdict_p99_us": float(np.percentile(verdict_us, 99)) if len(verdict_us) else None}
        rows.append({"scenario": name, **{f"{k}_{tag}": r[k] for tag, r in (("on", on), ("off", off))
                                          for k in ("docked_at_s", "delta_v")},
                     "intervened_steps": on["safety"]["intervened_steps"],
                     **{f"{figure}_{tag}": _per_constraint(r, key) for tag, r in (("on", on), ("off", off))
                        for figure, key in (("margins", "min_margin"), ("violated", "violated_steps"))},
                     "relative_errors_on": on["relative_errors"], "relative_errors_off": off["relative_errors"]})
    s = load_scenario(SCENARIOS[0])
    speed = {}
    for tag, variant in (("off", derive(s, OFF)), ("on", derive(s, {"safety.abort": False})), ("monitor", s)):
        say(f"{SCENARIOS[0]} on the bus in lockstep, {LOCKSTEP_VARIANTS[tag]}, {BUS_S:g} s simulated")
        r = run_mission(variant, duration_s=BUS_S, runs_dir=runs_dir)
        speed[tag] = BUS_S / (r["wall_s"] - r["startup_s"])
    loss = 1.0 - speed["on"] / speed["off"]
    return {"timing": timing, "rows": rows, "lockstep_x_on": speed["on"], "lockstep_x_off": speed["off"],
            "lockstep_x_monitor": speed["monitor"], "lockstep_loss": loss,
            "lockstep_loss_monitor": 1.0 - speed["monitor"] / speed["off"], "bus_s": BUS_S,
            "target": {"what": f"the filter's p99 per command ≤ {FILTER_P99_US:g} µs", "value": timing["p99_us"],
                       "limit": FILTER_P99_US, "met": timing["p99_us"] <= FILTER_P99_US},
            "target_lockstep": {"what": f"lockstep speed with the filter within {LOCKSTEP_LOSS:.0%} of without it "
                                        "(share lost)", "value": loss, "limit": LOCKSTEP_LOSS,
                                "met": loss <= LOCKSTEP_LOSS}}


def safety_table(r: dict[str, Any]) -> tuple[str, list[str], list[str]]:
    t = r["timing"]
    rows = []
    for row in r["rows"]:
        for c in row["margins_on"]:
            rows.append([row["scenario"], c, fmt(row["margins_off"][c], ".3g"), str(row["violated_off"][c]),
                         fmt(row["margins_on"][c], ".3g"), str(row["violated_on"][c])])
    cost = [[row["scenario"], fmt(row["docked_at_s_off"], ".1f"), fmt(row["docked_at_s_on"], ".1f"),
             fmt(row["delta_v_off"], ".3f"), fmt(row["delta_v_on"], ".3f"), str(row["intervened_steps"]),
             fmt(max(row["relative_errors_on"].values()), ".2g")] for row in r["rows"]]
    after = ["", *table(["scenario", "docked at, without [s]", "with [s]", "delta-v without", "with",
                         "steps on a changed command", "learned gains' rel. error (with)"], cost), "",
             f"The filter per command, {t['calls']} commands of the first scenario: p50 {t['p50_us']:.1f} µs, p99 "
             f"{t['p99_us']:.1f} µs, max {t['max_us']:.0f} µs; on the {t['intervening_calls']} commands it changed, "
             f"p99 {fmt(t['intervening_p99_us'], '.1f')} µs. The abort monitor per verdict ({t.get('verdicts', 0)} "
             f"verdicts, one every 0.1 s): p50 {fmt(t.get('verdict_p50_us'), '.1f')} µs, p99 "
             f"{fmt(t.get('verdict_p99_us'), '.1f')} µs. Lockstep on the bus, {r['bus_s']:g} s simulated: "
             f"{r['lockstep_x_off']:.1f}× real time with neither, {r['lockstep_x_on']:.1f}× with the filter "
             f"({r['lockstep_loss']:+.1%} lost), {fmt(r.get('lockstep_x_monitor'), '.1f')}× with the filter and the "
             f"abort monitor ({fmt(r.get('lockstep_loss_monitor'), '+.1%')} lost: one more process on the two cores, "
             "fed one estimate and one command a period). The machine's noise is ±10 %.", "",
             target(r["target"]), "",
             target(r["target_lockstep"])]
    return ("Run-time assurance on (the filter, and the abort monitor where the scenario runs it) and off (neither), "
            "the same seeds. Each constraint's smallest margin on the truth (< 0: broken) and the steps that broke "
            f"it; passive safety judged at {safety.PASSIVE_SAMPLES} points of each state's drift over its horizon.",
            table(["scenario", "constraint", "margin without", "steps broken", "margin with", "steps broken"], rows),
            after)


SAFETY = Section("safety", safety_bench, safety_table)
