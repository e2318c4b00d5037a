"""The foxglove section: what the live view costs the flight. The same lockstep docking flight on the bus three
times: without the Foxglove bridge, with it, and with it and a client subscribed to every channel it serves
(``deploy/foxglove/client.py``, the protocol Foxglove speaks); the flight's speed (simulated seconds per wall
second, start-up left out) in each, and what the bridge served, thinned and dropped."""

from __future__ import annotations

import asyncio
import contextlib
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


def foxglove_bench(sz: Sizes, say: Say, runs_dir: Path) -> dict[str, Any]:
    s = load_scenario(SCENARIO)
    out: dict[str, Any] = {"scenario": SCENARIO, "sim_s": sz.lockstep_s}
    say("without the bridge")
    plain = run_mission(s, duration_s=sz.lockstep_s, runs_dir=runs_dir / "foxglove-off")
    say("with the bridge, nobody connected")
    alone = run_mission(s, duration_s=sz.lockstep_s, runs_dir=runs_dir / "foxglove-alone",
                        foxglove=("127.0.0.1", free_port()))
    watched, seen = {}, {}
    for case, topics in (("layout", TOPICS), ("watched", None)):
        say(f"with the bridge and a client on {'the layout' if topics else 'every channel'}")
        port, stop = free_port(), threading.Event()
        seen[case] = {}
        watcher = threading.Thread(target=_watch, args=(f"ws://127.0.0.1:{port}", stop, seen[case], topics),
                                   daemon=True)
        watcher.start()
        try:
            watched[case] = run_mission(s, duration_s=sz.lockstep_s, runs_dir=runs_dir / f"foxglove-{case}",
                                        foxglove=("127.0.0.1", port))
        finally:
            stop.set()
            watcher.join(timeout=10)
    for name, r in (("off", plain), ("alone", alone), ("layout", watched["layout"]), ("watched", watched["watched"])):
        out[name] = {"speed_x": _speed(r), "wall_s": r["wall_s"], "foxglove": r.get("foxglove")}
    out["received"] = seen
    out["loss_alone"] = 1 - out["alone"]["speed_x"] / out["off"]["speed_x"]
    out["loss_layout"] = 1 - out["layout"]["speed_x"] / out["off"]["speed_x"]
    out["loss_watched"] = 1 - out["watched"]["speed_x"] / out["off"]["speed_x"]
    out["target"] = {"what": "lockstep speed with the bridge and a client on the layout's channels, lost against "
                             f"without it, within the machine's noise ({NOISE:.0%})", "value": out["loss_layout"],
                     "limit": NOISE, "met": out["loss_layout"] <= NOISE}
    return out


def foxglove_table(r: dict[str, Any]) -> tuple[str, list[str], list[str]]:
    rows = []
    for name, what in (("off", "no bridge"), ("alone", "the bridge, no client"),
                       ("layout", "the bridge, a client on the layout's channels"),
                       ("watched", "the bridge, a client on every channel")):
        c = r[name]
        fx = c["foxglove"] or {}
        rows.append([what, fmt(c["speed_x"], ".1f"), fmt(c["wall_s"], ".1f"),
                     str(fx.get("scene", {}).get("updates", "—")),
                     str(fx.get("skipped", {}).get("estimate", 0)) if fx else "—",
                     str(sum(fx.get("thinned", {}).values())) if fx else "—"])
    got = r["received"]["watched"]
    after = ["", f"On every channel the client received {sum(got.values())} messages on {len(got)} channels "
             f"({got.get('/scene', 0)} scene updates, {got.get('/estimate', 0)} estimates). Speed lost to the bridge: "
             f"{r['loss_alone']:+.1%} alone, {r['loss_layout']:+.1%} with the layout's channels watched (the scene, "
             f"the telemetry, the truth), {r['loss_watched']:+.1%} with every channel watched: each per-step stream "
             "watched is one more delivery for its publisher on every step.", "",
             f"**target**: {r['target']['what']}: {r['target']['value']:+.1%} — "
             f"{'met' if r['target']['met'] else '**not met**'}"]
    return (f"`adpdock run {r['scenario']} --foxglove` in lockstep, {r['sim_s']:g} s simulated, on this 2-core "
            "machine. The bridge draws the scene from the controller's 10 Hz telemetry; it takes a per-step stream "
            "in only while a client watches it (the truth while the scene is watched), and Zenoh then thins it to "
            "50 a wall-clock second before it reaches the process.",
            table(["flight", "speed [× real time]", "wall [s]", "scene updates", "estimate steps not taken in",
                   "messages not sent on"], rows), after)


FOXGLOVE = Section("foxglove", foxglove_bench, foxglove_table)
