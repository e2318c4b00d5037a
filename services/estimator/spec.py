"""The estimator's face: its configuration, what it says and hears on the bus, and how its core is built."""

from __future__ import annotations

import msgspec

from bus_schema.messages import Role
from services.estimator.core import RelativeStateEstimator

SERVICE = "estimator"
ROLE = Role(publishes=("estimate",), subscribes=("sensor",), serves=("estimator/smoothed",))


class EstimatorConfig(msgspec.Struct, forbid_unknown_fields=True):
    dt: float
    model: str
    mean_motion: float
    sigma: float
    accel_noise: float
    initial_position_sigma: float
    initial_velocity_sigma: float
    history: int
    gate: float  # χ² (3 degrees of freedom) beyond which a measurement is an outlier
    max_rejections: int  # gated in a row before the filter re-initialises at the measurement
    efficiency_sigma: float = 0.0  # > 0: the thrust efficiency per axis is estimated too
    efficiency_noise: float = 0.0


def build(cfg: EstimatorConfig) -> RelativeStateEstimator:
    return RelativeStateEstimator(dt=cfg.dt, model=cfg.model, mean_motion=cfg.mean_motion, sigma=cfg.sigma,
                                  accel_noise=cfg.accel_noise, initial_position_sigma=cfg.initial_position_sigma,
                                  initial_velocity_sigma=cfg.initial_velocity_sigma, history=cfg.history,
                                  gate=cfg.gate, max_rejections=cfg.max_rejections,
                                  efficiency_sigma=cfg.efficiency_sigma, efficiency_noise=cfg.efficiency_noise)
