"""What learning bought, measured so that it can tell learning from not learning: the metrics, the least-squares
identification, and the four controllers on exact data."""

from __future__ import annotations

import numpy as np
import pytest

from deploy.analysis.fidelity import double_integrator, fidelity, identify, rel_fro, worst_entry
from deploy.analysis.learn import fly_learning_window, learn_from
from deploy.scenario import load_scenario


def test_worst_entry_looks_only_at_entries_that_matter():
    G_star = np.array([[10.0, 0.05], [1.0, -2.0]])  # 0.05 is under 1 % of 10: left out
    G = np.array([[10.5, 5.0], [1.2, -2.0]])
    assert worst_entry(G, G_star) == pytest.approx(0.2)  # the 1.0 entry, 20 % off
    assert rel_fro(G, G_star) == pytest.approx(np.linalg.norm(G - G_star) / np.linalg.norm(G_star))


@pytest.fixture(scope="module")
def docking_exact():
    s = load_scenario("docking")
    window = fly_learning_window(s)  # exact states on the nominal plant
    lc = learn_from(s, window)
    return s, window, fidelity(s, lc.K, lc.L, window)


def test_identification_on_exact_data_is_the_model(docking_exact):
    s, window, _ = docking_exact
    m, fitted = s.model(), identify(window, s.E, s.model().C, s.F)
    assert rel_fro(fitted.A, m.A) < 1e-8 and rel_fro(fitted.B, m.B) < 1e-8
    assert rel_fro(fitted.D, m.D) < 3e-6  # measured 1.1e-6: D's entries are 1e-6, its absolute error 2e-12


def test_the_metric_tells_learning_from_not_learning(docking_exact):
    """On exact data (measured here: learned 1e-10 K and 7e-9 L; identified 5e-12 and 2e-11), the double
    integrator's gains are 6e-4 (K) and 1.3e-2 (L) off: the no-model design is what learning must beat."""
    s, _, f = docking_exact
    assert set(f) >= {"learned", "no_model", "nominal", "identified"} and f["why"] == {}
    assert f["learned"]["K_rel_fro"] < 1e-8 and f["learned"]["L_rel_fro"] < 1e-7
    assert f["identified"]["K_rel_fro"] < 1e-10 and f["identified"]["L_rel_fro"] < 1e-9
    assert f["nominal"]["K_rel_fro"] == 0.0 and f["nominal"]["suboptimality"] == 0.0  # no plant change
    assert 5e-4 < f["no_model"]["K_rel_fro"] < 1e-3 and 1e-2 < f["no_model"]["L_rel_fro"] < 2e-2
    assert f["no_model"]["L_worst_entry"] == pytest.approx(1.0)  # D = 0: an L entry it cannot know
    assert not double_integrator(s).D.any()  # the design holds no disturbance


def test_what_could_not_be_designed_says_why():
    s = load_scenario("docking")
    f = fidelity(s, None, None, None)
    assert f["learned"] is None and f["identified"] is None and f["no_model"] is not None
    assert f["why"] == {"learned": "nothing was learned", "identified": "no learning window was kept"}


def test_the_bench_section_says_each_target_and_whether_it_was_met():
    from deploy.analysis.bench.fidelity import fidelity_table

    def e(k, l_):
        return {"K_rel_fro": k, "L_rel_fro": l_}

    row = {"scenario": "docking", "bus": True, "docked": True, "why": {}, "learned": e(3e-5, 1.5e-3),
           "no_model": e(6e-4, 1.3e-2), "nominal": e(0.0, 0.0), "identified": e(4.6e-6, 1.9e-4),
           "learned_over_identified": 7.9}
    r = {"rows": [row],
         "target": {"what": "within 0.5 %", "value": 1.5e-3, "limit": 0.005, "met": True},
         "target_identified": {"what": "at most 2× identified", "value": 7.9, "limit": 2.0, "met": False}}
    text, lines, after = fidelity_table(r)
    assert "plant as flown" in text
    assert lines[2] == "| docking | yes | 3.0e-05 / 1.5e-03 | 6.0e-04 / 1.3e-02 | 0.0e+00 / 0.0e+00 | " \
                       "4.6e-06 / 1.9e-04 | 7.9 |"
    assert "— met" in after[1] and "**not met**" in after[3]
