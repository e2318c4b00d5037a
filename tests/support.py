"""What the bus tests share: process checks, waiting on a predicate, and one service started as its own process."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgspec

from deploy.run.launcher import run_mission
from deploy.run.processes import LaunchError

ROOT = Path(__file__).resolve().parents[1]


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie still answers kill(0); it has ended all the same
    stat = Path(f"/proc/{pid}/stat")
    return stat.exists() and stat.read_text().split()[2] != "Z"


def descendants_of(pid: int) -> list[int]:
    """Every live process below ``pid``: its children, and theirs (a run's services are the children of its fork
    server, deploy/run/forked.py)."""
    parents = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()  # after the name, which may hold spaces
        except (OSError, IndexError):
            continue
        if fields[0] != "Z":
            parents[int(stat.parent.name)] = int(fields[1])
    found, frontier = [], [pid]
    while frontier:
        kids = [p for p, parent in parents.items() if parent in frontier]
        found += kids
        frontier = kids
    return found


def cmdline(pid: int) -> bytes:
    """A process's command line, b"" once it has ended: children_of lists a short-lived child (an ``ip netns exec``,
    a compiler helper) that may be gone by the time its entry is read."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def cpu_s(pid: int) -> float:
    """A running process's own CPU time so far (user + system, /proc/PID/stat), seconds."""
    with open(f"/proc/{pid}/stat") as fh:
        utime, stime = (int(x) for x in fh.read().rsplit(")", 1)[1].split()[11:13])
    return (utime + stime) / os.sysconf("SC_CLK_TCK")


def wait_until(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(0.05)


def why_no_counts(r: dict, service: str) -> dict:
    """What a run says of a service that wrote no counts as it stopped: its restarts, whether it was killed or how
    long it took to end, its exit code, and the last lines it logged."""
    log = Path(r["run_dir"]) / f"{service}.log"
    tail = log.read_text(errors="replace").splitlines()[-6:] if log.exists() else None
    return {"restarts": r["restarts"].get(service), "killed_at_stop": r["killed_at_stop"],
            "stop_s": r["stop_s"].get(service), "exit_code": r["exit_codes"].get(service), "log": tail}


def fly(s, **kwargs) -> tuple[threading.Thread, dict]:
    """``run_mission(s, **kwargs)`` on a thread, so that a test can act on the bus during the run; the summary
    lands in the returned dict when the thread ends (or, if the run failed, the LaunchError under "error")."""
    result: dict = {}

    def target() -> None:
        try:
            result.update(run_mission(s, **kwargs))
        except LaunchError as exc:
            result["error"] = exc

    thread = threading.Thread(target=target)
    thread.start()
    return thread, result


@contextlib.contextmanager
def cli_background(*args: str):
    """The real ``adpdock`` entry point started in a child process that the test talks to while it runs (a
    campaign it interrupts, a run it watches); yields the Popen (text pipes), killed if still running on exit."""
    proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


class ServiceProcess:
    """``python -m <module>`` with its JSON configuration, on Zenoh connecting to ``hub``; always ended on exit."""

    def __init__(self, module: str, config: msgspec.Struct, folder: Path, hub: str, vehicle: str = "deputy") -> None:
        name = module.rsplit(".", 1)[-1]
        self.config_path = folder / f"{name}.json"
        self.config_path.write_bytes(msgspec.json.encode(config))
        self.log_path = folder / f"{name}.log"
        self.argv = [sys.executable, "-m", module, "--vehicle", vehicle, "--connect", hub, "--listen",
                     "tcp/127.0.0.1:0", "--config", str(self.config_path)]
        self.proc: subprocess.Popen | None = None

    def start(self) -> ServiceProcess:
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen(self.argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                         env={**os.environ, "PYTHONPATH": str(ROOT)})
        return self

    def stop(self) -> int:
        assert self.proc is not None
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode

    def __enter__(self) -> ServiceProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def stderr_on_a_terminal(*args: str) -> tuple[int, str]:
    """Run adpdock with stderr on a pseudo-terminal (stdout piped); returns its exit code and what the terminal
    showed."""
    import pty

    leader, follower = pty.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", *args], stdout=subprocess.PIPE, stderr=follower,
                            cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    os.close(follower)
    shown = b""
    while True:
        try:
            chunk = os.read(leader, 4096)
        except OSError:  # the child closed the terminal
            break
        if not chunk:
            break
        shown += chunk
    proc.stdout.read()
    code = proc.wait(timeout=120)
    os.close(leader)
    return code, shown.decode(errors="replace")
