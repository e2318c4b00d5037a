"""The bus's floor: a bare lockstep chain of three processes on adpdock's own Zenoh settings, doing no work.

plant → estimator → controller → plant, 200 B payloads, the plant sending step k + 1 once command k is back:
what one lockstep step costs when nothing but the bus runs. ``adpdock bench`` reports our lockstep step as a
multiple of it.

* :func:`bare_chain` runs the chain with this process as the plant and returns the wall seconds a step took.
* ``python -m deploy.run.bare_chain IN OUT ENDPOINT``: one relay; every sample on IN goes out on OUT unchanged,
  taken with ``recv()`` on the main thread. It ends when its stdin closes.

Each session is opened as a service's is (:class:`bus_schema.runtime.BusConfig`: peer, loopback, the same
transmit queue), and each put is made as ``Node`` makes it: express, BLOCK on the command, DROP on the others.
"""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
import threading
import time

import zenoh

from bus_schema.runtime import ONE_SERVICE_RUNTIME, BusConfig
from deploy import ROOT

PAYLOAD = b"x" * 200
HOPS = ("bare/sensor", "bare/estimate", "bare/cmd")  # the chain's keys, in order
START_TIMEOUT_S = 30.0


def _congestion(key: str) -> zenoh.CongestionControl:
    return zenoh.CongestionControl.BLOCK if key == HOPS[-1] else zenoh.CongestionControl.DROP


def relay(inbound: str, outbound: str, endpoint: str) -> None:
    # as the launcher starts a service: a loopback port of its own, connected to the hub; gossip meshes them
    with BusConfig(connect=(endpoint,), listen=("tcp/127.0.0.1:0",)).open() as session:
        out, congestion = zenoh.KeyExpr(outbound), _congestion(outbound)
        sub = session.declare_subscriber(inbound, zenoh.handlers.FifoChannel(64))
        _token = session.liveliness().declare_token(f"bare/alive/{outbound}")  # bound: dropped, it is undeclared

        def until_stdin_closes() -> None:
            sys.stdin.read()
            os._exit(0)  # the blocked recv() and Zenoh's threads cannot keep a relay past its bench

        threading.Thread(target=until_stdin_closes, daemon=True).start()
        while True:
            session.put(out, sub.recv().payload.to_bytes(), express=True, congestion_control=congestion)


def bare_chain(steps: int = 5000, warmup: int = 500) -> float:
    """Wall seconds per lockstep step, the mean over ``steps`` steps after ``warmup`` unmeasured ones."""
    from deploy.run.processes import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {"ZENOH_RUNTIME": ONE_SERVICE_RUNTIME, **os.environ, "PYTHONPATH": str(ROOT)}  # as a service's
    relays: list[subprocess.Popen] = []
    with BusConfig(listen=(endpoint,)).open() as session:
        sub = session.declare_subscriber(HOPS[-1], zenoh.handlers.FifoChannel(64))
        try:
            for inbound, outbound in itertools.pairwise(HOPS):
                relays.append(subprocess.Popen([sys.executable, "-m", "deploy.run.bare_chain", inbound, outbound,
                                                endpoint], stdin=subprocess.PIPE, env=env))
            where, congestion = zenoh.KeyExpr(HOPS[0]), _congestion(HOPS[0])

            def put() -> None:
                session.put(where, PAYLOAD, express=True, congestion_control=congestion)
            deadline = time.monotonic() + START_TIMEOUT_S
            while sub.try_recv() is None:  # start-up: until a step goes round (a relay may not be meshed yet)
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the bare chain did not go round within {START_TIMEOUT_S:g} s")
                put()
                time.sleep(0.01)
            time.sleep(0.1)
            while sub.try_recv() is not None:  # the start-up's extra rounds
                pass
            for i in range(warmup + steps):
                if i == warmup:
                    start = time.perf_counter()
                put()
                sub.recv()
            return (time.perf_counter() - start) / steps
        finally:
            sub.undeclare()
            for p in relays:
                p.stdin.close()
            for p in relays:
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()


if __name__ == "__main__":
    relay(*sys.argv[1:4])
