"""A run's processes: forked from the fork server (deploy/run/forked.py) or exec'd, supervised (restarted after an
exit or a hang, with backoff), hit by the scenario's process faults, and ended whatever state they are in; what
each wrote as it stopped."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from deploy.run.forked import Forked, forkable, warm
from deploy.run.process_faults import ProcessFault

if TYPE_CHECKING:
    from deploy.run.ground import Telemetry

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


class ProcessGroup:
    """The run's child processes; ``stop`` ends every one of them, whatever state it is in."""

    def __init__(self, env: dict[str, str]) -> None:
        self.env = env
        self.procs: dict[str, subprocess.Popen | Forked] = {}
        self.logs: dict[str, Path] = {}
        self.argv: dict[str, list[str]] = {}
        self.stop_s: dict[str, float] = {}  # by stop(): seconds from SIGTERM to exit
        self.killed: list[str] = []  # by stop(): those that did not end within its grace
        self.hosted: dict[str, str] = {}  # service -> the process hosting it (compose)
        warm(env)  # the fork server imports while the launcher opens its session and the router starts

    def start(self, name: str, argv: list[str], log_path: Path) -> None:
        self.logs[name], self.argv[name] = log_path, argv
        self._spawn(name, "wb")

    def host(self, name: str, argv: list[str], log_path: Path, services: list[str]) -> None:
        """Start a process that hosts several services (deploy/run/compose.py)."""
        self.hosted.update(dict.fromkeys(services, name))
        self.start(name, argv, log_path)

    def owner(self, service: str) -> str:
        """The process a service runs in: its own, or its host's."""
        return self.hosted.get(service, service)

    def services(self) -> list[str]:
        """Every service with a process of its own or in a host (whose counts files the run has)."""
        return [*self.logs, *self.hosted]

    def restart(self, name: str) -> int:
        """Start the service again with the same arguments, its log continued; returns the new pid."""
        return self._spawn(name, "ab")

    def _spawn(self, name: str, log_mode: str) -> int:
        """Forked from the server that has the flight software imported where it can be (deploy/run/forked.py),
        exec'd otherwise."""
        argv = self.argv[name]
        if forkable(argv):
            self.procs[name] = Forked(argv, self.logs[name], log_mode, self.env)
        else:
            with open(self.logs[name], log_mode) as log:
                self.procs[name] = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT,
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
        sent = time.monotonic()
        p.send_signal(signal.SIGTERM)
        try:
            code = p.wait(timeout=grace_s)
            self.stop_s[name] = round(time.monotonic() - sent, 3)
            return code
        except subprocess.TimeoutExpired:
            p.kill()
            self.killed.append(name)
            return p.wait()

    def dead(self) -> dict[str, int]:
        return {n: p.returncode for n, p in self.procs.items() if p.poll() is not None}

    def stop(self, grace_s: float = 10.0, last: tuple[str, ...] = ("recorder", "router")) -> dict[str, int]:
        """End every process: SIGTERM, SIGKILL after ``grace_s``. Those in ``last`` are ended after the others,
        one by one in that order: the recorder hears everything the others said, through the router. Each stage
        has its own ``grace_s``: a slow stop of the others must not cut short the recorder's last writes.

        ``stop_s`` says how long each process that was still running took to end after its SIGTERM, ``killed``
        which ones had to be killed."""
        stages = [[n for n in self.procs if n not in last], *[[n] for n in last if n in self.procs]]
        for group in stages:
            running = [n for n in group if self.procs[n].poll() is None]
            sent = time.monotonic()
            deadline = sent + grace_s
            for n in running:
                self.procs[n].send_signal(signal.SIGCONT)  # a stopped (hung) process cannot act on SIGTERM
                self.procs[n].send_signal(signal.SIGTERM)
            for n in running:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    self.procs[n].wait(timeout=max(0.0, deadline - time.monotonic()))
                    self.stop_s[n] = round(time.monotonic() - sent, 3)  # an upper bound: reaped in turn
            for n in running:
                if self.procs[n].poll() is None:
                    self.procs[n].kill()
                    self.procs[n].wait()
                    self.killed.append(n)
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
        self.resume: list[tuple[float, subprocess.Popen | Forked]] = []  # SIGCONT due for a hung process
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


def rss_mb(pid: int) -> float | None:
    """A process's resident memory (VmRSS) in MB, None if it has ended."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


class MemoryTrack:
    """Every process's resident memory (and the launcher's own, as "ground") every ``every_s`` of wall time:
    what a soak checks for growth. ``samples``: [{"wall_s", "sim_t", "rss_mb": {process: MB}}, …]."""

    def __init__(self, every_s: float) -> None:
        self.every_s = every_s
        self.started = time.monotonic()
        self.next = self.started
        self.samples: list[dict[str, Any]] = []

    def check(self, group: ProcessGroup, sim_t: float) -> None:
        now = time.monotonic()
        if now < self.next:
            return
        self.next = now + self.every_s
        rss = {name: rss_mb(p.pid) for name, p in group.procs.items() if p.poll() is None}
        rss["ground"] = rss_mb(os.getpid())
        self.samples.append({"wall_s": round(now - self.started, 3), "sim_t": sim_t,
                             "rss_mb": {name: round(mb, 2) for name, mb in rss.items() if mb is not None}})


def service_counts(counts_path: Path) -> dict[str, Any]:
    """The message counts and CPU time a service wrote as it last stopped ({} if it never did: killed, or not a
    node)."""
    try:
        return json.loads(counts_path.read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def counts_file(run_dir: Path, service: str) -> Path:
    return run_dir / f"{service}.counts.json"


def last_error(log_path: Path) -> str:
    """The last error a service logged, in its own words (or its last line)."""
    lines = log_path.read_text(errors="replace").strip().splitlines() or [""]
    for line in reversed(lines):
        with contextlib.suppress(json.JSONDecodeError, AttributeError):
            record = json.loads(line)
            if record.get("level") == "error":
                fields = ", ".join(f"{k} {v}" for k, v in record.items() if k not in ("ts", "service", "level", "msg"))
                return (record.get("msg", "") + (f" ({fields})" if fields else ""))[:300]
    return lines[-1][:300]
