"""The soak section (``adpdock bench --only soak``; not in ``--quick``): one long docking flight in lockstep over
the bus with the recorder on, every process's resident memory sampled as it flies. It passes when every process's
memory stays within 10 % of what it held one minute into the flight (its own baseline, the same run), the
recorder wrote every message the services published, and no service was restarted.

The flight is the docking scenario at a 10 Hz sample rate (learning intervals of two samples, so the learner
still has 300 rows): 20,000 simulated seconds are 200,000 steps, ~5 minutes here. At the scenario's own 100 Hz
they would be 2,000,000 steps and ~40 minutes; ``Sizes.soak_rate_hz`` sets it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from deploy.analysis.bench.common import Say, Section, Sizes, fmt, table, target
from deploy.run.launcher import run_mission
from deploy.scenario import load_scenario
from deploy.scenario.load import derive

FLAT = 0.10  # the target: resident memory within this share of its level one minute in
SETTLED_S = 60.0  # wall seconds of flight after which memory is judged
SAMPLE_S = 5.0  # wall seconds between memory samples


def memory_growth(samples: list[dict[str, Any]], settled_s: float) -> dict[str, dict[str, float]]:
    """Per process, from MemoryTrack's samples: its resident MB at the first sample ``settled_s`` into the flight
    (the baseline), at the last, the largest after the baseline, and the largest departure from the baseline
    as a share of it. A process with no sample after ``settled_s`` is left out."""
    later = [x for x in samples if x["wall_s"] >= settled_s]
    out: dict[str, dict[str, float]] = {}
    for name in later[0]["rss_mb"] if later else ():
        track = [x["rss_mb"][name] for x in later if name in x["rss_mb"]]
        base = track[0]
        out[name] = {"at_settled_mb": base, "last_mb": track[-1], "max_mb": max(track),
                     "departure": max(abs(mb - base) for mb in track) / base}
    return out


def recorded_vs_published(summary: dict[str, Any]) -> dict[str, dict[str, int]]:
    """Per stream: what every service published and what the recorder wrote. Heartbeats are left out: they go
    out from the liveliness thread, which counts no publishes."""
    published: dict[str, int] = {}
    for counts in summary["messages"].values():
        for stream, n in counts.items():
            published[stream] = published.get(stream, 0) + n
    recorded = {k: v for k, v in (summary["recorded"] or {}).items() if not k.startswith("heartbeat/")}
    return {stream: {"published": published.get(stream, 0), "recorded": recorded.get(stream, 0)}
            for stream in sorted(set(published) | set(recorded))}


def soak(sz: Sizes, say: Say, runs_dir: Path) -> dict[str, Any]:
    s = derive(load_scenario("docking"), {"learning.sample_rate_hz": sz.soak_rate_hz,
                                          "learning.interval_steps": max(1, round(20 * sz.soak_rate_hz / 100.0))})
    steps = round(sz.soak_s * sz.soak_rate_hz)
    say(f"docking at {sz.soak_rate_hz:g} Hz for {sz.soak_s:g} s simulated ({steps} steps) in lockstep, recorded")
    r = run_mission(s, duration_s=sz.soak_s, runs_dir=runs_dir, record=True, memory_every_s=SAMPLE_S,
                    on_progress=say)
    samples = json.loads((Path(r["run_dir"]) / "memory.json").read_text())
    growth = memory_growth(samples, SETTLED_S)
    streams = recorded_vs_published(r)
    lost = {k: v for k, v in streams.items() if v["recorded"] != v["published"]}
    worst = max(growth.values(), key=lambda g: g["departure"])["departure"] if growth else None
    restarts = sum(len(v) for v in r["restarts"].values())
    return {"scenario": s.name, "rate_hz": sz.soak_rate_hz, "simulated_s": r["sim_s"], "steps": steps,
            "wall_s": r["wall_s"], "x_realtime": r["sim_s"] / (r["wall_s"] - r["startup_s"]),
            "docked": r["docked"], "memory": growth, "samples": len(samples), "streams": streams,
            "restarts": restarts, "killed_at_stop": r["killed_at_stop"],
            "target": {"what": f"every process's memory within {FLAT:.0%} of its level {SETTLED_S:g} s into the "
                               "flight (largest departure)", "value": worst, "limit": FLAT,
                       "met": worst is not None and worst <= FLAT and r["sim_s"] >= sz.soak_s},
            "target_recorded": {"what": "messages published but not recorded (every stream)",
                                "value": sum(v["published"] - v["recorded"] for v in lost.values()), "limit": 0,
                                "met": not lost},
            "target_restarts": {"what": "services restarted", "value": restarts, "limit": 0, "met": restarts == 0}}


def soak_table(r: dict[str, Any]) -> tuple[str, list[str], list[str]]:
    rows = [[name, f"{g['at_settled_mb']:.1f}", f"{g['last_mb']:.1f}", f"{g['max_mb']:.1f}", f"{g['departure']:.1%}"]
            for name, g in sorted(r["memory"].items())]
    streams = [[stream, str(v["published"]), str(v["recorded"])] for stream, v in r["streams"].items()]
    after = ["", *table(["stream", "published", "recorded"], streams), "",
             f"Docked: {r['docked']}; restarts {r['restarts']}; killed at the stop: {r['killed_at_stop'] or 'none'}.",
             "", target(r["target"]), "", target(r["target_recorded"]), "", target(r["target_restarts"])]
    return (
        f"The {r['scenario']} scenario at {r['rate_hz']:g} Hz, {r['simulated_s']:g} s simulated ({r['steps']} "
        f"steps) in lockstep over the bus with the recorder on, {r['wall_s']:.0f} s of wall time "
        f"({fmt(r['x_realtime'], '.1f')}× real time). Each process's resident memory (VmRSS, {r['samples']} samples "
        f"every {SAMPLE_S:g} s) against its own level {SETTLED_S:g} s into the flight; "
        "ground is the launcher's session.",
        table(["process", f"MB at {SETTLED_S:g} s", "MB at the end", "largest MB", "largest departure"], rows), after)


SOAK = Section("soak", soak, soak_table, in_quick=False)
