"""The foxglove section: what the live view costs the flight. The same lockstep docking flight on the bus without
the Foxglove bridge, with it, with it and a client on the layout's channels, and with it and a client subscribed to
every channel it serves (``deploy/foxglove/client.py``, the protocol Foxglove speaks), interleaved over
``ROUNDS`` rounds. Each case's speed (simulated seconds per wall second, start-up left out) is taken as a ratio to
the flight without the bridge in the same round, and the median ratio compared: this VM's speed drifts by half
between minutes (every process's CPU time grows with it), which a median over the whole section does not cancel.
Beside it the bridge's share of the CPU in the same flight (start-up left out), which the drift cancels out of;
and what the bridge served, thinned and dropped in its last round."""

from __future__ import annotations

import asyncio
import contextlib
import statistics
import threading
from pathlib import Path
from typing import Any

from deploy.analysis.bench.common import Say, Section, Sizes, fmt, table
from deploy.foxglove import client
from deploy.foxglove.layout import TOPICS
from deploy.run.launcher import run_mission
from deploy.run.processes import free_port
from deploy.scenario import load_scenario

SCENARIO = "docking"
NOISE = 0.10  # the machine's run-to-run spread of a lockstep flight's speed, measured in the lockstep section
ROUNDS = 8  # each case flown this many times, interleaved, twice in each place of the order; its median compared
SHARE = 0.5  # of the lockstep section's flight: shorter flights, more rounds, each round nearer in time to itself


def _speed(r: dict[str, Any]) -> float:
    return r["sim_s"] / (r["wall_s"] - r["startup_s"])


def _watch(url: str, stop: threading.Event, seen: dict[str, int], topics: tuple[str, ...] | None) -> None:
    """Subscribe to ``topics`` (None: every channel) and count what arrives, until the flight ends."""
    from websockets.exceptions import ConnectionClosed

    async def run() -> None:
        ws = await client.connect(url, 120.0)
        async with ws:
            _info, found = await client.channels(ws, {"/scene", *(topics or ())}, 120.0)
            with contextlib.suppress(TimeoutError, ConnectionClosed):  # the flight is over: nothing, or closed
                async for topic, _t, _payload in client.subscribe(ws, found, sorted(topics or found), 2.0):
                    seen[topic] = seen.get(topic, 0) + 1
                    if stop.is_set():
                        return

    asyncio.run(run())


def _flight(s, sz: Sizes, runs_dir: Path, case: str, topics: tuple[str, ...] | None,
            seen: dict[str, int] | None) -> dict[str, Any]:
    """One flight: without the bridge (case "off"), with it and nobody connected ("alone"), or with a client on
    ``topics`` (None: every channel) counting what it receives into ``seen``."""
    if case == "off":
        return run_mission(s, duration_s=SHARE * sz.lockstep_s, runs_dir=runs_dir / "foxglove-off")
    port, stop = free_port(), threading.Event()
    watcher = None
    if seen is not None:
        watcher = threading.Thread(target=_watch, args=(f"ws://127.0.0.1:{port}", stop, seen, topics), daemon=True)
        watcher.start()
    try:
        return run_mission(s, duration_s=SHARE * sz.lockstep_s, runs_dir=runs_dir / f"foxglove-{case}",
                           foxglove=("127.0.0.1", port))
    finally:
        stop.set()
        if watcher is not None:
            watcher.join(timeout=10)


def foxglove_bench(sz: Sizes, say: Say, runs_dir: Path) -> dict[str, Any]:
    s = load_scenario(SCENARIO)
    out: dict[str, Any] = {"scenario": SCENARIO, "sim_s": SHARE * sz.lockstep_s, "rounds": ROUNDS}
    cases = {"off": None, "alone": None, "layout": TOPICS, "watched": None}
    speeds: dict[str, list[float]] = {case: [] for case in cases}
    shares: dict[str, list[float]] = {case: [] for case in cases}
    last: dict[str, dict[str, Any]] = {}
    seen: dict[str, dict[str, int]] = {}
    # The cases interleaved, round after round, the order rotated each round (each case as often in each place): this
    # machine's speed drifts by more than the effect between two flights minutes apart (measured: the flight
    # without the bridge from 4.4 to 10.9× within ten minutes, every service's CPU time 1.5× in the slow ones)
    order = list(cases.items())
    for i in range(ROUNDS):
        for case, topics in order[i % len(order):] + order[: i % len(order)]:
            say(f"round {i + 1}/{ROUNDS}: {case}")
            seen[case] = {}
            watching = case in ("layout", "watched")
            last[case] = r = _flight(s, sz, runs_dir / f"round-{i}", case, topics, seen[case] if watching else None)
            speeds[case].append(_speed(r))
            cpu = r["cpu_flight_s"]  # each process's CPU time from its ready to its stop
            shares[case].append(cpu.get("foxglove_bridge", 0.0) / sum(cpu.values()))
    for case in cases:
        r = last[case]
        ratios = [x / off for x, off in zip(speeds[case], speeds["off"], strict=True)]
        out[case] = {"speed_x": statistics.median(speeds[case]), "speeds_x": speeds[case],
                     "ratio_to_off": statistics.median(ratios), "ratios_to_off": ratios,
                     "bridge_cpu_share": statistics.median(shares[case]), "wall_s": r["wall_s"],
                     "foxglove": r.get("foxglove")}
    out["received"] = {case: seen[case] for case in ("layout", "watched")}
    for case in ("alone", "layout", "watched"):
        out[f"loss_{case}"] = 1 - out[case]["ratio_to_off"]
    out["target"] = {"what": "lockstep speed with the bridge and a client on the layout's channels, lost against "
                             f"without it in the same round (median), within the machine's noise ({NOISE:.0%})",
                     "value": out["loss_layout"], "limit": NOISE, "met": out["loss_layout"] <= NOISE}
    return out


def foxglove_table(r: dict[str, Any]) -> tuple[str, list[str], list[str]]:
    rows = []
    rounds = r.get("rounds", 1)
    for name, what in (("off", "no bridge"), ("alone", "the bridge, no client"),
                       ("layout", "the bridge, a client on the layout's channels"),
                       ("watched", "the bridge, a client on every channel")):
        c = r[name]
        fx = c["foxglove"] or {}
        each = ", ".join(fmt(x, ".1f") for x in c.get("speeds_x", [c["speed_x"]]))
        ratio = "—" if name == "off" or "ratio_to_off" not in c else fmt(c["ratio_to_off"], ".2f")
        share = "—" if name == "off" or "bridge_cpu_share" not in c else f"{c['bridge_cpu_share']:.1%}"
        rows.append([what, fmt(c["speed_x"], ".1f"), each, ratio, share, fmt(c["wall_s"], ".1f"),
                     str(fx.get("scene", {}).get("updates", "—")),
                     str(fx.get("skipped", {}).get("estimate", 0)) if fx else "—",
                     str(sum(fx.get("thinned", {}).values())) if fx else "—"])
    got = r["received"]["watched"]
    after = ["", f"On every channel the client received {sum(got.values())} messages on {len(got)} channels "
             f"({got.get('/scene', 0)} scene updates, {got.get('/estimate', 0)} estimates). Speed lost to the bridge, "
             "against the flight without it in the same round (median): "
             f"{r['loss_alone']:+.1%} alone, {r['loss_layout']:+.1%} with the layout's channels watched (the scene, "
             f"the telemetry, the truth's downlink), {r['loss_watched']:+.1%} with every channel watched: each "
             "per-step stream watched is one more delivery for its publisher on every step.", "",
             f"The medians of the speeds alone say {1 - r['layout']['speed_x'] / r['off']['speed_x']:+.1%} for the "
             f"layout's channels: the flight without the bridge itself ran at {min(r['off']['speeds_x']):.1f}–"
             f"{max(r['off']['speeds_x']):.1f}× here, a spread larger than the effect, so neither figure is finer "
             "than this machine's noise. The bridge's share of the vehicle's CPU, which the drift does not move, "
             f"was {r['layout']['bridge_cpu_share']:.1%} with the layout's channels watched: on two saturated cores "
             "the flight loses about that, and its publishers' deliveries to the bridge besides.", "",
             f"**target**: {r['target']['what']}: {r['target']['value']:+.1%} — "
             f"{'met' if r['target']['met'] else '**not met**'}"]
    return (f"`adpdock run {r['scenario']} --foxglove` in lockstep, {r['sim_s']:g} s simulated, on this 2-core "
            f"machine, each case flown {rounds} times, interleaved (each flight's speed against the same round's "
            "flight without the bridge, the median of those ratios compared; the bridge's CPU share is of all the "
            "vehicle's processes' CPU time in the same flight, start-up left out; the last round's wall "
            "time and counts shown). The bridge draws the scene from the downlink streams at 10 Hz simulated (the "
            "controller's telemetry, the plant's truth/downlink); it takes a per-step stream in only while a client "
            "watches it, and Zenoh then thins it to 50 a wall-clock second before it reaches the process.",
            table(["flight", "speed [× real time], median", "each round", "to no bridge, same round (median)",
                   "the bridge's CPU share (median)", "wall [s]", "scene updates",
                   "estimate steps not taken in", "messages not sent on"], rows), after)


FOXGLOVE = Section("foxglove", foxglove_bench, foxglove_table)
