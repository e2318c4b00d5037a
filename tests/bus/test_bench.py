"""adpdock bench: the cheap sections really measured (small sizes), a fleet on one bus, and BENCHMARKS.md as the
rendering of the committed JSON. The figures themselves are the benchmark's to report, not a test's to time."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from deploy.analysis import bench
from deploy.analysis.bench import soak
from deploy.scenario import load_scenario
from tests.conftest import ROOT, run_cli
from tests.support import alive, stderr_on_a_terminal

pytestmark = pytest.mark.xdist_group("bench")  # make test: one worker builds its module-scoped fixture once

SMALL = replace(bench.QUICK, sigmas=(0.01,), paper_cap=2000, repeats=2, learner_n=(6,), learner_q=(2, 3),
                learning_cap=5000)  # the smoothed states converge in ~110 evaluations, the filtered ones never


@pytest.fixture(scope="module")
def measured():
    return bench.run_bench(True, ("learning_vs_noise", "vi", "learner_vs_are", "scale_learner"), sizes=SMALL)


def test_smoothing_is_what_makes_noisy_data_learnable(measured):
    """At the docking σ: the true states learn the oracle's gains; the filtered estimates do not; the smoothed
    ones (what the flight software learns from) are within the issue's 1 %."""
    (row,) = measured["learning_vs_noise"]["rows"]
    assert row["sigma"] == load_scenario("docking").sensor.sigma
    assert row["exact"]["max"] < 1e-6
    assert row["smoothed"]["max"] < 0.01 and measured["learning_vs_noise"]["target"]["met"] is True
    assert row["filtered"]["max"] is None or row["filtered"]["max"] > 10 * row["smoothed"]["max"]


def test_the_adaptive_step_reaches_the_paper_step_s_accuracy_in_fewer_evaluations(measured):
    r = measured["vi"]
    assert r["paper"]["evaluations"] == SMALL.paper_cap and not r["paper"]["converged"]
    assert r["fast"]["converged"] and r["fast"]["relative_P_error_at_threshold"] < r["paper"]["relative_P_error"]
    assert 1 <= r["fast"]["evaluations_to_same_accuracy"] < r["fast"]["evaluations_to_threshold"]
    assert r["ratio_evaluations"] == SMALL.paper_cap / r["fast"]["evaluations_to_same_accuracy"]


def test_learner_against_the_are_is_a_ratio_of_times_measured_together(measured):
    for row in measured["learner_vs_are"]["rows"]:
        assert row["vi_solve_over_are"] == pytest.approx(row["vi_solve_s"] / row["are_s"])
        assert row["learn_total_s"] > row["vi_solve_s"] > 0 and row["relative_K_error"] < 1e-4


def test_synthetic_plants_are_learned_to_the_are_s_gains(measured):
    rows = measured["scale_learner"]["rows"]
    assert [(r["n"], r["q"]) for r in rows] == [(6, 2), (6, 3)]
    for r in rows:
        assert r["converged"] and r["relative_K_error"] < 1e-5
        assert r["intervals"] == 2 * r["unknowns"] and r["peak_mb"] > 0


def test_render_writes_every_table_and_plot(measured, tmp_path):
    written = bench.render(measured, tmp_path / "BENCHMARKS.md")
    text = (tmp_path / "BENCHMARKS.md").read_text()
    for name in ("learning_vs_noise", "vi", "learner_vs_are", "scale_learner"):
        assert f"## {name}" in text
    m = measured["machine"]
    assert f"{m['cpu']}, {m['cores']} cores" in text
    assert {p.name for p in written[1:]} == {"learning_vs_noise.png", "scale_learner.png"}
    assert all(p.read_bytes().startswith(b"\x89PNG") for p in written[1:])
    assert "![scale_learner](benchmarks/scale_learner.png)" in text


def test_benchmarks_md_is_the_rendering_of_the_committed_results(tmp_path):
    """One source: BENCHMARKS.md is regenerated from benchmarks/results.json, never edited by hand."""
    report = json.loads((ROOT / "benchmarks" / "results.json").read_text())
    assert set(bench.SECTIONS) <= set(report) and report["quick"] is False
    bench.render(report, tmp_path / "BENCHMARKS.md")
    assert (tmp_path / "BENCHMARKS.md").read_text() == (ROOT / "BENCHMARKS.md").read_text()


@pytest.mark.realtime
def test_two_vehicles_fly_on_one_bus_each_in_its_own_namespace(tmp_path):
    """`adpdock run --vehicles 2`: two sets of processes on one bus, neither hearing the other's messages."""
    proc = run_cli("run", "docking", "--vehicles", "2", "--realtime", "--duration", "2", "--json", "--no-report",
                   "--runs-dir", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    fleet = json.loads(proc.stdout)
    assert fleet["vehicles"] == 2 and fleet["ids"] == ["deputy-1", "deputy-2"]
    assert fleet["steps"] == 400 and 0 <= fleet["deadline_misses"] <= 400
    assert 0 < fleet["cpu_per_sim_s_per_vehicle"] < 2
    for r in fleet["runs"]:
        assert r["messages"]["plant"]["sensor"] == 200 + r["resent"].get("sensor", 0)
        # cross-talk would double what the estimator hears
        assert r["received"]["estimator"]["sensor"] == r["messages"]["plant"]["sensor"]
        assert not [name for name, pid in r["pids"].items() if alive(pid)]
    folders = {Path(r["run_dir"]).name.split("-2026")[0] for r in fleet["runs"]}
    assert len(folders) == 2 and len({r["run_dir"] for r in fleet["runs"]}) == 2
    lat = np.concatenate([np.load(Path(r["run_dir"]) / "record.npz")["latency"] for r in fleet["runs"]])
    # every step counted, a missed deadline (NaN in the record) as the deadline itself
    counted = np.where(np.isfinite(lat), lat, 0.01)
    assert fleet["latency_ms_p99"] == pytest.approx(1e3 * np.percentile(counted, 99, method="inverted_cdf"))
    assert fleet["p99_is_miss"] == (fleet["deadline_misses"] > 0 and fleet["latency_ms_p99"] >= 10.0)


def test_render_refuses_json_that_is_no_bench_report(tmp_path):
    path = tmp_path / "other.json"
    path.write_text(json.dumps({"scenario": "docking"}))
    proc = run_cli("bench", "--render", str(path))
    assert proc.returncode == 2 and "is not the output of adpdock bench --json" in proc.stderr


def test_long_commands_show_a_live_line_on_a_terminal_and_nothing_when_piped():
    code, shown = stderr_on_a_terminal("bench", "--quick", "--only", "vi")
    assert code == 0
    assert "[1/1] vi: " in shown and "\r\x1b[K" in shown  # the live line, redrawn in place and cleared
    piped = run_cli("bench", "--quick", "--only", "vi", "--json")
    assert piped.returncode == 0 and piped.stderr == ""
    assert set(json.loads(piped.stdout)) >= {"machine", "vi"}


def test_a_short_soak_judges_memory_recording_and_restarts_of_every_process(tmp_path, monkeypatch):
    """The soak section on a 400 s flight at 10 Hz (~6 s): memory judged from 2 s in, every stream recorded."""
    monkeypatch.setattr(soak, "SETTLED_S", 2.0)
    monkeypatch.setattr(soak, "SAMPLE_S", 0.5)
    r = soak.soak(replace(bench.FULL, soak_s=400.0), lambda _text: None, tmp_path)
    assert r["simulated_s"] == 400.0 and r["steps"] == 4000 and r["docked"] is True  # at ~214 s, as at 100 Hz
    assert {"plant", "estimator", "controller", "learner", "params", "recorder", "ground"} <= set(r["memory"])
    assert all(g["departure"] >= 0 and g["max_mb"] >= g["at_settled_mb"] > 10 for g in r["memory"].values())
    assert r["streams"]["truth"] == {"published": 4000, "recorded": 4000}
    assert r["target_recorded"]["met"] and r["target_restarts"]["met"]


def test_memory_growth_tells_a_flat_process_from_a_growing_one():
    samples = [{"wall_s": t, "sim_t": 10 * t, "rss_mb": {"flat": 100.0 + (t % 2), "leak": 100.0 + 5 * t}}
               for t in range(0, 10)]
    growth = soak.memory_growth(samples, 3.0)
    assert growth["flat"] == {"at_settled_mb": 101.0, "last_mb": 101.0, "max_mb": 101.0,
                              "departure": pytest.approx(1 / 101)}
    assert growth["leak"]["at_settled_mb"] == 115.0 and growth["leak"]["departure"] == pytest.approx(30 / 115)
    assert soak.memory_growth(samples, 60.0) == {}  # nothing judged before the minute


def test_recorded_against_published_sums_the_publishers_and_leaves_heartbeats_out():
    summary = {"messages": {"plant": {"truth": 10, "events": 1}, "learner": {"events": 2}},
               "recorded": {"truth": 9, "events": 3, "heartbeat/<service>": 40}}
    assert soak.recorded_vs_published(summary) == {"events": {"published": 3, "recorded": 3},
                                                   "truth": {"published": 10, "recorded": 9}}


def test_the_soak_is_refused_with_quick():
    proc = run_cli("bench", "--quick", "--only", "soak")
    assert proc.returncode == 2 and "is not measured with --quick" in proc.stderr
