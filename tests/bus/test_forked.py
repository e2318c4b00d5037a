"""The fork server (deploy/run/forked.py): a service forked from it answers as the same command line exec'd would:
its exit code (a usage error's 2, a signal's negative number), its one-line error in its own log, its command
line in /proc, its own CPU time; and the server ends with the process that started it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from deploy.run.forked import Forked, forkable
from tests.support import ROOT, alive, cmdline, cpu_s, wait_until


def env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT)}


def router(folder: Path) -> tuple[list[str], Path]:
    """A router's command line and log: a long-lived service that needs no bus peers and ends on SIGTERM."""
    config = folder / "router.json5"
    config.write_text('{mode: "router", listen: {endpoints: ["tcp/127.0.0.1:0"]}, '
                      'scouting: {multicast: {enabled: false}}}')
    return [sys.executable, "-m", "deploy.run.router", "--config", str(config)], folder / "router.log"


def started(argv: list[str], log: Path) -> Forked:
    """The router forked, once it has said it started."""
    proc = Forked(argv, log, "wb", env())
    wait_until(lambda: '"started"' in log.read_text(), 30, "the router started")
    return proc


def test_a_bad_configuration_exits_2_in_one_line_as_exec_d(tmp_path):
    bad = tmp_path / "learner.json"
    bad.write_text('{"dt": "fast"}')
    argv = [sys.executable, "-m", "services.learner", "--config", str(bad)]
    assert forkable(argv) and not forkable(["ip", "netns", "exec", "h1", *argv])
    with pytest.raises(OSError, match="No such file or directory"):
        Forked(argv, tmp_path / "no" / "such.log", "wb", env())  # said, as opening it for an exec would
    forked = Forked(argv, tmp_path / "forked.log", "wb", env())
    assert forked.wait(timeout=30) == 2
    exec_d = subprocess.run(argv, capture_output=True, text=True, env=env(), cwd=ROOT, timeout=60, check=False)
    assert exec_d.returncode == 2
    assert (tmp_path / "forked.log").read_text() == exec_d.stderr  # the same one sentence, no traceback
    assert len(exec_d.stderr.strip().splitlines()) == 1 and "Traceback" not in exec_d.stderr


def test_a_forked_service_has_its_own_command_line_cpu_and_signals(tmp_path):
    """The router reads its configuration and waits for SIGTERM: a long-lived service with no bus peers needed."""
    argv, log = router(tmp_path)
    first = started(argv, log)
    assert cmdline(first.pid).rstrip(b"\0") == " ".join(argv).encode()
    # the server's imports are not its own to repeat: measured 0.00 s forked, 0.13-0.15 s exec'd at "started"
    assert cpu_s(first.pid) < 0.05
    first.send_signal(signal.SIGTERM)
    assert first.wait(timeout=10) == 0 and '"stopped"' in log.read_text()
    second = Forked(argv, log, "ab", env())  # a restart: the log continued
    wait_until(lambda: log.read_text().count('"started"') == 2, 30, "the router started again")
    second.kill()
    assert second.wait(timeout=10) == -signal.SIGKILL and second.poll() == -signal.SIGKILL
    assert not alive(second.pid)


def test_the_server_ends_with_the_process_that_started_it(tmp_path):
    program = ("import os, sys\n"
               "from deploy.run.forked import warm, _server\n"
               "warm(dict(os.environ))\n"
               "print(_server(dict(os.environ)).proc.pid, flush=True)\n")
    proc = subprocess.run([sys.executable, "-c", program], capture_output=True, text=True, env=env(), cwd=ROOT,
                          timeout=60, check=True)
    server = int(proc.stdout)
    wait_until(lambda: not alive(server), 10, "the server to end after its launcher")


def test_a_service_whose_fork_server_died_still_stops_and_says_its_code_was_lost(tmp_path):
    """The server killed under a running router: the router runs on (an orphan), a SIGTERM still ends it, and
    waiting for it neither raises nor hangs; it says LOST for its code, which died with its parent. The next
    service forks from a new server."""
    from deploy.run import forked

    argv, log = router(tmp_path)
    orphan = started(argv, log)
    server = forked._server(env()).proc
    server.kill()
    server.wait(timeout=10)
    assert orphan.poll() is None and alive(orphan.pid)
    with pytest.raises(subprocess.TimeoutExpired):
        orphan.wait(timeout=0.2)  # still running: a wait with a timeout says so, as Popen's does
    orphan.send_signal(signal.SIGTERM)
    assert orphan.wait(timeout=10) == forked.LOST and orphan.poll() == forked.LOST
    assert '"stopped"' in log.read_text()
    after = Forked(argv, tmp_path / "after.log", "wb", env())
    assert forked._server(env()).proc.pid != server.pid
    after.kill()
    assert after.wait(timeout=10) == -signal.SIGKILL
