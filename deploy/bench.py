"""``adpdock bench``: every performance figure, each beside a baseline measured in the same run, as a ratio.

Sections (the keys of ``--json``):

* ``learning_vs_noise``: the learned gains' relative error against sensor σ, learning from the filtered
  estimates and from the smoothed ones; baseline: the same window's true states.
* ``vi``: the paper's step ε_k = 1/k against the adaptive step, iterations and wall time to the same accuracy.
* ``learner_vs_are``: the learner's solve time over scipy's ARE solve time.
* ``latency_ms``: measurement → command latency, p50 and p99, at 50, 100 and 200 Hz in real time; baseline:
  the raw Zenoh round trip between two processes (no codec, no services).
* ``lockstep``: simulated seconds per wall second of the multi-process run against the in-process run.
* ``scale_vehicles``: 1, 2, 4 and 8 vehicles on one bus (``adpdock run --vehicles N``): p99 latency, deadline
  misses, CPU per vehicle; baseline: one vehicle.
* ``scale_learner``: learner time and peak memory as the state dimension n and the exosystem's q grow, on
  synthetic plants; baseline: scipy's ARE at the same n.

Each section's ``target`` says what the issue asks and whether this run met it. ``render`` writes
BENCHMARKS.md (tables and plots) from the JSON alone.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
import tracemalloc
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg

from deploy.closed_loop import fly_mission, gains_report
from deploy.launcher import free_port, latency_figures, run_fleet, run_mission
from deploy.learn import fly_learning_window, learn_from
from deploy.scenario import Scenario, derive, load_scenario
from deploy.scenario.configs import service_configs
from numerics.discretise import zoh
from numerics.kron import Array
from numerics.metrics import relative_error
from numerics.value_iteration import value_iteration
from services.learner.core import (
    LearningError,
    LeastSquares,
    Trajectory,
    data_matrices,
    interval_integrals,
    theta,
    value_iteration_from_data,
    vi_map_from_data,
)
from services.learner.spec import learn_trajectory
from sim_bridge.oracle import Optimum, optimum, solve_are

SECTIONS = ("learning_vs_noise", "vi", "learner_vs_are", "latency_ms", "lockstep", "scale_vehicles", "scale_learner")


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
    fleet_s: float  # wall seconds of each fleet run
    learner_n: tuple[int, ...]  # state dimensions (q = 2)
    learner_q: tuple[int, ...]  # exosystem dimensions (n = 6)


FULL = Sizes(sigmas=(0.001, 0.003, 0.01, 0.03, 0.1), paper_cap=100_000, repeats=20, rates_hz=(50.0, 100.0, 200.0),
             realtime_s=30.0, lockstep_s=100.0, vehicles=(1, 2, 4, 8), fleet_s=20.0, learner_n=(6, 12, 18, 24),
             learner_q=(2, 4, 8, 16))
QUICK = Sizes(sigmas=(0.003, 0.01, 0.03), paper_cap=10_000, repeats=5, rates_hz=(50.0, 100.0, 200.0),
              realtime_s=6.0, lockstep_s=30.0, vehicles=(1, 2, 4, 8), fleet_s=6.0, learner_n=(6, 12),
              learner_q=(2, 4))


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


def _errors(K: Array | None, L: Array | None, best: Optimum) -> dict[str, Any]:
    """The relative K and L errors of closed_loop.gains_report, and the larger of the two (None: not learned)."""
    rel = gains_report(K, L, best)["relative_errors"]
    return {"K": None, "L": None, "max": None} if rel is None else {**rel, "max": max(rel.values())}


def learning_vs_noise(sz: Sizes, say: Callable[[str], None], _runs_dir: Path) -> dict[str, Any]:
    """The docking mission flown in-process to the end of its window at each σ; learned from the window's filtered
    estimates, from its smoothed ones (what the flight software does) and, as the baseline, from its true states.
    The exploration uses no feedback (K0 = 0), so the flown trajectory is the same at every σ."""
    base = load_scenario("docking")
    best = optimum(base.model(), base.Q, base.R, base.Qbar, base.Rbar)  # σ changes the sensor, not the plant
    k0, k1 = base.window_steps()
    rows = []
    for i, sigma in enumerate(sz.sigmas):
        say(f"σ = {sigma:g} ({i + 1}/{len(sz.sigmas)})")
        s = derive(base, {"sensor.sigma": sigma})
        r = fly_mission(s, duration_s=(k1 + 2) * s.dt)
        log = r["log"]
        cfg = service_configs(s, steps=k1 + 2).learner

        def from_states(x: Array, s: Scenario = s, log: dict = log, cfg: Any = cfg) -> dict[str, Any]:
            traj = Trajectory(t=log["t"][k0:k1 + 1], x=x[k0:k1 + 1], u=log["u"][k0:k1], v=log["v"][k0:k1 + 1],
                              hold=s.learning.samples_per_command)
            try:
                lc = learn_trajectory(cfg, traj)
            except LearningError as exc:
                return {"K": None, "L": None, "max": None, "refused": str(exc)}
            return _errors(lc.K, lc.L, best)

        smoothed = _errors(None if r["K"] is None else np.array(r["K"]),
                           None if r["L"] is None else np.array(r["L"]), best)
        exact = from_states(log["x"])
        rows.append({"sigma": sigma, "filtered": from_states(log["x_hat"]), "smoothed": smoothed, "exact": exact,
                     "smoothed_over_exact": None if smoothed["max"] is None else smoothed["max"] / exact["max"]})
    at = next((r for r in rows if r["sigma"] == base.sensor.sigma), None)
    met = at is not None and at["smoothed"]["max"] is not None and at["smoothed"]["max"] <= 0.01
    return {"scenario": "docking", "unit": "m", "docking_sigma": base.sensor.sigma, "rows": rows,
            "target": {"what": "smoothed-state learning within 1 % of the oracle at the docking σ",
                       "value": None if at is None else at["smoothed"]["max"], "limit": 0.01, "met": met}}


def _window(s: Scenario) -> tuple[Any, Any, Any]:
    """The scenario's learning window with exact states, its data matrices and the VI map built from them."""
    traj = fly_learning_window(s)
    ints = interval_integrals(traj, s.learning.interval_steps)
    dm0 = data_matrices(ints, np.zeros((6, s.E.shape[0])))  # X_0 = 0: the VI loop's data
    ls0 = LeastSquares(theta(dm0, s.R))
    return traj, ints, vi_map_from_data(ls0, dm0.delta, 6, 3, s.Q, s.R)


def vi(sz: Sizes, say: Callable[[str], None], _runs_dir: Path) -> dict[str, Any]:
    """On the paper's scenario: the paper's ε_k = 1/k run to its cap, then the adaptive step to the accuracy the
    paper's step reached (relative ‖P − P*‖), and to the learner's own threshold."""
    s = load_scenario("paper")
    best = optimum(s.model(), s.Q, s.R, s.Qbar, s.Rbar)
    say("paper: flying the window")
    _traj, _ints, vi_map = _window(s)

    def solve(step: str, cap: int, callback: Any = None) -> Any:
        return value_iteration(vi_map, s.P0, threshold=s.learning.threshold, step=step,
                               reset_bound=s.learning.reset_bound, max_evaluations=cap, callback=callback)

    say(f"paper step: up to {sz.paper_cap} evaluations")
    paper_s, paper = median_time(lambda: solve("paper", sz.paper_cap), 1)
    accuracy = relative_error(paper.P, best.P)
    reached: list[int] = []

    def watch(k: int, P: Array, _res: float) -> None:
        if not reached and relative_error(P, best.P) <= accuracy:
            reached.append(k)

    say("adaptive step")
    full_s, fast = median_time(lambda: solve("adaptive", s.learning.max_evaluations), sz.repeats)
    solve("adaptive", s.learning.max_evaluations, watch)
    same = reached[0] if reached else None
    same_s = median_time(lambda: solve("adaptive", same), sz.repeats)[0] if same else None
    return {"scenario": "paper",
            "paper": {"evaluations": paper.evaluations, "converged": paper.converged, "wall_s": paper_s,
                      "relative_P_error": accuracy},
            "fast": {"evaluations_to_same_accuracy": same, "wall_s_to_same_accuracy": same_s,
                     "evaluations_to_threshold": fast.evaluations, "wall_s_to_threshold": full_s,
                     "relative_P_error_at_threshold": relative_error(fast.P, best.P), "converged": fast.converged},
            "ratio_evaluations": None if same is None else paper.evaluations / same,
            "ratio_wall": None if same_s is None else paper_s / same_s}


def learner_vs_are(sz: Sizes, say: Callable[[str], None], _runs_dir: Path) -> dict[str, Any]:
    """The data-driven VI solve (what replaces the ARE) and the whole learning step (integrals, one least-squares
    factorisation per basis matrix X_j, Problem 1 from data), each over scipy's ARE on the same model."""
    rows = []
    for name in ("paper", "docking"):
        say(name)
        s = load_scenario(name)
        model = s.model()
        traj, ints, vi_map = _window(s)
        are_s, _ = median_time(lambda model=model, s=s: solve_are(model.A, model.B, s.Q, s.R), max(sz.repeats, 50))
        vi_s, _ = median_time(lambda vi_map=vi_map, s=s: value_iteration(
            vi_map, s.P0, threshold=s.learning.threshold, step=s.learning.step, reset_bound=s.learning.reset_bound,
            max_evaluations=s.learning.max_evaluations), sz.repeats)
        total_s, lc = median_time(lambda s=s, traj=traj: learn_from(s, traj), min(sz.repeats, 5))
        rows.append({"scenario": name, "are_s": are_s, "vi_solve_s": vi_s, "learn_total_s": total_s,
                     "vi_solve_over_are": vi_s / are_s, "learn_total_over_are": total_s / are_s,
                     "intervals": ints.intervals, "evaluations": lc.vi.evaluations, **{
                         f"relative_{k}_error": v
                         for k, v in gains_report(lc.K, lc.L, optimum(model, s.Q, s.R, s.Qbar, s.Rbar))[
                             "relative_errors"].items()}})
    worst = max(r["vi_solve_over_are"] for r in rows)
    return {"rows": rows, "target": {"what": "the learner's VI solve within 10× of the ARE solve", "value": worst,
                                     "limit": 10.0, "met": worst <= 10.0}}


def raw_zenoh_round_trip(samples: int = 3000) -> dict[str, float]:
    """Round trips of 120 bytes to a raw Zenoh echo process (no codec, no runtime): the floor under every hop."""
    import threading

    import zenoh

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    echo = subprocess.Popen([sys.executable, "-m", "deploy.zenoh_echo", endpoint], stdin=subprocess.PIPE,
                            env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
    got = threading.Event()
    times = []
    try:
        with zenoh.open(conf) as session:
            sub = session.declare_subscriber("bench/echo/back", lambda _sample: got.set())
            pub = session.declare_publisher("bench/echo/out", express=True)
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:  # until the echo answers
                got.clear()
                pub.put(b"x" * 120)
                if got.wait(0.2):
                    break
            for _ in range(samples):
                got.clear()
                start = time.perf_counter()
                pub.put(b"x" * 120)
                got.wait(1.0)
                times.append(time.perf_counter() - start)
            sub.undeclare()
            pub.undeclare()
    finally:
        echo.stdin.close()
        try:
            echo.wait(timeout=10)
        except subprocess.TimeoutExpired:
            echo.kill()
            echo.wait()
    rtt = np.array(times[100:])
    return {"p50": 1e3 * float(np.median(rtt)), "p99": 1e3 * float(np.percentile(rtt, 99))}


def latency_ms(sz: Sizes, say: Callable[[str], None], runs_dir: Path) -> dict[str, Any]:
    """The docking mission in real time at each rate: wall time from the plant publishing step k's measurement to
    holding command k (plant → estimator → controller → plant: three hops)."""
    base = load_scenario("docking")
    say("raw Zenoh round trip")
    floor = raw_zenoh_round_trip()
    rates = {}
    for hz in sz.rates_hz:
        say(f"{hz:g} Hz in real time for {sz.realtime_s:g} s")
        s = derive(base, {"learning.sample_rate_hz": hz})
        r = run_mission(s, duration_s=sz.realtime_s, realtime=True, runs_dir=runs_dir)
        stats = latency_figures(Path(r["run_dir"]) / "record.npz")
        three_hops = 1.5 * floor["p50"]  # a round trip is two hops
        rates[f"{hz:g}"] = {**stats, "deadline_s": 1.0 / hz,
                            "p50_over_raw_floor": stats.get("latency_ms_p50", np.nan) / three_hops}
    p99 = rates.get("100", {}).get("latency_ms_p99")
    return {"rates_hz": rates, "raw_zenoh_round_trip_ms": floor,
            "target": {"what": "p99 ≤ 2 ms at 100 Hz, one vehicle", "value": p99, "limit": 2.0,
                       "met": p99 is not None and p99 <= 2.0}}


def lockstep(sz: Sizes, say: Callable[[str], None], runs_dir: Path) -> dict[str, Any]:
    """The same docking flight in lockstep: every service its own process over Zenoh, and the same cores in one
    process (the baseline). Start-up is left out of the multi-process time and reported apart."""
    s = load_scenario("docking")
    say(f"in-process, {sz.lockstep_s:g} s simulated")
    start = time.perf_counter()
    fly_mission(s, duration_s=sz.lockstep_s)
    in_process = sz.lockstep_s / (time.perf_counter() - start)
    say(f"multi-process over Zenoh, {sz.lockstep_s:g} s simulated")
    bus = run_mission(s, duration_s=sz.lockstep_s, runs_dir=runs_dir)
    multi = sz.lockstep_s / (bus["wall_s"] - bus["startup_s"])
    return {"rate_hz": s.learning.sample_rate_hz, "simulated_s": sz.lockstep_s, "multi_process_x_realtime": multi,
            "in_process_x_realtime": in_process, "ratio_multi_to_in_process": multi / in_process,
            "startup_s": bus["startup_s"],
            "target": {"what": "lockstep ≥ 20× real time at 100 Hz (multi-process)", "value": multi, "limit": 20.0,
                       "met": multi >= 20.0}}


def scale_vehicles(sz: Sizes, say: Callable[[str], None], runs_dir: Path) -> dict[str, Any]:
    """N vehicles at once on one bus in real time at 100 Hz, each its own processes under adpdock/<vehicle>-i/."""
    s = load_scenario("docking")
    rows = []
    for n in sz.vehicles:
        say(f"{n} vehicle{'s' if n > 1 else ''}, {sz.fleet_s:g} s in real time")
        fleet = run_fleet(s, n, duration_s=sz.fleet_s, realtime=True, runs_dir=runs_dir)
        rows.append({"vehicles": n, "steps": fleet["steps"], "deadline_misses": fleet["deadline_misses"],
                     "latency_ms_p50": fleet.get("latency_ms_p50"), "latency_ms_p99": fleet.get("latency_ms_p99"),
                     "cpu_s_per_vehicle": fleet["cpu_s_per_vehicle"],
                     "cpu_per_sim_s_per_vehicle": fleet["cpu_per_sim_s_per_vehicle"]})
    one = rows[0]["latency_ms_p99"]
    for r in rows:
        r["p99_over_one_vehicle"] = None if not one or r["latency_ms_p99"] is None else r["latency_ms_p99"] / one
    most = rows[-1]
    return {"rate_hz": s.learning.sample_rate_hz, "wall_s": sz.fleet_s, "rows": rows,
            "target": {"what": f"p99 ≤ 5 ms for {most['vehicles']} vehicles", "value": most["latency_ms_p99"],
                       "limit": 5.0, "met": most["latency_ms_p99"] is not None and most["latency_ms_p99"] <= 5.0}}


def synthetic_problem(n: int, q: int, seed: int = 0) -> tuple[Trajectory, dict[str, Array], Array, Array]:
    """A plant of n states (n/2 lightly damped oscillators, CW-like: position outputs, a thruster per axis) and an
    exosystem of q states (oscillators at distinct frequencies, a constant when q is odd), flown with a multi-tone
    exploration and no feedback for twice the intervals the rank condition needs. Returns the window, the
    learner's matrices, and the plant's A and B (for the ARE baseline)."""
    rng = np.random.default_rng(seed)
    m = p = n // 2
    omega = rng.uniform(0.05, 0.5, m)
    A = np.block([[np.zeros((m, m)), np.eye(m)], [-np.diag(omega**2), -np.diag(rng.uniform(0.0, 0.05, m))]])
    A[m:, :m] += 0.01 * rng.standard_normal((m, m))  # couplings between the axes
    A -= max(0.0, np.linalg.eigvals(A).real.max() + 0.02) * np.eye(n)  # stable: a long window stays bounded
    B = np.vstack([np.zeros((m, m)), np.eye(m)])
    E = np.zeros((q, q))
    for i, w in enumerate(np.linspace(0.2, 1.5, q // 2)):
        E[2 * i, 2 * i + 1], E[2 * i + 1, 2 * i] = w, -w
    C = np.hstack([np.eye(p), np.zeros((p, m))])
    F = rng.standard_normal((p, q))
    dt, hold, interval_steps = 0.05, 2, 10
    intervals = 2 * (n * (n + 1) // 2 + (m + q) * n)
    steps = intervals * interval_steps
    Phi, Gamma = zoh(np.block([[A, np.zeros((n, q))], [np.zeros((q, n)), E]]), np.vstack([B, np.zeros((q, m))]), dt)
    freqs = rng.uniform(0.1, 3.0, (12, m))
    phases = rng.uniform(0, 2 * np.pi, (12, m))
    z = np.empty((steps + 1, n + q))
    z[0] = np.concatenate([rng.standard_normal(n), np.ones(q)])
    u = np.empty((steps, m))
    for k in range(steps):
        if k % hold == 0:
            t = k * dt
            command = 0.5 * np.sin(freqs * t + phases).sum(axis=0)
        u[k] = command
        z[k + 1] = Phi @ z[k] + Gamma @ command
    traj = Trajectory(t=np.arange(steps + 1) * dt, x=z[:, :n], u=u, v=z[:, n:], hold=hold)
    return traj, {"C": C, "F": F, "Q": np.eye(n), "R": np.eye(m), "Qbar": np.eye(n), "Rbar": np.eye(m),
                  "interval_steps": interval_steps}, A, B


def scale_learner(sz: Sizes, say: Callable[[str], None], _runs_dir: Path) -> dict[str, Any]:
    """Algorithm 2 on synthetic plants as n grows (q = 2) and as q grows (n = 6): the whole learning step's wall
    time and peak memory (tracemalloc, a second run), the gains' error against the ARE's, and the ARE's time."""
    rows = []
    for n, q in [*((n, 2) for n in sz.learner_n), *((6, q) for q in sz.learner_q if q != 2)]:
        say(f"n = {n}, q = {q}")
        traj, mats, A, B = synthetic_problem(n, q)

        def learn(traj: Trajectory = traj, mats: dict = mats, n: int = n) -> Any:
            return value_iteration_from_data(traj, **mats, P0=np.eye(n), threshold=1e-9, step="adaptive",
                                             reset_bound=1e6, max_evaluations=20_000)

        learn_s, lc = median_time(learn, 1)
        tracemalloc.start()
        learn()
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        are_s, P = median_time(lambda A=A, B=B, mats=mats: solve_are(A, B, mats["Q"], mats["R"]), 20)
        K_star = np.linalg.solve(mats["R"], B.T @ P)
        rows.append({"n": n, "m": n // 2, "q": q, "intervals": lc.intervals, "unknowns": lc.rank_required,
                     "evaluations": lc.vi.evaluations, "converged": lc.vi.converged, "learn_s": learn_s,
                     "peak_mb": peak / 2**20, "are_s": are_s, "learn_over_are": learn_s / are_s,
                     "relative_K_error": relative_error(lc.K, K_star)})
    return {"rows": rows}


# section -> what measures it: (sizes, progress, folder for run folders) -> its figures
MEASURE: dict[str, Callable[[Sizes, Callable[[str], None], Path], dict[str, Any]]] = {
    "learning_vs_noise": learning_vs_noise, "vi": vi, "learner_vs_are": learner_vs_are, "latency_ms": latency_ms,
    "lockstep": lockstep, "scale_vehicles": scale_vehicles, "scale_learner": scale_learner}
assert tuple(MEASURE) == SECTIONS


def run_bench(quick: bool, sections: tuple[str, ...] = SECTIONS, on_progress: Callable[[str], None] | None = None,
              runs_dir: Path | None = None, sizes: Sizes | None = None) -> dict[str, Any]:
    """Every asked section, in order; the JSON ``adpdock bench --json`` prints. ``sizes`` overrides QUICK/FULL."""
    sz = sizes or (QUICK if quick else FULL)
    say = on_progress or (lambda _text: None)
    report: dict[str, Any] = {"machine": machine(), "quick": quick, "sizes": asdict(sz)}
    with tempfile.TemporaryDirectory(prefix="adpdock-bench-") as tmp:
        folder = runs_dir or Path(tmp)
        for i, name in enumerate(sections):
            def progress(text: str, i: int = i, name: str = name) -> None:
                say(f"[{i + 1}/{len(sections)}] {name}: {text}")

            start = time.perf_counter()
            result = MEASURE[name](sz, progress, folder)
            report[name] = {**result, "section_s": time.perf_counter() - start}
    return report



def _f(x: Any, fmt: str = ".3g") -> str:
    return "—" if x is None else format(x, fmt)


def _target(t: dict[str, Any]) -> str:
    verdict = "met" if t["met"] else "**not met**"
    return f"**target**: {t['what']}: {_f(t['value'])} against {_f(t['limit'])} — {verdict}"


def _table(head: list[str], rows: list[list[str]]) -> list[str]:
    """A Markdown table: the header, the rule, one line per row of cells."""
    return [f"| {' | '.join(head)} |", "|" + "---|" * len(head), *(f"| {' | '.join(cells)} |" for cells in rows)]


def markdown(report: dict[str, Any], figures: dict[str, str] | None = None) -> str:
    """The report as Markdown tables (what ``adpdock bench`` prints and BENCHMARKS.md holds); ``figures`` maps a
    section to the image shown under its table."""
    m = report["machine"]
    figures = figures or {}
    out = [f"Measured on {m['cpu']}, {m['cores']} cores, {m['system']}; Python {m['python']}, numpy {m['numpy']}, "
           f"scipy {m['scipy']}; {m['date']}; {'--quick' if report['quick'] else 'full'} run. Every ratio's "
           "baseline was measured in the same run on the same machine.", ""]

    def section(name: str, text: str, table: list[str], after: list[str]) -> None:
        out.extend([*([""] if len(out) > 2 else []), f"## {name}", "", text, "", *table, *after])
        if name in figures:
            out.extend(["", f"![{name}]({figures[name]})"])

    if "learning_vs_noise" in report:
        r = report["learning_vs_noise"]
        section("learning_vs_noise",
                "Max relative gain error (K and L) of the docking scenario's learned controller against the oracle, "
                "learning from the window's filtered estimates and from its RTS-smoothed ones; the baseline learns "
                "from the same window's true states.",
                _table(["sensor σ [m]", "filtered K", "filtered L", "smoothed K", "smoothed L", "exact (baseline)",
                        "smoothed ÷ exact"],
                       [[f"{row['sigma']:g}", _f(row["filtered"]["K"]), _f(row["filtered"]["L"]),
                         _f(row["smoothed"]["K"]), _f(row["smoothed"]["L"]), _f(row["exact"]["max"]),
                         _f(row["smoothed_over_exact"], ".2g")] for row in r["rows"]]),
                ["", _target(r["target"])])
    if "vi" in report:
        r = report["vi"]
        p, f = r["paper"], r["fast"]
        same_ms = f["wall_s_to_same_accuracy"] and f["wall_s_to_same_accuracy"] * 1e3
        section("vi",
                f"Data-driven VI on the `{r['scenario']}` scenario: the paper's ε_k = 1/k against the adaptive step, "
                "to the same accuracy (relative ‖P − P*‖).",
                _table(["step", "evaluations", "wall", "relative ‖P − P*‖"],
                       [["paper ε_k = 1/k (cap)", str(p["evaluations"]), f"{p['wall_s'] * 1e3:.1f} ms",
                         f"{p['relative_P_error']:.2e}"],
                        ["adaptive, to the same accuracy", _f(f["evaluations_to_same_accuracy"]),
                         f"{_f(same_ms, '.2f')} ms", f"≤ {p['relative_P_error']:.2e}"],
                        ["adaptive, to its threshold", str(f["evaluations_to_threshold"]),
                         f"{f['wall_s_to_threshold'] * 1e3:.2f} ms", f"{f['relative_P_error_at_threshold']:.2e}"]]),
                ["", f"Paper step ÷ adaptive step to the same accuracy: {_f(r['ratio_evaluations'], '.0f')}× the "
                     f"evaluations, {_f(r['ratio_wall'], '.0f')}× the wall time."])
    if "learner_vs_are" in report:
        r = report["learner_vs_are"]
        section("learner_vs_are",
                "The data-driven VI solve (what replaces the ARE) and the whole learning step (interval integrals, "
                "a least-squares factorisation per basis matrix X_j, Problem 1 from data), over scipy's "
                "`solve_continuous_are` on the same model (medians).",
                _table(["scenario", "ARE", "VI solve", "÷ ARE", "learning step", "÷ ARE", "intervals", "rel K err",
                        "rel L err"],
                       [[row["scenario"], f"{row['are_s'] * 1e3:.3f} ms", f"{row['vi_solve_s'] * 1e3:.2f} ms",
                         f"{row['vi_solve_over_are']:.1f}×", f"{row['learn_total_s'] * 1e3:.0f} ms",
                         f"{row['learn_total_over_are']:.0f}×", str(row["intervals"]),
                         f"{row['relative_K_error']:.1e}", f"{row['relative_L_error']:.1e}"] for row in r["rows"]]),
                ["", _target(r["target"])])
    if "latency_ms" in report:
        r = report["latency_ms"]
        z = r["raw_zenoh_round_trip_ms"]
        section("latency_ms",
                "Real time: wall time from the plant publishing step k's measurement to holding command k "
                "(plant → estimator → controller → plant, three hops). Baseline: the raw Zenoh round trip "
                f"(two hops, 120 B, no codec): p50 {z['p50']:.3f} ms, p99 {z['p99']:.3f} ms.",
                _table(["rate", "steps", "p50", "p99", "max", "deadline misses", "p50 ÷ raw 3-hop floor"],
                       [[f"{hz} Hz", str(row["steps"]), f"{_f(row.get('latency_ms_p50'))} ms",
                         f"{_f(row.get('latency_ms_p99'))} ms", f"{_f(row.get('latency_ms_max'))} ms",
                         str(row["deadline_misses"]), f"{_f(row['p50_over_raw_floor'], '.1f')}×"]
                        for hz, row in r["rates_hz"].items()]),
                ["", _target(r["target"])])
    if "lockstep" in report:
        r = report["lockstep"]
        section("lockstep",
                f"Docking at {r['rate_hz']:g} Hz, {r['simulated_s']:g} s simulated, as fast as the processes go.",
                _table(["run", "simulated s per wall s"],
                       [["every service its own process over Zenoh", f"{r['multi_process_x_realtime']:.1f}×"],
                        ["the same cores in one process (baseline)", f"{r['in_process_x_realtime']:.0f}×"],
                        ["ratio", f"{r['ratio_multi_to_in_process']:.3f}"]]),
                ["", f"Start-up (left out above): {r['startup_s']:.1f} s.", "", _target(r["target"])])
    if "scale_vehicles" in report:
        r = report["scale_vehicles"]
        section("scale_vehicles",
                f"N vehicles on one bus in real time at {r['rate_hz']:g} Hz for {r['wall_s']:g} s "
                "(`adpdock run --vehicles N`, each its own processes under adpdock/<vehicle>-i/). CPU is each "
                "vehicle's processes' own, start-up left out; per simulated second it is the share of one core.",
                _table(["vehicles", "steps", "p50", "p99", "p99 ÷ 1 vehicle", "deadline misses", "CPU per vehicle",
                        "CPU s per sim s"],
                       [[str(row["vehicles"]), str(row["steps"]), f"{_f(row['latency_ms_p50'])} ms",
                         f"{_f(row['latency_ms_p99'])} ms", _f(row["p99_over_one_vehicle"], ".2f"),
                         str(row["deadline_misses"]), f"{row['cpu_s_per_vehicle']:.2f} s",
                         f"{row['cpu_per_sim_s_per_vehicle']:.3f}"] for row in r["rows"]]),
                ["", _target(r["target"])])
    if "scale_learner" in report:
        r = report["scale_learner"]
        section("scale_learner",
                "Algorithm 2 on synthetic plants (n/2 damped, coupled oscillators with a thruster each, position "
                "outputs; q exosystem states), twice the intervals the rank condition needs, exact states. Peak "
                "memory by tracemalloc; the baseline is scipy's ARE on the same plant.",
                _table(["n", "m", "q", "unknowns", "intervals", "evaluations", "learning step", "peak memory", "ARE",
                        "÷ ARE", "rel K err"],
                       [[str(row["n"]), str(row["m"]), str(row["q"]), str(row["unknowns"]), str(row["intervals"]),
                         str(row["evaluations"]), f"{row['learn_s'] * 1e3:.0f} ms", f"{row['peak_mb']:.1f} MB",
                         f"{row['are_s'] * 1e3:.2f} ms", f"{row['learn_over_are']:.0f}×",
                         f"{row['relative_K_error']:.1e}"] for row in r["rows"]]),
                [])
    return "\n".join(out) + "\n"


def plots(report: dict[str, Any], folder: Path) -> dict[str, Path]:
    """The sections' plots as PNGs in ``folder`` (matplotlib, headless); section -> file."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    made: dict[str, Path] = {}

    def save(name: str, fig: Any) -> None:
        fig.tight_layout()
        made[name] = folder / f"{name}.png"
        fig.savefig(made[name], dpi=100)
        plt.close(fig)

    if "learning_vs_noise" in report:
        r = report["learning_vs_noise"]
        sig = [row["sigma"] for row in r["rows"]]
        fig, ax = plt.subplots(figsize=(7, 4.2))
        for key, label in (("filtered", "filtered estimates"), ("smoothed", "smoothed estimates"),
                           ("exact", "true states (baseline)")):
            ax.loglog(sig, [np.nan if row[key]["max"] is None else row[key]["max"] for row in r["rows"]], "o-",
                      label=label)
        ax.axhline(r["target"]["limit"], color="r", linestyle=":", label="target 1 %")
        ax.axvline(r["docking_sigma"], color="0.5", linestyle="--", label="docking scenario's σ")
        ax.set(xlabel="sensor σ [m]", ylabel="max relative gain error (K, L)",
               title="Learned gains against the oracle, by sensor noise")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize="small", loc="center right")  # the empty band between the curves
        save("learning_vs_noise", fig)
    if "latency_ms" in report:
        rates = report["latency_ms"]["rates_hz"]
        names = list(rates)
        fig, ax = plt.subplots(figsize=(7, 4.2))
        at = np.arange(len(names))
        ax.bar(at - 0.2, [rates[h].get("latency_ms_p50", np.nan) for h in names], 0.4, label="p50")
        ax.bar(at + 0.2, [rates[h].get("latency_ms_p99", np.nan) for h in names], 0.4, label="p99")
        ax.axhline(1.5 * report["latency_ms"]["raw_zenoh_round_trip_ms"]["p50"], color="k", linestyle="--",
                   label="raw Zenoh 3-hop floor (p50)")
        ax.axhline(2.0, color="r", linestyle=":", label="target p99 at 100 Hz")
        ax.set_xticks(at, [f"{h} Hz" for h in names])
        ax.set(ylabel="measurement → command latency [ms]", title="Closed-loop latency in real time")
        ax.legend(fontsize="small")
        save("latency_ms", fig)
    if "scale_vehicles" in report:
        rows = report["scale_vehicles"]["rows"]
        n = [row["vehicles"] for row in rows]
        fig, ax = plt.subplots(figsize=(7, 4.2))
        ax.plot(n, [row["latency_ms_p99"] for row in rows], "o-", label="p99 latency")
        ax.plot(n, [row["latency_ms_p50"] for row in rows], "s-", label="p50 latency")
        ax.axhline(5.0, color="r", linestyle=":", label="target p99 for 8 vehicles")
        ax.set(xlabel="vehicles on one bus", ylabel="latency [ms]", title="Vehicles on one bus (real time, 100 Hz)")
        ax.set_xticks(n)
        right = ax.twinx()
        right.bar(n, [row["deadline_misses"] / row["steps"] * 100 for row in rows], alpha=0.25, color="C3",
                  label="deadline misses")
        right.set_ylabel("deadline misses [% of steps]")
        ax.legend(loc="upper left", fontsize="small")
        right.legend(loc="upper center", fontsize="small")
        save("scale_vehicles", fig)
    if "scale_learner" in report:
        rows = report["scale_learner"]["rows"]
        fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4.2))
        for label, pick in (("n grows (q = 2)", lambda r: r["q"] == 2), ("q grows (n = 6)", lambda r: r["n"] == 6)):
            sel = sorted((r for r in rows if pick(r)), key=lambda r: r["unknowns"])
            a.loglog([r["unknowns"] for r in sel], [r["learn_s"] for r in sel], "o-", label=label)
            b.loglog([r["unknowns"] for r in sel], [r["peak_mb"] for r in sel], "o-", label=label)
        a.set(xlabel="unknowns n(n+1)/2 + (m+q)n", ylabel="learning step [s]", title="Learner time")
        b.set(xlabel="unknowns n(n+1)/2 + (m+q)n", ylabel="peak memory [MB]", title="Learner peak memory")
        for ax in (a, b):
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize="small")
        save("scale_learner", fig)
    return made


def render(report: dict[str, Any], out: Path) -> list[Path]:
    """BENCHMARKS.md at ``out`` and its plots in benchmarks/ beside it, from a report alone; returns the files."""
    folder = out.parent / "benchmarks"
    made = plots(report, folder)
    text = ("# adpdock benchmarks\n\nGenerated by `adpdock bench --render benchmarks/results.json` from the JSON "
            "of `adpdock bench --json`; do not edit by hand.\n\n"
            + markdown(report, {k: str(p.relative_to(out.parent)) for k, p in made.items()}))
    out.write_text(text, encoding="utf-8")
    return [out, *made.values()]
