"""The secure bus on real processes: a real router process (``python -m deploy.run.router``) with user/password
authentication, the access-control list of deploy/security/roles.py and mutual TLS, and real client sessions with the
credentials of ``adpdock keys init``. Each denial is shown against a positive control that gets through, and the
thrust test also against a router without the list, where the forbidden commands do arrive."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from bus_schema.messages import ThrustCommand, Truth, decode, encode, key
from bus_schema.runtime import BusConfig, BusUnavailableError
from deploy.analysis.closed_loop import fly_mission
from deploy.run.launcher import run_mission
from deploy.run.processes import free_port
from deploy.scenario import load_scenario
from deploy.security.keys import init
from deploy.security.roles import Keys, client_settings, router_settings, zenoh_file
from tests.conftest import ROOT
from tests.support import alive, wait_until, why_no_counts

pytestmark = pytest.mark.xdist_group("router")  # make test: one worker builds its module-scoped fixture once

VEHICLE = "deputy"


@pytest.fixture(scope="module")
def keys(tmp_path_factory) -> Keys:
    return init(tmp_path_factory.mktemp("keys") / "k", tls=True)


@contextmanager
def router(keys: Keys, tmp_path: Path, *, tls: bool = False, with_acl: bool = True) -> Iterator[str]:
    """A router process on a free loopback port; yields its endpoint and ends it afterwards."""
    endpoint = f"{'tls' if tls else 'tcp'}/127.0.0.1:{free_port()}"
    conf = tmp_path / f"router-{endpoint.split(':')[-1]}.json5"
    conf.write_text(zenoh_file(router_settings(keys, endpoint, VEHICLE, with_acl=with_acl)))
    proc = subprocess.Popen([sys.executable, "-m", "deploy.run.router", "--config", str(conf)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            env={**os.environ, "PYTHONPATH": str(ROOT)}, cwd=ROOT)
    try:
        def accepts() -> bool:
            try:
                session(keys, "ground", endpoint, tmp_path).close()
                return True
            except BusUnavailableError:
                assert proc.poll() is None, proc.stderr.read().decode()
                return False
        wait_until(accepts, 30, "the router to accept clients")
        yield endpoint
    finally:
        proc.terminate()
        proc.wait(timeout=15)


def session(keys: Keys, name: str, endpoint: str, tmp_path: Path, **override):
    """A client session with ``name``'s credentials (``override`` replaces settings, None removes one)."""
    settings = {**client_settings(keys, name, endpoint), **override}
    conf = tmp_path / f"{name}-{endpoint.split(':')[-1]}-{len(override)}.json5"
    conf.write_text(zenoh_file({k: v for k, v in settings.items() if v is not None}))
    return BusConfig(config_file=str(conf)).open()


def test_an_unauthenticated_client_cannot_open_a_session(keys, tmp_path):
    with router(keys, tmp_path) as endpoint:
        with pytest.raises(BusUnavailableError, match="cannot join the bus"):
            BusConfig(mode="client", connect=(endpoint,)).open()  # no credentials at all
        with pytest.raises(BusUnavailableError):
            session(keys, "controller", endpoint, tmp_path, **{"transport/auth/usrpwd/password": "guess"})
        session(keys, "controller", endpoint, tmp_path).close()  # the right password is let in


def _commands_heard(keys: Keys, endpoint: str, tmp_path: Path) -> list[ThrustCommand]:
    """The bridge's credentials put 20 thrust commands, then the controller's one: what the plant heard."""
    heard: list[ThrustCommand] = []
    where = key(VEHICLE, "cmd/thrust")
    plant = session(keys, "plant", endpoint, tmp_path)
    bridge = session(keys, "mavlink_bridge", endpoint, tmp_path)
    controller = session(keys, "controller", endpoint, tmp_path)
    try:
        sub = plant.declare_subscriber(where, lambda s: heard.append(decode(s.payload.to_bytes(), ThrustCommand,
                                                                              where)))
        k = 0

        def reached() -> bool:  # the controller's commands reach the plant: the route is up
            nonlocal k
            k += 1
            controller.put(where, encode(ThrustCommand(k=k, t=0.0, u=[0.0, 0.0, 0.0], mode=2)))
            return bool(heard)
        wait_until(reached, 20, "a controller command at the plant")
        for i in range(20):
            bridge.put(where, encode(ThrustCommand(k=1000 + i, t=0.0, u=[0.05, 0.05, 0.05], mode=2)))
        controller.put(where, encode(ThrustCommand(k=5000, t=0.0, u=[0.0, 0.0, 0.0], mode=2)))
        wait_until(lambda: any(c.k == 5000 for c in heard), 20, "the controller's last command")
        sub.undeclare()
    finally:
        for s in (controller, bridge, plant):
            s.close()
    return heard


def test_the_bridge_cannot_command_the_thrusters_and_without_the_list_it_could(keys, tmp_path):
    with router(keys, tmp_path) as endpoint:
        heard = _commands_heard(keys, endpoint, tmp_path)
    assert not [c for c in heard if 1000 <= c.k < 5000]  # none of the bridge's 20
    with router(keys, tmp_path, with_acl=False) as endpoint:
        heard = _commands_heard(keys, endpoint, tmp_path)
    assert len([c for c in heard if 1000 <= c.k < 5000]) == 20  # the check can fail: here every one arrives


@pytest.mark.parametrize("flight_service", ["estimator", "controller", "learner", "params"])
def test_no_flight_service_hears_truth(keys, tmp_path, flight_service):
    where = key(VEHICLE, "truth")
    with router(keys, tmp_path) as endpoint:
        plant = session(keys, "plant", endpoint, tmp_path)
        spy = session(keys, flight_service, endpoint, tmp_path)
        ground = session(keys, "recorder", endpoint, tmp_path)  # a ground reader: allowed, the positive control
        spied: list[bytes] = []
        control: list[bytes] = []
        try:
            s1 = spy.declare_subscriber(where, lambda s: spied.append(s.payload.to_bytes()))
            s2 = ground.declare_subscriber(key(VEHICLE, "**"), lambda s: control.append(s.payload.to_bytes()))
            step = 0

            def enough() -> bool:
                nonlocal step
                step += 1
                plant.put(where, encode(Truth(k=step, t=0.0, x=[0.0] * 6, e=[0.0] * 3)))
                return len(control) >= 20
            wait_until(enough, 20, "20 truths at the recorder")
            s1.undeclare()
            s2.undeclare()
        finally:
            for s in (ground, spy, plant):
                s.close()
    assert spied == []


def test_with_tls_a_client_without_a_certificate_is_refused(keys, tmp_path):
    with router(keys, tmp_path, tls=True) as endpoint:
        with pytest.raises(BusUnavailableError):
            session(keys, "controller", endpoint, tmp_path, **{"transport/link/tls/connect_private_key": None,
                                                                "transport/link/tls/connect_certificate": None})
        session(keys, "controller", endpoint, tmp_path).close()  # with its certificate it is let in


@pytest.mark.parametrize("tls", [False, True])
def test_a_secure_run_is_the_local_run_bit_for_bit(keys, tmp_path, tls):
    """Every service a client of the router with its own credentials (and certificate): the same lockstep run.
    With TLS also the ground side: the MAVLink bridge (to a port nobody listens on) and the recorder, whose
    credentials let them read everything they need. docking runs the abort monitor: its role lets it hear
    its estimates and commands (abort/estimate, abort/command) and the controller hear its every verdict (a
    verdict the router kept back would hold each step 2 s and be said)."""
    s = load_scenario("docking")
    ground = {"record": True, "mavlink": f"udpout:127.0.0.1:{free_port()}"} if tls else {}
    r = run_mission(s, duration_s=20.0, runs_dir=tmp_path, secure=keys if tls else Keys(_password_only(keys, tmp_path)),
                    **ground)
    assert (Path(r["run_dir"]) / "zenoh" / "router.json5").stat().st_mode & 0o777 == 0o600
    assert all(not sum(v.values()) for v in r["invalid"].values())
    record = np.load(Path(r["run_dir"]) / "record.npz")
    baseline = fly_mission(s, duration_s=20.0)
    np.testing.assert_array_equal(record["x"], baseline["log"]["x"])
    np.testing.assert_array_equal(record["u"], baseline["log"]["u"])
    assert not [pid for pid in r["pids"].values() if alive(pid)]
    assert r["abort_verdicts"] is not None, why_no_counts(r, "abort_monitor")  # None once in a fresh clone's make test
    assert r["abort_verdicts"] == {"clear": 200} and r["received"]["controller"]["abort/verdict"] == 200
    assert not [e for e in r["events"] if "no verdict from the abort monitor" in e]
    if tls:
        assert r["received"]["mavlink_bridge"]["telemetry"] == 200  # 10 Hz of 20 s
        published: dict[str, int] = {}
        for counts in r["messages"].values():
            for stream, n in counts.items():
                published[stream] = published.get(stream, 0) + n
        assert r["recorded"] is not None, why_no_counts(r, "recorder")  # None once in a fresh clone's make test
        assert {k: n for k, n in r["recorded"].items() if k != "heartbeat/<service>"} == published


def _password_only(keys: Keys, tmp_path: Path) -> Path:
    """The same passwords without the certificates: a tcp/ router."""
    root = tmp_path / "passwords"
    root.mkdir(mode=0o700)
    for p in keys.root.glob("*.password"):
        (root / p.name).write_text(p.read_text())
    (root / "router.usrpwd").write_text(keys.dictionary.read_text())
    return root
