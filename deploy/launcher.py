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
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from bus_schema.messages import (
    MODES,
    ControllerMode,
    Event,
    GainSet,
    Heartbeat,
    LearnerStatus,
    StateEstimate,
    Truth,
    ViTrace,
)
from bus_schema.runtime import BusConfig, BusUnavailableError, Node
from deploy.closed_loop import (
    docking_summary,
    expectations_report,
    gains_report,
    relearn_report,
    relearn_times,
    release_gains,
    truth_report,
)
from deploy.keys import write_private
from deploy.netns import Hosts, NamespaceError
from deploy.process_faults import ProcessFault
from deploy.scenario import Scenario, scenario_json
from deploy.scenario.configs import bus_fault_plan, service_configs
from deploy.scenario.expectations import RunFacts
from deploy.security import Keys, client_settings, router_settings, zenoh_file
from services.recorder.spec import recording_files
from sim_bridge.oracle import optimum

MODULES = {"plant": "sim_bridge.plant", "params": "services.params", "estimator": "services.estimator",
           "controller": "services.controller", "learner": "services.learner",
           "mavlink_bridge": "services.mavlink_bridge", "recorder": "services.recorder"}
HEARTBEAT_STALE_S = 5.0  # during start-up, a live token with no beat for this long is a hung process
HANG_S = 3.0  # during the run, no beat for this long (15 missed) is a hang: the supervisor replaces the process
RESTART_BACKOFF_S = (0.5, 1.0, 2.0, 4.0)  # wait before a service's 1st, 2nd, … restart; one more is a crash loop
START_GRACE_S = 10.0  # a restarted process has this long to send its first beat


class LaunchError(RuntimeError):
    """A run that could not be carried out: a service died or never came up. The text says which and where."""


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@dataclass
class Telemetry:
    """What the ground session hears, for the live line and the summary."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    truth: Truth | None = None
    mode: int = 0
    gains: GainSet | None = None
    learner: LearnerStatus | None = None
    events: list[Event] = field(default_factory=list)
    beats: dict[str, tuple[int, float]] = field(default_factory=dict)  # service -> (seq, when it last advanced)
    estimates: dict[int, StateEstimate] = field(default_factory=dict)  # by step: a step sent again is kept once
    releases: dict[int, GainSet] = field(default_factory=dict)  # every gains release, by version
    traces: list[ViTrace] = field(default_factory=list)

    def sim_t(self) -> float:
        with self.lock:
            return -1.0 if self.truth is None else self.truth.t

    def forget(self, service: str, grace_s: float) -> None:
        """A replaced process: its successor's beats count from zero, and it has ``grace_s`` to send one."""
        with self.lock:
            self.beats[service] = (-1, time.monotonic() + grace_s)

    def on_beat(self, beat: Heartbeat) -> None:
        with self.lock:
            last = self.beats.get(beat.service)
            if last is None or beat.seq != last[0]:  # a repeated beat is no sign of life
                self.beats[beat.service] = (beat.seq, time.monotonic())

    def stale(self, services: tuple[str, ...], limit_s: float) -> dict[str, float]:
        """Services whose heartbeat has not advanced for longer than ``limit_s`` seconds."""
        now = time.monotonic()
        with self.lock:
            return {s: now - self.beats[s][1] for s in services if s in self.beats and now - self.beats[s][1] > limit_s}

    def on(self, attr: str) -> Callable[[Any], None]:
        def store(msg: Any) -> None:
            with self.lock:
                if attr == "events":
                    self.events.append(msg)
                elif attr == "traces":
                    self.traces.append(msg)
                elif attr == "estimates":
                    self.estimates[msg.k] = msg
                elif attr == "gains":
                    self.gains = msg
                    self.releases[msg.version] = msg
                elif attr == "mode":
                    self.mode = msg.mode
                else:
                    setattr(self, attr, msg)
        return store


class ProcessGroup:
    """The run's child processes; ``stop`` ends every one of them, whatever state it is in."""

    def __init__(self, env: dict[str, str]) -> None:
        self.env = env
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}
        self.argv: dict[str, list[str]] = {}

    def start(self, name: str, argv: list[str], log_path: Path) -> None:
        self.logs[name], self.argv[name] = log_path, argv
        self._spawn(name, "wb")

    def restart(self, name: str) -> int:
        """Start the service again with the same arguments, its log continued; returns the new pid."""
        return self._spawn(name, "ab")

    def _spawn(self, name: str, log_mode: str) -> int:
        with open(self.logs[name], log_mode) as log:
            self.procs[name] = subprocess.Popen(self.argv[name], stdout=log, stderr=subprocess.STDOUT,
                                                stdin=subprocess.DEVNULL, env=self.env)
        return self.procs[name].pid

    def kill(self, name: str) -> None:
        """SIGKILL and reap (a stopped process dies too)."""
        p = self.procs[name]
        if p.poll() is None:
            p.kill()
        p.wait()

    def stop_one(self, name: str, grace_s: float = 10.0) -> int:
        """SIGTERM one process and wait for it (SIGKILL after ``grace_s``)."""
        p = self.procs[name]
        p.send_signal(signal.SIGTERM)
        try:
            return p.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            p.kill()
            return p.wait()

    def dead(self) -> dict[str, int]:
        return {n: p.returncode for n, p in self.procs.items() if p.poll() is not None}

    def stop(self, grace_s: float = 10.0, last: tuple[str, ...] = ("recorder", "router")) -> dict[str, int]:
        """End every process: SIGTERM, SIGKILL after ``grace_s``. Those in ``last`` are ended after the others,
        one by one in that order: the recorder hears everything the others said, through the router."""
        deadline = time.monotonic() + grace_s
        stages = [[n for n in self.procs if n not in last], *[[n] for n in last if n in self.procs]]
        for group in stages:
            procs = [self.procs[n] for n in group]
            for p in procs:
                if p.poll() is None:
                    p.send_signal(signal.SIGCONT)  # a stopped (hung) process cannot act on SIGTERM
                    p.send_signal(signal.SIGTERM)
            for p in procs:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    p.wait(timeout=max(0.0, deadline - time.monotonic()))
            for p in procs:
                if p.poll() is None:
                    p.kill()
                    p.wait()
        return {n: p.returncode for n, p in self.procs.items()}


class Supervisor:
    """Restarts services that exit or hang, with backoff; gives up (LaunchError) on a crash loop."""

    def __init__(self, group: ProcessGroup, telemetry: Telemetry, services: tuple[str, ...]) -> None:
        self.group, self.telemetry = group, telemetry
        self.services = tuple(n for n in services if n != "plant")
        self.pending: dict[str, float] = {}  # service -> when to start it again
        self.restarts: dict[str, list[dict[str, Any]]] = {}

    def check(self) -> None:
        now = time.monotonic()
        for name, code in self.group.dead().items():
            if name in self.services and name not in self.pending:
                self._schedule(name, f"exited with code {code}", now)
        watched = tuple(n for n in self.services if n not in self.pending)
        for name, silent in self.telemetry.stale(watched, HANG_S).items():
            self.group.kill(name)
            self._schedule(name, f"hung: no heartbeat for {silent:.1f} s", now)
        for name, due in list(self.pending.items()):
            if now >= due:
                del self.pending[name]
                self.telemetry.forget(name, START_GRACE_S)
                self.restarts[name][-1]["pid"] = self.group.restart(name)

    def _schedule(self, name: str, reason: str, now: float) -> None:
        done = self.restarts.setdefault(name, [])
        if len(done) >= len(RESTART_BACKOFF_S):
            raise LaunchError(f"service {name} {reason} after {len(done)} restarts; giving up (see "
                              f"{self.group.logs[name]})")
        self.pending[name] = now + RESTART_BACKOFF_S[len(done)]
        done.append({"at_s": round(self.telemetry.sim_t(), 3), "reason": reason, "pid": None})


class ProcessFaultInjector:
    """The scenario's process faults, each fired once the run's simulated time reaches it, each at a live process
    of its own: a fault due while its service is down (or already hit) waits for the next process."""

    def __init__(self, faults: list[ProcessFault], group: ProcessGroup, telemetry: Telemetry) -> None:
        self.waiting, self.group, self.telemetry = list(faults), group, telemetry
        self.resume: list[tuple[float, subprocess.Popen]] = []  # SIGCONT due for a hung process
        self.fired: list[dict[str, Any]] = []

    def check(self) -> None:
        t, now = self.telemetry.sim_t(), time.monotonic()
        hit = {x["pid"] for x in self.fired}
        for f in [f for f in self.waiting if t >= f.at]:
            p = self.group.procs[f.service]
            if p.poll() is not None or p.pid in hit:
                continue
            self.waiting.remove(f)
            hit.add(p.pid)
            os.kill(p.pid, signal.SIGKILL if f.kind == "service_kill" else signal.SIGSTOP)
            self.fired.append({"kind": f.kind, "service": f.service, "at_s": round(t, 3), "pid": p.pid})
            if f.kind == "service_hang" and f.duration is not None:
                self.resume.append((now + f.duration, p))
        for due, p in list(self.resume):
            if now >= due:
                self.resume.remove((due, p))
                if p.poll() is None:  # not replaced by the supervisor meanwhile
                    p.send_signal(signal.SIGCONT)


def service_counts(counts_path: Path) -> dict[str, Any]:
    """The message counts and CPU time a service wrote as it last stopped ({} if it never did: killed, or not a
    node)."""
    try:
        return json.loads(counts_path.read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def counts_file(run_dir: Path, service: str) -> Path:
    return run_dir / f"{service}.counts.json"


def run_mission(s: Scenario, *, duration_s: float | None = None, realtime: bool | None = None, vehicle: str = "deputy",
                runs_dir: Path = Path("runs"), on_progress: Callable[[str], None] | None = None,
                start_timeout_s: float = 60.0, hub_port: int | None = None, mavlink: str | None = None,
                signing_passphrase_file: str = "", stop: threading.Event | None = None,
                record: bool = False, secure: Keys | None = None, router: str | None = None,
                netns: bool = False, command_timeout_s: float | None = None, join: str | None = None,
                gate: threading.Barrier | None = None) -> dict[str, Any]:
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
    opening it here; ``gate``: once every service but the plant is live, wait there before starting the plant."""
    if netns and secure is None:
        raise ValueError("netns runs go through the secure router: give secure= credentials")
    realtime = s.run.realtime if realtime is None else realtime
    duration = duration_s or s.run.duration_s
    steps = round(duration * s.learning.sample_rate_hz)  # shorter than the learning window is allowed: no gains then
    stamp = time.strftime("%Y%m%d-%H%M%S")
    run_dir = runs_dir / f"{s.name}-{vehicle}-{stamp}-{os.getpid()}"
    run_dir.mkdir(parents=True, exist_ok=True)
    cfgs = service_configs(s, steps=steps, realtime=realtime, mavlink_url=mavlink,
                           signing_passphrase_file=signing_passphrase_file,
                           recording_path=str(run_dir / "recording.mcap") if record else None)
    cfgs.plant.record_path = str(run_dir / "record.npz")
    if command_timeout_s is not None:  # lockstep: how long the plant waits for a command before it gives up
        cfgs.plant.command_timeout_s = command_timeout_s
    cfgs.params.persist_path = str(run_dir / "params-table.json")  # params.json is its configuration
    cfgs.learner.gains_path = cfgs.controller.gains_path = str(run_dir / "gains.json")  # survives restarts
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
        group = ProcessGroup(env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])})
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
            group.start("router", [sys.executable, "-m", "deploy.router", "--config", str(zenoh_dir / "router.json5")],
                        run_dir / "router.log")
            ground_bus = BusConfig(config_file=str(zenoh_dir / "ground.json5"))

            def bus_args(name: str) -> list[str]:
                return ["--zenoh-config", str(zenoh_dir / f"{name}.json5")]
        telemetry = Telemetry()
        supervisor = Supervisor(group, telemetry, services)
        injector = ProcessFaultInjector([f for f in s.faults if isinstance(f, ProcessFault)], group, telemetry)
        say = on_progress or (lambda _text: None)
        started = time.monotonic()
        with _ground_node(vehicle, ground_bus, group) as ground:
            ground.subscribe("truth", Truth, telemetry.on("truth"))
            ground.subscribe("controller/mode", ControllerMode, telemetry.on("mode"))
            ground.subscribe("gains", GainSet, telemetry.on("gains"))
            ground.subscribe("learner/status", LearnerStatus, telemetry.on("learner"))
            ground.subscribe("events", Event, telemetry.on("events"))
            ground.subscribe("estimate", StateEstimate, telemetry.on("estimates"))  # for the report
            ground.subscribe("learner/trace", ViTrace, telemetry.on("traces"))
            ground.subscribe("heartbeat/*", Heartbeat, telemetry.on_beat)
            ground.ready()
            try:
                for name in services:
                    if name == "plant" and gate is not None:  # the plant is last: the others are starting
                        _wait_live(ground, group, telemetry, services[:-1], start_timeout_s)
                        say("waiting for the other vehicles")
                        gate.wait(timeout=start_timeout_s)
                    argv = [sys.executable, "-m", MODULES[name], "--vehicle", vehicle, *bus_args(name),
                            "--config", str(run_dir / f"{name}.json"), "--counts", str(counts_file(run_dir, name)),
                            *bus_faults]
                    if netns:
                        argv = hosts[name].wrap(argv)
                    group.start(name, argv, run_dir / f"{name}.log")
                    say("starting services")
                _wait_live(ground, group, telemetry, services, start_timeout_s)
                live_s = time.monotonic() - started
                while group.procs["plant"].poll() is None:
                    if stop is not None and stop.is_set():
                        group.stop_one("plant")
                        break
                    if "router" in group.dead():
                        raise LaunchError(f"the router exited with code {group.dead()['router']} during the run "
                                          f"({_last_error(group.logs['router'])}); see {group.logs['router']}")
                    injector.check()
                    supervisor.check()
                    say(_progress_line(telemetry, s, steps))
                    time.sleep(0.1)  # the supervisor's polling period; the run itself is paced by the plant
                if group.procs["plant"].returncode != 0:
                    raise LaunchError(f"the plant exited with code {group.procs['plant'].returncode} "
                                      f"({_last_error(group.logs['plant'])}); see {group.logs['plant']}")
            finally:
                codes = group.stop()
    wall_s = time.monotonic() - started
    save_telemetry(run_dir, telemetry)
    summary = _summary(s, run_dir, group, telemetry, codes, wall_s=wall_s, live_s=live_s,
                       restarts=supervisor.restarts, injected=injector.fired)
    summary["stopped_early"] = stop is not None and stop.is_set()
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def save_telemetry(run_dir: Path, tm: Telemetry) -> None:
    """What the report needs beside the plant's record, as the ground heard it: every step's estimate (x̂ and
    √diag P) in estimates.npz, every learning's value iterates in vi_trace.json, every gains release in
    releases.json and every event (with its time) in events.json."""
    with tm.lock:
        est = [tm.estimates[k] for k in sorted(tm.estimates)]
        traces, events = list(tm.traces), list(tm.events)
        releases = [tm.releases[v] for v in sorted(tm.releases)]
    np.savez(run_dir / "estimates.npz", k=np.array([e.k for e in est], dtype=int).reshape(-1),
             x=np.array([e.x for e in est], dtype=float).reshape(-1, 6),
             sigma=np.sqrt(np.array([np.diag(np.reshape(e.P, (6, 6))) for e in est], dtype=float).reshape(-1, 6)))
    for name, items in (("vi_trace", traces), ("releases", releases), ("events", events)):
        (run_dir / f"{name}.json").write_bytes(msgspec.json.encode(items))


def _recording(run_dir: Path) -> dict[str, Any] | None:
    """Where the recording is and how often it was flushed, None without the recorder."""
    try:
        cfg = json.loads((run_dir / "recorder.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return {"path": cfg["path"], "files": recording_files(cfg["path"]),
            "flush_interval_s": cfg.get("flush_interval_s", 0.2)}


def _final_params(run_dir: Path) -> dict[str, float] | None:
    """The parameter values at the end: the store's persisted table once anything was tuned, else the starting
    values of its configuration (None if neither can be read)."""
    path = run_dir / "params-table.json"
    if not path.exists():
        try:
            cfg = json.loads((run_dir / "params.json").read_text())
        except (OSError, json.JSONDecodeError):
            return None
        return {name: value for name, value, _lo, _hi in cfg["params"]}
    try:
        table = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return dict(zip(table["names"], table["values"], strict=True))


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


def _last_error(log_path: Path) -> str:
    """The last error a service logged, in its own words (or its last line)."""
    lines = log_path.read_text(errors="replace").strip().splitlines() or [""]
    for line in reversed(lines):
        with contextlib.suppress(json.JSONDecodeError, AttributeError):
            record = json.loads(line)
            if record.get("level") == "error":
                fields = ", ".join(f"{k} {v}" for k, v in record.items() if k not in ("ts", "service", "level", "msg"))
                return (record.get("msg", "") + (f" ({fields})" if fields else ""))[:300]
    return lines[-1][:300]


def _check_hung(group: ProcessGroup, telemetry: Telemetry, services: tuple[str, ...]) -> None:
    hung = telemetry.stale(services, HEARTBEAT_STALE_S)
    if hung:
        name, silent = next(iter(hung.items()))
        raise LaunchError(f"service {name} is hung: alive but no heartbeat for {silent:.1f} s "
                          f"(pid {group.procs[name].pid}); see {group.logs[name]}")


def _wait_live(ground: Node, group: ProcessGroup, telemetry: Telemetry, services: tuple[str, ...],
               timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        _check_hung(group, telemetry, services)
        died = group.dead()
        if died:
            name, code = next(iter(died.items()))
            raise LaunchError(f"service {name} exited with code {code} during start-up "
                              f"({_last_error(group.logs[name])}); see {group.logs[name]}")
        missing = ground.wait_for(list(services), timeout_s=0.5)
        if not missing:
            return
        if time.monotonic() > deadline:
            raise LaunchError(f"services {', '.join(missing)} did not come up within {timeout_s:g} s")


def _progress_line(tm: Telemetry, s: Scenario, steps: int) -> str:
    with tm.lock:
        truth, mode, learner = tm.truth, tm.mode, tm.learner
    if truth is None:
        return "waiting for the first step"
    line = f"t = {truth.t:7.1f} / {steps * s.dt:g} s  mode {MODES[mode]:<7}  |e| {np.linalg.norm(truth.e):8.3f}"
    if learner is not None:
        line += f"  learner {learner.state} {100 * learner.progress:3.0f}%"
    return line


def _relearn(s: Scenario, tm: Telemetry) -> dict[str, Any]:
    """The re-learning a watching learner did: every release, when it saw the plant change, when the controller
    took new gains."""
    detected, swapped = relearn_times(tm.events)
    releases = [release_gains(r) for r in tm.releases.values()]
    return relearn_report(s, releases, detected_at_s=detected, swapped_at_s=swapped)


def _summary(s: Scenario, run_dir: Path, group: ProcessGroup, tm: Telemetry, codes: dict[str, int], *,
             wall_s: float, live_s: float, restarts: dict[str, list[dict[str, Any]]],
             injected: list[dict[str, Any]]) -> dict[str, Any]:
    best = optimum(s.model(), s.Q, s.R, s.Qbar, s.Rbar)
    record = dict(np.load(run_dir / "record.npz"))
    g = tm.gains
    K, L = (np.array(g.K).reshape(3, 6), np.array(g.L).reshape(3, g.q)) if g is not None else (None, None)
    counts = {name: service_counts(counts_file(run_dir, name)) for name in group.logs}
    docking = docking_summary(s, record)
    facts = RunFacts(events=[(e.source, e.text) for e in tm.events], restarts={n: len(r) for n, r in restarts.items()},
                     counts={name: {t: v for t, v in c.items() if isinstance(v, dict)} for name, c in counts.items()})
    return {
        "scenario": s.name,
        **gains_report(K, L, best),
        **({"relearn": _relearn(s, tm)} if s.learning.monitor_s > 0 else {}),
        **({"nonlinear": truth_report(s, K, L)} if s.plant.truth == "nonlinear" else {}),
        "reference": {"K": best.K.tolist(), "L": best.L.tolist()},
        **docking,
        **expectations_report(s, record, docking["docked_at_s"], facts),
        "restarts": restarts,  # service -> [{at_s (simulated), reason, pid}]
        "process_faults": injected,
        "mode": MODES[tm.mode],
        "messages": {name: c.get("published", {}) for name, c in counts.items()},
        "received": {name: c.get("received", {}) for name, c in counts.items()},
        "invalid": {name: c.get("invalid", {}) for name, c in counts.items()},
        # lockstep steps whose messages the plant sent again (a late command), and how the services took them
        "resent": counts.get("plant", {}).get("resent", {}),
        "duplicates": {name: c["duplicates"] for name, c in counts.items() if "duplicates" in c},
        "late": {name: c["late"] for name, c in counts.items() if "late" in c},
        # what the run's bus faults did to each service's publishes
        "bus_faults": {name: {f: c[f] for f in ("lost", "delayed", "garbled") if f in c}
                       for name, c in counts.items() if any(f in c for f in ("lost", "delayed", "garbled"))},
        "mavlink": counts.get("mavlink_bridge", {}).get("mavlink"),
        "recorded": counts.get("recorder", {}).get("recorded"),  # per stream, None without the recorder
        # a recorder killed mid-run loses at most what arrived within one flush interval
        "recording": _recording(run_dir),
        "cpu_s": {name: c.get("cpu_s") for name, c in counts.items()},  # each service's CPU time, as it stopped
        # the same without its start-up (imports, session, subscriptions): what flying cost
        "cpu_flight_s": {name: round(c["cpu_s"] - c["cpu_ready_s"], 3) for name, c in counts.items()
                         if c.get("cpu_s") is not None and c.get("cpu_ready_s") is not None},
        "params": _final_params(run_dir),
        "events": [f"[{e.source}] {e.text}" for e in tm.events],
        "pids": {name: p.pid for name, p in group.procs.items()},
        "exit_codes": codes,
        "wall_s": wall_s,
        "startup_s": live_s,
        "sim_s": len(record["t"]) * s.dt,  # the steps flown
        "run_dir": str(run_dir),
    }


def latency_figures(record_path: Path) -> dict[str, Any]:
    """A run's measurement → command latency per step (the plant's record; NaN where a deadline was missed)."""
    lat = np.load(record_path)["latency"]
    return latency_stats(lat)


def latency_stats(lat: np.ndarray) -> dict[str, Any]:
    ok = lat[np.isfinite(lat)]
    stats: dict[str, Any] = {"steps": int(lat.size), "deadline_misses": int(lat.size - ok.size)}
    if ok.size:
        stats.update(latency_ms_p50=1e3 * float(np.percentile(ok, 50)),
                     latency_ms_p99=1e3 * float(np.percentile(ok, 99)), latency_ms_max=1e3 * float(ok.max()))
    return stats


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
    with BusConfig(listen=(hub,)).open():
        threads = [threading.Thread(target=fly_one, args=(vid,), name=f"fleet-{vid}") for vid in ids]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    if errors:
        first = next(vid for vid in ids if vid in errors and not errors[vid].startswith("stopped:"))
        raise LaunchError(f"vehicle {first}: {errors[first]}")
    runs = [results[vid] for vid in ids]
    lat = np.concatenate([np.load(Path(r["run_dir"]) / "record.npz")["latency"] for r in runs])
    cpu = [sum(r["cpu_flight_s"].values()) for r in runs]
    return {"scenario": s.name, "vehicles": n, "ids": ids, **latency_stats(lat),
            "cpu_s_per_vehicle": float(np.mean(cpu)),
            # CPU seconds of flight (start-up left out) per simulated second: in real time, the share of one core
            # each vehicle takes
            "cpu_per_sim_s_per_vehicle": float(np.mean([c / r["sim_s"] for c, r in zip(cpu, runs, strict=True)])),
            "docked": [r["docked"] for r in runs], "wall_s": time.monotonic() - started, "runs": runs}
