"""The learner's face: its configuration, what it says and hears on the bus, and the one place its settings meet
the core (Algorithm 2 on a window, the gains release it publishes)."""

from __future__ import annotations

import msgspec
import numpy as np

from bus_schema.messages import GainSet, Role, SmoothedTrajectory
from numerics.value_iteration import ViCallback
from services.learner.core import LearnedController, Trajectory, value_iteration_from_data

ROLE = Role(publishes=("gains", "learner/status", "learner/trace"),
            subscribes=("exostate", "learner/request", "params"),
            asks=("estimator/smoothed", "params/get", "controller/command"))
SERVICE = "learner"


class LearnerConfig(msgspec.Struct, forbid_unknown_fields=True):
    dt: float
    hold: int
    k0: int
    k1: int
    C: list[list[float]]
    F: list[list[float]]
    Q: list[list[float]]
    R: list[list[float]]
    Qbar: list[list[float]]
    Rbar: list[list[float]]
    P0: list[list[float]]
    interval_steps: int
    threshold: float
    step: str
    reset_bound: float
    max_evaluations: int
    algorithm: str
    pi_max_iterations: int
    history: int  # exostate steps kept for windows an operator may still open (the estimator keeps as many)
    query_timeout_s: float = 30.0
    gains_path: str = ""  # the last release, kept across a restart ("" keeps nothing)
    monitor_steps: int = 0  # after a release, check the value function on each this many fresh steps (0: never)
    relearn_residual: float = 0.005  # the relative Bellman residual beyond which (twice running) it asks to re-learn


def learn_trajectory(cfg: LearnerConfig, traj: Trajectory, callback: ViCallback | None = None) -> LearnedController:
    """Algorithm 2 with the learner's settings: the one place they meet the core (bus, in-process, adpdock learn)."""
    m = {name: np.array(getattr(cfg, name)) for name in ("C", "F", "Q", "R", "Qbar", "Rbar", "P0")}
    return value_iteration_from_data(
        traj, C=m["C"], F=m["F"], Q=m["Q"], R=m["R"], Qbar=m["Qbar"], Rbar=m["Rbar"],
        interval_steps=cfg.interval_steps, P0=m["P0"], threshold=cfg.threshold, step=cfg.step,
        reset_bound=cfg.reset_bound, max_evaluations=cfg.max_evaluations, algorithm=cfg.algorithm,
        pi_max_iterations=cfg.pi_max_iterations, callback=callback)


def trajectory(cfg: LearnerConfig, window: SmoothedTrajectory, v: np.ndarray) -> Trajectory:
    """The smoothed window as the core takes it, with the exostate v over it (one row per step k0..k1)."""
    n_steps = window.k1 - window.k0
    t = (window.k0 + np.arange(n_steps + 1)) * cfg.dt
    return Trajectory(t=t, x=np.array(window.x).reshape(n_steps + 1, 6), u=np.array(window.u).reshape(n_steps, 3),
                      v=v, hold=cfg.hold)


def learn(cfg: LearnerConfig, window: SmoothedTrajectory, v: np.ndarray,
          callback: ViCallback | None = None) -> LearnedController:
    """Algorithm 2 on the smoothed window and the exostate over it."""
    return learn_trajectory(cfg, trajectory(cfg, window, v), callback)


def gains_message(lc: LearnedController, cfg: LearnerConfig, window: tuple[int, int], version: int, k: int,
                  t: float) -> GainSet:
    """The gains release of a learned controller over ``window``."""
    return GainSet(k=k, t=t, version=version, K=lc.K.reshape(-1).tolist(), L=lc.L.reshape(-1).tolist(),
                   P=lc.P.reshape(-1).tolist(), q=lc.L.shape[1], rank=lc.rank, rank_required=lc.rank_required,
                   window_k0=window[0], window_k1=window[1], algorithm=cfg.algorithm, converged=lc.vi.converged)
