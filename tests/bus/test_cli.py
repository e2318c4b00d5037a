"""`adpdock learn` through the real entry point: the --json contract, the summary, and exit code 2 for bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import run_cli

pytestmark = pytest.mark.xdist_group("cli")  # make test: one worker builds its module-scoped fixture once

JSON_KEYS = {"K", "L", "P", "iterations", "resets", "rank", "rank_required", "algorithm", "step", "reference",
             "errors", "elapsed_s"}


@pytest.fixture(scope="module")
def paper_json():
    proc = run_cli("learn", "paper", "--json")
    assert proc.returncode == 0, proc.stderr
    return proc


def test_json_is_one_object_and_nothing_else(paper_json):
    report = json.loads(paper_json.stdout)  # fails if anything else is on stdout
    assert set(report) >= JSON_KEYS
    assert set(report["reference"]) >= {"K", "L", "P", "X", "U"}
    assert set(report["errors"]) >= {"K", "L", "P"}
    assert np.array(report["K"]).shape == (3, 6) and np.array(report["L"]).shape == (3, 8)
    assert report["rank"] == report["rank_required"] == 87
    assert report["algorithm"] == "vi" and report["step"] == "adaptive" and report["converged"]
    assert set(report["fidelity"]) == {"against", "why", "learned", "no_model", "nominal", "identified"}
    # measured: learned 4.0e-9, the double integrator 4.9e-3
    assert report["fidelity"]["learned"]["L_rel_fro"] < 1e-8 and report["fidelity"]["no_model"]["L_rel_fro"] > 3e-3
    assert paper_json.stderr == ""


def test_json_errors_are_the_differences_to_the_reference(paper_json):
    r = json.loads(paper_json.stdout)
    for key in ("K", "L", "P"):
        diff = np.abs(np.array(r[key]) - np.array(r["reference"][key])).max()
        assert r["errors"][key] == pytest.approx(diff, rel=1e-12)
    assert r["errors"]["L"] / np.abs(np.array(r["reference"]["L"])).max() < 1e-8  # measured 3.7e-9


def test_readable_summary():
    proc = run_cli("learn", "paper-gains")
    assert proc.returncode == 0, proc.stderr
    assert "converged" in proc.stdout and "learned L:" in proc.stdout and "rank condition: 87 of 87" in proc.stdout


def test_paper_step_reports_its_cap(tmp_path):
    path = tmp_path / "slow.toml"
    path.write_text('extends = "paper"\n[learning]\nstep = "paper"\nmax_evaluations = 2000\n')
    proc = run_cli("learn", str(path), "--json")
    assert proc.returncode == 0
    report = json.loads(proc.stdout)
    assert report["converged"] is False and report["evaluations"] == 2000
    assert "cap of 2000 evaluations" in report["stop_reason"]
    assert "did not converge" in proc.stderr


@pytest.mark.parametrize(("args", "toml", "message"), [
    (["learn", "nosuch"], None, "no built-in scenario named 'nosuch'"),
    (["learn", "{path}"], 'extends = "paper"\n[cost]\nR = [1, 2]\n', "cost.R must be"),
    (["learn", "{path}"], 'extends = "paper"\n[learning]\nduration_s = 25.0\n', "rank condition failed"),
    (["learn", "{path}"], 'extends = "paper"\n[learning]\ninterval_steps = 400\n',
     "holds 50 intervals but the rank condition needs at least 87"),
    (["learn", "{path}"], 'extends = "paper"\n[cost]\nQ = [[0,0,0,0,0,0],[0,0,0,0,0,0],[0,0,0,0,0,0],'
                          '[0,0,0,0,0,0],[0,0,0,0,0,0],[0,0,0,0,0,0]]\n', "stabilis"),
])
def test_bad_input_exits_2_with_one_line(tmp_path, args, toml, message):
    path = tmp_path / "bad.toml"
    if toml is not None:
        path.write_text(toml)
    proc = run_cli(*[a.replace("{path}", str(path)) for a in args])
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == ""
    assert message in proc.stderr
    assert "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


RUN_KEYS = {"K", "L", "reference", "errors", "final_tracking_error", "final_relative_speed", "docked", "delta_v",
            "messages", "invalid", "pids", "wall_s", "sim_s", "params", "cpu_s", "mavlink"}


def test_run_json_contract_through_the_real_command(tmp_path):
    """A short `adpdock run --json` (no learning yet): one JSON object with the issue's keys, every pid gone."""
    proc = run_cli("run", "docking", "--duration", "3", "--json", "--vehicle", "deputy-7", "--runs-dir", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert set(report) >= RUN_KEYS
    assert report["K"] is None and report["docked"] is False and report["sim_s"] == 3.0
    assert set(report["pids"]) == {"plant", "params", "estimator", "controller", "learner", "abort_monitor"}
    assert report["messages"]["plant"]["sensor"] == 300
    assert (tmp_path / Path(report["run_dir"]).name / "summary.json").exists()
    assert Path(report["report"]).is_file() and Path(report["report"]).parent == Path(report["run_dir"]) / "report"
    for pid in report["pids"].values():
        assert not Path(f"/proc/{pid}").exists() or Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z"


@pytest.mark.parametrize(("args", "message"), [
    (["run", "docking", "--vehicle", "a/b"], "--vehicle: vehicle id 'a/b' must be 1–32 letters"),
])
def test_run_usage_errors_exit_2_in_one_line(args, message):
    proc = run_cli(*args)
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_schema_command_prints_the_json_schema():
    proc = run_cli("schema")
    assert proc.returncode == 0
    schema = json.loads(proc.stdout)
    assert "cmd/thrust" in schema["streams"] and "$defs" in schema
