"""The estimator process: ``python -m services.estimator``.

Consumes sensor (position and the thrust held before it), publishes estimate (x̂ and covariance) every step,
and answers the queryable estimator/smoothed with the RTS-smoothed trajectory over any window it still holds.
It starts at the first measurement it hears, whatever its step (a restarted estimator joins a running plant),
and predicts through steps whose messages were lost. A repeated measurement of the step it is at (the lockstep
plant sends a step again when its command is late) is answered with the same estimate again; an older one is
late and dropped. Both are counted (``duplicates``, ``late``), neither is invalid.
"""

from __future__ import annotations

import sys
import threading
from typing import NoReturn

import numpy as np

from bus_schema.messages import Measurement, Severity, SmoothedTrajectory, SmoothRequest, StateEstimate
from bus_schema.runtime import Node, QueryRefusedError, bus_config, load_config, service_main
from services.estimator.spec import ROLE, SERVICE, EstimatorConfig, build

UNKNOWN_VARIANCE = 1e12  # the covariance of an estimate before the first position: nothing known (finite on the bus)


def run(args) -> int:
    cfg: EstimatorConfig = load_config(args.config, EstimatorConfig)
    estimator = build(cfg)
    lock = threading.Lock()  # measurements and queries arrive on Zenoh threads
    last: list[StateEstimate] = []  # the estimate of the step the filter is at
    with Node(SERVICE, args.vehicle, bus_config(args), role=ROLE) as node:
        def on_query(req: SmoothRequest) -> SmoothedTrajectory:
            with lock:
                if estimator.k < req.k1:  # a normal race with the learner, not an invalid request
                    raise QueryRefusedError(f"step {req.k1} not filtered yet (at step {estimator.k})")
                window = estimator.smooth(req.k0, req.k1)  # ValueError: a window it does not hold
            return SmoothedTrajectory(k0=req.k0, k1=req.k1, x=window.x.reshape(-1).tolist(),
                                      u=window.u.reshape(-1).tolist())

        def on_measurement(msg: Measurement) -> None:
            # Filtering runs here, on the Zenoh thread: a hand-off to another thread costs more than the step.
            with lock:
                if estimator.started and msg.k <= estimator.k:
                    if msg.k == estimator.k and last:
                        node.note("duplicates", "sensor")
                        node.publish("estimate", last[0])
                    else:
                        node.note("late", "sensor")
                    return
                if estimator.started and msg.k > estimator.k + 1:
                    # Lost messages: predict through the steps they held, with the thrust held before this one
                    # (commands are held for several steps, so that is the best guess the bus leaves).
                    first = estimator.k + 1
                    for j in range(first, msg.k):
                        estimator.step(j, np.array(msg.thrust_prev), None)
                    node.event(Severity.WARNING,
                               f"no sensor message for steps {first}..{msg.k - 1}: predicted through them")
                z = None if msg.position is None else np.array(msg.position)
                if not estimator.started and z is None:
                    # Joined between sensor samples (a restart): nothing is known yet, and the estimate says so,
                    # so that the controller commands this step (zero thrust: SAFE or STANDBY) and the plant
                    # moves on to the step that brings a position.
                    node.note("before first position", "sensor")
                    node.publish("estimate", StateEstimate(k=msg.k, t=msg.t, x=[0.0] * 6,
                                                           P=np.diag([UNKNOWN_VARIANCE] * 6).reshape(-1).tolist(),
                                                           measured=False))
                    return
                if not estimator.started and msg.k > 0:
                    node.event(Severity.WARNING, f"estimator started at step {msg.k} (t = {msg.t:.2f} s): "
                                                 "initialised from this measurement")
                try:
                    est = estimator.step(msg.k, np.array(msg.thrust_prev), z)
                except ValueError as exc:
                    node.reject("sensor", str(exc))
                    return
                node.last_k, node.sim_t = msg.k, msg.t
                if est.rejected:
                    node.event(Severity.WARNING, f"measurement of step {msg.k} (t = {msg.t:.2f} s): {est.rejected}")
                last[:] = [StateEstimate(k=msg.k, t=msg.t, x=est.x.tolist(), P=est.P.reshape(-1).tolist(),
                                         measured=est.measured)]
                node.publish("estimate", last[0])

        node.serve("estimator/smoothed", on_query)
        node.subscribe("sensor", Measurement, on_measurement)
        node.ready()
        node.stop.wait()
    return 0


def main(argv: list[str] | None = None) -> NoReturn:
    service_main(SERVICE, run, argv, __doc__.splitlines()[0])


if __name__ == "__main__":
    sys.exit(main())
