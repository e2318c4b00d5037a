"""adpdock montecarlo: dispersed runs over the cores, statistics, and any run flown again alone to the same numbers."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from deploy.analysis.montecarlo import Wide, default_spread, dispersion, failure_cause
from deploy.scenario import derive, load_scenario
from tests.conftest import run_cli

pytestmark = pytest.mark.xdist_group("montecarlo")  # make test: one worker builds its module-scoped fixture once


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
    assert report["learned_and_docked_rate"] == 1.0 and report["failures"] == {}
    assert all(r["cause"] is None and r["learned_rel_fro"] < 0.01 for r in report["runs"])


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
