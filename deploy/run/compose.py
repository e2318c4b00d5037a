"""``python -m deploy.run.compose PLAN``: a vehicle's flight services hosted in one process (``adpdock run
--compose``), the ROS 2 component-container idea.

PLAN is JSON: ``{"counts": FILE, "services": [{"service": name, "argv": [...]}, …]}``, each argv what
``python -m <that service>`` would be given, FILE where the host writes its CPU time as it stops (the services'
own counts leave CPU out: it is the process's). Every service runs its own ``run(args)`` on a thread of its own
and is still its own Zenoh node: its own session, keys, liveliness token, heartbeat, counts file and
access-control role. What they share is the interpreter (one start-up instead of four, one GIL) and the
process's fate: a crash or a kill takes them all, so a scenario's process faults need separate processes.

SIGTERM or SIGINT stops every node; the host ends once each service's ``run`` has returned (each closes its own
session), with the worst exit code among them. A service that fails its configuration exits the host with 2.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import signal
import sys
import threading
import time
from typing import Any

from bus_schema.runtime import (
    BusUnavailableError,
    ConfigError,
    bus_arguments,
    log,
    nodes,
    share_process,
    stop_all_nodes,
    write_atomic,
)

# the flight services a host carries, and where each one's run(args) is
RUNS = {"params": "services.params.node", "estimator": "services.estimator.node",
        "controller": "services.controller.node", "learner": "services.learner.node"}
HOST = "flight"  # the host's own name: its process, log and counts file


def parse(plan: list[dict[str, Any]]) -> list[tuple[str, argparse.Namespace]]:
    """Each planned service's name and parsed arguments (the node's own command line)."""
    out = []
    for entry in plan:
        name = entry["service"]
        if name not in RUNS:
            raise ConfigError(f"a composed host carries {', '.join(RUNS)}, not {name!r}")
        parser = argparse.ArgumentParser(prog=f"{HOST}:{name}", exit_on_error=False)
        bus_arguments(parser)
        try:
            out.append((name, parser.parse_args(entry["argv"])))
        except argparse.ArgumentError as exc:
            raise ConfigError(f"{name}: {exc}") from None
    return out


def host(services: list[tuple[str, argparse.Namespace]], counts_path: str) -> int:
    codes: dict[str, int] = {}
    share_process()

    def serve(name: str, args: argparse.Namespace) -> None:
        try:
            codes[name] = importlib.import_module(RUNS[name]).run(args)
        except (ConfigError, ValueError) as exc:
            sys.stderr.write(f"{name}: {exc}\n")
            codes[name] = 2
        except BusUnavailableError as exc:
            sys.stderr.write(f"{name}: {exc}\n")
            codes[name] = 1
        except Exception as exc:  # one service's failure must still stop its neighbours cleanly
            log(name, "error", "service failed", reason=repr(exc))
            codes[name] = 1
        if codes[name] != 0:
            stop_all_nodes()  # the host stands or falls whole: the supervisor restarts it as one

    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop_all_nodes())
    threads = [threading.Thread(target=serve, args=(name, args), name=name) for name, args in services]
    for t in threads:
        t.start()
    ready = 0.0  # CPU time once the last service was ready (a node leaves nodes() as it closes)
    while any(t.is_alive() for t in threads):
        for t in threads:
            t.join(timeout=0.1)  # short joins: the main thread stays free to run the signal handler
        ready = max([ready, *(n.ready_cpu_s for n in nodes())])
    counts = {"cpu_s": round(time.process_time(), 3), "cpu_ready_s": round(ready, 3), "codes": codes}
    log(HOST, "info", "stopped", **counts)
    if counts_path:
        write_atomic(counts_path, json.dumps(counts).encode())
    return max(codes.values(), default=0)


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    started = time.monotonic()
    try:
        if len(argv) != 1:
            raise ConfigError("usage: python -m deploy.run.compose PLAN (a JSON list of {service, argv})")
        with open(argv[0], encoding="utf-8") as fh:
            plan = json.load(fh)
        code = host(parse(plan["services"]), plan.get("counts", ""))
    except (ConfigError, OSError, json.JSONDecodeError, KeyError, TypeError) as exc:
        sys.stderr.write(f"{HOST}: {exc}\n")
        code = 2
    log(HOST, "info", "exiting", code=code, uptime_s=round(time.monotonic() - started, 3))
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)  # as service_main: no Zenoh thread left behind keeps the host alive


if __name__ == "__main__":
    main()
