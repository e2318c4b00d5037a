"""``adpdock run``: every service as its own OS process on real Zenoh, started, supervised and stopped.

The launcher opens its own ground session listening on a free loopback port; each service listens on a
random loopback port of its own and connects to it, and Zenoh's gossip meshes the peers. Processes start
with subprocess (never fork after a session opens). The run waits until every service is live, lets the
plant fly the scenario, then stops every process cleanly: SIGTERM, then SIGKILL for any that hang — also on
Ctrl-C and when a service dies at start. Each run writes a folder with the configurations, one log per
service, the plant's exact record and summary.json.

During the run the :class:`Supervisor` restarts a service that exits or hangs (its heartbeat stops for
HANG_S) after a backoff, with the same configuration; a restarted learner or controller reloads the persisted
gains, a restarted estimator initialises from the next measurement, and in lockstep the plant sends its step
again until the command comes. The plant is the world: if it dies, the run ends. The scenario's process faults
(SIGKILL, SIGSTOP of a service at a simulated time) are injected here, and its bus faults handed to every node.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import zenoh

from bus_schema.messages import ControllerMode, Event, GainSet, Heartbeat, LearnerStatus, Truth, ViTrace
from bus_schema.runtime import BusConfig, BusUnavailableError, Node
from deploy import ROOT
from deploy.run import ground
from deploy.run.compose import HOST, RUNS
from deploy.run.ground import Telemetry, latency_stats, progress_line, save_telemetry
from deploy.run.netns import Hosts, NamespaceError
from deploy.run.process_faults import ProcessFault
from deploy.run.processes import (
    HANG_S,
    HEARTBEAT_STALE_S,
    LaunchError,
    MemoryTrack,
    ProcessFaultInjector,
    ProcessGroup,
    Supervisor,
    counts_file,
    free_port,
    last_error,
)
from deploy.scenario import Scenario, scenario_json
from deploy.scenario.configs import bus_fault_plan, command_steps, service_configs
from deploy.security.keys import write_private
from deploy.security.roles import Keys, client_settings, router_settings, zenoh_file

MODULES = {"plant": "sim_bridge.plant", "params": "services.params", "estimator": "services.estimator",
           "controller": "services.controller", "learner": "services.learner",
           "abort_monitor": "services.abort_monitor", "mavlink_bridge": "services.mavlink_bridge",
           "recorder": "services.recorder", "foxglove_bridge": "services.foxglove_bridge"}


ROUTER_START_S = 15.0  # the router process has this long to accept the launcher's own session


def _secure_configs(run_dir: Path, keys: Keys, vehicle: str, listen: str, endpoints: dict[str, str]) -> Path:
    """The router's and every process's Zenoh configuration files (they hold passwords: 0600, folder 0700);
    ``endpoints``: where each process reaches the router."""
    zenoh_dir = run_dir / "zenoh"
    zenoh_dir.mkdir(mode=0o700)
    files = {"router": router_settings(keys, listen, vehicle),
             **{name: client_settings(keys, name, where) for name, where in endpoints.items()}}
    for name, settings in files.items():
        write_private(zenoh_dir / f"{name}.json5", zenoh_file(settings))
    return zenoh_dir


def _ground_node(vehicle: str, bus: BusConfig, group: ProcessGroup) -> Node:
    """The launcher's own session; with a router, once the router accepts it."""
    deadline = time.monotonic() + ROUTER_START_S
    while True:
        try:
            return Node("ground", vehicle, bus, quiet=True)
        except BusUnavailableError as exc:
            if "router" not in group.procs:
                raise LaunchError(str(exc)) from None
            if "router" in group.dead() or time.monotonic() > deadline:
                group.stop()
                raise LaunchError(f"the router did not accept the launcher ({exc}); "
                                  f"see {group.logs['router']}") from None
            time.sleep(0.1)  # the router process is starting: ask again


def _check_hung(group: ProcessGroup, telemetry: Telemetry, services: tuple[str, ...]) -> None:
    hung = telemetry.stale(services, HEARTBEAT_STALE_S)
    if hung:
        name, silent = next(iter(hung.items()))
        owner = group.owner(name)
        raise LaunchError(f"service {name} is hung: alive but no heartbeat for {silent:.1f} s "
                          f"(pid {group.procs[owner].pid}); see {group.logs[owner]}")


def _wait_live(ground: Node, group: ProcessGroup, telemetry: Telemetry, services: tuple[str, ...],
               timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        _check_hung(group, telemetry, services)
        died = group.dead()
        if died == {"plant": 0}:  # a short flight, flown before its liveliness reached us: not a failure
            return
        if died:
            name, code = next(iter(died.items()))
            raise LaunchError(f"service {name} exited with code {code} during start-up "
                              f"({last_error(group.logs[name])}); see {group.logs[name]}")
        missing = ground.wait_for(list(services), timeout_s=0.5)
        if not missing:
            return
        if time.monotonic() > deadline:
            raise LaunchError(f"services {', '.join(missing)} did not come up within {timeout_s:g} s")


def compose_refusal(s: Scenario, netns: bool) -> str | None:
    """Why ``s`` cannot fly with its flight services hosted in one process (one sentence), or None."""
    if netns:
        return "--compose hosts the flight services in one process, --netns puts each on a host of its own; drop one"
    if any(isinstance(f, ProcessFault) for f in s.faults):
        return (f"scenario {s.name} kills or hangs single services, which --compose hosts in one process; "
                "fly it without --compose")
    return None


def flies_realtime(s: Scenario, realtime: bool | None) -> bool:
    """Whether a run flies in real time: as asked, or (None) as the scenario says (run.realtime)."""
    return s.run.realtime if realtime is None else realtime


def run_mission(s: Scenario, *, duration_s: float | None = None, realtime: bool | None = None, vehicle: str = "deputy",
                runs_dir: Path = Path("runs"), on_progress: Callable[[str], None] | None = None,
                start_timeout_s: float = 60.0, hub_port: int | None = None, mavlink: str | None = None,
                signing_passphrase_file: str = "", stop: threading.Event | None = None,
                record: bool = False, secure: Keys | None = None, router: str | None = None,
                netns: bool = False, command_timeout_s: float | None = None, join: str | None = None,
                gate: threading.Barrier | None = None, compose: bool = False,
                memory_every_s: float | None = None, foxglove: tuple[str, int] | None = None) -> dict[str, Any]:
    """Fly the scenario with one process per service; returns the summary (also written to summary.json).

    ``mavlink`` is the MAVLink link for the bridge (none without it); the plant starts last and waits for the
    others, so the bridge sees the whole run. Setting ``stop`` ends the run early but cleanly: the plant stops
    first (writing its record of the steps flown), then the rest, and the summary covers what was flown.
    ``record`` adds the recorder: every message on every key into recording.mcap in the run folder.
    ``realtime`` None: as the scenario says (run.realtime). ``secure``: the credentials of ``adpdock keys init``;
    a router (listening on ``router``, default a free loopback port, TLS when the keys hold certificates)
    authenticates every process and checks every message against the access-control list. ``netns`` (with
    ``secure``): every service on a host of its own, a network namespace reaching the router over a veth pair.
    ``join``: meet the bus at this endpoint (another process listens there, see :func:`run_fleet`) instead of
    opening it here; ``gate``: once every service but the plant is live, wait there before starting the plant.
    ``compose``: the flight services hosted in one process (deploy/run/compose.py), the plant and the rest apart.
    ``memory_every_s``: sample every process's resident memory that often during the flight, into memory.json
    (:class:`MemoryTrack`'s samples). ``foxglove`` (host, port): the Foxglove bridge serves a live view there."""
    if netns and secure is None:
        raise ValueError("netns runs go through the secure router: give secure= credentials")
    refusal = compose_refusal(s, netns) if compose else None
    if refusal:
        raise ValueError(refusal)
    realtime = flies_realtime(s, realtime)
    duration = duration_s or s.run.duration_s
    steps = round(duration * s.learning.sample_rate_hz)  # shorter than the learning window is allowed: no gains then
    stamp = time.strftime("%Y%m%d-%H%M%S")
    run_dir = runs_dir / f"{s.name}-{vehicle}-{stamp}-{os.getpid()}"
    run_dir.mkdir(parents=True, exist_ok=True)
    cfgs = service_configs(s, steps=steps, realtime=realtime, mavlink_url=mavlink,
                           signing_passphrase_file=signing_passphrase_file,
                           recording_path=str(run_dir / "recording.mcap") if record else None, foxglove=foxglove)
    cfgs.plant.record_path = str(run_dir / "record.npz")
    cfgs.estimator.estimates_path = str(run_dir / "estimates.npz")  # each estimator process writes its own
    if command_timeout_s is not None:  # lockstep: how long the plant waits for a command before it gives up
        cfgs.plant.command_timeout_s = command_timeout_s
    cfgs.params.persist_path = str(run_dir / "params-table.json")  # params.json is its configuration
    cfgs.learner.gains_path = cfgs.controller.gains_path = str(run_dir / "gains.json")  # survives restarts
    cfgs.learner.window_path = str(run_dir / "window.npz")  # what the last release was learned on (fidelity)
    if cfgs.mavlink_bridge is not None:
        cfgs.mavlink_bridge.tlog_path = str(run_dir / "mavlink.tlog")
    services = tuple(cfgs.as_dict())  # start order: the plant last
    (run_dir / "scenario.json").write_text(scenario_json(s))  # what `adpdock report` rebuilds the scenario from
    for name, cfg in cfgs.as_dict().items():
        (run_dir / f"{name}.json").write_bytes(msgspec.json.encode(cfg))
    bus_faults: list[str] = []
    plan = bus_fault_plan(s)
    if plan is not None:
        (run_dir / "bus-faults.json").write_bytes(msgspec.json.encode(plan))
        bus_faults = ["--bus-faults", str(run_dir / "bus-faults.json")]
    with contextlib.ExitStack() as stack:  # the run's namespaces, removed once every process has ended
        group = ProcessGroup(env={**os.environ, "PYTHONPATH": str(ROOT)})
        if secure is None:
            hub = join or f"tcp/127.0.0.1:{hub_port or free_port()}"
            ground_bus = BusConfig(connect=(hub,), listen=("tcp/127.0.0.1:0",)) if join else BusConfig(listen=(hub,))

            def bus_args(_name: str) -> list[str]:
                return ["--connect", hub, "--listen", "tcp/127.0.0.1:0"]
        else:
            endpoint = router or f"{'tls' if secure.tls else 'tcp'}/127.0.0.1:{hub_port or free_port()}"
            if netns:  # the router listens on every address: loopback for the launcher, the veths for the hosts
                try:
                    hosts = stack.enter_context(Hosts(services))
                except NamespaceError as exc:
                    raise LaunchError(str(exc)) from None
                scheme, port = endpoint.split("/")[0], endpoint.rsplit(":", 1)[1]
                endpoints = {name: f"{scheme}/{h.router_address}:{port}" for name, h in hosts.items()}
                zenoh_dir = _secure_configs(run_dir, secure, vehicle, f"{scheme}/0.0.0.0:{port}",
                                            {**endpoints, "ground": endpoint})
            else:
                zenoh_dir = _secure_configs(run_dir, secure, vehicle, endpoint,
                                            {name: endpoint for name in (*services, "ground")})
            group.start("router", [sys.executable, "-m", "deploy.run.router", "--config",
                                   str(zenoh_dir / "router.json5")], run_dir / "router.log")
            ground_bus = BusConfig(config_file=str(zenoh_dir / "ground.json5"))

            def bus_args(name: str) -> list[str]:
                return ["--zenoh-config", str(zenoh_dir / f"{name}.json5")]
        telemetry = Telemetry()
        plan: list[dict[str, Any]] = []  # with compose: the flight services' command lines, for their host
        supervisor = Supervisor(group, telemetry, services if not compose else
                                (*(n for n in services if n not in RUNS), HOST))
        injector = ProcessFaultInjector([f for f in s.faults if isinstance(f, ProcessFault)], group, telemetry)
        say = on_progress or (lambda _text: None)
        started = time.monotonic()
        with _ground_node(vehicle, ground_bus, group) as session:
            # the ground's clock: the truth every downlink period, drained by this loop (see Node.subscribe_drained)
            session.subscribe_drained("truth/downlink", Truth, telemetry.on("truth"))
            session.subscribe("controller/mode", ControllerMode, telemetry.on("mode"))
            session.subscribe("gains", GainSet, telemetry.on("gains"))
            session.subscribe("learner/status", LearnerStatus, telemetry.on("learner"))
            session.subscribe("events", Event, telemetry.on("events"))
            session.subscribe("learner/trace", ViTrace, telemetry.on("traces"))
            session.subscribe("heartbeat/*", Heartbeat, telemetry.on_beat)
            session.ready()
            try:
                for name in services:
                    if name == "plant" and gate is not None:  # the plant is last: the others are starting
                        _wait_live(session, group, telemetry, services[:-1], start_timeout_s)
                        say("waiting for the other vehicles")
                        gate.wait(timeout=start_timeout_s)
                    args = ["--vehicle", vehicle, *bus_args(name), "--config", str(run_dir / f"{name}.json"),
                            "--counts", str(counts_file(run_dir, name)), *bus_faults]
                    if compose and name in RUNS:
                        plan.append({"service": name, "argv": args})
                        if len(plan) < len(RUNS):
                            continue
                        (run_dir / "flight-plan.json").write_text(json.dumps(
                            {"counts": str(counts_file(run_dir, HOST)), "services": plan}))
                        group.host(HOST, [sys.executable, "-m", "deploy.run.compose",
                                          str(run_dir / "flight-plan.json")], run_dir / f"{HOST}.log",
                                   [entry["service"] for entry in plan])
                        say("starting services")
                        continue
                    argv = [sys.executable, "-m", MODULES[name], *args]
                    if netns:
                        argv = hosts[name].wrap(argv)
                    group.start(name, argv, run_dir / f"{name}.log")
                    say("starting services")
                _wait_live(session, group, telemetry, services, start_timeout_s)
                live_s = time.monotonic() - started
                memory = MemoryTrack(memory_every_s) if memory_every_s else None
                while group.procs["plant"].poll() is None:
                    if stop is not None and stop.is_set():
                        group.stop_one("plant")
                        break
                    if "router" in group.dead():
                        raise LaunchError(f"the router exited with code {group.dead()['router']} during the run "
                                          f"({last_error(group.logs['router'])}); see {group.logs['router']}")
                    # The plant is the rig, never restarted: a hung one would hold this loop for ever (seen: a
                    # plant whose Zenoh session wedged as a fleet's peers meshed, its liveliness query never
                    # timing out). Its heartbeat thread beats on through lockstep waits, so silence is a hang.
                    silent = telemetry.stale(("plant",), HANG_S).get("plant")
                    if silent is not None:
                        raise LaunchError(f"the plant is hung: no heartbeat for {silent:.1f} s (pid "
                                          f"{group.procs['plant'].pid}); see {group.logs['plant']}")
                    session.drain()
                    injector.check()
                    supervisor.check()
                    if memory is not None:
                        memory.check(group, telemetry.sim_t())
                    say(progress_line(telemetry, s, steps))
                    time.sleep(0.1)  # the supervisor's polling period; the run itself is paced by the plant
                if group.procs["plant"].returncode != 0:
                    raise LaunchError(f"the plant exited with code {group.procs['plant'].returncode} "
                                      f"({last_error(group.logs['plant'])}); see {group.logs['plant']}")
            finally:
                codes = group.stop()
                session.drain()  # what came in since the last look
    wall_s = time.monotonic() - started
    if memory is not None:
        (run_dir / "memory.json").write_text(json.dumps(memory.samples))
    save_telemetry(run_dir, telemetry)
    summary = ground.summary(s, run_dir, group, telemetry, codes, wall_s=wall_s, live_s=live_s,
                       restarts=supervisor.restarts, injected=injector.fired)
    summary["stopped_early"] = stop is not None and stop.is_set()
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def fleet_ids(prefix: str, n: int) -> list[str]:
    """Vehicle ids of a fleet of n: the prefix alone for one vehicle, else <prefix>-1 … <prefix>-n."""
    return [prefix] if n == 1 else [f"{prefix}-{i + 1}" for i in range(n)]


def run_fleet(s: Scenario, n: int, *, vehicle: str = "deputy", runs_dir: Path = Path("runs"),
              on_progress: Callable[[str], None] | None = None, start_timeout_s: float = 180.0,
              **kwargs: Any) -> dict[str, Any]:
    """``n`` vehicles flying ``s`` at once on one bus, each under its own key namespace adpdock/<vehicle>/ and
    each with its own processes, run folder and summary. Every plant starts once every vehicle's services are
    live, so the vehicles fly together, not during each other's start-up. The bus is one Zenoh hub session
    opened here for the whole fleet; every process meets it, and gossip meshes them. Returns the fleet's
    summary: each vehicle's, and latency, deadline misses and CPU per vehicle over all of them."""
    ids = fleet_ids(vehicle, n)
    gate = threading.Barrier(n)
    results: dict[str, dict[str, Any]] = {}
    errors: dict[str, str] = {}
    status: dict[str, str] = {}
    say = on_progress or (lambda _text: None)
    hub = f"tcp/127.0.0.1:{free_port()}"

    def fly_one(vid: str) -> None:
        def progress(text: str) -> None:
            status[vid] = text
            say(f"{n} vehicles: {sum('t =' in x for x in status.values())} flying; {vid}: {text}")

        try:
            results[vid] = run_mission(s, vehicle=vid, runs_dir=runs_dir, on_progress=progress, join=hub, gate=gate,
                                       start_timeout_s=start_timeout_s, **kwargs)
        except threading.BrokenBarrierError:
            errors[vid] = "stopped: another vehicle could not start"
        except LaunchError as exc:
            errors[vid] = str(exc)
            gate.abort()  # the others stop waiting for this one
    started = time.monotonic()
    session = BusConfig(listen=(hub,)).open()
    try:
        threads = [threading.Thread(target=fly_one, args=(vid,), name=f"fleet-{vid}") for vid in ids]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        # the flights are over and written: a hub that cannot close in time (Zenoh's own deadline, reached with 16
        # composed vehicles on 2 cores) changes none of them
        with contextlib.suppress(zenoh.ZError):
            session.close()
    if errors:
        first = next(vid for vid in ids if vid in errors and not errors[vid].startswith("stopped:"))
        raise LaunchError(f"vehicle {first}: {errors[first]}")
    runs = [results[vid] for vid in ids]
    # the steps that wait for a command (in lockstep the command steps alone: the others hold, latency 0)
    every = command_steps(s, flies_realtime(s, kwargs.get("realtime")))
    lat = np.concatenate([np.load(Path(r["run_dir"]) / "record.npz")["latency"][::every] for r in runs])
    cpu = [sum(r["cpu_flight_s"].values()) for r in runs]
    return {"scenario": s.name, "vehicles": n, "ids": ids, **latency_stats(lat, s.dt),
            "cpu_s_per_vehicle": float(np.mean(cpu)),
            # CPU seconds of flight (start-up left out) per simulated second: in real time, the share of one core
            # each vehicle takes
            "cpu_per_sim_s_per_vehicle": float(np.mean([c / r["sim_s"] for c, r in zip(cpu, runs, strict=True)])),
            "docked": [r["docked"] for r in runs], "wall_s": time.monotonic() - started, "runs": runs}
