"""The learner's face: its configuration, what it says and hears on the bus, and the one place its settings meet
the core (Algorithm 2 on a window, the gains release it publishes)."""

from __future__ import annotations

import io
from typing import Annotated, Literal

import msgspec
import numpy as np
from msgspec import Meta

from bus_schema.messages import GainSet, Role, SmoothedTrajectory
from bus_schema.runtime import write_atomic
from numerics.value_iteration import ViCallback
from services.common.params import Param
from services.learner.core import LearnedController, LearningError, Trajectory, value_iteration_from_data

ROLE = Role(publishes=("gains", "learner/status", "learner/trace"),
            subscribes=("exostate", "learner/request", "params"),
            asks=("estimator/smoothed", "params/get", "controller/command"))
SERVICE = "learner"
PARAMS = (Param("LRN_THRESHOLD", "learning.threshold", "the relative VI stop rule (read when a window is learned)",
                "0.001× to 1000×", lambda v, s: (1e-3 * v, 1e3 * v)),)


class LearningSettings(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The scenario's [learning] section: the learning window, the data it holds and Algorithm 2's settings."""

    duration_s: Annotated[float, Meta(gt=0, description="length of the learning window, s")]
    sample_rate_hz: Annotated[float, Meta(gt=0, description="state samples per second seen by the learner")]
    samples_per_command: Annotated[int, Meta(ge=1, description="samples per held thrust command (2 lets the "
                                                               "learner integrate by Simpson)")]
    interval_steps: Annotated[int, Meta(ge=1, description="samples per data interval [t_l, t_l+1]; a multiple of "
                                                          "samples_per_command")]
    algorithm: Annotated[Literal["vi", "pi"], Meta(description="\"vi\" (Algorithm 2) or \"pi\" (VI, then "
                                                               "off-policy policy iteration from its K)")]
    whiten: Annotated[Literal["ar1", "none"], Meta(description="\"ar1\": generalised least squares of the data "
                                                            "equation, its residuals' correlation from interval to "
                                                            "interval (AR(1)) fitted to the window; \"none\": the "
                                                            "paper's ordinary least squares")]
    step: Annotated[Literal["adaptive", "paper"], Meta(description="the VI step rule: \"adaptive\" (step control "
                                                                   "on the Riccati residual) or \"paper\" (ε_k = "
                                                                   "1/k)")]
    threshold: Annotated[float, Meta(gt=0, description="the VI stop rule, relative: |P_k − P_k−1|/ε_k < threshold·"
                                                       "|Q + KᵀRK|, about |P − P*|/|P*|")]
    seed: Annotated[int, Meta(ge=0, description="seed of the exploration signal")]
    P0: Annotated[float | list[list[float]], Meta(
        description="initial value matrix: a positive number (that multiple of I6) or a 6×6 matrix",
        extra={"kind": "weight", "size": 6})]
    max_uncertainty: Annotated[float, Meta(gt=0, description="gains whose L the estimator's uncertainty of the "
                                                             "window's disturbance leaves more uncertain than this "
                                                             "(relative, 1σ) are refused, saying so")]
    extend_uncertainty: Annotated[float, Meta(gt=0, description="an L more uncertain than this (relative, 1σ) is not "
                                                                "released while the window may grow: the learner "
                                                                "collects as much again (up to twice "
                                                                "learning.duration_s) and learns on the whole")]
    reset_bound: Annotated[float, Meta(gt=0, description="b, the radius of B_0: B_r = {P ⪰ 0, |P| ≤ b·10^r} with the "
                                                         "adaptive step, b(r+1) with the paper's (the paper: 10)")]
    max_evaluations: Annotated[int, Meta(ge=1, description="cap on evaluations of the VI map; reaching it is "
                                                           "reported")]
    pi_max_iterations: Annotated[int, Meta(ge=1, description="cap on policy-iteration steps for algorithm = "
                                                             "\"pi\"")]
    start_s: Annotated[float, Meta(ge=0, description="adpdock run: the learning window starts this long into the "
                                                     "run (the filter settles)")]
    monitor_s: Annotated[float, Meta(ge=0, description="after a release the learner checks its value function on "
                                                       "each this many seconds of fresh data (the Bellman "
                                                       "residual); 0: never")]
    relearn_residual: Annotated[float, Meta(gt=0, description="relative Bellman residual on fresh data beyond which "
                                                              "(twice in a row) the learner asks the controller to "
                                                              "re-learn")]
    relearn_duration_s: Annotated[float, Meta(gt=0, description="length of a re-learning window (operator's or the "
                                                                "learner's own), s: the LRN_WIN_S parameter's "
                                                                "starting value, 0.25 to 2 times "
                                                                "learning.duration_s (default: "
                                                                "learning.duration_s)")] | None = None


class LearnerConfig(msgspec.Struct, forbid_unknown_fields=True):
    dt: float
    hold: int
    k0: int
    k1: int
    C: list[list[float]]  # the tracking error is e = Cx + Fv: what tracking means, not the plant
    F: list[list[float]]
    Q: list[list[float]]
    R: list[list[float]]
    Qbar: list[list[float]]
    Rbar: list[list[float]]
    P0: list[list[float]]
    history: int  # exostate steps kept for windows an operator may still open (the estimator keeps as many)
    settings: LearningSettings  # the scenario's [learning] section (LRN_THRESHOLD tunes its threshold)
    query_timeout_s: float = 30.0
    gains_path: str = ""  # the last release, kept across a restart ("" keeps nothing)
    monitor_steps: int = 0  # after a release, check the value function on each this many fresh steps (0: never)
    window_path: str = ""  # where the window of the last release is kept for the ground ("" keeps none)
    max_window_steps: int = 0  # a window too uncertain to release grows up to this many steps (0: never)
    lockstep: bool = True  # the controller waits for the learner's answer at a window's end (real time: nothing does)


class WindowTooShortError(LearningError):
    """Gains too uncertain to release from a window that may grow (learn_window's ``can_grow``): collect more."""


def learn_window(cfg: LearnerConfig, traj: Trajectory, callback: ViCallback | None = None, *,
                 can_grow: bool = False) -> LearnedController:
    """Algorithm 2 with the learner's settings: the one place they meet the core (bus, in-process, adpdock learn).
    Gains too uncertain to release (:func:`too_uncertain`) raise WindowTooShortError when the window ``can_grow``, else
    LearningError."""
    m = {name: np.array(getattr(cfg, name)) for name in ("C", "F", "Q", "R", "Qbar", "Rbar", "P0")}
    lrn = cfg.settings
    lc = value_iteration_from_data(
        traj, C=m["C"], F=m["F"], Q=m["Q"], R=m["R"], Qbar=m["Qbar"], Rbar=m["Rbar"],
        interval_steps=lrn.interval_steps, P0=m["P0"], threshold=lrn.threshold, step=lrn.step,
        reset_bound=lrn.reset_bound, max_evaluations=lrn.max_evaluations, algorithm=lrn.algorithm, whiten=lrn.whiten,
        pi_max_iterations=lrn.pi_max_iterations, callback=callback)
    why = too_uncertain(lc, lrn, can_grow=can_grow)
    if why and can_grow:
        raise WindowTooShortError(why)
    if why:
        raise LearningError(f"{why}; lengthen learning.duration_s, or give the sensor a higher rate or a smaller σ")
    return lc


def too_uncertain(lc: LearnedController, settings: LearningSettings, *, can_grow: bool) -> str | None:
    """Why gains this uncertain are not released (None: they are): beyond learning.max_uncertainty, or beyond
    learning.extend_uncertainty while the window ``can_grow`` (then the learner collects more instead)."""
    u = lc.L_uncertainty
    if u is not None and can_grow and u > settings.extend_uncertainty:
        limit, bound = "learning.extend_uncertainty", settings.extend_uncertainty
    elif u is not None and u > settings.max_uncertainty:
        limit, bound = "learning.max_uncertainty", settings.max_uncertainty
    else:
        return None
    return (f"the learned L is uncertain by {100 * u:.2g} % (1σ), beyond {limit} {100 * bound:g} %: the estimator's "
            "disturbance over the window is that uncertain (every interval shares it, so no resampling of the same "
            "data helps)")


def trajectory(cfg: LearnerConfig, window: SmoothedTrajectory, v: np.ndarray) -> Trajectory:
    """The smoothed window as the core takes it, with the exostate v over it (one row per step k0..k1)."""
    n_steps = window.k1 - window.k0
    t = (window.k0 + np.arange(n_steps + 1)) * cfg.dt
    given = bool(window.d_steps)
    return Trajectory(t=t, x=np.array(window.x).reshape(n_steps + 1, 6), u=np.array(window.u).reshape(n_steps, 3),
                      v=v, hold=cfg.hold, d_steps=np.array(window.d_steps) - window.k0 if given else None,
                      d_factor=np.array(window.d_factor).reshape(len(window.d_steps), 6, -1) if given else None)


def gains_message(lc: LearnedController, cfg: LearnerConfig, window: tuple[int, int], version: int, k: int,
                  t: float) -> GainSet:
    """The gains release of a learned controller over ``window``."""
    return GainSet(k=k, t=t, version=version, K=lc.K.reshape(-1).tolist(), L=lc.L.reshape(-1).tolist(),
                   P=lc.P.reshape(-1).tolist(), q=lc.L.shape[1], rank=lc.rank, rank_required=lc.rank_required,
                   window_k0=window[0], window_k1=window[1], algorithm=cfg.settings.algorithm,
                   converged=lc.vi.converged,
                   L_uncertainty=-1.0 if lc.L_uncertainty is None else min(lc.L_uncertainty, 1e15))


def save_window(path: str, traj: Trajectory) -> None:
    """The window of the last release, for the ground to judge what learning bought (deploy/analysis/fidelity.py)."""
    buffer = io.BytesIO()
    np.savez(buffer, t=traj.t, x=traj.x, u=traj.u, v=traj.v, hold=traj.hold)
    write_atomic(path, buffer.getvalue())


def load_window(path: str) -> Trajectory | None:
    """What :func:`save_window` wrote, None if there is none (nothing learned, or not kept)."""
    try:
        with np.load(path) as w:
            return Trajectory(t=w["t"], x=w["x"], u=w["u"], v=w["v"], hold=int(w["hold"]))
    except (OSError, ValueError, KeyError):
        return None
