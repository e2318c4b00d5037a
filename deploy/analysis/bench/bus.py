"""The bus's sections: latency in real time beside the raw Zenoh round trip, lockstep speed beside the
in-process run, and vehicles on one bus."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from deploy import ROOT
from deploy.analysis.bench.common import Say, Section, Sizes, fmt, table, target
from deploy.analysis.closed_loop import fly_mission
from deploy.run.bare_chain import bare_chain
from deploy.run.ground import latency_figures, latency_ms_text
from deploy.run.launcher import run_fleet, run_mission
from deploy.run.processes import LaunchError, free_port
from deploy.scenario import derive, load_scenario


def raw_zenoh_round_trip(samples: int = 3000) -> dict[str, float]:
    """Round trips of 120 bytes to a raw Zenoh echo process (no codec, no runtime): the floor under every hop."""
    import threading

    import zenoh

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    echo = subprocess.Popen([sys.executable, "-m", "deploy.run.zenoh_echo", endpoint], stdin=subprocess.PIPE,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    got = threading.Event()
    times = []
    try:
        with zenoh.open(conf) as session:
            sub = session.declare_subscriber("bench/echo/back", lambda _sample: got.set())
            pub = session.declare_publisher("bench/echo/out", express=True)
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:  # until the echo answers
                got.clear()
                pub.put(b"x" * 120)
                if got.wait(0.2):
                    break
            for _ in range(samples):
                got.clear()
                start = time.perf_counter()
                pub.put(b"x" * 120)
                got.wait(1.0)
                times.append(time.perf_counter() - start)
            sub.undeclare()
            pub.undeclare()
    finally:
        echo.stdin.close()
        try:
            echo.wait(timeout=10)
        except subprocess.TimeoutExpired:
            echo.kill()
            echo.wait()
    rtt = np.array(times[100:])
    return {"p50": 1e3 * float(np.median(rtt)), "p99": 1e3 * float(np.percentile(rtt, 99))}


P99_MS_100HZ = 1.5  # the target, one vehicle in real time


def latency_ms(sz: Sizes, say: Say, runs_dir: Path) -> dict[str, Any]:
    """The docking mission in real time at each rate: wall time from the plant publishing step k's measurement to
    holding command k (plant → estimator → controller → plant: three hops)."""
    base = load_scenario("docking")
    say("raw Zenoh round trip")
    floor = raw_zenoh_round_trip()
    rates = {}
    for hz in sz.rates_hz:
        say(f"{hz:g} Hz in real time for {sz.realtime_s:g} s")
        s = derive(base, {"learning.sample_rate_hz": hz})
        r = run_mission(s, duration_s=sz.realtime_s, realtime=True, runs_dir=runs_dir)
        stats = latency_figures(Path(r["run_dir"]) / "record.npz", s.dt)
        three_hops = 1.5 * floor["p50"]  # a round trip is two hops
        rates[f"{hz:g}"] = {**stats, "p50_over_raw_floor": stats.get("latency_ms_p50", np.nan) / three_hops}
    at_100 = rates.get("100", {})
    p99, misses = at_100.get("latency_ms_p99"), at_100.get("deadline_misses")
    return {"rates_hz": rates, "raw_zenoh_round_trip_ms": floor,
            "target": {"what": f"p99 ≤ {P99_MS_100HZ:g} ms at 100 Hz, one vehicle, misses counted", "value": p99,
                       "limit": P99_MS_100HZ, "met": p99 is not None and p99 <= P99_MS_100HZ},
            "target_misses": {"what": f"no deadline missed at 100 Hz in {at_100.get('steps')} steps",
                              "value": misses, "limit": 0, "met": misses == 0}}


LOCKSTEP_X = 30.0  # the targets: simulated seconds per wall second at 100 Hz, every service its own process
OVER_BARE_CHAIN = 2.5  # and a step at most this many bare-chain steps


def lockstep(sz: Sizes, say: Say, runs_dir: Path) -> dict[str, Any]:
    """The same docking flight in lockstep: every service its own process over Zenoh, the same cores in one
    process, and the bus's floor (a bare chain of three processes relaying 200 B, no work). Start-up is left out
    of the multi-process time and reported apart."""
    s = load_scenario("docking")
    period = 1.0 / s.learning.sample_rate_hz
    say("the bare chain (the bus's floor)")
    bare_step = bare_chain()
    say(f"in-process, {sz.lockstep_s:g} s simulated")
    start = time.perf_counter()
    fly_mission(s, duration_s=sz.lockstep_s)
    in_process = sz.lockstep_s / (time.perf_counter() - start)
    say(f"multi-process over Zenoh, {sz.lockstep_s:g} s simulated")
    bus = run_mission(s, duration_s=sz.lockstep_s, runs_dir=runs_dir)
    multi = sz.lockstep_s / (bus["wall_s"] - bus["startup_s"])
    step = period / multi
    return {"rate_hz": s.learning.sample_rate_hz, "simulated_s": sz.lockstep_s, "multi_process_x_realtime": multi,
            "in_process_x_realtime": in_process,
            "step_us": 1e6 * step, "bare_chain_step_us": 1e6 * bare_step, "bare_chain_x_realtime": period / bare_step,
            "over_bare_chain": step / bare_step, "startup_s": bus["startup_s"],
            "target": {"what": f"lockstep ≥ {LOCKSTEP_X:g}× real time at 100 Hz (multi-process)", "value": multi,
                       "limit": LOCKSTEP_X, "met": multi >= LOCKSTEP_X},
            "target_bare_chain": {"what": f"a lockstep step at most {OVER_BARE_CHAIN:g}× the bare chain's",
                                  "value": step / bare_step, "limit": OVER_BARE_CHAIN,
                                  "met": step / bare_step <= OVER_BARE_CHAIN}}


VEHICLES_P99_MS = 5.0  # the targets for fleets: p99 with misses counted
COMPOSED_MISSED = 0.001  # and at most this share of deadlines missed by the largest composed fleet


def _fleet_rows(s: Any, counts: tuple[int, ...], wall_s: float, say: Say, runs_dir: Path, compose: bool
                ) -> list[dict[str, Any]]:
    rows = []
    for n in counts:
        say(f"{n} vehicle{'s' if n > 1 else ''}{' composed' if compose else ''}, {wall_s:g} s in real time")
        try:
            fleet = run_fleet(s, n, duration_s=wall_s, realtime=True, runs_dir=runs_dir, compose=compose)
        except LaunchError as exc:  # a fleet this machine cannot carry is a figure too: say why
            rows.append({"vehicles": n, "failed": str(exc)})
            continue
        rows.append({"vehicles": n, "steps": fleet["steps"], "deadline_misses": fleet["deadline_misses"],
                     "latency_ms_p50": fleet.get("latency_ms_p50"), "latency_ms_p99": fleet.get("latency_ms_p99"),
                     "p50_is_miss": fleet.get("p50_is_miss"), "p99_is_miss": fleet.get("p99_is_miss"),
                     "cpu_s_per_vehicle": fleet["cpu_s_per_vehicle"],
                     "cpu_per_sim_s_per_vehicle": fleet["cpu_per_sim_s_per_vehicle"]})
    one = rows[0].get("latency_ms_p99")
    for r in rows:
        p99 = r.get("latency_ms_p99")
        r["p99_over_one_vehicle"] = None if not one or p99 is None else p99 / one
    return rows


def scale_vehicles(sz: Sizes, say: Say, runs_dir: Path) -> dict[str, Any]:
    """N vehicles at once on one bus in real time at 100 Hz, each its own processes under adpdock/<vehicle>-i/;
    then composed (each vehicle's flight services in one process, the plant apart)."""
    s = load_scenario("docking")
    rows = _fleet_rows(s, sz.vehicles, sz.fleet_s, say, runs_dir, compose=False)
    composed = _fleet_rows(s, sz.composed_vehicles, sz.fleet_s, say, runs_dir, compose=True)
    most, big = rows[-1], composed[-1]
    clean = [r["vehicles"] for r in composed if r.get("deadline_misses") == 0]
    missed = big["deadline_misses"] / big["steps"] if "steps" in big else 1.0
    return {"rate_hz": s.learning.sample_rate_hz, "wall_s": sz.fleet_s, "rows": rows, "composed": composed,
            "largest_composed_without_miss": max(clean, default=0),
            "target": {"what": f"p99 ≤ {VEHICLES_P99_MS:g} ms for {most['vehicles']} vehicles (misses counted)",
                       "value": most.get("latency_ms_p99"), "limit": VEHICLES_P99_MS,
                       "met": (most.get("latency_ms_p99") or np.inf) <= VEHICLES_P99_MS},
            "target_composed": {
                "what": f"{big['vehicles']} composed vehicles: p99 ≤ {VEHICLES_P99_MS:g} ms, at most "
                        f"{100 * COMPOSED_MISSED:g} % of deadlines missed (p99 shown)",
                "value": big.get("latency_ms_p99"), "limit": VEHICLES_P99_MS,
                "met": (big.get("latency_ms_p99") or np.inf) <= VEHICLES_P99_MS and missed <= COMPOSED_MISSED}}


def latency_ms_table(r: dict[str, Any]) -> tuple[str, list[str], list[str]]:
    z = r["raw_zenoh_round_trip_ms"]
    return (
        "Real time: wall time from the plant publishing step k's measurement to holding command k "
        "(plant → estimator → controller → plant, three hops), over every step: a step whose command missed its "
        "deadline counts as the deadline (≥: a percentile that falls on a miss). Baseline: the raw Zenoh round trip "
        f"(two hops, 120 B, no codec): p50 {z['p50']:.3f} ms, p99 {z['p99']:.3f} ms.",
        table(["rate", "steps", "p50", "p99", "max", "deadline misses", "p50 ÷ raw 3-hop floor"],
               [[f"{hz} Hz", str(row["steps"]), latency_ms_text(row, "p50", ".3g"),
                 latency_ms_text(row, "p99", ".3g"), f"{fmt(row.get('latency_ms_max'))} ms",
                 str(row["deadline_misses"]), f"{fmt(row['p50_over_raw_floor'], '.1f')}×"]
                for hz, row in r["rates_hz"].items()]),
        ["", target(r["target"]), "", target(r["target_misses"])])


def latency_ms_plot(r: dict[str, Any], plt: Any) -> Any:
    rates = r["rates_hz"]
    names = list(rates)
    fig, ax = plt.subplots(figsize=(7, 4.2))
    at = np.arange(len(names))
    ax.bar(at - 0.2, [rates[h].get("latency_ms_p50", np.nan) for h in names], 0.4, label="p50")
    ax.bar(at + 0.2, [rates[h].get("latency_ms_p99", np.nan) for h in names], 0.4, label="p99")
    ax.axhline(1.5 * r["raw_zenoh_round_trip_ms"]["p50"], color="k", linestyle="--",
               label="raw Zenoh 3-hop floor (p50)")
    ax.axhline(P99_MS_100HZ, color="r", linestyle=":", label="target p99 at 100 Hz")
    ax.set_xticks(at, [f"{h} Hz" for h in names])
    ax.set(ylabel="measurement → command latency [ms]", title="Closed-loop latency in real time")
    ax.legend(fontsize="small")
    return fig


def lockstep_table(r: dict[str, Any]) -> tuple[str, list[str], list[str]]:
    rows = [["every service its own process over Zenoh", f"{r['multi_process_x_realtime']:.1f}×",
             f"{r['step_us']:.0f} µs"],
            ["the same cores in one process (baseline)", f"{r['in_process_x_realtime']:.0f}×",
             f"{1e6 / r['rate_hz'] / r['in_process_x_realtime']:.0f} µs"],
            ["bare chain: three processes relaying 200 B, no work (baseline)", f"{r['bare_chain_x_realtime']:.1f}×",
             f"{r['bare_chain_step_us']:.0f} µs"]]
    after = ["", f"Start-up (left out above): {r['startup_s']:.1f} s.", "", target(r["target"]), "",
             target(r["target_bare_chain"])]
    return (
        f"Docking at {r['rate_hz']:g} Hz, {r['simulated_s']:g} s simulated, as fast as the processes go. The bare "
        "chain is the bus's floor: plant → estimator → controller → plant on the same Zenoh settings, each relay "
        "taking its sample with recv() on its main thread.",
        table(["run", "simulated s per wall s", "a step"], rows), after)


def scale_vehicles_table(r: dict[str, Any]) -> tuple[str, list[str], list[str]]:
    def rows(table_rows: list[dict[str, Any]]) -> list[list[str]]:
        return [[str(row["vehicles"]), f"failed: {row['failed']}", *["–"] * 6] if "failed" in row else
                [str(row["vehicles"]), str(row["steps"]), latency_ms_text(row, "p50", ".3g"),
                 latency_ms_text(row, "p99", ".3g"), fmt(row["p99_over_one_vehicle"], ".2f"),
                 str(row["deadline_misses"]), f"{row['cpu_s_per_vehicle']:.2f} s",
                 f"{row['cpu_per_sim_s_per_vehicle']:.3f}"] for row in table_rows]

    head = ["vehicles", "steps", "p50", "p99", "p99 ÷ 1 vehicle", "deadline misses", "CPU per vehicle",
            "CPU s per sim s"]
    after = ["", target(r["target"]), "", "Composed (`--compose`): each vehicle's flight services in one process, "
             "each still its own Zenoh node; the plant apart.", "", *table(head, rows(r["composed"])), "",
             f"Largest composed fleet with no deadline missed: {r['largest_composed_without_miss']} vehicle(s).", "",
             target(r["target_composed"])]
    return (
        f"N vehicles on one bus in real time at {r['rate_hz']:g} Hz for {r['wall_s']:g} s "
        "(`adpdock run --vehicles N`, each its own processes under adpdock/<vehicle>-i/). CPU is each "
        "vehicle's processes' own, start-up left out; per simulated second it is the share of one core. "
        "Percentiles over every step, a missed deadline counted as the deadline (≥: one falls on a miss).",
        table(head, rows(r["rows"])), after)


def scale_vehicles_plot(r: dict[str, Any], plt: Any) -> Any:
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for label, rows, style in (("separate", r["rows"], "-"), ("composed", r["composed"], "--")):
        flown = [row for row in rows if "failed" not in row]
        n = [row["vehicles"] for row in flown]
        ax.plot(n, [row["latency_ms_p99"] for row in flown], "o" + style, label=f"p99, {label}")
        ax.plot(n, [row["latency_ms_p50"] for row in flown], "s" + style, label=f"p50, {label}")
    ax.axhline(VEHICLES_P99_MS, color="r", linestyle=":", label="target p99")
    ax.set(xlabel="vehicles on one bus", ylabel="latency [ms] (misses counted as the deadline)",
           title="Vehicles on one bus (real time, 100 Hz)")
    ax.legend(loc="upper left", fontsize="small")
    return fig


LATENCY_MS = Section("latency_ms", latency_ms, latency_ms_table, latency_ms_plot)
LOCKSTEP = Section("lockstep", lockstep, lockstep_table)
SCALE_VEHICLES = Section("scale_vehicles", scale_vehicles, scale_vehicles_table, scale_vehicles_plot)
