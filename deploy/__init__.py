"""The operator's side, by job: ``scenario/`` (the files, their sections, faults, expectations and the per-service
configurations), ``run/`` (the launcher and its supervisor, the ground view, the router, namespaces, process
faults, systemd units), ``analysis/`` (the in-process runner, reports, benchmarks, Monte Carlo),
``security/`` (roles and access control, credentials), and ``cli.py``, the ``adpdock`` command."""

import os
from pathlib import Path

# One BLAS thread per process, set before numpy loads (here, in the package every entry point imports first) and
# inherited by every service the launcher starts. The flight software is several processes on few cores, and
# OpenBLAS's threads only contend: on this 2-core machine the learner at n = 6, q = 16 took 2.6 s with its
# default two threads and 0.26 s with one; at n = 24, 0.80 s and 0.39 s.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
# Zenoh's runtimes all handed to one worker thread (its defaults: two for rx, one each for tx, net, acc and app),
# read as Zenoh starts in each process, so set here for every entry point and service alike. A process that
# handles one message at a time pays only for the hand-offs between threads. Measured here over four alternated
# pairs of 40 s lockstep docking flights: 2.7-3.1 s of the services' CPU against 3.2-3.7 s, 2.2-2.6 s of wall
# against 2.5-3.5 s. A user's own ZENOH_RUNTIME is kept.
os.environ.setdefault("ZENOH_RUNTIME", "(rx: (handover: app), tx: (handover: app), net: (handover: app), "
                                       "acc: (handover: app), app: (worker_threads: 1))")

DEPLOY = Path(__file__).resolve().parent  # the assets beside the code: zenoh/, systemd/
ROOT = DEPLOY.parent  # the checkout: what a service process needs on its PYTHONPATH
