"""The estimator's face: its configuration, what it says and hears on the bus, and how its core is built."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import msgspec
import numpy as np
from msgspec import Meta

from bus_schema.messages import Role
from services.estimator.core import ORBITAL, MeasurementStream, RelativeStateEstimator

SERVICE = "estimator"
ROLE = Role(publishes=("estimate", "abort/estimate"), subscribes=("sensor",), serves=("estimator/smoothed",))


class EstimatorSettings(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The scenario's [estimator] section: the navigation filter's model and tuning."""

    model: Annotated[Literal["cw", "cw_j2", "kinematic"], Meta(
        description="\"cw\" (nominal Clohessy–Wiltshire, this mean motion), \"cw_j2\" (the same with the orbit's J2, "
                    "Schweighart–Sedwick's linear model) or \"kinematic\" (double integrator)")]
    accel_noise: Annotated[float, Meta(ge=0, description="process noise: white acceleration density, scenario "
                                                         "units/s²·√s")]
    initial_position_sigma: Annotated[float, Meta(gt=0, description="prior σ of the position at the first "
                                                                    "measurement")]
    initial_velocity_sigma: Annotated[float, Meta(gt=0, description="prior σ of the velocity at the first "
                                                                    "measurement")]
    innovation_gate: Annotated[float, Meta(gt=0, description="a measurement with χ² innovation d² (3 dof) beyond "
                                                             "this is an outlier, not fused")]
    max_rejections: Annotated[int, Meta(ge=0, description="outliers in a row after which the filter re-initialises "
                                                          "at the measurement (or takes them for a sensor's step: "
                                                          "isolate_sensor_steps)")]
    efficiency_sigma: Annotated[float, Meta(ge=0, description="prior σ of each thruster axis's efficiency "
                                                              "(delivered / commanded thrust), estimated by the "
                                                              "filter; 0: assumed 1, not estimated")]
    efficiency_noise: Annotated[float, Meta(ge=0, description="how fast the efficiencies may change: random-walk "
                                                              "density, 1/√s")]
    disturbance_sigma: Annotated[float, Meta(ge=0, description="prior σ of each mode of the unknown acceleration D v "
                                                               "(drag, J2 forcing), which the filter estimates "
                                                               "with a copy of the exosystem per axis; 0: not "
                                                               "estimated")] = 0.0
    disturbance_noise: Annotated[float, Meta(ge=0, description="how fast those modes may drift: random-walk density, "
                                                               "scenario units/s²/√s")] = 0.0
    refit_mean_motion: Annotated[bool, Meta(description="when a window's innovations fail their χ² test, fit the CW "
                                                        "model's mean motion to it by maximum likelihood and fly on "
                                                        "with the fit if it explains the data (\"cw\", "
                                                        "\"cw_j2\")")] = True
    fading: Annotated[bool, Meta(description="once its innovations stay biased (a model that is wrong), the "
                                             "navigation filter fades its predictions' covariance to match them, so "
                                             "that its band holds what the model misses; once their spread outgrows "
                                             "the declared σ, it estimates the sensor's noise from them; the "
                                             "learner's windows are smoothed without either")] = True
    isolate_sensor_steps: Annotated[bool, Meta(description="when the outliers in a row that reach max_rejections "
                                                           "are one constant offset (a sensor that stepped: a "
                                                           "vehicle cannot jump), take it for the sensor's bias and "
                                                           "correct every later measurement by it instead of "
                                                           "re-initialising on them")] = True


class EstimatorConfig(msgspec.Struct, forbid_unknown_fields=True):
    dt: float
    mean_motion: float  # the nominal model's (the scenario's orbit.mean_motion)
    j2_s: float  # Schweighart–Sedwick's s of the scenario's orbit (the "cw_j2" model's J2)
    sigma: float  # the sensor's noise σ, as the scenario declares it
    exosystem: list[list[float]]  # E as the operator states it: the modes an unknown disturbance D v can have
    history: int  # filtered steps kept for windows the learner may still ask for
    settings: EstimatorSettings
    abort_every: int = 0  # every this many steps the estimate also goes to the abort monitor (0: no monitor)
    publish_every: int = 1  # lockstep: the estimate is published every this many steps, the controller's command steps
    # where each estimator process writes every step's estimate (k, x̂, √diag P), as estimates_file names it
    # ("": nowhere); the ground merges them once the run ends (deploy.run.ground.merge_estimates)
    estimates_path: str = ""


ESTIMATES_COLUMNS = {"k": (), "x": (6,), "sigma": (6,)}  # an estimates file's columns: the step, x̂ and √diag P


def estimates_file(path: str, pid: int) -> Path:
    """This process's own estimates file beside ``path`` (estimates.npz -> estimates.<pid>.npz): a restarted
    estimator must not write over the rows of the one it replaced."""
    p = Path(path)
    return p.with_name(f"{p.stem}.{pid}{p.suffix}")


def build(cfg: EstimatorConfig, *, history: int | None = None, disturbance_noise: float | None = None,
          mean_motion: float | None = None, smoothing: bool = False) -> RelativeStateEstimator:
    """The filter the scenario's [estimator] section describes; ``smoothing``: the second filter, whose windows the
    learner gets, which neither fades nor decides for itself what the sensor did (see core.advance)."""
    e = cfg.settings
    return RelativeStateEstimator(dt=cfg.dt, model=e.model, mean_motion=cfg.mean_motion if mean_motion is None
                                  else mean_motion, j2_s=cfg.j2_s, sigma=cfg.sigma,
                                  accel_noise=e.accel_noise, initial_position_sigma=e.initial_position_sigma,
                                  initial_velocity_sigma=e.initial_velocity_sigma,
                                  history=cfg.history if history is None else history,
                                  gate=e.innovation_gate, max_rejections=e.max_rejections,
                                  efficiency_sigma=e.efficiency_sigma, efficiency_noise=e.efficiency_noise,
                                  disturbance_sigma=e.disturbance_sigma,
                                  disturbance_noise=e.disturbance_noise if disturbance_noise is None
                                  else disturbance_noise,
                                  exosystem=np.array(cfg.exosystem),
                                  fading=e.fading and not smoothing,
                                  isolate_sensor_steps=e.isolate_sensor_steps and not smoothing)


def build_stream(cfg: EstimatorConfig) -> MeasurementStream:
    """The estimator's per-message core. When the disturbance's modes may drift (``disturbance_noise`` > 0) the
    published estimates come from that navigation filter, whose band then holds what the nominal model misses over a
    long flight; the learner's windows are smoothed by a second filter fed the same measurements that holds the
    modes constant, as they are over a window. One filter would trade the two: measured on approach, a drift of
    1e-9 made the filter 100 % consistent (50.7 % without) and the smoothed window the learner gets 13 % off in L.

    Both are rebuilt at another mean motion when a window refits it (MeasurementStream.smoothed)."""
    two = cfg.settings.disturbance_sigma > 0 and cfg.settings.disturbance_noise > 0

    def rebuild(mean_motion: float, history: int | None) -> tuple[RelativeStateEstimator,
                                                                    RelativeStateEstimator | None]:
        if two:
            return (build(cfg, history=1, mean_motion=mean_motion),
                    build(cfg, history=history, disturbance_noise=0.0, mean_motion=mean_motion, smoothing=True))
        return build(cfg, history=history, mean_motion=mean_motion), None

    orbital = cfg.settings.model in ORBITAL
    refit = cfg.settings.refit_mean_motion and orbital
    return MeasurementStream(*rebuild(cfg.mean_motion, None), mean_motion=cfg.mean_motion if orbital else 0.0,
                             rebuild=rebuild if refit else None, abort_every=cfg.abort_every,
                             publish_every=cfg.publish_every)
