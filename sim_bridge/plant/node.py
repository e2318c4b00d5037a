"""The plant/sensor emulator process: ``python -m sim_bridge.plant``. It owns simulated time.

Each step k it publishes the measurement (with the thrust the actuators held before it), the exostate and
the truth (and every downlink period the truth on truth/downlink too, for the ground's watchers; with a
rangefinder, every abort-monitor period its distance to the chief on range), then obtains command k and holds it
over [t_k, t_{k+1}):

* lockstep: it waits for command k — the same seed gives the same run, bit for bit. A command that has not
  come within ``resend_s`` has its step's messages sent again, identical: a message lost on the way (or a
  service restarted since) is made good, and every service answers a repeated step with what it answered
  before, so the run stays exact. Between command steps (``await_every``, the controller's hold, when
  service_configs finds it exact) it waits for nothing and holds the command, which is all the controller
  would send there;
* real time: it waits until the wall clock reaches t_{k+1}; a command that has not arrived by then is a
  deadline miss (counted) and the newest command that did arrive, even a late one, is held. This is the HIL
  mode: a hardware plant would speak the same keys. A clock_stall fault stops the clock for a while; the
  schedule then runs on from the step it stopped at (no burst of catch-up steps).
"""

from __future__ import annotations

import queue
import sys
import time
from typing import NoReturn

import numpy as np

from bus_schema.columns import ColumnLog
from bus_schema.messages import Exostate, Measurement, Range, Severity, ThrustCommand, Truth, downlink_every
from bus_schema.runtime import Node, bus_config, load_config, log, service_main
from sim_bridge.faults import WorldFaults
from sim_bridge.plant.core import Plant, PositionSensor, RangeSensor
from sim_bridge.plant.spec import ROLE, SERVICE, PlantConfig, build, change_dynamics, range_sensor


def run(args) -> int:
    cfg: PlantConfig = load_config(args.config, PlantConfig)
    plant, sensor, faults = build(cfg)
    inbox: queue.Queue = queue.Queue()
    with Node(SERVICE, args.vehicle, bus_config(args), role=ROLE) as node:
        node.subscribe_queue("cmd/thrust", ThrustCommand, inbox)
        node.ready()
        missing = node.wait_for(cfg.wait_for, cfg.start_timeout_s)
        if node.stop.is_set():  # stopped while the others were starting: no step flown, nothing wrong
            return fly(node, cfg, plant, sensor, faults, inbox)
        if missing:
            log(SERVICE, "error", "services never came up", missing=missing)
            return 1
        return fly(node, cfg, plant, sensor, faults, inbox)


def fly(node: Node, cfg: PlantConfig, plant: Plant, sensor: PositionSensor, faults: WorldFaults,
        inbox: queue.Queue) -> int:
    # u: commanded; u_applied: what the (possibly faulty) thrusters delivered; mode: the controller's, per step;
    # intervened: the controller's run-time assurance filter changed that command;
    # latency: wall seconds from publishing step k's measurement to holding its command (NaN: deadline missed;
    # 0: a lockstep step between command steps, whose command is the held one)
    n, m, q = plant.n, plant.m, len(plant.v)
    record = ColumnLog(cfg.record_path or None, {"t": (), "x": (n,), "v": (q,), "u": (m,), "u_applied": (m,),
                                                 "mode": (), "intervened": (), "latency": ()})
    try:
        return _steps(node, cfg, plant, sensor, faults, inbox, record, range_sensor(cfg))
    finally:
        record.close()


def _steps(node: Node, cfg: PlantConfig, plant: Plant, sensor: PositionSensor, faults: WorldFaults,
           inbox: queue.Queue, record: ColumnLog, ranger: RangeSensor | None) -> int:
    C, F = plant.model.C, plant.model.F
    u = np.zeros(plant.m)
    mode, intervened = 0, False
    misses = 0
    resent = 0
    downlink = downlink_every(cfg.dt)
    start = time.monotonic()
    for k in range(cfg.steps):
        if node.stop.is_set():
            break
        stall = faults.stall_s(plant.t) if cfg.realtime else 0.0
        if stall > 0:
            node.event(Severity.WARNING, f"clock stalled at t = {plant.t:.2f} s for {stall:g} s (fault)")
            node.stop.wait(stall)
            start += stall  # the schedule runs on from here: no catch-up burst
        node.last_k, node.sim_t = k, plant.t
        x, v = plant.x, plant.v
        z = faults.measure(plant.t, sensor.measure(k, x))
        # The measurement first: it starts the critical path (estimator, then controller); the controller
        # waits for whichever of estimate k and exostate k comes last, so the order changes no number.
        sent = time.perf_counter()
        truth = Truth(k=k, t=plant.t, x=x.tolist(), e=(C @ x + F @ v).tolist())
        # the flight inputs, sent again with a late command (truth is for the ground only)
        inputs = [("sensor", Measurement(k=k, t=plant.t, position=None if z is None else z.tolist(),
                                         thrust_prev=u.tolist())),
                  ("exostate", Exostate(k=k, t=plant.t, v=v.tolist()))]
        distance = None if ranger is None else ranger.measure(k, x)
        if distance is not None:  # the abort monitor's, on its period
            inputs.append(("range", Range(k=k, t=plant.t, range=distance)))
        for stream, msg in (*inputs, ("truth", truth)):
            node.publish(stream, msg)
        if k % downlink == 0:
            node.publish("truth/downlink", truth)
        held = k % cfg.await_every != 0  # lockstep, between command steps: the controller sends nothing new
        if held:
            on_time = None
        elif cfg.realtime:
            on_time, late = await_command(node, inbox, k, start + (k + 1) * cfg.dt)
            misses += on_time is None
            command = on_time or late  # a late command is still the controller's newest word
        else:
            given_up = time.monotonic() + cfg.command_timeout_s
            while True:
                on_time, _ = await_command(node, inbox, k, min(given_up, time.monotonic() + cfg.resend_s))
                if on_time is not None or node.stop.is_set() or time.monotonic() >= given_up:
                    break
                resent += 1
                for stream, msg in inputs:
                    node.note("resent", stream)
                    node.publish(stream, msg)
            command = on_time
        if held:
            pass  # u, mode and intervened as the last command left them
        elif command is None:
            if not cfg.realtime:
                if not node.stop.is_set():
                    log(SERVICE, "error", "no command arrived", k=k, timeout_s=cfg.command_timeout_s)
                    node.event(Severity.ERROR, f"no thrust command for step {k} within {cfg.command_timeout_s:g} s")
                    return 1
                break
            # real time: nothing new came; hold the last command
        else:
            u, mode, intervened = command
        applied = faults.actuate(plant.t, u)
        record.append(t=plant.t, x=x, v=v, u=u, u_applied=applied, mode=mode, intervened=intervened,
                      latency=0.0 if held else time.perf_counter() - sent if on_time is not None else float("nan"))
        if cfg.realtime:
            wait = start + (k + 1) * cfg.dt - time.monotonic()
            if wait > 0:
                time.sleep(wait)  # pacing to the wall clock is this mode's purpose
        change_dynamics(plant, cfg.dynamics_changes)
        plant.step(applied)
    log(SERVICE, "info", "finished", steps=plant.k, deadline_misses=misses, resent_steps=resent)
    node.event(Severity.INFO,
               f"plant finished after {plant.k} steps, {misses} deadline misses, {resent} steps sent again")
    return 0


Command = tuple[np.ndarray, int, bool]  # u, the controller's mode, whether its safety filter changed u


def await_command(node: Node, inbox: queue.Queue, k: int,
                  deadline: float) -> tuple[Command | None, Command | None]:
    """The command stamped k with the controller's mode and whether its safety filter changed it (None if the
    deadline passes first), and the newest command for an earlier step that came in meanwhile (late; None if none
    did)."""
    late = None
    while not node.stop.is_set():
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            break
        try:
            _, msg = inbox.get(timeout=min(remaining, 0.5))
        except queue.Empty:
            continue
        if msg.k == k:
            return (np.array(msg.u), msg.mode, msg.intervened), late
        if msg.k > k:
            node.reject("cmd/thrust", f"command for future step {msg.k} while at step {k}")
        else:
            late = np.array(msg.u), msg.mode, msg.intervened
    return None, late


def main(argv: list[str] | None = None) -> NoReturn:
    service_main(SERVICE, run, argv, __doc__.splitlines()[0])


if __name__ == "__main__":
    sys.exit(main())
