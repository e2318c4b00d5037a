"""World faults: what orbit does to the sensor and the thrusters, applied by the plant in simulated time.

Pure and seeded. A fault is active over [at, at + duration) (no duration: to the end of the run).

Sensor faults change the measurement the flight software receives:
    sensor_dropout      no measurement at all
    sensor_bias         z + bias (a 3-vector, length units)
    sensor_drift        z + rate · (t − at): a bias that creeps in (``rate`` a 3-vector, length units/s)
    sensor_outliers     with probability ``rate`` per measurement, z + ``magnitude`` · (a random unit vector)
    sensor_noise        the noise σ multiplied by ``factor`` (≥ 1)
Thruster faults change the thrust the plant applies; the flight software still reports what it commanded:
    thruster_stuck      axis ``axis`` delivers ``value`` whatever is commanded
    thruster_leak       axis ``axis`` delivers ``value`` on top of the command: one thruster stuck open, the one
                        opposite still answering (a command of −value cancels it)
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

Seconds = Annotated[float, Meta(ge=0)]
Duration = Annotated[float, Meta(gt=0)] | None  # s; None: to the end of the run (JSON has no infinity)
Axis = Annotated[int, Meta(ge=0, le=2)]


class WorldFault(msgspec.Struct, forbid_unknown_fields=True, frozen=True, kw_only=True, tag_field="kind"):
    """One declared world fault (a scenario's ``[[faults]]`` entry): one Struct per kind, its ``kind`` the tag,
    its parameters its own fields, what it does to the sensor or the thrusters its own method."""

    at: Seconds
    duration: Duration = None

    @property
    def kind(self) -> str:
        return self.__struct_config__.tag

    def active(self, t: float) -> bool:
        return self.at <= t and (self.duration is None or t < self.at + self.duration)

    def measure(self, z: Array, rng: np.random.Generator, sigma: float, t: float) -> Array | None:
        """The measurement at t with this fault active (the sensor faults change it)."""
        return z

    def actuate(self, u: Array) -> Array:
        """The thrust applied with this fault active (the thruster faults change it, in place)."""
        return u


class SensorDropout(WorldFault, tag="sensor_dropout"):
    def measure(self, z: Array, rng: np.random.Generator, sigma: float, t: float) -> Array | None:
        return None


class SensorBias(WorldFault, tag="sensor_bias"):
    bias: tuple[float, float, float]  # length units

    def measure(self, z: Array, rng: np.random.Generator, sigma: float, t: float) -> Array | None:
        return z + np.array(self.bias)


class SensorDrift(WorldFault, tag="sensor_drift"):
    rate: tuple[float, float, float]  # length units per second

    def measure(self, z: Array, rng: np.random.Generator, sigma: float, t: float) -> Array | None:
        return z + np.array(self.rate) * (t - self.at)


class SensorOutliers(WorldFault, tag="sensor_outliers"):
    rate: Annotated[float, Meta(ge=0, le=1)]  # probability per measurement
    magnitude: Annotated[float, Meta(ge=0)]

    def measure(self, z: Array, rng: np.random.Generator, sigma: float, t: float) -> Array | None:
        if rng.uniform() < self.rate:
            direction = rng.standard_normal(3)
            z = z + self.magnitude * direction / np.linalg.norm(direction)
        return z


class SensorNoise(WorldFault, tag="sensor_noise"):
    factor: Annotated[float, Meta(ge=1)]  # σ multiplied by this

    def measure(self, z: Array, rng: np.random.Generator, sigma: float, t: float) -> Array | None:
        return z + sigma * math.sqrt(max(self.factor**2 - 1.0, 0.0)) * rng.standard_normal(3)


class ThrusterStuck(WorldFault, tag="thruster_stuck"):
    axis: Axis
    value: float  # delivered whatever is commanded

    def actuate(self, u: Array) -> Array:
        u[self.axis] = self.value
        return u


class ThrusterLeak(WorldFault, tag="thruster_leak"):
    axis: Axis
    value: float  # delivered on top of whatever is commanded

    def actuate(self, u: Array) -> Array:
        u[self.axis] += self.value
        return u


class ThrusterDead(WorldFault, tag="thruster_dead"):
    axis: Axis

    def actuate(self, u: Array) -> Array:
        u[self.axis] = 0.0
        return u


class ThrustEfficiency(WorldFault, tag="thrust_efficiency"):
    axis: Axis
    efficiency: Annotated[float, Meta(ge=0, le=1)]  # the share of the command delivered

    def actuate(self, u: Array) -> Array:
        u[self.axis] *= self.efficiency
        return u


class MassChange(WorldFault, tag="mass_change"):
    ratio: Annotated[float, Meta(ge=0.1, le=10)]  # the new mass over the old: 1/ratio of the acceleration

    def actuate(self, u: Array) -> Array:
        u /= self.ratio
        return u


class MeanMotionError(WorldFault, tag="mean_motion_error"):
    ratio: Annotated[float, Meta(ge=0.1, le=10)]  # the true mean motion over the nominal one


class ClockStall(WorldFault, tag="clock_stall"):
    duration: Annotated[float, Meta(gt=0)]  # wall seconds the clock stops


AnyWorldFault = (SensorDropout | SensorBias | SensorDrift | SensorOutliers | SensorNoise | ThrusterStuck
                 | ThrusterLeak | ThrusterDead | ThrustEfficiency | MassChange | MeanMotionError
                 | ClockStall)  # what a configuration decodes
KINDS: dict[str, type[WorldFault]] = {c.__struct_config__.tag: c for c in AnyWorldFault.__args__}
SENSOR_FAULTS = ("sensor_dropout", "sensor_bias", "sensor_drift", "sensor_outliers", "sensor_noise")
THRUSTER_FAULTS = ("thruster_stuck", "thruster_leak", "thruster_dead", "thrust_efficiency", "mass_change")
DYNAMICS_FAULTS = ("mean_motion_error",)
PLANT_CHANGES = ("thrust_efficiency", "mass_change", *DYNAMICS_FAULTS)  # faults that change the plant itself
TIMING_FAULTS = ("clock_stall",)
WORLD_FAULTS = tuple(KINDS)


class WorldFaults:
    """The faults of a run: ``measure`` turns the true sensor reading into the faulty one, ``actuate`` the
    commanded thrust into the applied one."""

    def __init__(self, faults: list[WorldFault], sigma: float, seed: int) -> None:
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
            if f.active(t):
                z = f.measure(z, self.rng, self.sigma, t)
                if z is None:
                    return None
        return z

    def actuate(self, t: float, u: Array) -> Array:
        u = np.array(u, dtype=float)
        for f in self.faults:
            if f.active(t):
                u = f.actuate(u)
        return u
