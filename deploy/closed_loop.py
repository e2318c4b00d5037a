"""The whole mission in one process: plant, sensor, estimator, controller and learner cores in lockstep.

This is the baseline the multi-process run over Zenoh is measured against, and the order of operations
per step is the bus protocol's, so the two agree bit for bit on a lockstep run:

    step k:  plant has x_k, v_k  ─► sensor z_k (every sensor_every steps), truth, exostate
             estimator: predict with u_{k−1} (the held command, echoed by the actuator), update with z_k
             at k = window end: learner smooths [k0, k_end], learns, offers gains (a barrier before command k)
             controller: on command steps, u_k from the mode machine; between them the held u
             plant: hold u_k over [t_k, t_{k+1})
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from deploy.learn import exploration_signal, max_abs, relative_error
from deploy.scenario import Scenario
from numerics.kron import Array
from services.controller.core import ControllerLimits, Gains, Mode, ModeMachine
from services.estimator.core import RelativeStateEstimator, SmoothedWindow
from services.learner.core import LearnedController, LearningError, Trajectory, value_iteration_from_data
from sim_bridge.oracle import Optimum, optimum
from sim_bridge.plant.core import Plant, PositionSensor


def make_estimator(s: Scenario) -> RelativeStateEstimator:
    _, k_end = s.window_steps()
    return RelativeStateEstimator(dt=s.dt, model=s.estimator_model, mean_motion=s.mean_motion, sigma=s.sensor_sigma,
                                  accel_noise=s.accel_noise, initial_position_sigma=s.initial_position_sigma,
                                  initial_velocity_sigma=s.initial_velocity_sigma, history=k_end + 1)


def make_controller(s: Scenario) -> ModeMachine:
    limits = ControllerLimits(thrust_limit=s.thrust_limit, stale_s=s.stale_s, max_position_sigma=s.max_position_sigma,
                              recover_s=s.recover_s, max_gain=s.max_gain)
    return ModeMachine(limits, s.initial_gain, exploration_signal(s), q=s.E.shape[0])


def learn_window(s: Scenario, window: SmoothedWindow, v: Array) -> LearnedController:
    """Algorithm 2 on the smoothed window; ``v`` holds the exostate at the window's steps."""
    model = s.model()  # C and F only: what the operator specifies as tracking
    t = (window.k0 + np.arange(window.x.shape[0])) * s.dt
    traj = Trajectory(t=t, x=window.x, u=window.u, v=v, hold=s.samples_per_command)
    return value_iteration_from_data(
        traj, C=model.C, F=model.F, Q=s.Q, R=s.R, Qbar=s.Qbar, Rbar=s.Rbar, interval_steps=s.interval_steps,
        P0=s.P0, threshold=s.threshold, step=s.step, reset_bound=s.reset_bound, max_evaluations=s.max_evaluations,
        algorithm=s.algorithm, pi_max_iterations=s.pi_max_iterations)


def gains_message(lc: LearnedController, version: int) -> Gains:
    return Gains(version=version, K=lc.K, L=lc.L, converged=lc.vi.converged, rank=lc.rank,
                 rank_required=lc.rank_required)


@dataclass
class MissionLog:
    """Per-step records of a run (truth, estimate, command, mode), from which the summary is computed."""

    t: list[float] = field(default_factory=list)
    x: list[Array] = field(default_factory=list)
    x_hat: list[Array] = field(default_factory=list)
    v: list[Array] = field(default_factory=list)
    u: list[Array] = field(default_factory=list)
    mode: list[int] = field(default_factory=list)
    events: list[str] = field(default_factory=list)

    def arrays(self) -> dict[str, Array]:
        return {name: np.asarray(getattr(self, name)) for name in ("t", "x", "x_hat", "v", "u", "mode")}


def docking_summary(s: Scenario, log: dict[str, Array]) -> dict[str, Any]:
    """Tracking error and relative speed against the reference −Fv, whether and when docked, delta-v."""
    model = s.model()
    x, v, u, t = log["x"], log["v"], log["u"], log["t"]
    ref_pos = -(v @ model.F.T)
    ref_vel = -(v @ (model.F @ model.E).T)
    pos_err = np.linalg.norm(x[:, :3] - ref_pos, axis=1)
    vel_err = np.linalg.norm(x[:, 3:] - ref_vel, axis=1)
    inside = (pos_err < s.position_tolerance) & (vel_err < s.speed_tolerance)
    dwell = max(1, round(s.dwell_s / s.dt))
    docked_at = None
    run = 0
    for i, ok in enumerate(inside):
        run = run + 1 if ok else 0
        if run >= dwell:
            docked_at = float(t[i - dwell + 1])
            break
    return {
        "docked": docked_at is not None,
        "docked_at_s": docked_at,
        "final_tracking_error": float(pos_err[-1]),
        "final_relative_speed": float(vel_err[-1]),
        "max_thrust": float(np.abs(u).max()) if len(u) else 0.0,
        "delta_v": float(np.sum(np.linalg.norm(u, axis=1)) * s.dt),
    }


def gains_report(lc: LearnedController | None, best: Optimum) -> dict[str, Any]:
    if lc is None:
        return {"K": None, "L": None, "errors": None}
    return {"K": lc.K.tolist(), "L": lc.L.tolist(),
            "errors": {"K": max_abs(lc.K, best.K), "L": max_abs(lc.L, best.L)},
            "relative_errors": {"K": relative_error(lc.K, best.K), "L": relative_error(lc.L, best.L)}}


def fly_mission(s: Scenario, duration_s: float | None = None,
                on_step: Callable[[int, float, Mode], None] | None = None) -> dict[str, Any]:
    """Fly the scenario in-process; returns the summary the multi-process run also reports."""
    model = s.model()
    best = optimum(model, s.Q, s.R, s.Qbar, s.Rbar)
    plant = Plant(model, s.dt, s.x0, s.v0)
    sensor = PositionSensor(s.sensor_sigma, s.sensor_every, s.sensor_seed)
    estimator = make_estimator(s)
    controller = make_controller(s)
    k0, k_end = s.window_steps()
    steps = round((duration_s or s.run_duration_s) * s.sample_rate_hz)
    log = MissionLog()
    window_v: list[Array] = []
    learned: LearnedController | None = None
    u_prev = np.zeros(3)
    command = np.zeros(3)
    for k in range(steps):
        t = k * s.dt
        x, v = plant.x, plant.v
        est = estimator.step(k, u_prev, sensor.measure(k, x))
        if k0 <= k <= k_end:
            window_v.append(v)
        if k == k_end:
            try:
                learned = learn_window(s, estimator.smooth(k0, k_end), np.array(window_v))
                log.events += controller.offer_gains(gains_message(learned, 1), t)
            except LearningError as exc:
                log.events.append(f"learning refused: {exc}")
        if k % s.samples_per_command == 0:
            result = controller.step(t, est.x, est.P, t, v)
            command = result.u
            log.events += result.events
        log.t.append(t)
        log.x.append(x)
        log.x_hat.append(est.x)
        log.v.append(v)
        log.u.append(command)
        log.mode.append(int(controller.mode))
        if on_step is not None:
            on_step(k, t, controller.mode)
        plant.step(command)
        u_prev = command
    arrays = log.arrays()
    return {"scenario": s.name, **gains_report(learned, best),
            "reference": {"K": best.K.tolist(), "L": best.L.tolist()},
            **docking_summary(s, arrays), "mode": Mode(controller.mode).name, "events": log.events,
            "sim_s": steps * s.dt, "log": arrays}
