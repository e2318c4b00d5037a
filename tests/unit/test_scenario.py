"""Scenario files: built-ins, extends, and one clear sentence for every class of bad input."""

from __future__ import annotations

import numpy as np
import pytest

from deploy.scenario import KEYS, ScenarioError, builtin_names, load_scenario

X = 'extends = "paper"\n'


def write(tmp_path, text: str, name: str = "s.toml"):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return str(path)


def test_builtins_load_and_every_key_is_documented_where_it_is_declared():
    assert {"paper", "paper-gains"} <= set(builtin_names())
    assert all(len(doc) > 10 for doc in KEYS.values()), [k for k, d in KEYS.items() if len(d) <= 10]
    s = load_scenario("paper")
    np.testing.assert_array_equal(s.Q, 0.05 * np.eye(6))
    np.testing.assert_array_equal(s.R, 10 * np.eye(3))
    assert s.E[0, 1] == 0.1 and s.E[6, 7] == 0.4
    assert s.learning.step == "adaptive" and s.learning.duration_s == 100.0


def test_extends_overrides_only_named_keys(tmp_path):
    s = load_scenario(write(tmp_path, X + '[learning]\nstep = "paper"\n[cost]\nR = [[1,0,0],[0,2,0],[0,0,3]]\n'))
    assert s.learning.step == "paper"
    np.testing.assert_array_equal(s.R, np.diag([1.0, 2.0, 3.0]))
    assert s.learning.duration_s == load_scenario("paper").learning.duration_s


def test_built_in_extending_a_built_in():
    assert load_scenario("paper-gains").E[1, 0] == -1.0
    assert load_scenario("paper-gains").learning.reset_bound == 10.0


def test_exosystem_given_whole_needs_its_own_d(tmp_path):
    with pytest.raises(ScenarioError, match=r"needs the paper's 8 exostates but the exosystem has 2"):
        load_scenario(write(tmp_path, X + '[exosystem]\nE = [[0, 1], [-1, 0]]\ninitial_state = [1, 0]\n'))
    s = load_scenario(write(tmp_path, X + '[exosystem]\nE = [[0, 1], [-1, 0]]\ninitial_state = [1, 0]\n'
                                      '[model]\nD = [[0,0],[0,0],[0,0],[0,0],[0,0],[0,0]]\nF = [[1,0],[0,1],[0,0]]\n'))
    assert s.E.shape == (2, 2) and s.F.shape == (3, 2)


@pytest.mark.parametrize(("text", "message"), [
    (X + '[learning]\nstepp = "paper"\n', "unknown scenario key learning.stepp; did you mean learning.step?"),
    (X + '[cost]\nQ = "big"\n', "cost.Q must be a positive number or a 6×6 symmetric positive semidefinite"),
    (X + '[cost]\nR = [[1, 0], [0, 1]]\n', "cost.R must be a positive number or a 3×3"),
    (X + '[cost]\nR = -1\n', "cost.R must be a positive number"),
    (X + '[orbit]\nmean_motion = nan\n', "orbit.mean_motion must be a finite number"),
    (X + '[orbit]\nreference_radius_km = inf\n', "orbit.reference_radius_km must be a finite number"),
    (X + '[plant]\ninitial_state = [1, 2, 3]\n', "plant.initial_state must be a list of 6 finite numbers"),
    (X + '[exosystem]\ninitial_state = [1, 0]\n', "exosystem.initial_state must be a list of 8"),
    (X + '[learning]\nalgorithm = "qlearning"\n', 'learning.algorithm must be one of "pi", "vi"'),
    (X + '[learning]\nseed = 1.5\n', "learning.seed must be a whole number"),
    (X + '[learning]\ninterval_steps = 21\n', "must be a multiple of learning.samples_per_command"),
    (X + '[learning]\nduration_s = 0.01\n', "holds fewer samples than one interval"),
    (X + '[learning]\nP0 = 100.0\n', "learning.P0 lies outside B_0"),
    (X + '[exploration]\nband_rad_s = [2.0, 1.0]\n', "must be [low, high] with 0 < low < high"),
    (X + '[sensor]\nrate_hz = 1.0\n', "controller.stale_s = 0.5 s is no longer than the sensor's period, 1 s"),
    (X + '[sensor]\nrange_sigma = 0.01\n', "sensor.range_sigma = 0.01 needs safety.abort = true: the rangefinder"),
    (X + '[exploration]\ninitial_gain = [[1, 2]]\n', "exploration.initial_gain must be a 3×6 matrix"),
    ('extends = "nosuch"\n', "no built-in scenario named 'nosuch'"),
    ('extends = 3\n', "extends must be the name of a built-in scenario"),
    ('[orbit]\nmean_motion = 0.001\n', "scenario is missing key"),
    (X + '[cost\nQ = 1\n', "is not valid TOML"),
])
def test_bad_input_gets_one_sentence_naming_the_key(tmp_path, text, message):
    with pytest.raises(ScenarioError) as err:
        load_scenario(write(tmp_path, text))
    assert message in str(err.value)
    assert "\n" not in str(err.value)


def test_missing_file_and_unknown_name():
    with pytest.raises(ScenarioError, match="does not exist"):
        load_scenario("no/such/file.toml")
    with pytest.raises(ScenarioError, match="no built-in scenario named 'papr'"):
        load_scenario("papr")


def test_lockstep_waits_on_command_steps_only_where_that_is_exact(tmp_path):
    """configs.command_steps: every built-in flown in lockstep waits on its command steps alone; a measurement,
    controller telemetry or an exostate fault between them, or real time, and it waits on every step."""
    from deploy.scenario import derive
    from deploy.scenario.configs import command_steps, service_configs

    for name in builtin_names():
        s = load_scenario(name)
        if s.run.realtime:
            continue
        cfg = service_configs(s, steps=10)
        assert command_steps(s) == cfg.plant.await_every == cfg.estimator.publish_every == 2, name
    s = load_scenario("docking")
    assert command_steps(s, realtime=True) == service_configs(s, steps=10, realtime=True).plant.await_every == 1
    assert command_steps(derive(s, {"sensor.rate_hz": 100.0 / 3})) == 1  # a measurement every 3rd step
    # measured every 20th step, telemetry every 10th
    assert command_steps(derive(s, {"learning.samples_per_command": 4, "sensor.rate_hz": 5.0})) == 1
    assert command_steps(derive(s, {"learning.samples_per_command": 5})) == 5
    assert command_steps(load_scenario("fault-message-loss")) == 2  # lost sensor messages: predicted through
    path = tmp_path / "exostate-loss.toml"
    path.write_text('extends = "docking"\n[[faults]]\nkind = "message_loss"\nkey = "exostate"\nfraction = 0.1\n'
                    'at = 150.0\nduration = 10.0\n')
    assert command_steps(load_scenario(str(path))) == 1  # a lost exostate is a hole in the learner's data
