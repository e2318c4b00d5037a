"""The Zenoh router: ``python -m deploy.run.router --config ROUTER.json5``.

Zenoh's own router (zenohd) is not on our registries; a Python session in router mode routes for the others.
With the configuration ``adpdock run --secure`` writes, it authenticates every client (user name and password,
and with ``--tls`` its certificate) and checks every message against the access-control list of
``deploy/security/roles.py``. It runs until SIGTERM or SIGINT.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from typing import NoReturn

from bus_schema.runtime import BusConfig, BusUnavailableError, ConfigError, log

SERVICE = "router"


def main(argv: list[str] | None = None) -> NoReturn:
    parser = argparse.ArgumentParser(prog="python -m deploy.run.router", description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True, help="the router's Zenoh configuration file")
    args = parser.parse_args(argv)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        session = BusConfig(config_file=args.config).open()
    except (ConfigError, BusUnavailableError) as exc:
        sys.stderr.write(f"router: {exc}\n")
        os._exit(2 if isinstance(exc, ConfigError) else 1)
    log(SERVICE, "info", "started", pid=os.getpid(), config=args.config)
    stop.wait()
    session.close()
    log(SERVICE, "info", "stopped")
    sys.stderr.flush()
    os._exit(0)


if __name__ == "__main__":
    main()
