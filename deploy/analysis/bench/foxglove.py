"""The foxglove section: what the live view costs the flight. The same lockstep docking flight on the bus three
times: without the Foxglove bridge, with it, and with it and a client subscribed to every channel it serves
(``deploy/foxglove/client.py``, the protocol Foxglove speaks); the flight's speed (simulated seconds per wall
second, start-up left out) in each, and what the bridge served, thinned and dropped."""

from __future__ import annotations

import asyncio
import threading
from pathlib import Path
from typing import Any

from deploy.analysis.bench.common import Say, Section, Sizes, fmt, table
from deploy.foxglove import client
from deploy.run.launcher import run_mission
from deploy.run.processes import free_port
from deploy.scenario import load_scenario

SCENARIO = "docking"
NOISE = 0.10  # the machine's run-to-run spread of a lockstep flight's speed, measured in the lockstep section


def _speed(r: dict[str, Any]) -> float:
    return r["sim_s"] / (r["wall_s"] - r["startup_s"])


def _watch(url: str, stop: threading.Event, seen: dict[str, int]) -> None:
    """Subscribe to every channel and count what arrives, until the flight ends."""
    async def run() -> None:
        ws = await client.connect(url, 120.0)
        async with ws:
            _info, found = await client.channels(ws, {"/scene"}, 120.0)
            try:
                async for topic, _t, _payload in client.subscribe(ws, found, sorted(found), 2.0):
                    seen[topic] = seen.get(topic, 0) + 1
                    if stop.is_set():
                        return
            except TimeoutError:
                return  # nothing for 2 s: the flight is over

    asyncio.run(run())


def foxglove_bench(sz: Sizes, say: Say, runs_dir: Path) -> dict[str, Any]:
    s = load_scenario(SCENARIO)
    out: dict[str, Any] = {"scenario": SCENARIO, "sim_s": sz.lockstep_s}
    say("without the bridge")
    plain = run_mission(s, duration_s=sz.lockstep_s, runs_dir=runs_dir / "foxglove-off")
    say("with the bridge, nobody connected")
    alone = run_mission(s, duration_s=sz.lockstep_s, runs_dir=runs_dir / "foxglove-alone",
                        foxglove=("127.0.0.1", free_port()))
    say("with the bridge and a client subscribed to everything")
    port, stop, seen = free_port(), threading.Event(), {}
    watcher = threading.Thread(target=_watch, args=(f"ws://127.0.0.1:{port}", stop, seen), daemon=True)
    watcher.start()
    try:
        watched = run_mission(s, duration_s=sz.lockstep_s, runs_dir=runs_dir / "foxglove-watched",
                              foxglove=("127.0.0.1", port))
    finally:
        stop.set()
        watcher.join(timeout=10)
    for name, r in (("off", plain), ("alone", alone), ("watched", watched)):
        out[name] = {"speed_x": _speed(r), "wall_s": r["wall_s"], "foxglove": r.get("foxglove")}
    out["received"] = seen
    out["loss_alone"] = 1 - out["alone"]["speed_x"] / out["off"]["speed_x"]
    out["loss_watched"] = 1 - out["watched"]["speed_x"] / out["off"]["speed_x"]
    out["target"] = {"what": "lockstep speed with the bridge and a client watching, lost against without it, within "
                             f"the machine's noise ({NOISE:.0%})", "value": out["loss_watched"], "limit": NOISE,
                     "met": out["loss_watched"] <= NOISE}
    return out


def foxglove_table(r: dict[str, Any]) -> tuple[str, list[str], list[str]]:
    rows = []
    for name, what in (("off", "no bridge"), ("alone", "the bridge, no client"),
                       ("watched", "the bridge, a client on every channel")):
        c = r[name]
        fx = c["foxglove"] or {}
        rows.append([what, fmt(c["speed_x"], ".1f"), fmt(c["wall_s"], ".1f"),
                     str(fx.get("scene", {}).get("updates", "—")), str(sum(fx.get("thinned", {}).values()))
                     if fx else "—", str(sum(fx.get("dropped", {}).values())) if fx else "—"])
    got = r["received"]
    after = ["", f"The client received {sum(got.values())} messages on {len(got)} channels "
             f"({got.get('/scene', 0)} scene updates, {got.get('/estimate', 0)} estimates). Speed lost to the bridge: "
             f"{r['loss_alone']:+.1%} alone, {r['loss_watched']:+.1%} watched.", "",
             f"**target**: {r['target']['what']}: {r['target']['value']:+.1%} — "
             f"{'met' if r['target']['met'] else '**not met**'}"]
    return (f"`adpdock run {r['scenario']} --foxglove` in lockstep, {r['sim_s']:g} s simulated, on this 2-core "
            "machine; the bridge thins each stream to 50 a wall-clock second and the scene to 20.",
            table(["flight", "speed [× real time]", "wall [s]", "scene updates", "thinned", "dropped"], rows), after)


FOXGLOVE = Section("foxglove", foxglove_bench, foxglove_table)
