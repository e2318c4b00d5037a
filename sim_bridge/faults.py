"""World faults: what orbit does to the sensor and the thrusters, applied by the plant in simulated time.

Pure and seeded. A fault is active over [at, at + duration) (no duration: to the end of the run).

Sensor faults change the measurement the flight software receives:
    sensor_dropout      no measurement at all
    sensor_bias         z + bias (a 3-vector, length units)
    sensor_outliers     with probability ``rate`` per measurement, z + ``magnitude`` · (a random unit vector)
    sensor_noise        the noise σ multiplied by ``factor`` (≥ 1)
Thruster faults change the thrust the plant applies; the flight software still reports what it commanded:
    thruster_stuck      axis ``axis`` delivers ``value`` whatever is commanded
    thruster_dead       axis ``axis`` delivers nothing
    thrust_efficiency   axis ``axis`` delivers ``efficiency`` (0…1) of the command
    mass_change         the vehicle's mass is ``ratio`` times what it was (docked cargo, fuel burnt): every axis
                        delivers 1/ratio of the acceleration commanded
The spacecraft's own dynamics (the plant propagates a changed model from ``at`` on):
    mean_motion_error   the true orbit's mean motion is ``ratio`` times the nominal one the scenario names
                        (configs.py hands the plant the changed A)
The rig's timing (real-time runs only):
    clock_stall         at ``at`` the plant's clock stops for ``duration`` wall seconds, then runs on from where it
                        stopped: no step is skipped and none is hurried to catch up
"""

from __future__ import annotations

import math
from typing import Annotated

import msgspec
import numpy as np
from msgspec import Meta

from numerics.kron import Array

SENSOR_FAULTS = ("sensor_dropout", "sensor_bias", "sensor_outliers", "sensor_noise")
THRUSTER_FAULTS = ("thruster_stuck", "thruster_dead", "thrust_efficiency", "mass_change")
DYNAMICS_FAULTS = ("mean_motion_error",)
PLANT_CHANGES = ("thrust_efficiency", "mass_change", *DYNAMICS_FAULTS)  # faults that change the plant itself
TIMING_FAULTS = ("clock_stall",)
WORLD_FAULTS = SENSOR_FAULTS + THRUSTER_FAULTS + DYNAMICS_FAULTS + TIMING_FAULTS
# the parameters each kind takes in a scenario's [[faults]] entry, beyond kind, at and duration
PARAMS: dict[str, tuple[str, ...]] = {
    "sensor_dropout": (), "sensor_bias": ("bias",), "sensor_outliers": ("rate", "magnitude"),
    "sensor_noise": ("factor",), "thruster_stuck": ("axis", "value"), "thruster_dead": ("axis",),
    "thrust_efficiency": ("axis", "efficiency"), "mass_change": ("ratio",), "mean_motion_error": ("ratio",),
    "clock_stall": ("duration",),
}
Seconds = Annotated[float, Meta(ge=0)]
Duration = Annotated[float, Meta(gt=0)] | None  # s; None: to the end of the run (JSON has no infinity)


class FaultSpec(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """One declared world fault (a scenario's ``[[faults]]`` entry); parameters a kind does not use stay default."""

    kind: str
    at: Seconds
    duration: Duration = None
    bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rate: Annotated[float, Meta(ge=0, le=1)] = 0.0
    magnitude: Annotated[float, Meta(ge=0)] = 0.0
    factor: Annotated[float, Meta(ge=1)] = 1.0
    axis: Annotated[int, Meta(ge=0, le=2)] = 0
    value: float = 0.0
    efficiency: Annotated[float, Meta(ge=0, le=1)] = 1.0
    ratio: Annotated[float, Meta(ge=0.1, le=10)] = 1.0

    def active(self, t: float) -> bool:
        return self.at <= t and (self.duration is None or t < self.at + self.duration)


class WorldFaults:
    """The faults of a run: ``measure`` turns the true sensor reading into the faulty one, ``actuate`` the
    commanded thrust into the applied one."""

    def __init__(self, faults: list[FaultSpec], sigma: float, seed: int) -> None:
        unknown = [f.kind for f in faults if f.kind not in WORLD_FAULTS]
        if unknown:
            raise ValueError(f"not world faults: {', '.join(unknown)}")
        self.faults = faults
        self.sigma = sigma
        self.rng = np.random.default_rng(seed)  # its own stream: the nominal sensor noise is not disturbed
        self.stalled: set[int] = set()  # the clock stalls that have happened

    def stall_s(self, t: float) -> float:
        """Wall seconds the clock stalls before the step at t: each clock_stall once, at the first step at or
        after its start."""
        due = [i for i, f in enumerate(self.faults) if f.kind == "clock_stall" and i not in self.stalled and t >= f.at]
        self.stalled.update(due)
        return sum(self.faults[i].duration or 0.0 for i in due)

    def measure(self, t: float, z: Array | None) -> Array | None:
        if z is None:
            return None
        z = z.copy()
        for f in self.faults:
            if not f.active(t):
                continue
            if f.kind == "sensor_dropout":
                return None
            if f.kind == "sensor_bias":
                z += np.array(f.bias)
            elif f.kind == "sensor_outliers" and self.rng.uniform() < f.rate:
                direction = self.rng.standard_normal(3)
                z += f.magnitude * direction / np.linalg.norm(direction)
            elif f.kind == "sensor_noise":
                z += self.sigma * math.sqrt(max(f.factor**2 - 1.0, 0.0)) * self.rng.standard_normal(3)
        return z

    def actuate(self, t: float, u: Array) -> Array:
        u = np.array(u, dtype=float)
        for f in self.faults:
            if not f.active(t):
                continue
            if f.kind == "thruster_stuck":
                u[f.axis] = f.value
            elif f.kind == "thruster_dead":
                u[f.axis] = 0.0
            elif f.kind == "thrust_efficiency":
                u[f.axis] *= f.efficiency
            elif f.kind == "mass_change":
                u /= f.ratio
        return u
