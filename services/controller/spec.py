"""The controller's face: its configuration, what it says and hears on the bus, its tunable parameters, and the
adapters between bus messages and its core."""

from __future__ import annotations

import msgspec
import numpy as np

from bus_schema.messages import Role, downlink_every
from services.common.exploration import ExplorationSignal
from services.common.params import Param
from services.controller.core import Controller, ControllerLimits, ModeMachine, Timing
from services.safety.core import Retreat, SafetyFilter, SafetyLimits

SERVICE = "controller"
ROLE = Role(publishes=("cmd/thrust", "abort/command", "controller/mode", "telemetry", "learner/request"),
            subscribes=("estimate", "exostate", "gains", "learner/status", "abort/verdict", "params"),
            serves=("controller/command",), asks=("params/get",))
RELEARN_WINDOW_MAX = 2.0  # LRN_WIN_S may reach this multiple of learning.duration_s

# What an operator may tune in flight. A "controller." key tunes that ControllerLimits field; EXP_AMP and
# LRN_WIN_S have effects of their own (Controller.apply_params).
PARAMS = (
    Param("CTL_THR_LIM", "controller.thrust_limit", "per-axis thrust limit, scenario length/s²",
          "0.001× to 10× the scenario's", lambda v, s: (1e-3 * v, 10 * v)),
    Param("EXP_AMP", "exploration.amplitude", "peak exploration input per axis, scenario length/s²",
          "0 to 10×", lambda v, s: (0.0, 10 * v)),
    Param("SAFE_STALE_S", "controller.stale_s", "SAFE when no measurement has been fused for this long, s",
          "one step to 60 s", lambda v, s: (s.dt, 60.0)),
    Param("SAFE_POS_SIGMA", "controller.max_position_sigma", "SAFE when the position σ exceeds this, scenario length",
          "0.001× to 1000×", lambda v, s: (1e-3 * v, 1e3 * v)),
    Param("SAFE_VEL_SIGMA", "controller.max_velocity_sigma", "SAFE when the velocity σ exceeds this, scenario "
          "length/s (0: no limit)", "0 to 1000× `controller.max_position_sigma` per second",
          lambda v, s: (0.0, 1e3 * s.controller.max_position_sigma)),
    Param("SAFE_RECOVER_S", "controller.recover_s", "healthy this long before SAFE hands back, s",
          "0 to 600 s", lambda v, s: (0.0, 600.0)),
    Param("CTL_GAIN_MAX", "controller.max_gain", "gains with a larger entry are refused",
          "0.001× to 1000×", lambda v, s: (1e-3 * v, 1e3 * v)),
    Param("LRN_WIN_S", "learning.relearn_duration_s", "length of a re-learning window, s",
          "0.25× to 2× `learning.duration_s`",
          lambda v, s: (0.25 * s.learning.duration_s, RELEARN_WINDOW_MAX * s.learning.duration_s)),
)
LIMIT_PARAMS = {p.name: p.key.removeprefix("controller.") for p in PARAMS if p.key.startswith("controller.")}


class ControllerConfig(msgspec.Struct, forbid_unknown_fields=True):
    dt: float
    hold: int
    q: int
    limits: ControllerLimits
    K0: list[list[float]]
    exploration_amplitudes: list[list[float]]
    exploration_frequencies: list[list[float]]
    exploration_phases: list[list[float]]
    barrier_k: int  # the learning window's last step: lockstep waits here for the learner
    lockstep: bool
    relearn_window_s: float  # length of a window opened by an operator's re-learn
    barrier_timeout_s: float = 120.0
    gains_path: str = ""  # the learner's last release: a restarted controller flies it instead of exploring
    safety: SafetyLimits = msgspec.field(default_factory=SafetyLimits)  # the run-time assurance filter's constraints
    mean_motion: float = 0.0  # the nominal orbit's, which the filter predicts the drift with (as the estimator)
    abort_every: int = 0  # the abort monitor's period in steps (0: none runs); lockstep waits for its verdicts
    abort_lag: int = 0  # steps from a judged step to the one its verdict is heeded at


def build(cfg: ControllerConfig) -> Controller:
    eta = ExplorationSignal(np.array(cfg.exploration_amplitudes), np.array(cfg.exploration_frequencies),
                            np.array(cfg.exploration_phases))
    timing = Timing(dt=cfg.dt, hold=cfg.hold, barrier_k=cfg.barrier_k, lockstep=cfg.lockstep,
                    relearn_window_s=cfg.relearn_window_s, barrier_timeout_s=cfg.barrier_timeout_s,
                    telemetry_every=downlink_every(cfg.dt), abort_every=cfg.abort_every,
                    abort_lag=cfg.abort_lag)
    safety = SafetyFilter(cfg.safety, cfg.mean_motion, cfg.dt * cfg.hold) if cfg.safety.enabled else None
    machine = ModeMachine(cfg.limits, np.array(cfg.K0), eta, cfg.q, safety, Retreat.of(cfg.safety))
    return Controller(machine, timing, LIMIT_PARAMS)
