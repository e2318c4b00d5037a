"""The learner's watch on its value function, flown in-process: a real change is seen, a vehicle held at the port
is not taken for one."""

from __future__ import annotations

from deploy.analysis.closed_loop import fly_mission
from deploy.scenario import derive, load_scenario


def test_held_at_the_port_the_watch_does_not_take_noise_for_a_plant_change():
    """thrust-loss flown on to 550 s: the loss is seen at 250 s and re-learned once. Docked at 350.3 s, held at
    the port for 200 s, it asks for nothing more (at relearn_residual 0.5 % and without the safety filter, flown to
    450 s: the value hardly changed there, 7e-4 to 1.9e-2 against 3.1 while the release flew, and its relative
    residual rose to 0.3–16 %; before the quiet checks were set aside, that asked for two more re-learns, exploring
    next to the chief)."""
    r = fly_mission(derive(load_scenario("thrust-loss"), {"run.duration_s": 550.0}))
    changes = [e for e in r["events"] if "plant change detected" in e]
    assert len(changes) == 1 and "t = 250.00 s" in changes[0]
    assert r["docked"] and r["relearn"]["versions"] == [1, 2]
