"""The fidelity of whole flights in one process, pinned where the learner stands today (issue 15's principal
gap): from the smoothed window, a least-squares fit beats the learner, and where the model is wrong the learner
loses to the nominal model. These assertions are what issue 15 must turn round."""

from __future__ import annotations

from deploy.analysis.closed_loop import fly_mission
from deploy.scenario import load_scenario


def test_on_docking_identification_from_the_same_window_beats_the_learner():
    """Measured: learned K 3.1e-5, L 1.5e-3; identified K 4.6e-6, L 1.9e-4; no model K 6.2e-4, L 1.3e-2."""
    f = fly_mission(load_scenario("docking"))["fidelity"]
    assert f["learned"]["L_rel_fro"] < f["no_model"]["L_rel_fro"] / 5
    assert f["identified"]["L_rel_fro"] < f["learned"]["L_rel_fro"] / 5


def test_where_the_model_is_wrong_the_learner_loses_to_the_nominal_model():
    """fault-mean-motion-error: measured learned L 1.2e-2 against the true plant's optimum, nominal 2.6e-3."""
    f = fly_mission(load_scenario("fault-mean-motion-error"))["fidelity"]
    assert f["learned"]["L_rel_fro"] > 3 * f["nominal"]["L_rel_fro"]
    assert f["nominal"]["L_rel_fro"] > 1e-3  # the nominal model is wrong here: its optimum is not the plant's
