"""Benchmark of the learner against scipy's ARE solve, measured in the same run on this machine.

For each built-in scenario: the learning window is flown once (exact states); then, per VI step rule,
the data-driven VI (Algorithm 2) and the model-based VI (Algorithm 1) are run and timed, and scipy's
ARE solve is timed beside them. Times are medians of repeated runs; the figures that matter are the
ratios to the ARE, which travel between machines better than seconds do.

    python benchmarks/bench_learn.py [--json] [--repeats N] [--paper-cap N]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from deploy.learn import fly_learning_window, learn_from
from deploy.scenario import builtin_names, load_scenario
from numerics.metrics import max_abs, relative_error
from numerics.value_iteration import value_iteration
from services.learner.core import (
    LeastSquares,
    data_matrices,
    interval_integrals,
    theta,
    vi_map_from_data,
)
from sim_bridge.oracle import model_based_vi, optimum, solve_are


def median_time(fn: Callable[[], object], repeats: int) -> tuple[float, object]:
    """Median wall time of ``fn`` over ``repeats`` calls, and its last result."""
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), result


def machine() -> dict[str, object]:
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__}


def bench_scenario(name: str, repeats: int, paper_cap: int) -> dict[str, object]:
    s = load_scenario(name)
    model = s.model()
    traj = fly_learning_window(s)
    best = optimum(model, s.Q, s.R, s.Qbar, s.Rbar)
    are_s, _ = median_time(lambda: solve_are(model.A, model.B, s.Q, s.R), max(repeats, 50))

    # The data matrices and Θ_0's factorisation are built once per window; the VI solve is what replaces the ARE.
    ints = interval_integrals(traj, s.interval_steps)
    dm0 = data_matrices(ints, np.zeros((6, s.E.shape[0])))  # X_0 = 0: the VI loop's data
    prepare_s, ls0 = median_time(lambda: LeastSquares(theta(dm0, s.R)), repeats)
    vi_map = vi_map_from_data(ls0, dm0.delta, 6, 3, s.Q, s.R)

    rows = []
    for step in ("adaptive", "paper"):
        cap = s.max_evaluations if step == "adaptive" else paper_cap
        sv = replace(s, step=step, max_evaluations=cap)
        solve_s, vi = median_time(lambda sv=sv: value_iteration(vi_map, sv.P0, threshold=sv.threshold, step=sv.step,
                                                                reset_bound=sv.reset_bound,
                                                                max_evaluations=sv.max_evaluations),
                                  repeats if step == "adaptive" else 1)
        total_s, lc = median_time(lambda sv=sv: learn_from(sv, traj), 1 if step == "paper" else min(repeats, 5))
        mb = model_based_vi(model, s.Q, s.R, s.P0, threshold=s.threshold, step=step, reset_bound=s.reset_bound,
                            max_evaluations=cap)
        rows.append({
            "step": step,
            "converged": vi.converged,
            "evaluations": vi.evaluations,
            "iterations": vi.iterations,
            "resets": vi.resets,
            "residual": vi.residual,
            "vi_solve_s": solve_s,
            "learn_total_s": total_s,
            "vi_solve_over_are": solve_s / are_s,
            "learn_total_over_are": total_s / are_s,
            "max_abs_L_error": max_abs(lc.L, best.L),
            "relative_K_error": relative_error(lc.K, best.K),
            "relative_L_error": relative_error(lc.L, best.L),
            "model_based_evaluations": mb.evaluations,
            "model_based_converged": mb.converged,
        })
    return {"scenario": name, "are_s": are_s, "data_prepare_s": prepare_s, "intervals": ints.intervals,
            "steps": rows}


def print_table(report: dict[str, object]) -> None:
    m = report["machine"]
    print(f"adpdock learner benchmark — {m['cpu']}, {m['cores']} cores, Python {m['python']}, numpy {m['numpy']}")
    print("times are medians; ratios are to scipy's solve_continuous_are measured in the same run\n")
    head = ("scenario", "step", "conv", "evals", "resets", "VI solve", "÷ARE", "learn total", "÷ARE",
            "rel K err", "rel L err", "max|L−L*|", "Alg.1 evals")
    print(" | ".join(head))
    print(" | ".join("---" for _ in head))
    for sc in report["scenarios"]:
        for r in sc["steps"]:
            print(" | ".join([
                sc["scenario"], r["step"], "yes" if r["converged"] else "no", str(r["evaluations"]), str(r["resets"]),
                f"{r['vi_solve_s'] * 1e3:.2f} ms", f"{r['vi_solve_over_are']:.1f}×",
                f"{r['learn_total_s'] * 1e3:.0f} ms", f"{r['learn_total_over_are']:.0f}×",
                f"{r['relative_K_error']:.1e}", f"{r['relative_L_error']:.1e}", f"{r['max_abs_L_error']:.1e}",
                str(r["model_based_evaluations"]) + ("" if r["model_based_converged"] else " (cap)"),
            ]))
        print(f"  {sc['scenario']}: scipy ARE {sc['are_s'] * 1e3:.3f} ms; Θ_0 factorisation "
              f"{sc['data_prepare_s'] * 1e3:.1f} ms over {sc['intervals']} intervals")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    parser.add_argument("--repeats", type=int, default=20, help="timed repetitions of the fast solves")
    parser.add_argument("--paper-cap", type=int, default=100_000, help="evaluation cap for the paper's ε_k = 1/k")
    args = parser.parse_args()
    report = {"machine": machine(),
              "scenarios": [bench_scenario(n, args.repeats, args.paper_cap) for n in builtin_names()]}
    if args.json:
        json.dump(report, sys.stdout, indent=1)
        print()
    else:
        print_table(report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
