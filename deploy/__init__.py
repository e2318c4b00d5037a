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

DEPLOY = Path(__file__).resolve().parent  # the assets beside the code: zenoh/, systemd/
ROOT = DEPLOY.parent  # the checkout: what a service process needs on its PYTHONPATH
