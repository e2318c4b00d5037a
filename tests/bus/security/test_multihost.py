"""The services as separate hosts on this machine (deploy/run/multihost.sh, adpdock run --netns): each in a network
namespace of its own, reaching the router over a veth pair, with mutual TLS. Skipped, saying why, where
namespaces are not permitted."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from deploy.analysis.closed_loop import fly_mission
from deploy.run.netns import Hosts, NamespaceError
from deploy.scenario import load_scenario
from deploy.security.keys import init
from tests.conftest import ROOT
from tests.support import alive, cmdline, descendants_of, fly, wait_until


def _namespaces_permitted() -> str | None:
    try:
        with Hosts(("probe",)):
            return None
    except NamespaceError as exc:
        return str(exc)


REASON = _namespaces_permitted()


@pytest.mark.skipif(REASON is not None, reason=f"network namespaces are not permitted here: {REASON}")
def test_the_namespaced_run_learns_the_local_runs_gains_and_flies_its_record_bit_for_bit(tmp_path):
    s = load_scenario("docking")
    keys = init(tmp_path / "keys", tls=True)
    # 140 s: the learning window closes at 130 s and its gains fly 10 s; the same record as the local run's is the
    # same docking (every message between two services crosses the router here: 66 s for 240 s; CI time)
    thread, r = fly(s, duration_s=140.0, runs_dir=tmp_path, secure=keys, netns=True)
    ours = os.stat("/proc/self/ns/net").st_ino
    services = {"plant", "params", "estimator", "controller", "learner"}

    def spread() -> bool:  # every service up, each in a network namespace of its own
        found = {}
        for pid in descendants_of(os.getpid()):
            cmd = cmdline(pid).split(b"\0")
            name = next((c.decode().split(".")[-1] for c in cmd if c.startswith((b"services.", b"sim_bridge."))), None)
            if name in services:
                try:
                    found[name] = os.stat(f"/proc/{pid}/ns/net").st_ino
                except OSError:  # ended since it was listed (a restart): the next poll sees its successor
                    continue
        return set(found) == services and ours not in found.values() and len(set(found.values())) == len(services)

    wait_until(spread, 60, "every service in a namespace of its own")
    thread.join(timeout=300)
    assert not thread.is_alive() and "error" not in r, r.get("error")
    endpoints = {json.loads((Path(r["run_dir"]) / "zenoh" / f"{n}.json5").read_text())["connect"]["endpoints"][0]
                 for n in services}
    assert len(endpoints) == len(services) and all(e.startswith("tls/10.77.") for e in endpoints)
    local = fly_mission(s, duration_s=140.0)
    assert r["K"] == local["K"] and r["L"] == local["L"] and r["K"] is not None
    record = np.load(Path(r["run_dir"]) / "record.npz")
    for column in ("x", "u", "mode"):
        np.testing.assert_array_equal(record[column], local["log"][column])
    assert not [pid for pid in r["pids"].values() if alive(pid)]
    left = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, check=False).stdout
    assert f"adpd{os.getpid() % 100000}-" not in left  # the namespaces are gone again


def test_the_script_says_what_it_needs_in_one_line_when_misused(tmp_path):
    proc = subprocess.run([str(ROOT / "deploy" / "run" / "multihost.sh"), "docking", "--router", "udp/x:1"],
                          capture_output=True, text=True, cwd=ROOT, timeout=60, check=False)
    assert proc.returncode == 2 and "is not an endpoint" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
