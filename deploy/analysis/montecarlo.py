"""``adpdock montecarlo``: one scenario flown many times, each run dispersed, over a Dask cluster.

A run is the in-process mission (the same cores the bus services run, in lockstep, bit for bit what the bus
gives) or, with ``bus``, the flight software itself: every service a process on the worker, on its own ports
under its own key namespace, into its own run folder, so bus and process faults can be campaigned too. The runs
are spread by :func:`deploy.analysis.engine.map_runs` (an embedded local cluster, one worker per core, or a
scheduler given by address); nothing here knows which.

Run i's dispersion is drawn from the campaign seed and i alone (from the scenario's [[dispersion]] tables, a
default spread around its start, or the wide spread of issue 15), so any run can be flown again by itself
(``--seed S --run I``) and gives the same numbers. Nothing is lost: the campaign folder holds the plan (every
run's seed and dispersion) before the first run starts, each run's result is appended the moment it comes back,
a worker lost on the way is logged with the runs it held, and ``resume`` flies only what is missing.

The campaign folder: ``plan.json`` and ``scenario.json`` (what to fly), ``runs.jsonl`` (one line per finished
run), ``lost.jsonl`` (one line per worker lost), and once every run is in, ``campaign.json`` (statistics and
every run), ``results.csv`` (one row per run, for pandas) and ``dispersion.png``.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from deploy.analysis.campaign_files import FIGURE, FIGURES, REPORT, TABLE, Folder, dispersion_figure, write_table
from deploy.analysis.engine import Lost, map_runs
from deploy.scenario import Scenario, ScenarioError, derive, scenario_from_json, scenario_json
from deploy.scenario.dispersion import Dispersion, draw

STATISTICS = ("gain_error", "learned_rel_fro", "final_error", "delta_v", "docked_at_s", "window_s", "L_uncertainty")
Z95 = 1.959963984540054  # the normal quantile of a two-sided 95 % interval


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
Spread = tuple[Dispersion, ...] | Wide


def around(s: Scenario, position_sigma: float | None = None, velocity_sigma: float | None = None,
           noise_scale: tuple[float, float] = (0.5, 2.0)) -> tuple[Dispersion, ...]:
    """The default spread, for a scenario that declares no [[dispersion]]: 1σ per initial position axis (default
    5 % of the initial range) and velocity axis (default: what would cover as much in the learning window), the
    sensor σ scaled uniformly within ``noise_scale``, new sensor and learning seeds."""
    r0 = float(np.linalg.norm(s.x0[:3]))
    p = 0.05 * r0 if position_sigma is None else position_sigma
    v = 0.05 * r0 / s.learning.duration_s if velocity_sigma is None else velocity_sigma
    seed = {"distribution": "integer", "low": 0.0, "high": float(2**31)}
    return tuple(msgspec.convert(e, Dispersion) for e in (
        {"key": "plant.initial_state", "distribution": "normal", "apply": "add", "sigma": [p] * 3 + [v] * 3},
        {"key": "sensor.sigma", "distribution": "uniform", "apply": "scale", "low": noise_scale[0],
         "high": noise_scale[1]},
        {"key": "sensor.seed", **seed}, {"key": "learning.seed", **seed}))


def dispersion(s: Scenario, seed: int, index: int, spread: Spread) -> dict[str, Any]:
    """Run ``index``'s changes to the scenario (dotted keys), drawn from (seed, index) alone."""
    rng = np.random.default_rng([seed, index])
    if isinstance(spread, Wide):
        return wide_dispersion(s, rng, spread)
    return draw(spread, s, rng)


def spread_json(spread: Spread) -> dict[str, Any]:
    """What plan.json keeps of the spread: enough to read it back (:func:`spread_from_json`)."""
    if isinstance(spread, Wide):
        return {"kind": "wide", **asdict(spread)}
    return {"kind": "dispersion", "entries": msgspec.to_builtins(spread)}


def spread_from_json(d: dict[str, Any]) -> Spread:
    if d["kind"] == "wide":
        return Wide(**{k: tuple(v) for k, v in d.items() if k != "kind"})
    return tuple(msgspec.convert(e, Dispersion) for e in d["entries"])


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


def fly_one(table_json: str, changes: dict[str, Any], bus_dir: str | None = None,
            vehicle: str = "deputy") -> dict[str, Any]:
    """One run (on a worker): the scenario with ``changes``, flown in-process, or with ``bus_dir`` as the
    flight software's processes on this machine (a run folder under ``bus_dir``, keys under adpdock/<vehicle>/);
    its figures."""
    s = derive(scenario_from_json(table_json, "the campaign"), changes)
    start = time.perf_counter()
    if bus_dir is None:
        from deploy.analysis.closed_loop import fly_mission

        r = fly_mission(s)
    else:
        from deploy.run.launcher import run_mission

        r = run_mission(s, vehicle=vehicle, runs_dir=Path(bus_dir))
    rel = r["relative_errors"]
    release = r["release"] or {}
    f = r["fidelity"]["learned"]
    learned = None if f is None else max(f["K_rel_fro"], f["L_rel_fro"])
    return {"success": bool(r["docked"] and r["passed"]), "docked": r["docked"], "docked_at_s": r["docked_at_s"],
            "gain_error": None if rel is None else max(rel["K"], rel["L"]), "learned_rel_fro": learned,
            "cause": failure_cause(r, learned),
            "relative_errors": rel, "fidelity": r["fidelity"], "final_error": r["final_tracking_error"],
            "delta_v": r["delta_v"], "mode": r["mode"], "wall_s": time.perf_counter() - start,
            "window_s": release.get("window_s"), "L_uncertainty": release.get("L_uncertainty"),
            **({"run_dir": r["run_dir"], "restarts": r["restarts"], "bus_faults": r["bus_faults"]}
               if bus_dir is not None else {})}


def failed(error: str) -> dict[str, Any]:
    """The figures of a run that did not finish (it raised, or killed its workers): a failure with its cause."""
    return {**{name: None for name in FIGURES}, "success": False, "docked": False, "cause": f"error: {error[:200]}"}


def wilson(successes: int, n: int) -> tuple[float, float]:
    """The Wilson score 95 % interval of a success rate (sound near 0 and 1, where the normal one is not)."""
    if n == 0:
        return 0.0, 1.0
    p, z2 = successes / n, Z95**2
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = Z95 * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def statistics(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Success rate with its 95 % interval, failures grouped by cause, and per statistic the median and 95th
    percentile over the runs where it is defined."""
    ok = sum(bool(r["success"]) for r in results)
    out: dict[str, Any] = {"success_rate": ok / len(results) if results else 0.0,
                           "success_ci95": list(wilson(ok, len(results))),
                           "learned_and_docked_rate": float(np.mean([r["cause"] is None for r in results]))
                           if results else 0.0}
    causes = [r["cause"] for r in results if r["cause"] is not None]
    out["failures"] = {c: causes.count(c) for c in sorted(set(causes), key=lambda c: (-causes.count(c), c))}
    for name in STATISTICS:
        values = [r[name] for r in results if r.get(name) is not None]  # runs recorded before a figure was: none
        out[name] = {"median": float(np.median(values)) if values else None,
                     "p95": float(np.percentile(values, 95)) if values else None, "defined_in": len(values)}
    return out


@dataclass(frozen=True)
class Progress:
    """Where a campaign stands, for a progress line: runs done of all, docked, this session's rate."""

    done: int
    total: int
    ok: int
    rate: float  # runs per second in this session
    workers: int
    lost: int  # workers lost so far

    def text(self, width: int = 20) -> str:
        filled = round(width * self.done / self.total) if self.total else width
        eta = (self.total - self.done) / self.rate if self.rate > 0 else math.inf
        left = "—" if math.isinf(eta) else f"{eta:.0f} s"
        return (f"[{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} runs, {self.ok} docked, "
                f"{self.rate:.2f} runs/s, ETA {left} ({self.workers} workers"
                + (f", {self.lost} lost)" if self.lost else ")"))


def plan(s: Scenario, runs: int, seed: int, spread: Spread, *, only: int | None = None,
         bus: bool = False) -> dict[str, Any]:
    """``runs`` dispersed runs (or run ``only`` alone), every dispersion drawn and checked: what plan.json holds.
    Raises ScenarioError for a campaign that cannot fly, before anything is written."""
    from deploy.analysis.closed_loop import needs_bus

    if needs_bus(s) and not bus:
        raise ScenarioError(f"scenario {s.name} injects {needs_bus(s)}, which needs the services on the bus; "
                            "campaign it with --bus")
    indices = [only] if only is not None else list(range(runs))
    changes = {i: dispersion(s, seed, i, spread) for i in indices}
    for i in indices:
        derive(s, changes[i])  # a dispersion the scenario cannot take is said here, before any run starts
    return {"scenario": s.name, "seed": seed, "indices": indices, "bus": bus, "spread": spread_json(spread),
            "dispersions": {str(i): changes[i] for i in indices}}


def campaign(s: Scenario, runs: int, seed: int, spread: Spread, *, only: int | None = None,
             workers: int | None = None, cluster: str | None = None, bus: bool = False,
             out_dir: Path, on_progress: Callable[[Progress], None] | None = None) -> dict[str, Any]:
    """:func:`plan` the campaign into ``out_dir`` and :func:`fly` it."""
    folder = Folder(out_dir)
    folder.write_plan(plan(s, runs, seed, spread, only=only, bus=bus), scenario_json(s))
    return fly(folder, workers=workers, cluster=cluster, on_progress=on_progress)


def fly(folder: Folder, *, workers: int | None = None, cluster: str | None = None,
        on_progress: Callable[[Progress], None] | None = None,
        on_start: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Fly every planned run the folder does not hold yet (all of them the first time; what is missing after a
    stop), appending each as it comes; then the report over all of them, written as campaign.json, results.csv
    and dispersion.png. ``on_start`` is told the engine's workers once it has them."""
    planned, s = folder.plan()
    table = scenario_json(s)
    done = folder.runs()
    todo = [i for i in planned["indices"] if i not in done]
    bus_dir = str(folder.path / "runs") if planned["bus"] else None
    # each bus run meets on a hub of its own (no multicast scouting), and under a namespace of its own besides
    tasks = {i: (table, planned["dispersions"][str(i)], bus_dir, f"run-{i}") for i in todo}
    say = on_progress or (lambda _p: None)
    start = time.perf_counter()
    engine = {"workers": 0, "lost": 0}

    def lost(w: Lost) -> None:
        engine["lost"] += 1
        folder.add_lost(w)

    def started(n: int) -> None:
        engine["workers"] = n
        if on_start is not None:
            on_start(n)

    new, ok = 0, sum(bool(r["success"]) for r in done.values())  # docked so far, kept runs included
    if tasks:
        for i, result in map_runs(fly_one, tasks, cluster=cluster, workers=workers, name=f"adpdock-{folder.path.name}",
                                  on_start=started, on_lost=lost):
            if "error" in result:
                result = failed(result["error"])
            record = {"index": i, "seed": planned["seed"], "dispersion": planned["dispersions"][str(i)], **result}
            folder.add_run(record)
            done[i] = record
            new += 1
            ok += bool(record["success"])
            say(Progress(done=len(done), total=len(planned["indices"]), ok=ok, rate=new / (time.perf_counter() - start),
                         workers=engine["workers"], lost=engine["lost"]))
    return finish(folder, planned, s, done, wall_s=time.perf_counter() - start, workers=engine["workers"],
                  cluster=cluster)


def finish(folder: Folder, planned: dict[str, Any], s: Scenario, done: dict[int, dict[str, Any]], *,
           wall_s: float, workers: int, cluster: str | None) -> dict[str, Any]:
    """The report over every planned run (every session's losses counted), written into the folder."""
    lost = folder.lost()
    rescheduled = sorted({i for w in lost for i in w["runs"]})
    per_run = [done[i] for i in planned["indices"]]
    report = {"scenario": s.name, "seed": planned["seed"], "count": len(per_run), "bus": planned["bus"],
              "engine": {"cluster": cluster or "local", "workers": workers},
              "spread": planned["spread"], "runs": per_run, **statistics(per_run),
              "workers_lost": len(lost), "rescheduled": rescheduled, "wall_s": wall_s, "folder": str(folder.path)}
    (folder.path / REPORT).write_text(json.dumps(report, indent=1))
    write_table(folder.path / TABLE, per_run)
    dispersion_figure(folder.path / FIGURE, per_run)
    return report
