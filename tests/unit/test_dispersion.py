"""A scenario's [[dispersion]] tables (deploy/scenario/dispersion.py) and the campaign's pure parts: the default
spread, the success rate's interval, the folder that keeps every run, the progress line."""

from __future__ import annotations

import json

import numpy as np
import pytest

from deploy.analysis.engine import Lost
from deploy.analysis.montecarlo import Folder, Progress, around, dispersion, spread_from_json, spread_json, wilson
from deploy.scenario import ScenarioError, derive, load_scenario
from deploy.scenario.dispersion import draw

SEED = {"distribution": "integer", "low": 0, "high": 2**31}


def with_dispersion(*tables: dict):
    return derive(load_scenario("docking"), {"dispersion": list(tables)})


def test_each_distribution_and_apply_draws_as_declared():
    s = with_dispersion(
        {"key": "plant.initial_state", "distribution": "normal", "apply": "add", "sigma": [1, 1, 1, 0, 0, 0]},
        {"key": "sensor.sigma", "distribution": "uniform", "apply": "scale", "low": 0.5, "high": 2.0},
        {"key": "cost.R", "distribution": "log_uniform", "low": 10.0, "high": 1000.0},
        {"key": "sensor.seed", **SEED})
    draws = [draw(s.dispersion, s, np.random.default_rng([1, i])) for i in range(300)]
    x0 = np.array([d["plant.initial_state"] for d in draws])
    assert np.all(x0[:, 3:] == 0.0) and np.std(x0[:, 0] - 1.0) == pytest.approx(1.0, abs=0.12)  # added, per axis
    assert len({tuple(row) for row in x0[:, :3]}) == 300
    factors = np.array([d["sensor.sigma"] for d in draws]) / s.sensor.sigma
    assert 0.5 <= factors.min() < 0.55 and 1.95 < factors.max() <= 2.0  # scaled: one factor
    R = np.array([d["cost.R"] for d in draws])
    assert 10.0 <= R.min() < 13.0 and 800.0 < R.max() <= 1000.0  # set: it replaces the value
    assert np.mean(R < 100.0) == pytest.approx(0.5, abs=0.1)  # log-uniform: half the draws below the middle decade
    assert all(isinstance(d["sensor.seed"], int) and 0 <= d["sensor.seed"] < 2**31 for d in draws)
    for d in draws[:3]:
        derive(s, d)  # a draw is a scenario change the scenario takes


def test_a_scalar_bound_scales_a_whole_matrix_and_a_list_bound_one_element_each():
    s = with_dispersion({"key": "model.D", "distribution": "uniform", "apply": "scale", "low": 2.0, "high": 3.0})
    D = np.array(draw(s.dispersion, s, np.random.default_rng(0))["model.D"])
    factor = D[4, 0] / s.D[4, 0]
    np.testing.assert_allclose(D, factor * s.D)
    assert 2.0 <= factor <= 3.0


def test_the_default_spread_is_the_dispersion_campaigns_always_drew():
    """around() as [[dispersion]] entries draws what the campaign drew before they existed, number for number."""
    s = load_scenario("docking")
    r0 = float(np.linalg.norm(s.x0[:3]))
    rng = np.random.default_rng([5, 2])
    p, v = 0.05 * r0, 0.05 * r0 / s.learning.duration_s
    x0 = s.x0 + np.concatenate([rng.normal(0.0, p, 3), rng.normal(0.0, v, 3)])
    before = {"plant.initial_state": [float(a) for a in x0],
              "sensor.sigma": float(s.sensor.sigma * rng.uniform(0.5, 2)),
              "sensor.seed": int(rng.integers(0, 2**31)), "learning.seed": int(rng.integers(0, 2**31))}
    assert dispersion(s, 5, 2, around(s)) == before
    assert spread_from_json(json.loads(json.dumps(spread_json(around(s))))) == around(s)


@pytest.mark.parametrize(("table", "message"), [
    ({"key": "nosuch.x", "distribution": "normal", "sigma": 1}, "nosuch.x is not a scenario key this scenario holds"),
    ({"key": "sensor.sigma", "distribution": "normal"}, "dispersion[0] (normal sensor.sigma) needs sigma"),
    ({"key": "sensor.sigma", "distribution": "gauss", "sigma": 1}, "dispersion[0].distribution must be one of"),
    ({"key": "plant.initial_state", "distribution": "normal", "apply": "add", "sigma": [1, 2]},
     "cannot take a draw of shape [2] (apply = add)"),
    ({"key": "model.F", "distribution": "uniform", "low": [1, 2], "high": [1, 2, 3]}, "bounds have different lengths"),
    ({"key": "sensor.sigma", "distribution": "uniform", "low": "a", "high": 2}, "dispersion[0].low must be a number"),
    ({"key": "sensor.sigma", "distribution": "uniform", "low": 3, "high": 2}, "low must not exceed high"),
    ({"key": "sensor.sigma", "distribution": "uniform", "low": 1, "high": 2, "foo": 1}, "has no key foo"),
    ({"distribution": "uniform", "low": 1, "high": 2}, "dispersion[0] needs key"),
    ({"key": "sensor.sigma", "distribution": "log_uniform", "low": 0, "high": 2}, "needs low > 0"),
    ({"key": "sensor.sigma", "distribution": "normal", "sigma": float("nan")}, "must be finite numbers"),
    ({"key": "sensor.seed", "distribution": "integer", "low": 0.5, "high": 2}, "an integer draw sets one whole"),
    ({"key": "sensor.sigma", "distribution": "normal", "apply": "add", "sigma": -1}, "sigma must not be negative"),
])
def test_a_wrong_dispersion_table_is_one_sentence(table, message):
    with pytest.raises(ScenarioError) as exc:
        with_dispersion(table)
    assert message in str(exc.value)


def test_a_dispersion_the_scenario_cannot_take_is_refused_by_the_scenario():
    """model.D of paper is the text "paper": it cannot be scaled."""
    with pytest.raises(ScenarioError, match=r"model\.D = 'paper' cannot take a draw"):
        derive(load_scenario("paper"), {"dispersion": [
            {"key": "model.D", "distribution": "uniform", "apply": "scale", "low": 1, "high": 2}]})


def test_a_declared_campaign_is_a_scenario_file():
    s = load_scenario("docking-campaign")
    assert [d.key for d in s.dispersion] == ["plant.initial_state", "sensor.sigma", "model.D", "sensor.seed",
                                             "learning.seed"]
    d = dispersion(s, 1, 0, s.dispersion)
    assert d == dispersion(s, 1, 0, s.dispersion) != dispersion(s, 1, 1, s.dispersion)
    assert 0.003 <= d["sensor.sigma"] <= 0.03
    derive(s, d)


def test_the_wilson_interval():
    assert wilson(3, 3) == pytest.approx((0.4385, 1.0), abs=1e-4)
    assert wilson(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert wilson(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    lo, hi = wilson(990, 1000)
    assert lo < 0.99 < hi and hi - lo < 0.015


def test_the_folder_keeps_whole_lines_and_the_first_record_of_a_run(tmp_path):
    f = Folder(tmp_path)
    f.write_plan({"indices": [0, 1]}, json.dumps({"name": "docking", "table": load_scenario("docking").table}))
    f.add_run({"index": 0, "gain_error": 1.0})
    f.add_run({"index": 0, "gain_error": 2.0})  # a rescheduled run reported twice: the first counts
    with open(tmp_path / "runs.jsonl", "a") as out:
        out.write('{"index": 1, "gain_e')  # a write cut short by a stop
    assert f.runs() == {0: {"index": 0, "gain_error": 1.0}}
    f.add_lost(Lost(worker="tcp://127.0.0.1:1", runs=(1,)))
    assert f.lost()[0]["runs"] == [1]
    plan, s = f.plan()
    assert plan == {"indices": [0, 1]} and s.name == "docking"


def test_the_progress_line_says_rate_and_eta():
    text = Progress(done=25, total=100, ok=24, rate=0.5, workers=2, lost=1).text()
    assert text.startswith("[#####...............] 25/100 runs, 24 docked, 0.50 runs/s, ETA 150 s (2 workers, 1 lost)")
