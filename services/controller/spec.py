"""The controller's face: its configuration, what it says and hears on the bus, its tunable parameters, and the
adapters between bus messages and its core."""

from __future__ import annotations

import msgspec
import numpy as np

from bus_schema.messages import Role
from services.common.exploration import ExplorationSignal
from services.controller.core import Controller, ControllerLimits, ModeMachine, Timing

SERVICE = "controller"
ROLE = Role(publishes=("cmd/thrust", "controller/mode", "telemetry", "learner/request"),
            subscribes=("estimate", "exostate", "gains", "learner/status", "params"),
            serves=("controller/command",), asks=("params/get",))
TELEMETRY_PERIOD_S = 0.1  # simulated seconds between telemetry messages; the bridge paces the radio itself


class ControllerConfig(msgspec.Struct, forbid_unknown_fields=True):
    dt: float
    hold: int
    q: int
    thrust_limit: float
    stale_s: float
    max_position_sigma: float
    recover_s: float
    max_gain: float
    K0: list[list[float]]
    exploration_amplitudes: list[list[float]]
    exploration_frequencies: list[list[float]]
    exploration_phases: list[list[float]]
    barrier_k: int  # the learning window's last step: lockstep waits here for the learner
    lockstep: bool
    relearn_window_s: float  # length of a window opened by an operator's re-learn
    transfer_s: float = 0.0  # bumpless transfer when new gains replace held ones
    barrier_timeout_s: float = 120.0
    gains_path: str = ""  # the learner's last release: a restarted controller flies it instead of exploring


def build(cfg: ControllerConfig) -> Controller:
    limits = ControllerLimits(thrust_limit=cfg.thrust_limit, stale_s=cfg.stale_s,
                              max_position_sigma=cfg.max_position_sigma, recover_s=cfg.recover_s,
                              max_gain=cfg.max_gain, transfer_s=cfg.transfer_s)
    eta = ExplorationSignal(np.array(cfg.exploration_amplitudes), np.array(cfg.exploration_frequencies),
                            np.array(cfg.exploration_phases))
    timing = Timing(dt=cfg.dt, hold=cfg.hold, barrier_k=cfg.barrier_k, lockstep=cfg.lockstep,
                    relearn_window_s=cfg.relearn_window_s, barrier_timeout_s=cfg.barrier_timeout_s,
                    telemetry_every=max(1, round(TELEMETRY_PERIOD_S / cfg.dt)))
    return Controller(ModeMachine(limits, np.array(cfg.K0), eta, cfg.q), timing)
