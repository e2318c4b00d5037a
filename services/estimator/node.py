"""The estimator process: ``python -m services.estimator``.

Consumes sensor (position and the thrust held before it), publishes estimate (x̂ and covariance) every step and
writes it to its own estimates file for the report, and answers the queryable estimator/smoothed with the
RTS-smoothed trajectory over any window it still holds.
What it does with each measurement (joining a running plant, predicting through lost steps, duplicates and
late ones) is :class:`services.estimator.core.MeasurementStream`; this node only locks, feeds it and publishes.
"""

from __future__ import annotations

import os
import sys
import threading
from typing import NoReturn

import numpy as np

from bus_schema.columns import ColumnLog
from bus_schema.messages import Measurement, SmoothedTrajectory, SmoothRequest
from bus_schema.runtime import Node, QueryRefusedError, bus_config, load_config, service_main
from services.estimator.core import NotFilteredYetError
from services.estimator.spec import ESTIMATES_COLUMNS, ROLE, SERVICE, EstimatorConfig, build_stream, estimates_file


def run(args) -> int:
    cfg: EstimatorConfig = load_config(args.config, EstimatorConfig)
    stream = build_stream(cfg)
    lock = threading.Lock()  # measurements and queries arrive on Zenoh threads
    # Every step's estimate, written here rather than sent to the ground: a second subscriber to the per-step
    # estimate cost the lockstep 14–31 % of its speed (A/B pairs of 40 s docking flights)
    written = ColumnLog(estimates_file(cfg.estimates_path, os.getpid()) if cfg.estimates_path else None,
                        ESTIMATES_COLUMNS)
    last_k = -1  # an estimate sent again (a step the plant sent again) is written once
    with Node(SERVICE, args.vehicle, bus_config(args), role=ROLE) as node:
        def on_query(req: SmoothRequest) -> SmoothedTrajectory:
            try:  # the stream takes the lock itself: a mean-motion refit searches without holding it
                return stream.smoothed(req.k0, req.k1, lock)  # ValueError: a window it does not hold
            except NotFilteredYetError as exc:
                raise QueryRefusedError(str(exc)) from None

        def on_measurement(msg: Measurement) -> None:
            nonlocal last_k
            # Filtering runs here, on the Zenoh thread: a hand-off to another thread costs more than the step.
            with lock:
                out = stream.on_measurement(msg)
                node.emit(out, clock="estimate")
                est = stream.last  # every step's, published or not (see MeasurementStream)
                if est is not None and est.k > last_k:
                    last_k = est.k
                    written.append(k=est.k, x=est.x, sigma=np.sqrt(est.variances()))

        node.serve("estimator/smoothed", on_query)
        node.subscribe("sensor", Measurement, on_measurement)
        node.ready()
        node.stop.wait()
    with lock:  # the session is closed: no measurement comes any more
        written.close()
    return 0


def main(argv: list[str] | None = None) -> NoReturn:
    service_main(SERVICE, run, argv, __doc__.splitlines()[0])


if __name__ == "__main__":
    sys.exit(main())
