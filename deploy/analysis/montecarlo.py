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

STATISTICS = ("gain_error", "learned_rel_fro", "final_error", "delta_v", "docked_at_s")


@dataclass(frozen=True)
class Spread:
    """How widely runs are dispersed around the scenario: 1σ per initial position and velocity axis (scenario
    units) and the range sensor σ is scaled within (uniform)."""

    position_sigma: float
    velocity_sigma: float
    noise_scale: tuple[float, float] = (0.5, 2.0)


@dataclass(frozen=True)
class Wide:
    """Issue 15's wide campaign: every run a different mission, not a perturbation of one. Drawn log-uniformly:
    the start range along the scenario's start direction, R (a factor over four decades), the unknown disturbance D
    (a factor of 0.1–10) and the sensor σ; the sensor rate uniformly from the whole divisors of the scenario's sample
    rate within ``rate_hz`` (the sensor measures every whole number of plant steps: on a 20 Hz scenario 1–20 Hz, as
    50 Hz would need a 100 Hz plant). Lengths in metres, converted by the scenario's units. What the mission's
    designer would change with them changes too: the run's length with the loop's speed, and the controller's
    SAFE limit with the sensor's period."""

    range_m: tuple[float, float] = (30.0, 300.0)
    r_decades: tuple[float, float] = (-2.0, 2.0)
    disturbance_scale: tuple[float, float] = (0.1, 10.0)
    sigma_m: tuple[float, float] = (0.001, 0.1)
    rate_hz: tuple[float, float] = (1.0, 50.0)


LEARNED_WITHIN = 0.01  # a run learned when its learned K and L are each within this relative Frobenius error


def default_spread(s: Scenario) -> Spread:
    """5 % of the initial range per position axis; velocity that would cover as much in the learning window."""
    r0 = float(np.linalg.norm(s.x0[:3]))
    return Spread(position_sigma=0.05 * r0, velocity_sigma=0.05 * r0 / s.learning.duration_s)


def dispersion(s: Scenario, seed: int, index: int, spread: Spread | Wide) -> dict[str, Any]:
    """Run ``index``'s changes to the scenario (dotted keys), drawn from (seed, index) alone."""
    rng = np.random.default_rng([seed, index])
    if isinstance(spread, Wide):
        return wide_dispersion(s, rng, spread)
    x0 = s.x0 + np.concatenate([rng.normal(0.0, spread.position_sigma, 3), rng.normal(0.0, spread.velocity_sigma, 3)])
    lo, hi = spread.noise_scale
    return {"plant.initial_state": [float(a) for a in x0],
            "sensor.sigma": float(s.sensor.sigma * rng.uniform(lo, hi)),
            "sensor.seed": int(rng.integers(0, 2**31)),
            "learning.seed": int(rng.integers(0, 2**31))}


def wide_dispersion(s: Scenario, rng: np.random.Generator, w: Wide) -> dict[str, Any]:
    def log_uniform(bounds: tuple[float, float]) -> float:
        return float(np.exp(rng.uniform(np.log(bounds[0]), np.log(bounds[1]))))

    m = s.units.length_m  # metres per scenario length unit
    r0 = s.x0[:3]
    start = r0 / np.linalg.norm(r0) * log_uniform(w.range_m) / m
    sample = s.learning.sample_rate_hz
    rates = [sample / k for k in range(1, int(sample) + 1)
             if float(sample / k).is_integer() and w.rate_hz[0] <= sample / k <= w.rate_hz[1]]
    r_factor = 10.0 ** rng.uniform(*w.r_decades)
    rate = float(rates[rng.integers(len(rates))])
    return {"plant.initial_state": [float(a) for a in np.concatenate([start, s.x0[3:]])],
            "cost.R": (s.R * r_factor).tolist(),
            # A costlier thrust is a slower loop: the bandwidth of an LQR double integrator goes as (Q/R)^¼, so the
            # mission is given that much longer to dock (never less than the scenario's own time).
            "run.duration_s": s.run.duration_s * max(1.0, r_factor**0.25),
            # SAFE after a few sensor periods with no measurement, as the scenario's own limit is for its own rate
            "controller.stale_s": max(s.controller.stale_s, 5.0 / rate),
            "model.D": (s.D * log_uniform(w.disturbance_scale)).tolist(),
            "sensor.sigma": log_uniform(w.sigma_m) / m,
            "sensor.rate_hz": rate,
            "sensor.seed": int(rng.integers(0, 2**31)),
            "learning.seed": int(rng.integers(0, 2**31))}


def failure_cause(r: dict[str, Any], learned: float | None) -> str | None:
    """Why a run failed, in a few words that group (None: docked, every expectation met, learned within
    LEARNED_WITHIN)."""
    refused = [e for e in r["events"] if "learning refused" in e]
    if refused:
        return "learning refused: " + refused[0].split("learning refused: ", 1)[1].split(":")[0]
    if "optimum" in r["fidelity"]["why"]:  # nothing to judge the gains against (e.g. the ARE's solver failed)
        return f"no optimum to judge by: {r['fidelity']['why']['optimum'][:80]}"
    if learned is None:
        return "nothing learned"
    if not r["docked"]:
        return f"not docked (mode {r['mode']})"
    failed = [e["name"] for e in r["expectations"] if not e["passed"]]
    if failed:
        return f"expectation failed: {failed[0]}"
    if learned > LEARNED_WITHIN:
        return f"learned gains beyond {100 * LEARNED_WITHIN:g} % of the optimum"
    return None


def fly_one(table_json: str, changes: dict[str, Any]) -> dict[str, Any]:
    """One run (in a worker process): the scenario with ``changes``, flown in-process; its figures."""
    from deploy.analysis.closed_loop import fly_mission

    s = derive(scenario_from_json(table_json, "the campaign"), changes)
    start = time.perf_counter()
    r = fly_mission(s)
    rel = r["relative_errors"]
    f = r["fidelity"]["learned"]
    learned = None if f is None else max(f["K_rel_fro"], f["L_rel_fro"])
    return {"success": bool(r["docked"] and r["passed"]), "docked": r["docked"], "docked_at_s": r["docked_at_s"],
            "gain_error": None if rel is None else max(rel["K"], rel["L"]), "learned_rel_fro": learned,
            "cause": failure_cause(r, learned),
            "relative_errors": rel, "fidelity": r["fidelity"], "final_error": r["final_tracking_error"],
            "delta_v": r["delta_v"],
            "mode": r["mode"], "wall_s": time.perf_counter() - start}


def statistics(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Success rate, and per statistic the median and 95th percentile over the runs where it is defined."""
    out: dict[str, Any] = {"success_rate": float(np.mean([r["success"] for r in results])) if results else 0.0,
                           "learned_and_docked_rate": float(np.mean([r["cause"] is None for r in results]))
                           if results else 0.0}
    causes = [r["cause"] for r in results if r["cause"] is not None]
    out["failures"] = {c: causes.count(c) for c in sorted(set(causes), key=lambda c: (-causes.count(c), c))}
    for name in STATISTICS:
        values = [r[name] for r in results if r[name] is not None]
        out[name] = {"median": float(np.median(values)) if values else None,
                     "p95": float(np.percentile(values, 95)) if values else None, "defined_in": len(values)}
    return out


def campaign(s: Scenario, runs: int, seed: int, spread: Spread | Wide, *, only: int | None = None,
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
              "spread": {"kind": "wide" if isinstance(spread, Wide) else "around", **asdict(spread)},
              "runs": per_run, **statistics([results[i] for i in indices]),
              "wall_s": time.perf_counter() - start}
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "scenario.json").write_text(table)
        (out_dir / "campaign.json").write_text(json.dumps(report, indent=1))
        report["folder"] = str(out_dir)
    return report
