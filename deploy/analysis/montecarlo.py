"""``adpdock montecarlo``: one scenario flown many times with dispersed seeds, initial states and sensor noise.

Each run is the in-process mission (the same cores the bus services run, in lockstep, bit for bit what the
bus gives), so a campaign spreads over the machine's cores with one worker process per core. Run i's
dispersion is drawn from the campaign seed and i alone, so any run can be flown again by itself
(``--seed S --run I``) and gives the same numbers. The campaign folder keeps every run's seed, dispersion and
result (campaign.json).
"""

from __future__ import annotations

import json
import multiprocessing
import os
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from deploy.scenario import Scenario, ScenarioError, derive, scenario_from_json, scenario_json

STATISTICS = ("gain_error", "final_error", "delta_v", "docked_at_s")


@dataclass(frozen=True)
class Spread:
    """How widely runs are dispersed around the scenario: 1σ per initial position and velocity axis (scenario
    units) and the range sensor σ is scaled within (uniform)."""

    position_sigma: float
    velocity_sigma: float
    noise_scale: tuple[float, float] = (0.5, 2.0)


def default_spread(s: Scenario) -> Spread:
    """5 % of the initial range per position axis; velocity that would cover as much in the learning window."""
    r0 = float(np.linalg.norm(s.x0[:3]))
    return Spread(position_sigma=0.05 * r0, velocity_sigma=0.05 * r0 / s.learning.duration_s)


def dispersion(s: Scenario, seed: int, index: int, spread: Spread) -> dict[str, Any]:
    """Run ``index``'s changes to the scenario (dotted keys), drawn from (seed, index) alone."""
    rng = np.random.default_rng([seed, index])
    x0 = s.x0 + np.concatenate([rng.normal(0.0, spread.position_sigma, 3), rng.normal(0.0, spread.velocity_sigma, 3)])
    lo, hi = spread.noise_scale
    return {"plant.initial_state": [float(a) for a in x0],
            "sensor.sigma": float(s.sensor.sigma * rng.uniform(lo, hi)),
            "sensor.seed": int(rng.integers(0, 2**31)),
            "learning.seed": int(rng.integers(0, 2**31))}


def fly_one(table_json: str, changes: dict[str, Any]) -> dict[str, Any]:
    """One run (in a worker process): the scenario with ``changes``, flown in-process; its figures."""
    from deploy.analysis.closed_loop import fly_mission

    s = derive(scenario_from_json(table_json, "the campaign"), changes)
    start = time.perf_counter()
    r = fly_mission(s)
    rel = r["relative_errors"]
    return {"success": bool(r["docked"] and r["passed"]), "docked": r["docked"], "docked_at_s": r["docked_at_s"],
            "gain_error": None if rel is None else max(rel["K"], rel["L"]),
            "relative_errors": rel, "fidelity": r["fidelity"], "final_error": r["final_tracking_error"],
            "delta_v": r["delta_v"],
            "mode": r["mode"], "wall_s": time.perf_counter() - start}


def statistics(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Success rate, and per statistic the median and 95th percentile over the runs where it is defined."""
    out: dict[str, Any] = {"success_rate": float(np.mean([r["success"] for r in results])) if results else 0.0}
    for name in STATISTICS:
        values = [r[name] for r in results if r[name] is not None]
        out[name] = {"median": float(np.median(values)) if values else None,
                     "p95": float(np.percentile(values, 95)) if values else None, "defined_in": len(values)}
    return out


def campaign(s: Scenario, runs: int, seed: int, spread: Spread, *, only: int | None = None,
             workers: int | None = None, out_dir: Path | None = None,
             on_progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Fly ``runs`` dispersed runs (or run ``only`` alone) over ``workers`` processes (default: every core)."""
    from deploy.analysis.closed_loop import needs_bus

    if needs_bus(s):
        raise ScenarioError(f"scenario {s.name} injects {needs_bus(s)}, which needs the services on the bus; a "
                            "Monte Carlo campaign flies in-process: choose a scenario with world faults only")
    indices = [only] if only is not None else list(range(runs))
    changes = {i: dispersion(s, seed, i, spread) for i in indices}
    table = scenario_json(s)
    for i in indices:
        derive(s, changes[i])  # a dispersion the scenario cannot take is said here, before any worker starts
    say = on_progress or (lambda _text: None)
    results: dict[int, dict[str, Any]] = {}
    workers = min(workers or os.cpu_count() or 1, len(indices))
    start = time.perf_counter()
    # spawn: a worker starts clean (no threads or sessions of this process are copied into it)
    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(fly_one, table, changes[i]): i for i in indices}
        for done, future in enumerate(as_completed(futures), 1):
            results[futures[future]] = future.result()
            ok = sum(r["success"] for r in results.values())
            say(f"{done}/{len(indices)} runs, {ok} docked ({workers} workers)")
    per_run = [{"index": i, "seed": seed, "dispersion": changes[i], **results[i]} for i in indices]
    report = {"scenario": s.name, "seed": seed, "count": len(per_run), "workers": workers,
              "spread": asdict(spread), "runs": per_run, **statistics([results[i] for i in indices]),
              "wall_s": time.perf_counter() - start}
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "scenario.json").write_text(table)
        (out_dir / "campaign.json").write_text(json.dumps(report, indent=1))
        report["folder"] = str(out_dir)
    return report
