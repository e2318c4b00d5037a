"""Service processes forked from a server that has imported the flight software once.

Measured over one ``make test`` here: 625 service processes started, and 270-290 s of their CPU spent before
each was ready, most of it importing numpy, scipy, filterpy and zenoh again in every process (the estimator
1.0 s a start: filterpy's package imports scipy.stats). A process forked from the server starts with those
modules loaded, copy-on-write. Each is still a process of its own: its own pid, Zenoh session (the server
opens none and starts no thread: forking it is safe), signal handlers, log and exit code; ``ps`` and
/proc/PID/cmdline show the command line it would have been started with (setproctitle).

* :class:`Forked`: a service forked from the server, with the part of ``subprocess.Popen`` the process group uses.
  The server is started with the first one and lives as long as the process that started it (an ``adpdock run``,
  a test worker, a campaign's worker): a run's restarts and every later run in that process fork from it too.
* ``python -m deploy.run.forked``: the server. It reads one request a line on stdin (JSON: argv, log, mode,
  env), forks, and answers ``{"pid": …}``; as each child ends it reaps it and says ``{"exit": pid, "code": …}``
  (negative: the signal, as Popen's). It ends when its stdin closes.

multiprocessing's forkserver does the same, but runs the launching program's main script again in every child
(its rule for scripts without a ``__main__`` guard): a user's script calling ``run_mission`` would start itself.
"""

from __future__ import annotations

import atexit
import contextlib
import gc
import json
import os
import runpy
import select
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

# What the server imports before its first fork: every node the launcher starts, and filterpy's filter, which the
# estimator imports where it builds one. A module not here is imported by the child that needs it.
PRELOAD = ("sim_bridge.plant.node", "services.estimator.node", "filterpy.kalman", "services.controller.node",
           "services.learner.node", "services.params.node", "services.recorder.node",
           "services.abort_monitor.node", "deploy.run.compose", "deploy.run.router")


def _lines(buffer: bytes) -> tuple[list[bytes], bytes]:
    """The complete lines of what a pipe gave so far, and the partial line after them (both ends of the server)."""
    *lines, rest = buffer.split(b"\n")
    return lines, rest


def forkable(argv: list[str]) -> bool:
    """Whether ``argv`` can be forked from the server: ``python -m MODULE …`` with this interpreter."""
    return len(argv) >= 3 and argv[0] == sys.executable and argv[1] == "-m"


class _Server:
    """The launcher's end of the server: one request at a time, the answers and exits read on a thread."""

    def __init__(self, env: dict[str, str]) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "deploy.run.forked"], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, env=env)
        self.exits: dict[int, int] = {}
        self.changed = threading.Condition()
        self._pids: list[int | str] = []
        self._request = threading.Lock()
        threading.Thread(target=self._read, name="forked-server", daemon=True).start()

    def _read(self) -> None:
        # os.read on the descriptor, not the pipe's buffered reader: closing that at the launcher's exit waits
        # for its lock, which a blocked read holds (measured: `adpdock run` hung at exit after Ctrl-C)
        fd, pending = self.proc.stdout.fileno(), b""
        while chunk := os.read(fd, 65536):
            lines, pending = _lines(pending + chunk)
            for line in lines:
                answer = json.loads(line)
                with self.changed:
                    if "exit" in answer:
                        self.exits[answer["exit"]] = answer["code"]
                    else:  # a pid, or why the server could not start the process
                        self._pids.append(answer.get("pid", answer.get("error")))
                    self.changed.notify_all()
        with self.changed:  # the server is gone: nothing it forked can be heard of again
            self.changed.notify_all()

    def close(self) -> None:
        """End the server (its stdin closed): at the launcher's exit, so that it does not outlive it by a moment."""
        with contextlib.suppress(OSError):
            self.proc.stdin.close()

    def alive(self) -> bool:
        return self.proc.poll() is None

    def fork(self, argv: list[str], log_path: str, log_mode: str, env: dict[str, str]) -> int:
        request = json.dumps({"argv": argv, "log": log_path, "mode": log_mode, "env": env}) + "\n"
        with self._request, self.changed:
            self.proc.stdin.write(request.encode())
            self.proc.stdin.flush()
            self.changed.wait_for(lambda: self._pids or not self.alive(), timeout=30.0)
            if not self._pids:
                raise OSError(f"the fork server did not start {argv[2]}")
            pid = self._pids.pop(0)
        if isinstance(pid, str):
            raise OSError(pid)
        return pid


_SERVER: _Server | None = None
_SERVER_LOCK = threading.Lock()


def warm(env: dict[str, str]) -> None:
    """Start the server now, if it is not running: its imports then overlap the launcher's own preparation."""
    _server(env)


def _server(env: dict[str, str]) -> _Server:
    global _SERVER
    with _SERVER_LOCK:
        if _SERVER is None or not _SERVER.alive():
            _SERVER = _Server(env)
            atexit.register(_SERVER.close)
        return _SERVER


# The exit code of a service whose fork server died before it: the server was its parent, so no one can tell its
# code any more (the orphan is reaped by init). Outside 0–255 and not a signal's negative number.
LOST = 1000
ORPHAN_POLL_S = 0.01  # how often a wait looks again at an orphan, which no one will report


def _gone(pid: int) -> bool:
    """Whether the process has ended (a zombie that its new parent has not reaped yet counts as ended)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] == "Z"
    except FileNotFoundError:
        return True


class Forked:
    """A service forked from the server, with the part of ``subprocess.Popen``'s interface the process group
    uses (pid, poll, wait, send_signal, kill, returncode).

    If the server dies first (killed by an operator, out of memory), its services run on as orphans: they are
    still signalled by pid and waited for by watching /proc, and one that ended says ``LOST`` for its code."""

    def __init__(self, argv: list[str], log_path: Path, log_mode: str, env: dict[str, str]) -> None:
        self.args = argv
        self._server = _server(env)
        self.pid = self._server.fork(argv, str(log_path), log_mode, env)
        self._lost = False  # it ended after its server: its code is LOST

    @property
    def returncode(self) -> int | None:
        with self._server.changed:
            code = self._server.exits.get(self.pid)
        if code is None and not self._lost and not self._server.alive() and _gone(self.pid):
            self._lost = True
        return LOST if code is None and self._lost else code

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        with self._server.changed:
            self._server.changed.wait_for(lambda: self.pid in self._server.exits or not self._server.alive(),
                                          timeout)
        deadline = None if timeout is None else time.monotonic() + timeout
        while (code := self.returncode) is None:  # an orphan: nothing will say when it ends, so look
            if deadline is not None and time.monotonic() >= deadline:
                raise subprocess.TimeoutExpired(self.args, timeout)
            time.sleep(ORPHAN_POLL_S)
        return code

    def send_signal(self, sig: int) -> None:
        if self.returncode is None:  # not yet ended: the pid is still this process's (or its orphan's)
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, sig)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


def _child(request: dict, log: int) -> None:
    """In the forked child: the log as stdout and stderr, no stdin, the run's environment, the service's title
    and arguments, then ``python -m MODULE`` as the interpreter runs it. Never returns."""
    import setproctitle

    code = 1
    try:
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        signal.signal(signal.SIGINT, signal.default_int_handler)  # the server's own ignores it
        null = os.open(os.devnull, os.O_RDONLY)
        for fd, target in ((null, 0), (log, 1), (log, 2)):
            os.dup2(fd, target)
        os.close(log)
        os.close(null)
        os.environ.clear()
        os.environ.update(request["env"])
        argv = request["argv"]
        setproctitle.setproctitle(" ".join(argv))
        sys.argv = [argv[2], *argv[3:]]  # run_module puts the module's file in sys.argv[0], as `python -m` does
        runpy.run_module(argv[2], run_name="__main__", alter_sys=True)
        code = 0
    except SystemExit as exc:  # sys.exit and argparse's usage errors, as the interpreter would end
        if exc.code is None or isinstance(exc.code, int):
            code = exc.code or 0
        else:  # a message: printed, and exit 1
            sys.stderr.write(f"{exc.code}\n")
    except BaseException:
        import traceback

        traceback.print_exc()
    finally:
        with contextlib.suppress(Exception):
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(code)


def serve() -> None:
    """The server's loop: fork on each request line, report each child's end; single-threaded, so forking is
    safe."""
    import importlib

    import setproctitle

    # Set up now, on the process's own arguments and environment: a child that has changed its environment
    # could not give itself a title any more (measured: its command line stayed the server's)
    setproctitle.setproctitle(setproctitle.getproctitle())
    for name in PRELOAD:
        importlib.import_module(name)
    # What is loaded now, every child keeps and never frees: out of the collector's reach, its objects are neither
    # traversed by each child's full collections nor have their pages copied when a collection touches them
    gc.freeze()
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGCHLD, lambda *_: None)  # a handler, so that SIGCHLD writes to the wakeup fd
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # an operator's Ctrl-C is the launcher's to act on
    requests = os.fdopen(sys.stdin.fileno(), "rb", buffering=0)
    pending = b""

    def answer(what: dict) -> None:
        os.write(sys.stdout.fileno(), (json.dumps(what) + "\n").encode())

    while True:
        ready, _, _ = select.select([requests, wake_r], [], [])
        if wake_r in ready:
            os.read(wake_r, 4096)
            while True:
                try:
                    pid, status = os.waitpid(-1, os.WNOHANG)
                except ChildProcessError:
                    break
                if pid == 0:
                    break
                answer({"exit": pid, "code": os.waitstatus_to_exitcode(status)})
        if requests in ready:
            chunk = os.read(requests.fileno(), 65536)
            if not chunk:
                return  # the launcher is gone
            lines, pending = _lines(pending + chunk)
            for line in lines:
                request = json.loads(line)
                # the log opened here, before the fork: it exists once the pid is answered, as an exec'd one's
                flags = os.O_WRONLY | os.O_CREAT | (os.O_APPEND if request["mode"] == "ab" else os.O_TRUNC)
                try:
                    log = os.open(request["log"], flags, 0o644)
                except OSError as exc:  # the launcher raises it, as opening the log for an exec'd one would
                    answer({"error": f"{request['log']}: {exc.strerror}"})
                    continue
                pid = os.fork()
                if pid == 0:
                    signal.set_wakeup_fd(-1)
                    os.close(wake_r)
                    os.close(wake_w)
                    _child(request, log)
                os.close(log)
                answer({"pid": pid})


if __name__ == "__main__":
    serve()
