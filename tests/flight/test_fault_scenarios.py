"""Every built-in world-fault scenario flown in-process passes its expectations, and each has a negative case
that shows they can fail; every fault kind has a scenario."""

from __future__ import annotations

import pytest

from deploy.analysis.closed_loop import fly_mission, needs_bus
from deploy.scenario import builtin_names, load_scenario

FAULT_SCENARIOS = [n for n in builtin_names() if n.startswith("fault-") and not needs_bus(load_scenario(n))]


@pytest.mark.parametrize("name", FAULT_SCENARIOS)
def test_each_fault_scenario_meets_its_expectations(name, flown):
    """In-process: the same cores as the bus run (which equals it bit for bit), 300× faster."""
    r = flown(name)
    assert r["faults"] and r["expectations"]
    assert r["passed"], [e for e in r["expectations"] if not e["passed"]]


NEGATIVE = {
    # what is changed (appended to a scenario extending the fault scenario) -> the expectation that must fail
    "fault-sensor-dropout": ("[controller]\nstale_s = 10.0\n", "SAFE within 0.6 s of the dropout"),
    "fault-sensor-bias": ("[estimator]\ninnovation_gate = 1e12\n", "SAFE within 1 s of the bias step"),
    "fault-sensor-outliers": ("[estimator]\ninnovation_gate = 1e12\n", "tracking error under 0.5 cm"),
    # 8× the noise and the estimator held to the declared σ (with its noise estimate it docked at 271.0 s)
    "fault-sensor-noise": ('[estimator]\nfading = false\n[[faults]]\nkind = "sensor_noise"\nat = 140.0\n'
                           'factor = 8.0\n', "docked by the end"),
    "fault-thruster-stuck": ('[[faults]]\nkind = "thruster_stuck"\nat = 160.0\nduration = 150.0\naxis = 1\n'
                             "value = 0.01\n", "docked by the end"),
    "fault-thruster-dead": ('[[faults]]\nkind = "thruster_dead"\nat = 140.0\naxis = 2\n', "docked by the end"),
    "fault-thrust-efficiency": ('[[faults]]\nkind = "thrust_efficiency"\nat = 140.0\naxis = 0\nefficiency = 0.0\n',
                                "docked by the end"),
    "fault-mass-change": ('[[faults]]\nkind = "mass_change"\nat = 140.0\nratio = 10.0\n', "docked by the end"),
    # run-time assurance off, filter and abort monitor: the halved L's port, ~1 m from the chief's centre, is
    # tracked (measured: 0.92 m)
    "fault-gains-corrupt": ("[safety]\nenabled = false\nabort = false\n", "never inside the keep-out sphere"),
    "fault-gains-corrupt-abort": ("[safety]\nabort = false\n", "never inside the keep-out sphere"),
    # the filter alone, not told of the leak, with no escape and no monitor: 1.08 m inside (measured). With the
    # monitor, also not told, its retreat at 224.5 s held the sphere by 45 µm: too close to be a negative. With no
    # assurance at all, 0.14 m from the chief's centre (tests/flight/test_safety.py)
    "fault-thruster-leak": ("[safety]\ndisturbance_bound = 0.0\nescape_range = 0.0\nabort = false\n",
                            "never inside the keep-out sphere"),
    # no escape and the jump not told from motion: SAFE, re-initialised on the jumped sensor, handed back, and the
    # approach tracks the port 0.7 m short, inside the sphere. (With no escape alone the estimator takes the jump for
    # the sensor's bias and the deputy docks on the true port, 0.48 m outside the sphere at the closest.)
    "fault-sensor-bias-chief": ("[safety]\nescape_range = 0.0\n[estimator]\nisolate_sensor_steps = false\n",
                                "never inside the keep-out sphere"),
    # no rangefinder: the estimator follows the creeping bias as motion and the deputy ends 1.3 m inside the sphere,
    # 0.2 m from the chief's centre (measured)
    "fault-sensor-drift-chief": ("[sensor]\nrange_sigma = 0.0\n", "never inside the keep-out sphere"),
    # 8× the nominal mean motion with the refit and the fading off (with the refit, the fit at the range's 2× docked
    # at 249.8 s; with the fading alone the deputy docked at 264.4 s, 94.9 % of its errors inside 3σ)
    "fault-mean-motion-error": ('[estimator]\nrefit_mean_motion = false\nfading = false\n[[faults]]\n'
                                'kind = "mean_motion_error"\nat = 0.0\nratio = 8.0\n', "docked by the end"),
}


@pytest.mark.parametrize("name", FAULT_SCENARIOS)
def test_each_fault_scenario_can_fail(name, tmp_path):
    """The negative case: without the response (SAFE disabled, no gate) or with a fault beyond what the vehicle
    can take, the expectation fails and says what it saw."""
    change, must_fail = NEGATIVE[name]
    path = tmp_path / "negative.toml"
    path.write_text(f'extends = "{name}"\n{change}')
    r = fly_mission(load_scenario(str(path)))
    failed = [e for e in r["expectations"] if not e["passed"]]
    assert not r["passed"] and any(e["name"].startswith(must_fail) for e in failed), r["expectations"]


def test_every_fault_kind_has_a_scenario():
    from bus_schema.faults import BUS_FAULTS
    from deploy.run.process_faults import PROCESS_FAULTS
    from deploy.scenario import FAULT_PARAMS
    from sim_bridge.faults import WORLD_FAULTS

    every = [n for n in builtin_names() if n.startswith("fault-")]
    kinds = {f.kind for n in every for f in load_scenario(n).faults}
    assert kinds == set(WORLD_FAULTS) | set(BUS_FAULTS) | set(PROCESS_FAULTS) == set(FAULT_PARAMS)
    assert set(NEGATIVE) == set(FAULT_SCENARIOS)
