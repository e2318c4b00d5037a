"""What every benchmark section shares: how much to measure, the machine, timing, and the Markdown pieces."""

from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy

from deploy.analysis.closed_loop import gains_report
from numerics.kron import Array
from sim_bridge.oracle import Optimum

Say = Callable[[str], None]


@dataclass(frozen=True)
class Section:
    """One benchmark section: what it measures (sizes, progress, folder for run folders -> its figures), its
    Markdown (figures -> text, table, lines after), and its plot (figures, pyplot -> figure; None: no plot)."""

    name: str
    measure: Callable[[Sizes, Say, Path], dict[str, Any]]
    table: Callable[[dict[str, Any]], tuple[str, list[str], list[str]]]
    plot: Callable[[dict[str, Any], Any], Any] | None = None
    in_quick: bool = True  # measured by --quick too (the soak is not: it is long by nature)


@dataclass(frozen=True)
class Sizes:
    """How much each section measures: the full run, or ``--quick`` (fewer points, shorter flights)."""

    sigmas: tuple[float, ...]  # m, sensor σ for learning_vs_noise
    paper_cap: int  # evaluations of the paper's step
    repeats: int  # timed repetitions of the fast solves (medians)
    rates_hz: tuple[float, ...]
    realtime_s: float  # wall seconds of each real-time latency run
    lockstep_s: float  # simulated seconds of the lockstep comparison
    vehicles: tuple[int, ...]
    composed_vehicles: tuple[int, ...]  # fleets flown with --compose
    fleet_s: float  # wall seconds of each fleet run
    learner_n: tuple[int, ...]  # state dimensions (q = 2)
    learner_q: tuple[int, ...]  # exosystem dimensions (n = 6)
    learner_nq: tuple[tuple[int, int], ...] = ()  # (n, q) pairs besides those
    fidelity_scenarios: tuple[str, ...] = ("docking",)  # flown on the bus for the fidelity section
    # flown in-process with and without the estimator's fading for the consistency section
    consistency_scenarios: tuple[str, ...] = ("docking", "fault-mean-motion-error")
    learning_cap: int | None = None  # learning_vs_noise: VI evaluations allowed (None: the scenario's 100,000)
    soak_s: float = 20_000.0  # simulated seconds of the soak
    soak_rate_hz: float = 10.0  # its sample rate (see deploy/analysis/bench/soak.py)
    campaign_runs: int = 10  # in-process docking runs of each campaign of the campaign section
    flood_rounds: int = 3  # alternated quiet and flooded real-time runs of the mavlink_flood section


FULL = Sizes(sigmas=(0.001, 0.003, 0.01, 0.03, 0.1), paper_cap=100_000, repeats=20, rates_hz=(50.0, 100.0, 200.0),
             realtime_s=30.0, lockstep_s=100.0, vehicles=(1, 2, 4, 8), composed_vehicles=(1, 2, 4, 8, 16),
             fleet_s=20.0, learner_n=(6, 12, 18, 24), learner_q=(2, 4, 8, 16), learner_nq=((24, 16),),
             fidelity_scenarios=("paper", "docking", "docking-nonlinear", "approach"),
             consistency_scenarios=("paper", "docking", "docking-nonlinear", "approach", "thrust-loss",
                                    "fault-mass-change", "fault-mean-motion-error", "fault-thruster-dead",
                                    "fault-thrust-efficiency", "fault-sensor-noise", "fault-sensor-bias"))
QUICK = Sizes(sigmas=(0.003, 0.01, 0.03), paper_cap=10_000, repeats=5, rates_hz=(50.0, 100.0, 200.0),
              realtime_s=6.0, lockstep_s=30.0, vehicles=(1, 2, 4, 8), composed_vehicles=(1, 8), fleet_s=6.0,
              learner_n=(6, 12), learner_q=(2, 4), campaign_runs=4, flood_rounds=1)


def machine() -> dict[str, Any]:
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__,
            "scipy": scipy.__version__, "system": f"{platform.system()} {platform.release()}",
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}


def median_time(fn: Callable[[], Any], repeats: int) -> tuple[float, Any]:
    """Median wall time of ``fn`` over ``repeats`` calls, and its last result."""
    times, result = [], None
    for _ in range(max(1, repeats)):
        start = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), result


def errors(K: Array | None, L: Array | None, best: Optimum) -> dict[str, Any]:
    """The relative K and L errors of closed_loop.gains_report, and the larger of the two (None: not learned)."""
    rel = gains_report(K, L, best)["relative_errors"]
    return {"K": None, "L": None, "max": None} if rel is None else {**rel, "max": max(rel.values())}


def fmt(x: Any, fmt: str = ".3g") -> str:
    return "—" if x is None else format(x, fmt)


def target(t: dict[str, Any]) -> str:
    verdict = "met" if t["met"] else "**not met**"
    return f"**target**: {t['what']}: {fmt(t['value'])} against {fmt(t['limit'])} — {verdict}"


def table(head: list[str], rows: list[list[str]]) -> list[str]:
    """A Markdown table: the header, the rule, one line per row of cells."""
    return [f"| {' | '.join(head)} |", "|" + "---|" * len(head), *(f"| {' | '.join(cells)} |" for cells in rows)]
