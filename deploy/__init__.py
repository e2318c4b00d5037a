"""The operator's side, by job: ``scenario/`` (the files, their sections, faults, expectations and the per-service
configurations), ``run/`` (the launcher and its supervisor, the ground view, the router, namespaces, process
faults, systemd units), ``analysis/`` (the in-process runner, reports, benchmarks, Monte Carlo),
``security/`` (roles and access control, credentials), and ``cli.py``, the ``adpdock`` command."""

from pathlib import Path

DEPLOY = Path(__file__).resolve().parent  # the assets beside the code: zenoh/, systemd/
ROOT = DEPLOY.parent  # the checkout: what a service process needs on its PYTHONPATH
