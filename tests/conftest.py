"""Shared fixtures: the built-in scenarios flown once per session (exact states, seeded)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import settings

from deploy.analysis.learn import fly_learning_window, learn
from deploy.scenario import load_scenario
from tests.support import ROOT

# Property tests are deterministic: the same examples on every run and machine.
settings.register_profile("adpdock", derandomize=True, max_examples=200, deadline=None)
settings.load_profile("adpdock")


@pytest.fixture(scope="session")
def paper():
    return load_scenario("paper")


@pytest.fixture(scope="session")
def paper_trajectory(paper):
    return fly_learning_window(paper)


@pytest.fixture(scope="session")
def paper_outcome(paper):
    return learn(paper)


@pytest.fixture(scope="session")
def flown():
    """A built-in scenario flown whole in one process, once per session (and test worker): ``flown(name)`` is its
    summary, log included. Several tests judge the same flight; each reads it, none changes it. A shorter flight
    of the same scenario is this one's first steps, bit for bit (the duration changes no number)."""
    from deploy.analysis.closed_loop import fly_mission

    cache: dict[str, dict] = {}

    def flight(name: str) -> dict:
        if name not in cache:
            cache[name] = fly_mission(load_scenario(name))
        return cache[name]

    return flight


@pytest.fixture(scope="session")
def docking_flight(flown):
    """The whole docking mission in one process (see flown)."""
    return flown("docking")


@pytest.fixture(scope="session")
def docking_run(tmp_path_factory):
    """The whole docking mission over the bus, once per session: (scenario, summary). The MAVLink bridge sends to a
    port where no ground station listens, and the recorder records (tests/bus/test_report.py re-plots the run from
    its folder and from its recording)."""
    import socket

    from deploy.run.launcher import run_mission

    s = load_scenario("docking")
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        nobody = sock.getsockname()[1]  # closed again before the run: nothing listens there
    return s, run_mission(s, runs_dir=tmp_path_factory.mktemp("runs"), mavlink=f"udpout:127.0.0.1:{nobody}",
                          record=True)


def run_cli(*args: str, cwd: Path | None = None, timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    """The real ``adpdock`` entry point in a child process, as a user would call it."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "deploy.cli", *args], capture_output=True, text=True,
                          timeout=timeout_s, cwd=cwd or ROOT, env=env, check=False)
