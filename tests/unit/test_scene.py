"""The 3-D scene core (services/scene/core.py): what it draws and where, in metres whatever the scenario's unit;
and the committed Foxglove layout is the one deploy/foxglove/layout.py builds."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from bus_schema.messages import Exostate, StateEstimate, ThrustCommand, Truth
from deploy.foxglove.layout import LAYOUT, TOPICS, layout
from services.scene.core import Scene, rotation
from services.scene.spec import SceneSettings

F = [[0.0, -0.05, 0.0], [2.0, 0.0, 0.0], [0.0, 0.0, 0.0]]


def rotate(q, v):
    """v rotated by the unit quaternion q (x, y, z, w), a protobuf message's or an array."""
    u, w = (np.array([q.x, q.y, q.z]), q.w) if hasattr(q, "w") else (np.asarray(q[:3]), q[3])
    return 2 * np.dot(u, v) * u + (w * w - np.dot(u, u)) * v + 2 * w * np.cross(u, v)


def decoded(message):
    """A foxglove-sdk message as a reader gets it: encoded, then decoded against its own protobuf schema."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    schema = message.get_schema()
    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name)).FromString(message.encode())


def fed(length_m: float = 1.0, **settings) -> Scene:
    s = Scene(SceneSettings(length_m=length_m, F=F, thrust_limit=0.05, **settings))
    P = np.diag([1e-4, 4e-4, 9e-4, 1e-6, 1e-6, 1e-6]).ravel().tolist()
    s.on_estimate(StateEstimate(k=7, t=0.07, x=[1.0, -30.0, 0.5, 0.0, 0.01, 0.0], P=P, measured=True))
    s.on_truth(Truth(k=7, t=0.07, x=[1.01, -30.0, 0.5, 0.0, 0.0, 0.0], e=[0.0, 0.0, 0.0]))
    s.on_command(ThrustCommand(k=7, t=0.07, u=[0.0, 0.03, -0.04], mode=1))
    s.on_exostate(Exostate(k=7, t=0.07, v=[1.0, 0.5, 0.0]))
    return s


def entities(s: Scene) -> dict:
    return {e.id: e for e in decoded(s.update()).entities}


def position(p) -> list[float]:
    return [p.position.x, p.position.y, p.position.z]


def test_nothing_is_drawn_before_the_first_estimate():
    s = Scene(SceneSettings(length_m=1.0, F=F, thrust_limit=0.05))
    assert s.update() is None and s.transforms() is None


@pytest.mark.parametrize("length_m", [1.0, 1000.0])
def test_the_deputy_its_3_sigma_ellipsoid_the_truth_and_the_port_are_drawn_in_metres(length_m):
    e = entities(fed(length_m))
    np.testing.assert_allclose(position(e["deputy"].cubes[0].pose), [length_m * 1.0, length_m * -30.0, length_m * 0.5])
    size = e["deputy_3sigma"].spheres[0].size
    np.testing.assert_allclose([size.x, size.y, size.z], length_m * 6 * np.array([0.01, 0.02, 0.03]))  # 2 × 3σ
    np.testing.assert_allclose(position(e["truth"].spheres[0].pose), [length_m * 1.01, length_m * -30.0,
                                                                       length_m * 0.5])
    # the reference is −F v: the port 2 m behind the chief along V-bar, swayed radially by 0.05 × 0.5
    np.testing.assert_allclose(position(e["port"].spheres[0].pose), length_m * np.array([0.025, -2.0, 0.0]))
    assert {kv.key: kv.value for kv in e["deputy"].metadata}["k"] == "7"


def test_the_thrust_arrow_points_along_the_command_and_its_length_grows_with_it():
    arrow = entities(fed())["thrust"].arrows[0]
    np.testing.assert_allclose(rotate(arrow.pose.orientation, np.array([1.0, 0.0, 0.0])), [0.0, 0.6, -0.8], atol=1e-12)
    assert arrow.shaft_length + arrow.head_length == pytest.approx(2.0 * 0.05 / (0.05 * np.sqrt(3)))


def test_the_keep_out_sphere_and_the_corridor_cone_are_drawn_where_declared():
    assert not {"keep_out", "corridor"} & set(entities(fed()))  # none declared: none drawn
    e = entities(fed(keep_out_radius=1.5, corridor_range=10.0, corridor_half_angle_deg=20.0,
                     docking_axis=[0.0, -1.0, 0.0]))
    assert e["keep_out"].spheres[0].size.x == pytest.approx(3.0)
    cone = e["corridor"].cylinders[0]
    np.testing.assert_allclose(position(cone.pose), [0.0, -5.0, 0.0], atol=1e-12)  # its middle, half r_c out
    np.testing.assert_allclose(rotate(cone.pose.orientation, np.array([0.0, 0.0, 1.0])), [0.0, -1.0, 0.0], atol=1e-12)
    assert (cone.bottom_scale, cone.top_scale) == (0.0, 1.0)  # the apex at the chief
    assert cone.size.x == pytest.approx(2 * 10.0 * np.tan(np.radians(20.0)))


@pytest.mark.parametrize("d", [[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.6, 0.0, 0.8]])
def test_rotations_take_the_primitive_s_axis_onto_any_direction_opposite_included(d):
    d = np.array(d)
    for a in (np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])):
        np.testing.assert_allclose(rotate(rotation(a, d), a), d, atol=1e-12)


def test_the_trajectory_spans_the_whole_flight_thinned_to_its_trail_and_ends_at_the_deputy():
    s = Scene(SceneSettings(length_m=1.0, F=F, thrust_limit=0.05, trail=5))
    P = np.eye(6).ravel().tolist()
    drawn = []
    for k in range(8):
        s.on_estimate(StateEstimate(k=k, t=0.01 * k, x=[float(k), 0.0, 0.0, 0.0, 0.0, 0.0], P=P, measured=True))
        drawn.append([p.x for p in entities(s)["trajectory"].lines[0].points])
    assert drawn[4] == [0.0, 1.0, 2.0, 3.0, 4.0]  # full: every position
    assert drawn[5] == [0.0, 2.0, 4.0, 5.0]  # one more: every other one kept, the deputy's own at the end
    assert drawn[7] == [0.0, 2.0, 4.0, 6.0, 7.0]
    (frame,) = decoded(s.transforms()).transforms
    assert (frame.parent_frame_id, frame.child_frame_id, frame.translation.x) == ("hill", "deputy", 7.0)


def test_the_committed_layout_is_the_one_built():
    assert json.loads(LAYOUT.read_text()) == layout()
    panels = json.dumps(layout())
    for needed in ('"ThreeDee"', '"StateTransitions"', '"Plot"', '"Log"', "/telemetry.x[0]", "/telemetry.u[2]",
                   "/truth/downlink.e[1]", "/controller/mode.mode", '"/log"'):
        assert needed in panels, needed
    watched = {p.split(".")[0].strip('"') for p in re.findall(r'"/[a-z/]+[".]', panels)}
    assert watched <= set(TOPICS) | {"/scene"}, watched  # the bench's layout case watches what the panels do


def test_the_controller_s_telemetry_alone_draws_the_deputy_its_sigma_the_port_and_the_thrust():
    from bus_schema.messages import ControllerTelemetry

    s = Scene(SceneSettings(length_m=1000.0, F=F, thrust_limit=0.05))
    s.on_telemetry(ControllerTelemetry(k=20, t=0.2, x=[0.001, -0.03, 0.0, 0.0, 0.0, 0.0],
                                       sigma=[1e-5, 2e-5, 3e-5, 0.0, 0.0, 0.0], v=[1.0, 0.0, 0.0],
                                       u=[0.0, 0.0, 0.01], mode=1, gains_version=0))
    e = entities(s)
    np.testing.assert_allclose(position(e["deputy"].cubes[0].pose), [1.0, -30.0, 0.0])
    size = e["deputy_3sigma"].spheres[0].size
    np.testing.assert_allclose([size.x, size.y, size.z], [0.06, 0.12, 0.18])
    np.testing.assert_allclose(position(e["port"].spheres[0].pose), [0.0, -2000.0, 0.0])
    assert "thrust" in e and "truth" not in e and {kv.key: kv.value for kv in e["deputy"].metadata}["k"] == "20"


def test_the_bridge_knows_which_topics_are_watched_by_whom():
    from types import SimpleNamespace

    from services.foxglove_bridge.node import Watchers

    w, a, b = Watchers(), SimpleNamespace(id=1), SimpleNamespace(id=2)
    est, scene = SimpleNamespace(topic="/estimate"), SimpleNamespace(topic="/scene")
    w.on_subscribe(a, est)
    w.on_subscribe(b, est)
    w.on_subscribe(a, scene)
    assert w.watched() == {"/estimate", "/scene"}
    w.on_unsubscribe(a, est)
    w.on_unsubscribe(a, scene)  # a disconnected: the server unsubscribes it from all
    assert w.watched() == {"/estimate"}
    w.on_unsubscribe(b, est)
    assert w.watched() == set()
