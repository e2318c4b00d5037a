"""`adpdock faults` through the real command on real processes: a passing and a failing scenario, the table, the
exit codes, and the fault scenario's record equal to the in-process run's bit for bit."""

from __future__ import annotations

import json

import numpy as np

from deploy.analysis.closed_loop import fly_mission
from deploy.scenario import load_scenario
from tests.conftest import run_cli


def test_adpdock_faults_flies_every_service_and_reports(tmp_path):
    """The real command on real processes: the bias scenario (a fault to the end of the run) passes, a dropout
    scenario whose SAFE is disabled fails, the table says which expectation and what was seen, and the exit
    code is 1."""
    # Short flights (CI time): learning shortened below the rank condition (refused: the controller keeps exploring),
    # each fault 8 s in, during exploration, and only the expectations that hold there; the command's behaviour
    # (the table, which expectation failed and what was seen, the exit code) is what is under test.
    short = '[learning]\nduration_s = 5.0\nstart_s = 1.0\n'
    bad = tmp_path / "no-safe.toml"
    bad.write_text('extends = "fault-sensor-dropout"\n[controller]\nstale_s = 10.0\n' + short +
                   '[run]\nduration_s = 15.0\n[[faults]]\nkind = "sensor_dropout"\nat = 8.0\nduration = 5.0\n')
    bias = tmp_path / "bias-early.toml"
    bias.write_text('extends = "fault-sensor-bias"\n' + short + '[run]\nduration_s = 20.0\n'
                    '[[faults]]\nkind = "sensor_bias"\nat = 8.0\nbias = [0.5, 0.0, 0.0]\n'
                    '[[expect]]\nname = "SAFE within 1 s of the bias step"\nkind = "mode_within"\nmode = "SAFE"\n'
                    'within_s = 1.0\n[[expect]]\nname = "no command beyond the thrust limit"\nkind = "thrust_within"\n')
    proc = run_cli("faults", str(bias), str(bad), "--json", "--runs-dir", str(tmp_path / "runs"), timeout_s=120.0)
    assert proc.returncode == 1, proc.stderr
    results = json.loads(proc.stdout)
    assert [r["scenario"] for r in results] == ["bias-early", "no-safe"]
    assert results[0]["passed"] and results[0]["kind"] == "sensor_bias", results[0]
    assert results[0]["published"]["plant"]["sensor"] >= 2000 and results[0]["recorded"] is None
    assert not results[1]["passed"]
    failed = [e for e in results[1]["expectations"] if not e["passed"]]
    assert failed[0]["name"] == "SAFE within 0.6 s of the dropout" and "never SAFE" in failed[0]["observed"]
    # the fault scenario flown on the bus is the in-process run of the same cores, bit for bit
    record = np.load(next((tmp_path / "runs").glob("bias-early-*/record.npz")))
    baseline = fly_mission(load_scenario(str(bias)))["log"]
    np.testing.assert_array_equal(record["x"], baseline["x"])
    np.testing.assert_array_equal(record["u"], baseline["u"])


def test_adpdock_faults_usage_errors_exit_2():
    proc = run_cli("faults", "paper-gains")
    assert proc.returncode == 2 and "declares no [[expect]]" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
