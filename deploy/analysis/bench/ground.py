"""The ground link under attack: docking in real time with the MAVLink bridge, beside a quiet ground station and
beside one that floods the bridge with well-formed hostile messages at 10,000 a second (PARAM_SET with NaN, ±inf,
huge and negative values and an unknown name, COMMAND_LONG with NaN parameters and unknown ids), the two
alternated over ``Sizes.flood_rounds`` rounds. The same seeds, one after the other, on this machine's two cores:
the control loop's latency and deadline misses with and without the flood (every round's steps pooled, and each
round's p99 apart), what the bridge refused and dropped, and whether every parameter stayed its own.

One pair is not a measurement here: the quiet run's own p99 moved 1.4-2.6 ms between runs minutes apart on this
machine, more than the 20 % the target allows, so the target is judged on the pooled steps of alternated rounds."""

from __future__ import annotations

import math
import os
import socket
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from deploy.analysis.bench.common import Say, Section, Sizes, fmt, table, target
from deploy.run.ground import latency_ms_text, latency_stats
from deploy.run.launcher import run_mission
from deploy.scenario import load_scenario
from deploy.scenario.configs import parameter_specs

FLOOD_PER_S = 10_000  # the flood
BURST = 100  # messages sent together, every BURST / FLOOD_PER_S seconds
P99_GROWTH = 0.2  # the target: the flooded p99 within this share of the quiet run's (this machine's noise)
HOSTILE_VALUES = (math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, -1.0)


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _send_hostile(mav: Any, sysid: int, i: int) -> None:
    """The i-th hostile message: none of them is a value or a command the bridge may act on."""
    kind, value = i % 4, HOSTILE_VALUES[(i // 4) % len(HOSTILE_VALUES)]
    if kind == 0:
        mav.param_set_send(sysid, 1, b"CTL_THR_LIM", value, mavlink.MAV_PARAM_TYPE_REAL32)
    elif kind == 1:
        mav.param_set_send(sysid, 1, b"NO_SUCH_PARAM", 1.0, mavlink.MAV_PARAM_TYPE_REAL32)
    elif kind == 2:
        mav.command_long_send(sysid, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, math.nan, math.nan, 0, 0, 0, 0, 0)
    else:
        mav.command_long_send(sysid, 1, 65000, 0, math.nan, 0, 0, 0, 0, 0, 0)


class Ground(threading.Thread):
    """A pymavlink ground station on udpin: it waits for the bridge's first message (that is how a UDP ground
    learns where the vehicle is), then floods it, or only listens."""

    def __init__(self, port: int, sysid: int, flood: bool) -> None:
        super().__init__(daemon=True)
        self.link = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
        self.sysid, self.flood = sysid, flood
        self.stop = threading.Event()
        self.sent, self.flood_s = 0, 0.0

    def run(self) -> None:
        # The flood stands for one from off board: on a vehicle only receiving it costs the flight computer. Here
        # the sender shares the two cores, so it runs idle-class (this thread only) and its own CPU is not what
        # the flight services must yield to; the rate it reached is reported. (Kept to the bridge's core as well,
        # it reached only 8,300 a second: not the flood asked.)
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        while not self.stop.is_set() and self.link.recv_match(blocking=True, timeout=0.2) is None:
            pass
        start = time.monotonic()
        while not self.stop.is_set():
            while self.link.recv_match(blocking=False) is not None:
                pass  # what the bridge says back, so that nothing piles up
            if self.flood:
                for _ in range(BURST):
                    _send_hostile(self.link.mav, self.sysid, self.sent)
                    self.sent += 1
            due = start + (self.sent if self.flood else 0) / FLOOD_PER_S
            self.stop.wait(max(0.0, due - time.monotonic()) if self.flood else 0.01)
        self.flood_s = time.monotonic() - start
        self.link.close()


def mavlink_flood(sz: Sizes, say: Say, runs_dir: Path) -> dict[str, Any]:
    s = load_scenario("docking")
    specs = parameter_specs(s)
    ranges, start = {p.name: (p.minimum, p.maximum) for p in specs}, {p.name: p.value for p in specs}
    runs: dict[str, list[dict[str, Any]]] = {"quiet": [], "flood": []}
    for i in range(sz.flood_rounds):
        for name, flood in (("quiet", False), ("flood", True)):
            say(f"round {i + 1} of {sz.flood_rounds}: real time with the MAVLink bridge for {sz.realtime_s:g} s, "
                f"ground {name}")
            port = _free_udp_port()
            ground = Ground(port, s.mavlink.system_id, flood)
            ground.start()
            try:
                r = run_mission(s, duration_s=sz.realtime_s, realtime=True, mavlink=f"udpout:127.0.0.1:{port}",
                                runs_dir=runs_dir)
            finally:
                ground.stop.set()
                ground.join(timeout=10)
            runs[name].append({"latency": np.load(Path(r["run_dir"]) / "record.npz")["latency"],
                               "sent": ground.sent, "flood_s": ground.flood_s, "mavlink": r["mavlink"] or {},
                               "restarts": len(r["restarts"].get("mavlink_bridge", [])), "params": r["params"] or {}})
    rows = {name: _pooled(each, s.dt, ranges, start) for name, each in runs.items()}
    quiet, flooded = rows["quiet"], rows["flood"]
    growth = _growth(quiet, flooded)
    rounds = []
    for quiet_run, flood_run in zip(runs["quiet"], runs["flood"], strict=True):
        q, f = latency_stats(quiet_run["latency"], s.dt), latency_stats(flood_run["latency"], s.dt)
        rounds.append({"quiet_p99_ms": q["latency_ms_p99"], "flood_p99_ms": f["latency_ms_p99"],
                       "flood_misses": f["deadline_misses"], "p99_growth": _growth(q, f)})
    return {"rows": rows, "rounds": rounds, "p99_growth": growth,
            "target": {"what": f"under the flood no deadline missed and p99 within {P99_GROWTH:.0%} of the quiet "
                               f"runs' (share grown; the steps of {sz.flood_rounds} alternated rounds pooled)",
                       "value": growth, "limit": P99_GROWTH,
                       "met": flooded["deadline_misses"] == 0 and growth <= P99_GROWTH}}


def _growth(quiet: dict[str, Any], flooded: dict[str, Any]) -> float:
    """The flooded p99's share grown over the quiet one's."""
    return flooded["latency_ms_p99"] / quiet["latency_ms_p99"] - 1.0


def _pooled(runs: list[dict[str, Any]], dt: float, ranges: dict[str, tuple[float, float]],
            start: dict[str, float]) -> dict[str, Any]:
    """One ground's runs as one: latency over all their steps, the bridge's counts and the messages sent summed,
    every parameter judged in every run."""
    mavlink: Counter[str] = Counter()
    for run in runs:
        mavlink.update(run["mavlink"])  # adds, and keeps the counts that are 0
    sent, flood_s = sum(r["sent"] for r in runs), sum(r["flood_s"] for r in runs)
    return {**latency_stats(np.concatenate([r["latency"] for r in runs]), dt), "runs": len(runs),
            "sent": sent, "sent_per_s": sent / flood_s if sent else 0.0, "mavlink": dict(mavlink),
            "bridge_restarts": sum(r["restarts"] for r in runs),
            "params_in_range": all(ranges[n][0] <= v <= ranges[n][1] for r in runs for n, v in r["params"].items()),
            "params_changed": sorted({n for r in runs for n, v in r["params"].items() if v != start[n]})}


def mavlink_flood_table(r: dict[str, Any]) -> tuple[str, list[str], list[str]]:
    rows = []
    for name, row in r["rows"].items():
        m = row["mavlink"] or {}
        rows.append([name, f"{row['sent']:,} ({row['sent_per_s']:,.0f}/s)", str(row["steps"]),
                     latency_ms_text(row, "p50", ".3g"), latency_ms_text(row, "p99", ".3g"),
                     f"{fmt(row.get('latency_ms_max'))} ms", str(row["deadline_misses"]),
                     f"{m.get('param_refused', 0):,} / {m.get('param_rate_limited', 0):,} / "
                     f"{m.get('command_denied', 0):,}",
                     "yes" if row["params_in_range"] and not row["params_changed"] else
                     f"NO: {', '.join(row['params_changed'])}", str(row["bridge_restarts"])])
    return ("Docking in real time at 100 Hz with the MAVLink bridge, beside a quiet ground station and beside one "
            f"flooding the bridge with hostile messages ({FLOOD_PER_S:,} a second asked), alternated over "
            f"{len(r.get('rounds', [])) or 1} rounds on this machine's 2 cores, each ground's steps pooled. Latency: "
            "measurement to command held, every step, a miss counted as the deadline.",
            table(["ground", "hostile messages sent", "steps", "p50", "p99", "max", "deadline misses",
                   "PARAM_SET refused / rate-limited / commands denied", "every parameter as it was",
                   "bridge restarts"], rows),
            ["", f"p99 flooded against quiet, every round's steps pooled: {r['p99_growth']:+.1%}; round by round "
                 + ", ".join(f"{x['p99_growth']:+.0%} ({x['flood_p99_ms']:.2f} against {x['quiet_p99_ms']:.2f} ms)"
                             for x in r.get("rounds", [])) + ".", "", target(r["target"])])


MAVLINK_FLOOD = Section("mavlink_flood", mavlink_flood, mavlink_flood_table)
