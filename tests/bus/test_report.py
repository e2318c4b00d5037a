"""Reports: the same figures from a run folder and from its MCAP recording, readable, and bad paths answered."""

from __future__ import annotations

import base64
import json
import re
from pathlib import Path

import numpy as np
import pytest

from deploy.analysis.report import load, load_recording, load_run_dir, write_report
from services.learner.core import ValueTrace
from sim_bridge.oracle import optimum
from tests.conftest import run_cli

pytestmark = pytest.mark.xdist_group("docking_run")  # make test: one worker flies docking_run once

FIGURES = {"vi_convergence", "positions", "y_against_x", "deputy_vs_chief", "thrust", "safety", "modes",
           "estimation_error"}


@pytest.fixture(scope="module")
def both(docking_run):
    """The session's docking run read from its folder and from its recording."""
    _, r = docking_run
    folder = Path(r["run_dir"])
    return r, load_run_dir(folder), load_recording(folder / "recording.mcap")


def test_the_recording_gives_the_run_folder_s_data_exactly(both):
    """An old run re-plotted from its recording alone shows what its folder shows: every step, bit for bit (the
    estimates: those that crossed the bus)."""
    _, a, b = both
    for name in ("t", "x", "v", "u", "mode", "intervened", "K", "L"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    # the folder has every step's estimate (the estimator writes them), the recording those on the bus: in
    # lockstep the command steps' (configs.command_steps), every 2nd
    for name in ("est_k", "est_x", "est_sigma"):
        np.testing.assert_array_equal(getattr(a, name)[::2], getattr(b, name), err_msg=name)
    assert len(a.x) == 33000 and len(a.est_k) == 33000 and len(b.est_k) == 16500  # none lost
    assert [t.version for t in a.traces] == [t.version for t in b.traces] == [1]
    np.testing.assert_array_equal(a.traces[0].P, b.traces[0].P)
    assert b.u_applied is None and a.u_applied is not None  # applied thrust never crosses the bus


def test_the_trace_is_the_learner_s_value_iteration_converging_to_the_oracle(both, docking_run):
    s, r = docking_run
    _, data, _ = both
    trace = data.traces[0]
    gains = json.loads((Path(r["run_dir"]) / "gains.json").read_text())
    np.testing.assert_array_equal(trace.P[-1].reshape(-1), gains["P"])  # the last iterate is the released P
    best = optimum(s.model(), s.Q, s.R, s.Qbar, s.Rbar)
    err = np.linalg.norm(trace.P - best.P, axis=(1, 2))
    assert err[-1] < 1e-4 * err[0]
    assert list(trace.evaluations) == list(range(1, len(trace.evaluations) + 1))


def test_report_embeds_every_figure_and_the_gains_table(both, tmp_path):
    r, data, _ = both
    html_path = write_report(data, tmp_path)
    page = html_path.read_text()
    assert {p.stem for p in tmp_path.glob("*.png")} == FIGURES
    images = re.findall(r"src='data:image/png;base64,([A-Za-z0-9+/=]+)'", page)
    assert len(images) == len(FIGURES)  # self-contained: each PNG is in the page itself
    assert all(base64.b64decode(i).startswith(b"\x89PNG") for i in images)
    assert "src='http" not in page and "<script" not in page
    assert f"{r['relative_errors']['K']:.3e}" in page and f"{r['relative_errors']['L']:.3e}" in page
    assert "docked at t = " in page
    # the fidelity table: from the run folder, the identified row too (the learner kept its window)
    assert "What learning bought" in page and "<th>identified</th><td>" in page
    assert f"{r['fidelity']['no_model']['L_rel_fro']:.3e}" in page


def test_figures_have_titles_axis_units_and_legends(both):
    import matplotlib.pyplot as plt

    from deploy.analysis.figures import figures

    _, data, _ = both
    made = figures(data)
    try:
        assert set(made) == FIGURES
        for name, (_caption, fig) in made.items():
            for ax in fig.axes:
                assert ax.get_ylabel(), (name, "y label")
                if ax.get_xlabel():
                    assert re.search(r"\[s\]|iteration|\[m\]", ax.get_xlabel()), (name, ax.get_xlabel())
            assert any(ax.get_title() for ax in fig.axes) or fig.get_suptitle(), name
            if name != "modes":
                assert any(ax.get_legend() for ax in fig.axes), (name, "legend")
            units = " ".join(ax.get_ylabel() for ax in fig.axes)
            if name not in ("vi_convergence", "modes"):
                assert "[m" in units, (name, units)
    finally:
        for _caption, fig in made.values():
            plt.close(fig)


def test_adpdock_report_on_a_recording_through_the_real_command(both, tmp_path):
    r, _, _ = both
    proc = run_cli("report", str(Path(r["run_dir"]) / "recording.mcap"), "--out", str(tmp_path), "--json")
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["report"] == str(tmp_path / "report.html") and len(out["figures"]) == len(FIGURES)
    assert out["gains"]["K"]["relative_error"] == pytest.approx(r["relative_errors"]["K"], rel=1e-12)


def _written(path: Path, files: dict[str, bytes]) -> Path:
    for name, data in files.items():
        (path.parent if path.suffix else path).joinpath(name).write_bytes(data)
    return path


@pytest.mark.parametrize(("setup", "message"), [
    (lambda p: p / "nothing-here", "is neither a run folder nor an .mcap recording"),
    (lambda p: p, "has no scenario.json; give the folder of a finished adpdock run"),
    (lambda p: _written(p, {"scenario.json": b"{}", "record.npz": b""}), "holds no saved scenario"),
    (lambda p: _written(p / "old.mcap", {"old.mcap": b""}), "does not say which scenario was flown"),
    (lambda p: _written(p / "bad.mcap", {"bad.mcap": b"not an mcap file at all"}), "is not a readable MCAP"),
])
def test_bad_paths_get_one_sentence_and_exit_2(tmp_path, setup, message):
    proc = run_cli("report", str(setup(tmp_path)))
    assert proc.returncode == 2, proc.stderr
    assert message in proc.stderr and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_a_long_trace_is_thinned_evenly_to_its_limit():
    trace = ValueTrace(limit=8)
    for k in range(1, 101):
        trace(k, np.full((6, 6), float(k)), 0.0)
    assert len(trace.evaluations) <= 8
    steps = np.diff(trace.evaluations)
    assert len(set(steps)) == 1  # evenly spread
    assert trace.evaluations[-1] > 100 - steps[0]  # reaches the end
    assert [P[0, 0] for P in trace.P] == [float(k) for k in trace.evaluations]


def test_load_tells_a_folder_from_a_recording(both):
    r, _, _ = both
    assert load(Path(r["run_dir"])).source == r["run_dir"]
    assert load(Path(r["run_dir"]) / "recording.mcap").source.endswith("recording.mcap")
