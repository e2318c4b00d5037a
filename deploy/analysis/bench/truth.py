"""The truth_step_us section: what a step of the nonlinear truth costs the plant, beside the linear plant's step
and beside an adaptive high-order solver on the same equations (scipy's DOP853 at rtol 1e-12, what the truth
used before the fixed-step RK4)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import scipy.integrate

from deploy.analysis.bench.common import Say, Section, Sizes, table, target
from deploy.scenario import load_scenario, orbit_of
from sim_bridge.nonlinear import Orbit, TwoBodyPlant, rhs
from sim_bridge.plant.core import Plant

STEP_US = 100.0  # the target for a nonlinear step
STEPS = 3000


def _per_step_us(step: Any, steps: int = STEPS) -> float:
    start = time.perf_counter()
    for k in range(steps):
        step(k)
    return 1e6 * (time.perf_counter() - start) / steps


def truth_step_us(sz: Sizes, say: Say, runs_dir: Path) -> dict[str, Any]:
    s = load_scenario("docking")
    m, orbit = s.model(), Orbit(*orbit_of(s))

    def thrust(k: int) -> np.ndarray:
        return 0.01 * np.sin([0.1 * k * s.dt, 0.2 * k * s.dt, 0.3 * k * s.dt])

    say(f"{STEPS} steps of each plant")
    truth, linear = TwoBodyPlant(m, orbit, s.dt, s.x0, s.v0), Plant(m, s.dt, s.x0, s.v0)
    rk4 = _per_step_us(lambda k: truth.step(thrust(k)))
    lin = _per_step_us(lambda k: linear.step(thrust(k)))
    y = np.concatenate([truth.chief, truth.offset])
    atol = np.concatenate([np.full(6, orbit.radius * 1e-12), np.full(6, 1e-12)])
    D, v = m.D[3:], truth.v

    def adaptive(k: int) -> None:
        nonlocal y
        p0, p1 = (thrust(k) + D @ v).tolist(), (D @ (m.E @ v)).tolist()
        y = scipy.integrate.solve_ivp(lambda t, z: rhs(list(z), t, p0, p1, orbit), (0.0, s.dt), y, method="DOP853",
                                      rtol=1e-12, atol=atol, first_step=s.dt).y[:, -1]

    dop853 = _per_step_us(adaptive, STEPS // 3)
    return {"scenario": s.name, "dt": s.dt, "steps": STEPS, "rk4_us": rk4, "linear_us": lin, "dop853_us": dop853,
            "rk4_over_linear": rk4 / lin, "dop853_over_rk4": dop853 / rk4,
            "target": {"what": f"a nonlinear truth step ≤ {STEP_US:g} µs", "value": rk4, "limit": STEP_US,
                       "met": rk4 <= STEP_US}}


def truth_step_us_table(r: dict[str, Any]) -> tuple[str, list[str], list[str]]:
    return (
        f"One plant step of the {r['scenario']} scenario (dt = {r['dt']:g} s, thrusting), {r['steps']} steps: the "
        "nonlinear truth (two bodies with J2, fixed-step RK4 on plain floats) beside the linear CW+J2 plant "
        "(baseline) and beside scipy's DOP853 at rtol 1e-12 on the same equations.",
        table(["plant", "a step", "÷ linear"],
              [["nonlinear, RK4", f"{r['rk4_us']:.1f} µs", f"{r['rk4_over_linear']:.1f}×"],
               ["linear CW+J2 (baseline)", f"{r['linear_us']:.1f} µs", "1×"],
               ["nonlinear, DOP853", f"{r['dop853_us']:.0f} µs", f"{r['dop853_us'] / r['linear_us']:.0f}×"]]),
        ["", target(r["target"])])


TRUTH_STEP_US = Section("truth_step_us", truth_step_us, truth_step_us_table)
