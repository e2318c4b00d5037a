"""Clean stops: at a stop every process of a vehicle ends by itself, within 2 s, its counts written. Repeated at
30 random moments (late start-up, flight, around the plant's own end), as a run stopped by an operator is.

A wall-clock deadline, so make test runs it apart (realtime): under the whole suite's load, seven processes ending
at once on two busy cores took the abort monitor past 2 s in about one suite run of four."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from deploy.run.launcher import run_mission
from deploy.scenario import load_scenario

pytestmark = pytest.mark.realtime

STOPS = 30
WITHIN_S = 2.0


def test_every_process_ends_by_itself_within_2_s_of_each_of_30_stops(tmp_path):
    s = load_scenario("docking")
    rng = np.random.default_rng(17)
    slowest = []
    for i in range(STOPS):
        stop = threading.Event()
        timer = threading.Timer(rng.uniform(0.8, 2.6), stop.set)  # the stimulus: an operator's stop at any moment
        timer.start()
        try:
            r = run_mission(s, duration_s=10.0, runs_dir=tmp_path / str(i), stop=stop)
        finally:
            timer.cancel()
        assert r["killed_at_stop"] == [], (i, r["stop_s"])
        assert all(code == 0 for code in r["exit_codes"].values()), (i, r["exit_codes"])
        assert all(cpu is not None for cpu in r["cpu_s"].values()), (i, r["cpu_s"])  # every count written
        slowest.append(max(((t, n) for n, t in r["stop_s"].items()), default=(0.0, "")))
    assert max(slowest)[0] <= WITHIN_S, slowest
