"""``adpdock run``: every service as its own OS process on real Zenoh, started, watched and stopped.

The launcher opens its own ground session listening on a free loopback port; each service listens on a
random loopback port of its own and connects to it, and Zenoh's gossip meshes the peers. Processes start
with subprocess (never fork after a session opens). The run waits until every service is live, lets the
plant fly the scenario, then stops every process cleanly: SIGTERM, then SIGKILL for any that hang — also on
Ctrl-C and when a service dies at start. Each run writes a folder with the configurations, one log per
service, the plant's exact record and summary.json.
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

from bus_schema.messages import MODES, ControllerMode, Event, GainSet, Heartbeat, LearnerStatus, Truth
from bus_schema.runtime import BusConfig, Node
from deploy.closed_loop import docking_summary, expectations_report, gains_report
from deploy.configs import service_configs
from deploy.scenario import Scenario
from sim_bridge.oracle import optimum

MODULES = {"plant": "sim_bridge.plant", "params": "services.params", "estimator": "services.estimator",
           "controller": "services.controller", "learner": "services.learner",
           "mavlink_bridge": "services.mavlink_bridge", "recorder": "services.recorder"}
HEARTBEAT_STALE_S = 5.0  # a live token with no beat for this long is a hung process (25 missed beats)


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
                elif attr == "mode":
                    self.mode = msg.mode
                else:
                    setattr(self, attr, msg)
        return store


class ProcessGroup:
    """The run's child processes; ``stop`` ends every one of them, whatever state it is in."""

    def __init__(self) -> None:
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}

    def start(self, name: str, argv: list[str], log_path: Path, env: dict[str, str]) -> None:
        self.logs[name] = log_path
        with open(log_path, "wb") as log:
            self.procs[name] = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                                env=env)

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

    def stop(self, grace_s: float = 10.0) -> dict[str, int]:
        for p in self.procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGCONT)  # a stopped (hung) process cannot act on SIGTERM
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for p in self.procs.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=max(0.0, deadline - time.monotonic()))
        for p in self.procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
        return {n: p.returncode for n, p in self.procs.items()}


def service_counts(log_path: Path) -> dict[str, Any]:
    """The message counts a service logs as it stops (its last 'stopped' line)."""
    counts: dict[str, Any] = {}
    with contextlib.suppress(OSError):
        for line in log_path.read_text(errors="replace").splitlines():
            if '"msg": "stopped"' in line:
                with contextlib.suppress(json.JSONDecodeError):
                    record = json.loads(line)
                    counts = {k: v for k, v in record.items() if isinstance(v, dict)}  # every table it keeps
                    counts["cpu_s"] = record.get("cpu_s")
    return counts


def run_mission(s: Scenario, *, duration_s: float | None = None, realtime: bool = False, vehicle: str = "deputy",
                runs_dir: Path = Path("runs"), on_progress: Callable[[str], None] | None = None,
                start_timeout_s: float = 60.0, hub_port: int | None = None, mavlink: str | None = None,
                signing_passphrase_file: str = "", stop: threading.Event | None = None,
                record: bool = False) -> dict[str, Any]:
    """Fly the scenario with one process per service; returns the summary (also written to summary.json).

    ``mavlink`` is the MAVLink link for the bridge (none without it); the plant starts last and waits for the
    others, so the bridge sees the whole run. Setting ``stop`` ends the run early but cleanly: the plant stops
    first (writing its record of the steps flown), then the rest, and the summary covers what was flown.
    ``record`` adds the recorder: every message on every key into recording.mcap in the run folder."""
    duration = duration_s or s.run_duration_s
    steps = round(duration * s.sample_rate_hz)  # shorter than the learning window is allowed: no gains then
    stamp = time.strftime("%Y%m%d-%H%M%S")
    run_dir = runs_dir / f"{s.name}-{vehicle}-{stamp}-{os.getpid()}"
    run_dir.mkdir(parents=True, exist_ok=True)
    cfgs = service_configs(s, steps=steps, realtime=realtime, mavlink_url=mavlink,
                           signing_passphrase_file=signing_passphrase_file,
                           recording_path=str(run_dir / "recording.mcap") if record else None)
    cfgs.plant.record_path = str(run_dir / "record.npz")
    cfgs.params.persist_path = str(run_dir / "params-table.json")  # params.json is its configuration
    if cfgs.mavlink_bridge is not None:
        cfgs.mavlink_bridge.tlog_path = str(run_dir / "mavlink.tlog")
    services = tuple(cfgs.as_dict())  # start order: the plant last
    for name, cfg in cfgs.as_dict().items():
        (run_dir / f"{name}.json").write_bytes(msgspec.json.encode(cfg))
    hub = f"tcp/127.0.0.1:{hub_port or free_port()}"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    group = ProcessGroup()
    telemetry = Telemetry()
    say = on_progress or (lambda _text: None)
    started = time.monotonic()
    with Node("ground", vehicle, BusConfig(listen=(hub,)), quiet=True) as ground:
        ground.subscribe("truth", Truth, telemetry.on("truth"))
        ground.subscribe("controller/mode", ControllerMode, telemetry.on("mode"))
        ground.subscribe("gains", GainSet, telemetry.on("gains"))
        ground.subscribe("learner/status", LearnerStatus, telemetry.on("learner"))
        ground.subscribe("events", Event, telemetry.on("events"))
        ground.subscribe("heartbeat/*", Heartbeat, telemetry.on_beat)
        ground.ready()
        try:
            for name in services:
                argv = [sys.executable, "-m", MODULES[name], "--vehicle", vehicle, "--connect", hub,
                        "--listen", "tcp/127.0.0.1:0", "--config", str(run_dir / f"{name}.json")]
                group.start(name, argv, run_dir / f"{name}.log", env)
            say("starting services")
            _wait_live(ground, group, telemetry, services, start_timeout_s)
            live_s = time.monotonic() - started
            while group.procs["plant"].poll() is None:
                if stop is not None and stop.is_set():
                    group.stop_one("plant")
                    break
                died = {n: c for n, c in group.dead().items() if n != "plant"}
                if died:
                    name, code = next(iter(died.items()))
                    raise LaunchError(f"service {name} exited with code {code} during the run; "
                                      f"see {group.logs[name]}")
                _check_hung(group, telemetry, services)
                say(_progress_line(telemetry, s, steps))
                time.sleep(0.1)  # the supervisor's polling period; the run itself is paced by the plant
            if group.procs["plant"].returncode != 0:
                raise LaunchError(f"the plant exited with code {group.procs['plant'].returncode}; "
                                  f"see {group.logs['plant']}")
        finally:
            codes = group.stop()
    wall_s = time.monotonic() - started
    summary = _summary(s, run_dir, group, telemetry, codes, wall_s=wall_s, live_s=live_s)
    summary["stopped_early"] = stop is not None and stop.is_set()
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def _recording(run_dir: Path) -> dict[str, Any] | None:
    """Where the recording is and how often it was flushed, None without the recorder."""
    try:
        cfg = json.loads((run_dir / "recorder.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return {"path": cfg["path"], "flush_interval_s": cfg.get("flush_interval_s", 0.2)}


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
            tail = group.logs[name].read_text(errors="replace").strip().splitlines()[-1:] or [""]
            raise LaunchError(f"service {name} exited with code {code} during start-up ({tail[0][:300]}); "
                              f"see {group.logs[name]}")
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


def _summary(s: Scenario, run_dir: Path, group: ProcessGroup, tm: Telemetry, codes: dict[str, int], *,
             wall_s: float, live_s: float) -> dict[str, Any]:
    best = optimum(s.model(), s.Q, s.R, s.Qbar, s.Rbar)
    record = dict(np.load(run_dir / "record.npz"))
    g = tm.gains
    K, L = (np.array(g.K).reshape(3, 6), np.array(g.L).reshape(3, g.q)) if g is not None else (None, None)
    counts = {name: service_counts(path) for name, path in group.logs.items()}
    docking = docking_summary(s, record)
    return {
        "scenario": s.name,
        **gains_report(K, L, best),
        "reference": {"K": best.K.tolist(), "L": best.L.tolist()},
        **docking,
        **expectations_report(s, record, docking["docked_at_s"]),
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
        "params": _final_params(run_dir),
        "events": [f"[{e.source}] {e.text}" for e in tm.events],
        "pids": {name: p.pid for name, p in group.procs.items()},
        "exit_codes": codes,
        "wall_s": wall_s,
        "startup_s": live_s,
        "sim_s": len(record["t"]) * s.dt,  # the steps flown
        "run_dir": str(run_dir),
    }
