"""The campaign section: ``adpdock montecarlo`` on its engine (an embedded Dask cluster on this machine). The same
in-process docking campaign with one worker and with two: runs per second and their ratio; and what the engine
costs per run, beside a run's own time (measured inside the worker): the wall time from the cluster being up to
the last result, less the runs' own time, per run. Starting the cluster is a fixed cost, reported apart."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from deploy.analysis.bench.common import Say, Section, Sizes, fmt, table, target
from deploy.analysis.montecarlo import Folder, around, fly, plan
from deploy.scenario import load_scenario, scenario_json

SPEEDUP = 1.7  # the targets: two workers at least 1.7 times one, on 2 cores ...
OVERHEAD = 0.05  # ... and the engine's cost per run at most 5 % of a docking run's own time
SCENARIO = "docking"


def _campaign(runs: int, workers: int, folder: Path, say: Say) -> dict[str, Any]:
    s = load_scenario(SCENARIO)
    f = Folder(folder)
    f.write_plan(plan(s, runs, 1, around(s)), scenario_json(s))
    up: list[float] = []
    start = time.perf_counter()
    report = fly(f, workers=workers, on_progress=lambda p: say(f"{workers} worker(s): {p.text()}"),
                 on_start=lambda _n: up.append(time.perf_counter()))
    end = time.perf_counter()
    own = np.array([r["wall_s"] for r in report["runs"]])
    flying = end - up[0]  # the cluster up to the report written
    return {"workers": workers, "runs": runs, "wall_s": end - start, "startup_s": up[0] - start,
            "flying_s": flying, "runs_per_s": runs / flying, "run_s_median": float(np.median(own)),
            "run_s_sum": float(own.sum()), "success_rate": report["success_rate"],
            # one worker flies the runs one after another: what the flying time holds beyond them is the engine's
            "overhead_per_run_s": float(flying - own.sum()) / runs if workers == 1 else None}


def campaign_bench(sz: Sizes, say: Say, runs_dir: Path) -> dict[str, Any]:
    one = _campaign(sz.campaign_runs, 1, runs_dir / "campaign-1", say)
    two = _campaign(sz.campaign_runs, 2, runs_dir / "campaign-2", say)
    ratio = float(two["runs_per_s"] / one["runs_per_s"])
    overhead = float(one["overhead_per_run_s"] / one["run_s_median"])
    return {"scenario": SCENARIO, "one": one, "two": two, "speedup": ratio, "overhead_fraction": overhead,
            "targets": [
                {"what": f"runs per second, two workers over one (in-process {SCENARIO}) ≥ {SPEEDUP:g}",
                 "value": ratio, "limit": SPEEDUP, "met": ratio >= SPEEDUP},
                {"what": f"the engine's time per run over a {SCENARIO} run's own time ≤ {OVERHEAD:.0%}",
                 "value": overhead, "limit": OVERHEAD, "met": overhead <= OVERHEAD}]}


def campaign_table(r: dict[str, Any]) -> tuple[str, list[str], list[str]]:
    rows = [[str(c["workers"]), str(c["runs"]), fmt(c["startup_s"], ".2f"), fmt(c["flying_s"], ".1f"),
             fmt(c["runs_per_s"], ".3f"), fmt(c["run_s_median"], ".2f"), f"{100 * c['success_rate']:.0f} %"]
            for c in (r["one"], r["two"])]
    one = r["one"]
    after = ["", f"Two workers fly {r['speedup']:.2f}× the runs per second of one. With one worker the runs fly one "
             f"after another: {one['flying_s']:.1f} s from the cluster being up to the report, of which the runs "
             f"themselves {one['run_s_sum']:.1f} s, so the engine costs {1e3 * one['overhead_per_run_s']:.0f} ms a run "
             f"({r['overhead_fraction']:.1%} of a run's {one['run_s_median']:.2f} s; it includes writing each run to "
             "the folder and the final table and figure). Starting the embedded cluster is a fixed "
             f"{one['startup_s']:.1f} s.", *(line for t in r["targets"] for line in ("", target(t)))]
    return (f"`adpdock montecarlo {r['scenario']}` in-process on the embedded Dask cluster of this 2-core machine, "
            "the same seeded runs with one worker and with two.",
            table(["workers", "runs", "cluster start [s]", "flying [s]", "runs/s", "run, median [s]", "success"],
                  rows), after)


CAMPAIGN = Section("campaign", campaign_bench, campaign_table)
