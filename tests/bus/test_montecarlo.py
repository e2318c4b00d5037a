"""adpdock montecarlo: dispersed runs over the cores, statistics, and any run flown again alone to the same numbers."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from deploy.analysis.montecarlo import default_spread, dispersion
from deploy.scenario import load_scenario
from tests.conftest import run_cli


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    runs = tmp_path_factory.mktemp("mc")
    proc = run_cli("montecarlo", "docking", "--runs", "3", "--seed", "5", "--workers", "2", "--json",
                   "--runs-dir", str(runs))
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout), runs


def test_a_campaign_reports_its_statistics_and_every_run(campaign):
    report, _ = campaign
    assert report["count"] == 3 and report["workers"] == 2 and 0.0 <= report["success_rate"] <= 1.0
    assert [r["index"] for r in report["runs"]] == [0, 1, 2]
    for name in ("gain_error", "final_error", "delta_v"):
        values = sorted(r[name] for r in report["runs"])
        assert report[name]["median"] == pytest.approx(values[1])
        assert values[1] <= report[name]["p95"] <= values[2]
    x0s = {tuple(r["dispersion"]["plant.initial_state"]) for r in report["runs"]}
    assert len(x0s) == 3 and len({r["dispersion"]["sensor.seed"] for r in report["runs"]}) == 3
    assert report["success_rate"] == sum(r["success"] for r in report["runs"]) / 3
    # measured: every run docks, gain errors 4.3e-5 to 5.4e-5 (max relative over K and L)
    assert report["success_rate"] == 1.0 and report["gain_error"]["p95"] < 1e-4
    assert all(r["fidelity"]["learned"] is not None and r["fidelity"]["identified"] is not None for r in report["runs"])


def test_the_campaign_folder_keeps_every_run_and_one_run_flies_again_alone(campaign, tmp_path):
    report, _ = campaign
    saved = json.loads((Path(report["folder"]) / "campaign.json").read_text())
    assert saved["runs"] == report["runs"]
    proc = run_cli("montecarlo", "docking", "--seed", "5", "--run", "1", "--json", "--runs-dir", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    (again,) = json.loads(proc.stdout)["runs"]
    first = report["runs"][1]
    assert again["dispersion"] == first["dispersion"]
    for name in ("gain_error", "final_error", "delta_v", "docked_at_s", "success"):
        assert again[name] == first[name], name  # bit for bit: the same run


def test_a_dispersion_depends_on_the_seed_and_the_index_alone():
    s = load_scenario("docking")
    spread = default_spread(s)
    assert dispersion(s, 5, 1, spread) == dispersion(s, 5, 1, spread)
    assert dispersion(s, 5, 1, spread) != dispersion(s, 5, 2, spread) != dispersion(s, 6, 1, spread)
