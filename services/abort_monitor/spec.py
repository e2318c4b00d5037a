"""The abort monitor's face: its configuration and what it hears and says on the bus. It hears the estimate (never
the truth) and the controller's command of each step it judges (abort/estimate, abort/command: the estimator and
the controller send them every period, so that it is not woken by every step); it says only its verdicts and
events, and it holds no gains: a corrupt release, a wrong filter or a broken controller law does not reach it."""

from __future__ import annotations

import msgspec

from bus_schema.messages import Role
from services.abort_monitor.core import AbortMonitor
from services.safety.core import ABORT_PERIOD_S, SafetyLimits

SERVICE = "abort_monitor"
ROLE = Role(publishes=("abort/verdict",), subscribes=("abort/estimate", "abort/command", "range"))


class AbortMonitorConfig(msgspec.Struct, forbid_unknown_fields=True):
    every: int  # judge every this many steps (a whole number of command holds)
    safety: SafetyLimits
    mean_motion: float  # the nominal orbit's, as the estimator holds it
    thrust_limit: float  # the controller's configured per-axis limit: what the retreat can count on
    range_sigma: float = 0.0  # the independent rangefinder's σ (sensor.range_sigma; 0: none)


def period_steps(dt: float, hold: int) -> int:
    """The monitor's period in steps: ABORT_PERIOD_S rounded to whole command holds (at least one)."""
    return max(1, round(ABORT_PERIOD_S / (dt * hold))) * hold


def build(cfg: AbortMonitorConfig) -> AbortMonitor:
    return AbortMonitor(cfg.safety, cfg.mean_motion, cfg.thrust_limit, cfg.every, cfg.range_sigma)
