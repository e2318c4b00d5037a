"""The plant's face: its configuration, what it says and hears on the bus, and how the world is built from it."""

from __future__ import annotations

from typing import Annotated, Literal

import msgspec
import numpy as np
from msgspec import Meta

from bus_schema.messages import Role
from sim_bridge.faults import AnyWorldFault, WorldFaults
from sim_bridge.model import OutputRegulationModel
from sim_bridge.nonlinear import Orbit, TwoBodyPlant
from sim_bridge.plant.core import Plant, PositionSensor, RangeSensor

ROLE = Role(publishes=("sensor", "exostate", "truth", "truth/downlink", "range"), subscribes=("cmd/thrust",))
SERVICE = "plant"


class PlantSettings(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The scenario's [plant] section: where the deputy starts and which truth it flies in."""

    initial_state: Annotated[list[float], Meta(min_length=6, max_length=6, description="x(0) = [x, y, z, ẋ, ẏ, ż] "
                                                                                      "in the Hill frame, scenario "
                                                                                      "units")]
    truth: Annotated[Literal["linear", "nonlinear"], Meta(description="\"linear\" (the CW+J2 model, exactly) or "
                                                                      "\"nonlinear\" (chief and deputy as two "
                                                                      "bodies with J2, sim_bridge/nonlinear.py)")]


class SensorSettings(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The scenario's [sensor] section: the relative-position sensor the plant emulates, and an independent
    rangefinder (range_sigma) if it has one."""

    sigma: Annotated[float, Meta(ge=0, description="position noise σ per axis, scenario length units")]
    rate_hz: Annotated[float, Meta(gt=0, description="position measurements per second; must divide "
                                                     "learning.sample_rate_hz")]
    seed: Annotated[int, Meta(ge=0, description="seed of the measurement noise")]
    range_sigma: Annotated[float, Meta(ge=0, description="σ of an independent rangefinder's distance to the "
                                                         "chief, scenario length units; its ranges go to the abort "
                                                         "monitor alone, every monitor period, and no fault of the "
                                                         "position sensor reaches them; 0: none")] = 0.0


class PlantConfig(msgspec.Struct, forbid_unknown_fields=True):
    A: list[list[float]]
    B: list[list[float]]
    C: list[list[float]]
    D: list[list[float]]
    E: list[list[float]]
    F: list[list[float]]
    dt: float
    x0: list[float]
    v0: list[float]
    sensor: SensorSettings  # the scenario's [sensor] section
    sensor_every: int  # plant steps per measurement (the sample rate over sensor.rate_hz)
    steps: int
    realtime: bool
    wait_for: list[str]
    record_path: str = ""  # where to write the exact per-step record (t, x, v, u, latency) when the run ends
    faults: list[AnyWorldFault] = msgspec.field(default_factory=list)  # world faults, applied in simulated time
    fault_seed: int = 0
    start_timeout_s: float = 60.0
    command_timeout_s: float = 30.0  # lockstep: a command that never comes ends the run with an error
    resend_s: float = 0.05  # lockstep: wall seconds without command k before step k's messages are sent again
    # lockstep: the plant waits for a command only every this many steps (the command steps) and holds it in
    # between, as the controller does (service_configs says when that is exact: see command_steps)
    await_every: int = 1
    range_every: int = 0  # the rangefinder's period in steps, the abort monitor's (0: no rangefinder)
    # dynamics faults: from simulated time at_s the plant propagates with this A (row-major n×n)
    dynamics_changes: list[tuple[float, list[list[float]]]] = msgspec.field(default_factory=list)
    # the nonlinear truth (sim_bridge/nonlinear.py): (radius, inclination rad, μ, J2, Earth radius); empty: linear
    orbit: list[float] = msgspec.field(default_factory=list)


def change_dynamics(plant: Plant, changes: list[tuple[float, list[list[float]]]]) -> None:
    """Apply the dynamics change due at the plant's time, if any (each once: it comes due on one step)."""
    for at, A in changes:
        if at <= plant.t < at + plant.dt:
            plant.change_dynamics(np.array(A))


def build(cfg: PlantConfig) -> tuple[Plant | TwoBodyPlant, PositionSensor, WorldFaults]:
    model = OutputRegulationModel(**{name: np.array(getattr(cfg, name), dtype=float) for name in "ABCDEF"})
    plant = (TwoBodyPlant(model, Orbit(*cfg.orbit), cfg.dt, np.array(cfg.x0), np.array(cfg.v0)) if cfg.orbit
             else Plant(model, cfg.dt, np.array(cfg.x0), np.array(cfg.v0)))
    return (plant,
            PositionSensor(cfg.sensor.sigma, cfg.sensor_every, cfg.sensor.seed),
            WorldFaults(cfg.faults, cfg.sensor.sigma, cfg.fault_seed))


def range_sensor(cfg: PlantConfig) -> RangeSensor | None:
    """The rangefinder, if the scenario has one and a monitor to hear it (configs: range_every; its own seed: the
    sensor's + 2, the faults' being + 1)."""
    if not cfg.range_every:
        return None
    return RangeSensor(cfg.sensor.range_sigma, cfg.range_every, cfg.sensor.seed + 2)
