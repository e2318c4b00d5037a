"""The whole mission in one process: plant, sensor, estimator, controller and learner cores in lockstep.

This is the baseline the multi-process run over Zenoh is measured against, and the order of operations
per step is the bus protocol's, so the two agree bit for bit on a lockstep run:

    step k:  plant has x_k, v_k  ─► sensor z_k (every sensor_every steps), truth, exostate
             estimator: predict with u_{k−1} (the held command, echoed by the actuator), update with z_k
             learner: exostate v_k; at a window's end it smooths [k0, k_end], learns and offers gains (the
                      barrier before command k); with learning.monitor_s it checks its value function on fresh
                      data and asks the controller to re-learn (services/learner/windows.py, as on the bus)
             controller: on command steps, u_k from the mode machine; between them the held u
                      (services/controller/core.Controller, as on the bus)
             plant: hold u_k over [t_k, t_{k+1})
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bus_schema.faults import GainsCorrupt
from bus_schema.messages import (
    CommandResult,
    Event,
    EventCode,
    Exostate,
    GainSet,
    Measurement,
    Mode,
    OperatorCommand,
    Outputs,
    Range,
    RelearnRequest,
    StateEstimate,
    decode,
    encode,
)
from deploy.analysis.fidelity import fidelity
from deploy.scenario import Scenario, changed_model
from deploy.scenario.configs import service_configs
from deploy.scenario.expectations import RunFacts, evaluate
from numerics.kron import Array
from numerics.metrics import max_abs, relative_error
from services.abort_monitor.spec import build as build_monitor
from services.controller.spec import build as build_controller
from services.estimator.spec import build_stream
from services.learner.windows import WindowLearner
from services.safety.core import judged
from sim_bridge.faults import WorldFault
from sim_bridge.oracle import Optimum, gain_cost, optimum
from sim_bridge.plant.spec import build as build_plant
from sim_bridge.plant.spec import change_dynamics, range_sensor


@dataclass
class MissionLog:
    """Per-step records of a run (truth, estimate, command, mode), from which the summary is computed."""

    t: list[float] = field(default_factory=list)
    x: list[Array] = field(default_factory=list)
    x_hat: list[Array] = field(default_factory=list)
    x_sigma: list[Array] = field(default_factory=list)  # the estimate's σ per state (its covariance's diagonal)
    v: list[Array] = field(default_factory=list)
    u: list[Array] = field(default_factory=list)
    u_applied: list[Array] = field(default_factory=list)
    mode: list[int] = field(default_factory=list)
    intervened: list[bool] = field(default_factory=list)  # the run-time assurance filter changed the command
    events: list[Event] = field(default_factory=list)  # stamped with the step at which they were said
    releases: list[GainSet] = field(default_factory=list)

    def arrays(self) -> dict[str, Array]:
        return {name: np.asarray(getattr(self, name))
                for name in ("t", "x", "x_hat", "x_sigma", "v", "u", "u_applied", "mode", "intervened")}


UNKNOWN_SIGMA = 1e5  # σ at or above this is the estimator's "nothing known yet" (√1e12)


def within_3sigma(err: Array, sigma: Array) -> float | None:
    """The share of estimation errors x̂ − x (every state, every step the estimator knew something) inside its own
    3σ: 99.7 % for a consistent filter. None when it never knew anything."""
    known = np.all(sigma < UNKNOWN_SIGMA, axis=1)
    return float(np.mean(np.abs(err[known]) <= 3.0 * sigma[known])) if known.any() else None


def safety_report(s: Scenario, log: dict[str, Array]) -> dict[str, Any]:
    """Whether the filter and the abort monitor flew, how many steps flew on a command the filter changed, when
    the first retreat (ABORT: the monitor's, an operator's or a fault's near the chief) began, and under
    ``constraints`` each constraint the scenario declares, judged on the truth: its smallest margin, the steps
    that broke it and when first."""
    retreat = np.asarray(log["mode"]) == Mode.ABORT
    return {"enabled": s.safety.enabled,
            "intervened_steps": int(np.sum(log["intervened"])) if "intervened" in log else 0,
            "abort_monitor": s.safety.abort,
            "retreat_at_s": float(log["t"][np.argmax(retreat)]) if retreat.any() else None,
            "constraints": judged(s.safety, log["t"], log["x"], s.orbit.mean_motion) if len(log["t"]) else {}}


def docking_summary(s: Scenario, log: dict[str, Array]) -> dict[str, Any]:
    """Tracking error and relative speed against the reference −Fv, whether and when docked, delta-v."""
    model = s.model()
    x, v, u, t = log["x"], log["v"], log["u"], log["t"]
    if not len(t):  # stopped before the first step was flown
        return {"docked": False, "docked_at_s": None, "final_tracking_error": None, "final_relative_speed": None,
                "max_thrust": 0.0, "delta_v": 0.0}
    ref_pos = -(v @ model.F.T)
    ref_vel = -(v @ (model.F @ model.E).T)
    pos_err = np.linalg.norm(x[:, :3] - ref_pos, axis=1)
    vel_err = np.linalg.norm(x[:, 3:] - ref_vel, axis=1)
    inside = (pos_err < s.success.position_tolerance) & (vel_err < s.success.speed_tolerance)
    dwell = max(1, round(s.success.dwell_s / s.dt))
    docked_at = None
    run = 0
    for i, ok in enumerate(inside):
        run = run + 1 if ok else 0
        if run >= dwell:
            docked_at = float(t[i - dwell + 1])
            break
    return {
        "docked": docked_at is not None,
        "docked_at_s": docked_at,
        "final_tracking_error": float(pos_err[-1]),
        "final_relative_speed": float(vel_err[-1]),
        "max_thrust": float(np.abs(u).max()) if len(u) else 0.0,
        "delta_v": float(np.sum(np.linalg.norm(u, axis=1)) * s.dt),
    }


def expectations_report(s: Scenario, record: dict[str, Array], docked_at_s: float | None,
                        facts: RunFacts) -> dict[str, Any]:
    """The scenario's faults and whether each expected response held (empty without [[expect]])."""
    outcomes = evaluate(s.expectations, s.faults, record, reference_F=s.F, thrust_limit=s.controller.thrust_limit,
                        docked_at_s=docked_at_s, facts=facts, safety=s.safety, mean_motion=s.orbit.mean_motion)
    return {"faults": [f.kind for f in s.faults], "expectations": [o.as_json() for o in outcomes],
            "passed": all(o.passed for o in outcomes)}


def gains_report(K: Array | None, L: Array | None, best: Optimum) -> dict[str, Any]:
    """Learned gains beside the oracle's: max abs and relative errors (None when nothing was learned)."""
    if K is None or L is None:
        return {"K": None, "L": None, "errors": None, "relative_errors": None}
    return {"K": K.tolist(), "L": L.tolist(),
            "errors": {"K": max_abs(K, best.K), "L": max_abs(L, best.L)},
            "relative_errors": {"K": relative_error(K, best.K), "L": relative_error(L, best.L)}}


def truth_report(s: Scenario, K: Array | None, L: Array | None) -> dict[str, Any]:
    """On the nonlinear truth: the learned gains against the linear oracle's, and what each costs on the linear
    model (gain_cost), the only plant with matrices to judge a gain by."""
    model = s.model()
    best = optimum(model, s.Q, s.R, s.Qbar, s.Rbar)
    costs = {"linear_oracle": gain_cost(model, s.Q, s.R, best.K, best.L)}
    if K is not None and L is not None:
        costs["learned"] = gain_cost(model, s.Q, s.R, K, L)
    return {"truth": s.plant.truth, **gains_report(K, L, best), "costs": costs}


def relearn_times(events: list[Event]) -> tuple[float | None, float | None]:
    """(when the learner saw the plant change, when the controller took gains after the first) from the run's
    events; None where it did not happen."""
    detected = next((e.t for e in events if e.code is EventCode.PLANT_CHANGE), None)
    swapped = next((e.t for e in events if e.code is EventCode.GAINS_ACCEPTED and e.version > 1), None)
    return detected, swapped


def release_report(s: Scenario, g: GainSet | None) -> dict[str, Any] | None:
    """The last release's provenance: its version, how long the window it was learned on was (one whose gains were
    too uncertain grows) and how uncertain its L is (None: not measured); None when nothing was released."""
    if g is None:
        return None
    return {"version": g.version, "window_s": (g.window_k1 - g.window_k0) * s.dt,
            "L_uncertainty": None if g.L_uncertainty < 0 else g.L_uncertainty}


def release_gains(g: GainSet) -> tuple[int, Array, Array]:
    """A gains release as relearn_report takes it: (version, K, L)."""
    return g.version, np.reshape(g.K, (3, 6)), np.reshape(g.L, (3, g.q))


def relearn_report(s: Scenario, releases: list[tuple[int, Array, Array]], detected_at_s: float | None,
                   swapped_at_s: float | None) -> dict[str, Any]:
    """The last release against the oracle of the plant as the faults left it (scenario.changed_model), and what
    each controller costs on that plant: the first release (learned before the change), the last, the oracle's,
    and the model-based gains of the nominal model (gain_cost: LQR cost and steady tracking error)."""
    changed = changed_model(s)
    best = optimum(changed, s.Q, s.R, s.Qbar, s.Rbar)
    nominal = optimum(s.model(), s.Q, s.R, s.Qbar, s.Rbar)
    costs = {"oracle": gain_cost(changed, s.Q, s.R, best.K, best.L),
             "nominal_model": gain_cost(changed, s.Q, s.R, nominal.K, nominal.L)}
    last = releases[-1] if releases else (None, None, None)
    if releases:
        (_, K0, L0), (_, K, L) = releases[0], last
        costs.update(old=gain_cost(changed, s.Q, s.R, K0, L0), new=gain_cost(changed, s.Q, s.R, K, L))
    return {**gains_report(last[1], last[2], best), "reference": {"K": best.K.tolist(), "L": best.L.tolist()},
            "detected_at_s": detected_at_s, "swapped_at_s": swapped_at_s,
            "versions": [v for v, _K, _L in releases], "costs": costs}


def needs_bus(s: Scenario) -> str | None:
    """The first fault the in-process run cannot fly: bus and process faults need the bus and its processes,
    a clock stall real time. None if there is none. A gains_corrupt fault is a pure change of the release: the
    in-process run applies it where the learner's gains reach the controller, as the learner's node does."""
    kinds = [f.kind for f in s.faults if not isinstance(f, WorldFault | GainsCorrupt) or f.kind == "clock_stall"]
    return kinds[0] if kinds else None


def fly_mission(s: Scenario, duration_s: float | None = None) -> dict[str, Any]:
    """Fly the scenario in-process; returns the summary the multi-process run also reports.

    World faults only (see :func:`needs_bus`)."""
    if needs_bus(s):
        raise ValueError(f"scenario {s.name} injects {needs_bus(s)}, which needs the services on the bus; "
                         "run it without --in-process")
    steps = round((duration_s or s.run.duration_s) * s.learning.sample_rate_hz)
    cfg = service_configs(s, steps=steps)
    best = optimum(s.model(), s.Q, s.R, s.Qbar, s.Rbar)
    plant, sensor, faults = build_plant(cfg.plant)
    ranger = range_sensor(cfg.plant)
    estimator = build_stream(cfg.estimator)
    controller = build_controller(cfg.controller)
    requests: list[RelearnRequest] = []  # the controller's re-learn requests, for the learner after its step
    estimates: list[StateEstimate] = []  # the estimator's, for the controller after the learner's step

    def relearn() -> CommandResult:
        """The learner's re-learn query, answered by the controller core as its node would."""
        result, out = controller.operator(OperatorCommand(command="relearn", source="learner"))
        take("controller", out)
        return result

    learner = WindowLearner(cfg.learner, fetch=estimator.smoothed, ask_relearn=relearn)
    monitor = build_monitor(cfg.abort_monitor) if cfg.abort_monitor is not None else None
    log = MissionLog()
    corrupt = [f for f in s.faults if isinstance(f, GainsCorrupt)]
    u_prev = np.zeros(3)
    command = np.zeros(3)
    mode = int(Mode.STANDBY)
    intervened = False

    def take(source: str, out: Outputs) -> None:
        """What a core said: to the other core, as the bus would carry it, and into the log."""
        nonlocal command, mode, intervened
        log.events += [Event(k=k, t=k * s.dt, source=source, severity=int(e.severity), text=e.text, code=e.code,
                             version=e.version) for e in out.events]
        for name, m in out.messages:
            if name == "estimate":
                estimates.append(m)
            elif name == "cmd/thrust":
                command, mode, intervened = np.array(m.u), m.mode, m.intervened
            elif name in ("abort/estimate", "abort/command"):
                if monitor is not None:  # as on the bus: the estimate and the command of each period's step
                    take("abort_monitor", monitor.on_message(name, m))
            elif name == "abort/verdict":
                take("controller", controller.on_message(name, m, 0.0))
            elif name == "learner/request":
                requests.append(m)
            elif name in ("gains", "learner/status"):
                if name == "gains":
                    for f in corrupt:
                        if f.active("gains", m.t):
                            m = decode(f.corrupt(encode(m)), GainSet, "gains")
                    log.releases.append(m)
                take("controller", controller.on_message(name, m, 0.0))

    for k in range(steps):
        t = k * s.dt
        x, v = plant.x, plant.v
        z = faults.measure(t, sensor.measure(k, x))
        distance = None if ranger is None else ranger.measure(k, x)
        if distance is not None and monitor is not None:  # the plant's first word of the step, as on the bus
            take("abort_monitor", monitor.on_message("range", Range(k=k, t=t, range=distance)))
        take("estimator", estimator.on_measurement(Measurement(k=k, t=t, position=None if z is None else z.tolist(),
                                                               thrust_prev=u_prev.tolist())))
        exostate = Exostate(k=k, t=t, v=v.tolist())
        # The learner first: a window that closes here is answered before its last step is commanded (the
        # lockstep barrier); a re-learn it asks for opens from the controller's next command step.
        take("learner", learner.on_exostate(exostate))
        while requests:
            take("learner", learner.on_request(requests.pop(0)))
        take("controller", controller.on_message("exostate", exostate, 0.0))  # lockstep: no wall time
        while estimates:  # a command step's (configs.command_steps); between them the command is held
            take("controller", controller.on_message("estimate", estimates.pop(0), 0.0))
        est = estimator.last
        log.t.append(t)
        log.x.append(x)
        log.x_hat.append(np.array(est.x))
        log.x_sigma.append(np.sqrt(est.variances()))
        log.v.append(v)
        log.u.append(command)
        applied = faults.actuate(t, command)
        log.u_applied.append(applied)
        log.mode.append(mode)
        log.intervened.append(intervened)
        change_dynamics(plant, cfg.plant.dynamics_changes)
        plant.step(applied)
        u_prev = command
    arrays = log.arrays()
    facts = RunFacts(events=[(e.source, e.text) for e in log.events])
    releases = [release_gains(g) for g in log.releases]
    K, L = releases[-1][1:] if releases else (None, None)
    docking = docking_summary(s, arrays)
    return {"scenario": s.name, **gains_report(K, L, best), "fidelity": fidelity(s, K, L, learner.learned_from),
            "release": release_report(s, log.releases[-1] if log.releases else None),
            **({"relearn": relearn_report(s, releases, *relearn_times(log.events))}
               if s.learning.monitor_s > 0 else {}),
            "reference": {"K": best.K.tolist(), "L": best.L.tolist()},
            **({"nonlinear": truth_report(s, K, L)} if s.plant.truth == "nonlinear" else {}),
            **docking, "safety": safety_report(s, arrays),
            **expectations_report(s, arrays, docking["docked_at_s"], facts),
            "estimator": {"within_3sigma": within_3sigma(arrays["x_hat"] - arrays["x"], arrays["x_sigma"])},
            "mode": Mode(mode).name,
            "events": [f"[{e.source}] {e.text}" for e in log.events], "sim_s": steps * s.dt, "log": arrays}
