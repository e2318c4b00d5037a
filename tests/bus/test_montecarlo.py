"""adpdock montecarlo over Dask: an embedded cluster, a real `dask scheduler` with two `dask worker` commands on
loopback, a worker killed mid-campaign, a campaign stopped and resumed, and a campaign of bus-in-the-loop runs
over a bus fault; any run flown again alone to the same numbers."""

from __future__ import annotations

import contextlib
import csv
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from deploy.analysis.engine import EngineError, map_runs
from deploy.analysis.montecarlo import FIGURES, Wide, around, dispersion, failure_cause
from deploy.run.processes import free_port
from deploy.scenario import derive, load_scenario
from tests.conftest import run_cli
from tests.support import ROOT, cli_background, stderr_on_a_terminal, wait_until

pytestmark = pytest.mark.xdist_group("montecarlo")  # make test: one worker builds the module's fixtures once
DASK = str(Path(sys.executable).with_name("dask"))
FLOWN = ("gain_error", "final_error", "delta_v", "docked_at_s", "success", "learned_rel_fro")  # a run's numbers
# What these tests fly: the campaign's machinery, not docking's figures (README, adpdock bench). A user's scenario
# file, docking from 12 m with a 60 s learning window: measured in-process 3.2-4.2 s a run, where docking's whole
# 330 s took 7.4-10 (eleven runs here: CI time); docked at 136-159 s in the campaign of seed 5.
SHORT = """
extends = "docking"
description = "docking from 12 m with a 60 s learning window: a short campaign's flight"
[plant]
initial_state = [0.5, -12.0, 0.2, 0.0, 0.0, 0.0]
[learning]
duration_s = 60.0
start_s = 5.0
[run]
duration_s = 190.0
"""


@pytest.fixture(scope="module")
def short(tmp_path_factory) -> str:
    path = tmp_path_factory.mktemp("scenario") / "docking-short.toml"
    path.write_text(SHORT)
    return str(path)


@pytest.fixture(scope="module")
def campaign(tmp_path_factory, short):
    """Three short docking runs (seed 5) on the embedded local cluster of two workers."""
    runs = tmp_path_factory.mktemp("mc")
    proc = run_cli("montecarlo", short, "--runs", "3", "--seed", "5", "--workers", "2", "--json",
                   "--runs-dir", str(runs))
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout), runs


def first_run_in(folder: Path) -> Path:
    """The runs.jsonl of the one campaign under ``folder``, once it holds its first run."""
    wait_until(lambda: any(p.read_text().count("\n") >= 1 for p in folder.glob("*/runs.jsonl")), 90,
               "the campaign's first run")
    return next(folder.glob("*/runs.jsonl"))


@pytest.fixture(scope="module")
def cluster():
    """A real Dask cluster as a user starts one: `dask scheduler` and two `dask worker` commands, on a free
    loopback port; all ended (their process groups) afterwards."""
    import distributed

    address = f"tcp://127.0.0.1:{free_port()}"
    procs = [subprocess.Popen([DASK, "scheduler", "--host", "127.0.0.1", "--port", address.rsplit(":", 1)[1],
                               "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)]
    try:
        for name in ("w1", "w2"):
            procs.append(subprocess.Popen([DASK, "worker", address, "--nthreads", "1", "--name", name,
                                           "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                          start_new_session=True, cwd=ROOT))
        with distributed.Client(address, timeout=30, set_as_default=False) as client:
            client.wait_for_workers(2, timeout=60)
            yield address, client
    finally:
        for p in procs:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()


def numbers(run: dict) -> dict:
    return {"index": run["index"], "dispersion": run["dispersion"], **{k: run[k] for k in FLOWN}}


def test_a_campaign_reports_its_statistics_and_every_run(campaign):
    report, _ = campaign
    assert report["count"] == 3 and report["engine"] == {"cluster": "local", "workers": 2}
    assert [r["index"] for r in report["runs"]] == [0, 1, 2]
    for name in ("gain_error", "final_error", "delta_v"):
        values = sorted(r[name] for r in report["runs"])
        assert report[name]["median"] == pytest.approx(values[1])
        assert values[1] <= report[name]["p95"] <= values[2]
    x0s = {tuple(r["dispersion"]["plant.initial_state"]) for r in report["runs"]}
    assert len(x0s) == 3 and len({r["dispersion"]["sensor.seed"] for r in report["runs"]}) == 3
    # measured: every run docks, gain errors 7.4e-5 to 1.03e-4 (max relative over K and L)
    assert report["success_rate"] == 1.0 and report["gain_error"]["p95"] < 2e-4
    lo, hi = report["success_ci95"]
    assert lo == pytest.approx(0.439, abs=1e-3) and hi == 1.0  # Wilson's 95 % interval of 3 of 3
    assert all(r["fidelity"]["learned"] is not None and r["fidelity"]["identified"] is not None for r in report["runs"])
    assert report["learned_and_docked_rate"] == 1.0 and report["failures"] == {}
    assert report["workers_lost"] == 0 and report["rescheduled"] == []


def test_the_campaign_folder_keeps_every_run_as_a_table(campaign):
    report, _ = campaign
    folder = Path(report["folder"])
    saved = json.loads((folder / "campaign.json").read_text())
    assert saved["runs"] == report["runs"]
    lines = [json.loads(line) for line in (folder / "runs.jsonl").read_text().splitlines()]
    assert sorted(r["index"] for r in lines) == [0, 1, 2]  # appended as each finished
    with open(folder / "results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["index"]) for r in rows] == [0, 1, 2]
    assert {"sensor.sigma", "plant.initial_state[5]", *FIGURES} <= set(rows[0])
    assert float(rows[1]["gain_error"]) == report["runs"][1]["gain_error"]
    assert (folder / "dispersion.png").stat().st_size > 10_000


def test_a_campaign_on_a_dask_scheduler_flies_the_same_runs_and_a_worker_killed_mid_way_loses_none(campaign, cluster,
                                                                                                 short, tmp_path):
    """Four runs over a user's scheduler and two workers; once the first is in, both workers are busy: one is
    SIGKILLed. Its nanny starts it again, Dask sends its run elsewhere, every run is reported once, and the runs are
    the embedded cluster's, number for number."""
    address, client = cluster
    with cli_background("montecarlo", short, "--runs", "4", "--seed", "5", "--cluster", address, "--json",
                        "--runs-dir", str(tmp_path)) as cli:
        runs_file = first_run_in(tmp_path)
        pids = client.run(os.getpid)  # worker address -> its process
        os.kill(next(iter(pids.values())), signal.SIGKILL)
        out, err = cli.communicate(timeout=180)
    assert cli.returncode == 0, err
    report = json.loads(out)
    assert report["engine"] == {"cluster": address, "workers": 2}
    recorded = [json.loads(line)["index"] for line in runs_file.read_text().splitlines()]
    assert sorted(recorded) == [0, 1, 2, 3]  # each once
    assert report["workers_lost"] == 1 and len(report["rescheduled"]) >= 1, report["rescheduled"]
    assert report["success_rate"] == 1.0
    first = campaign[0]["runs"]
    assert [numbers(r) for r in report["runs"][:3]] == [numbers(r) for r in first]  # wherever each flew
    lost = [json.loads(line) for line in (Path(report["folder"]) / "lost.jsonl").read_text().splitlines()]
    assert len(lost) == 1 and lost[0]["runs"] == report["rescheduled"]


def test_a_stopped_campaign_resumes_to_the_same_table(campaign, short, tmp_path):
    """Stopped (Ctrl-C) after its first run, then --resume: only the missing runs fly, and the final table is
    the uninterrupted campaign's."""
    with cli_background("montecarlo", short, "--runs", "3", "--seed", "5", "--workers", "2", "--json",
                        "--runs-dir", str(tmp_path)) as cli:
        runs_file = first_run_in(tmp_path)
        cli.send_signal(signal.SIGINT)
        _out, err = cli.communicate(timeout=30)
    assert cli.returncode == 130 and "--resume" in err, err
    folder = runs_file.parent
    kept = len(runs_file.read_text().splitlines())
    assert 1 <= kept < 3 and not (folder / "campaign.json").exists()
    proc = run_cli("montecarlo", "--resume", str(folder), "--workers", "2", "--json")
    assert proc.returncode == 0, proc.stderr
    resumed = json.loads(proc.stdout)
    assert [numbers(r) for r in resumed["runs"]] == [numbers(r) for r in campaign[0]["runs"]]
    for name in ("success_rate", "success_ci95", "failures", "gain_error", "delta_v", "docked_at_s"):
        assert resumed[name] == campaign[0][name], name

    def table(path: Path) -> list[dict]:
        with open(path, newline="") as f:
            return [{k: v for k, v in row.items() if k != "wall_s"} for row in csv.DictReader(f)]

    assert table(folder / "results.csv") == table(Path(campaign[0]["folder"]) / "results.csv")
    assert len((folder / "runs.jsonl").read_text().splitlines()) == 3  # the kept runs were not flown again


BUS_SLICE = """
extends = "docking"
description = "docking for 25 s, its learning window too short to learn, a tenth of the lidar's messages lost from 5 s"
[learning]
duration_s = 5.0
start_s = 1.0
[run]
duration_s = 25.0
[[faults]]
kind = "message_loss"
key = "sensor"
fraction = 0.1
at = 5.0
duration = 10.0
[[expect]]
name = "no command beyond the thrust limit"
kind = "thrust_within"
"""


def test_a_bus_in_the_loop_campaign_flies_a_bus_fault_scenario(tmp_path):
    """Loss on the bus, which no in-process run can fly: with --bus each run is the flight software's processes on
    the worker, its own hub, namespace and run folder. Docking cut to 25 s with a learning window too short for the
    rank condition (a scenario file of the user's; CI time), so the learner refuses: the campaign says so as each
    run's cause."""
    scenario = tmp_path / "bus-slice.toml"
    scenario.write_text(BUS_SLICE)
    refused = run_cli("montecarlo", str(scenario), "--runs", "2", "--runs-dir", str(tmp_path))
    assert refused.returncode == 2 and "campaign it with --bus" in refused.stderr
    proc = run_cli("montecarlo", str(scenario), "--runs", "2", "--bus", "--workers", "2", "--json",
                   "--runs-dir", str(tmp_path), timeout_s=300)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert report["bus"] and report["count"] == 2
    assert sum(report["failures"].values()) == 2 and all(c.startswith("learning refused") for c in report["failures"])
    dirs = {r["run_dir"] for r in report["runs"]}
    assert len(dirs) == 2 and all(Path(d).parent == Path(report["folder"]) / "runs" for d in dirs)
    for r in report["runs"]:
        assert f"-run-{r['index']}-" in Path(r["run_dir"]).name  # its own key namespace, adpdock/run-<i>/
        summary = json.loads((Path(r["run_dir"]) / "summary.json").read_text())
        assert summary["sim_s"] == pytest.approx(25.0) and summary["passed"]  # flown whole, the thrust held
        lost = sum(n for fates in summary["bus_faults"].values() for n in fates.get("lost", {}).values())
        assert lost > 0 and r["bus_faults"] == summary["bus_faults"]  # the fault was injected on the bus
        assert summary["process_faults"] == [] and not any(r["restarts"].values())


def test_one_run_flies_again_alone_to_the_same_numbers_with_a_progress_bar_on_a_terminal(campaign, short, tmp_path):
    code, shown = stderr_on_a_terminal("montecarlo", short, "--seed", "5", "--run", "1", "--workers", "1",
                                       "--runs-dir", str(tmp_path))
    assert code == 0, shown
    assert "[####################] 1/1 runs, 1 docked, " in shown and " runs/s, ETA 0 s (1 workers)" in shown
    (again,) = json.loads(next(tmp_path.glob("*/campaign.json")).read_text())["runs"]
    assert numbers(again) == numbers(campaign[0]["runs"][1])  # bit for bit: the same run


def test_a_dispersion_depends_on_the_seed_and_the_index_alone():
    s = load_scenario("docking")
    spread = around(s)
    assert dispersion(s, 5, 1, spread) == dispersion(s, 5, 1, spread)
    assert dispersion(s, 5, 1, spread) != dispersion(s, 5, 2, spread) != dispersion(s, 6, 1, spread)


def test_a_wide_dispersion_draws_every_mission_within_its_bounds_and_the_scenario_takes_it():
    """approach (metres, 20 Hz): start 30–300 m along its start direction, R over four decades, D 0.1–10×, σ 1 mm–10
    cm, and a sensor rate that divides the sample rate."""
    s = load_scenario("approach")
    draws = [dispersion(s, 3, i, Wide()) for i in range(200)]
    assert draws[7] == dispersion(s, 3, 7, Wide()) != dispersion(s, 4, 7, Wide())
    ranges = [np.linalg.norm(d["plant.initial_state"][:3]) for d in draws]
    r_factors = [d["cost.R"][0][0] / s.R[0, 0] for d in draws]
    d_factors = [d["model.D"][4][0] / s.D[4, 0] for d in draws]
    sigmas = [d["sensor.sigma"] for d in draws]
    for values, lo, hi in ((ranges, 30, 300), (r_factors, 1e-2, 1e2), (d_factors, 0.1, 10), (sigmas, 1e-3, 0.1)):
        assert lo <= min(values) < 1.5 * lo and hi / 1.5 < max(values) <= hi  # the whole range is drawn
    assert {d["sensor.rate_hz"] for d in draws} == {1.0, 2.0, 4.0, 5.0, 10.0, 20.0}
    np.testing.assert_allclose(np.cross(draws[0]["plant.initial_state"][:3], s.x0[:3]), 0.0, atol=1e-9)
    for d in draws[:5]:
        derive(s, d)


def test_each_failure_is_named_by_its_cause():
    base = {"events": [], "docked": True, "mode": "DOCKED", "expectations": [{"name": "docked", "passed": True}],
            "fidelity": {"why": {}}}
    assert failure_cause(base, 0.002) is None
    assert failure_cause(base, 0.02) == "learned gains beyond 1 % of the optimum"
    assert failure_cause({**base, "docked": False, "mode": "TRACKING"}, 0.002) == "not docked (mode TRACKING)"
    assert failure_cause({**base, "expectations": [{"name": "thrust", "passed": False}]}, 0.002) == (
        "expectation failed: thrust")
    refused = {**base, "events": ["[learner] learning refused: rank 40 of the 45 needed: more excitation"]}
    assert failure_cause(refused, None) == "learning refused: rank 40 of the 45 needed"
    assert failure_cause({**base, "fidelity": {"why": {"optimum": "the ARE has no stabilising solution"}}}, None) == (
        "no optimum to judge by: the ARE has no stabilising solution")


def test_an_unreachable_scheduler_and_one_with_no_worker_are_one_sentence_each():
    """The engine's own answers (the command prints them as they are and exits 1), with a short wait."""
    address = f"tcp://127.0.0.1:{free_port()}"
    with pytest.raises(EngineError, match=f"no Dask scheduler answered at {address} within 1 s"):
        list(map_runs(dict, {0: ()}, cluster=address, timeout_s=1.0))
    scheduler = subprocess.Popen([DASK, "scheduler", "--host", "127.0.0.1", "--port", address.rsplit(":", 1)[1],
                                  "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_until(lambda: _listening(address), 30, "the scheduler")
        with pytest.raises(EngineError, match=f"the Dask scheduler at {address} has no worker after 1 s; start one "
                                              f"with `dask worker {address}`"):
            list(map_runs(dict, {0: ()}, cluster=address, timeout_s=1.0))
    finally:
        scheduler.terminate()
        scheduler.wait(timeout=10)


def _listening(address: str) -> bool:
    import socket

    host, port = address.removeprefix("tcp://").rsplit(":", 1)
    with socket.socket() as s:
        return s.connect_ex((host, int(port))) == 0
