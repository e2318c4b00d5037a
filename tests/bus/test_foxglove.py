"""The Foxglove bridge on a real run: a WebSocket client speaking Foxglove's protocol (foxglove.sdk.v1) connects
during a lockstep flight, sees every stream advertised with its JSON Schema, subscribes, and receives scene
updates whose deputy is where the estimator put it; the recording's scene decodes against Foxglove's
own protobuf schemas; and the flight with the bridge and a client is the flight without them, step for step."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import numpy as np
import pytest

from bus_schema.messages import STREAMS, message_schema
from deploy.foxglove import client
from deploy.run.processes import free_port
from deploy.scenario import load_scenario
from services.foxglove_bridge.spec import HEARTBEATS
from tests.conftest import run_cli
from tests.support import cli_background

pytestmark = pytest.mark.xdist_group("foxglove")  # make test: one worker flies the module's runs once
DURATION_S = "40"  # simulated: exploring, with thrust and a trajectory; no gains are learned that early
SCENES = 30  # scene updates the client takes before it leaves


async def watch(url: str, deadline_s: float = 120.0) -> dict:
    """Connect (retrying until the bridge serves), take the advertised channels, subscribe to the scene and the
    estimates, and keep SCENES scene updates."""
    ws = await client.connect(url, deadline_s)
    async with ws:
        wanted = {"/heartbeat" if s == HEARTBEATS else f"/{s}" for s in STREAMS} | {"/scene", "/tf", "/log"}
        server, channels = await client.channels(ws, wanted, deadline_s)
        scene_of = client.protobuf_class(channels["/scene"])
        scenes, estimates = [], 0
        async for topic, _log_time, payload in client.subscribe(ws, channels, ["/scene", "/estimate"], deadline_s):
            if topic == "/scene":
                scenes.append(scene_of.FromString(payload))
                if len(scenes) == SCENES:
                    break
            else:
                estimates += 1
                assert "k" in json.loads(payload)
        return {"server": server, "channels": channels, "scenes": scenes, "estimates": estimates}


@pytest.fixture(scope="module")
def flown(tmp_path_factory):
    """docking for 40 s in lockstep with the bridge, the recorder, and a client watching; and the same 40 s with
    neither."""
    runs = tmp_path_factory.mktemp("fx")
    port = free_port()
    with cli_background("run", "docking", "--duration", DURATION_S, "--foxglove", f"127.0.0.1:{port}", "--record",
                        "--no-report", "--json", "--runs-dir", str(runs / "with")) as run:
        seen = asyncio.run(watch(f"ws://127.0.0.1:{port}"))
        out, err = run.communicate(timeout=180)
    assert run.returncode == 0, err
    plain = run_cli("run", "docking", "--duration", DURATION_S, "--no-report", "--json", "--runs-dir",
                    str(runs / "without"), timeout_s=180)
    assert plain.returncode == 0, plain.stderr
    return json.loads(out), seen, json.loads(plain.stdout)


def test_every_stream_is_advertised_with_its_json_schema_and_the_scene_with_foxglove_s(flown):
    _summary, seen, _plain = flown
    assert seen["server"]["name"] == "adpdock deputy"
    channels = seen["channels"]
    for stream, kind in STREAMS.items():
        c = channels["/heartbeat" if stream == HEARTBEATS else f"/{stream}"]
        assert (c["encoding"], c["schemaName"], c["schemaEncoding"]) == ("json", kind.__name__, "jsonschema")
        assert json.loads(c["schema"]) == json.loads(message_schema(kind)), stream  # the bus contract's own
    assert (channels["/scene"]["schemaName"], channels["/scene"]["encoding"]) == ("foxglove.SceneUpdate", "protobuf")
    assert channels["/tf"]["schemaName"] == "foxglove.FrameTransforms"
    assert channels["/log"]["schemaName"] == "foxglove.Log"


def test_the_scene_shows_the_deputy_where_the_estimator_put_it(flown):
    summary, seen, _plain = flown
    est = np.load(Path(summary["run_dir"]) / "estimates.npz")
    at = {int(k): x for k, x in zip(est["k"], est["x"], strict=True)}
    matched, truth_seen = 0, False
    for update in seen["scenes"]:
        entities = {e.id: e for e in update.entities}
        assert {"chief", "deputy", "deputy_3sigma", "trajectory", "port"} <= set(entities)
        # the truth is drawn from its first truth/downlink on (another process's stream: under load a client that
        # connects early can see the first scenes before it), and from then on in every scene
        assert "truth" in entities or not truth_seen
        truth_seen = "truth" in entities
        deputy = entities["deputy"]
        k = int({kv.key: kv.value for kv in deputy.metadata}["k"])
        p = deputy.cubes[0].pose.position
        np.testing.assert_allclose([p.x, p.y, p.z], at[k][:3], rtol=0, atol=1e-9)  # metres: docking is in m
        sigma = entities["deputy_3sigma"].spheres[0].size
        assert 0 < sigma.x < 1.0  # 2 × 3σ of a filter that has converged on a 1 cm lidar
        matched += 1
    assert matched == SCENES and seen["estimates"] > 0 and truth_seen
    fx = summary["foxglove"]
    # its counts written as it stopped (once missing under the whole suite's load: who was killed, how long each took)
    assert fx["scene"].get("updates", 0) >= SCENES, (summary["killed_at_stop"], summary["stop_s"])
    assert fx["skipped"]["estimate"] > 0  # lockstep outruns 50 a second: Zenoh thinned the estimates


def test_the_recording_opens_with_the_scene_in_foxglove_s_schemas(flown):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    summary, _seen, _plain = flown
    with open(Path(summary["run_dir"]) / "recording.mcap", "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        scenes, frames, estimates = [], [], {}
        for schema, channel, _message, decoded in reader.iter_decoded_messages(topics=["/scene", "/tf"]):
            (scenes if channel.topic == "/scene" else frames).append((schema.name, decoded))
        fh.seek(0)
        for _schema, _channel, message in make_reader(fh).iter_messages(topics=["adpdock/deputy/estimate"]):
            e = json.loads(message.data)
            estimates[e["k"]] = e["x"]
    assert {name for name, _ in scenes} == {"foxglove.SceneUpdate"}
    assert {name for name, _ in frames} == {"foxglove.FrameTransforms"}
    assert len(scenes) == len(frames) == pytest.approx(float(DURATION_S) / 0.1, abs=2)  # one every 0.1 s simulated
    for _name, update in scenes[::50]:
        deputy = next(e for e in update.entities if e.id == "deputy")
        k = int({kv.key: kv.value for kv in deputy.metadata}["k"])
        p = deputy.cubes[0].pose.position
        np.testing.assert_allclose([p.x, p.y, p.z], estimates[k][:3], atol=1e-9)
    drawn = {e.id: e for e in scenes[0][1].entities}
    s = load_scenario("docking")  # it declares a keep-out sphere and a corridor: both drawn to its sizes
    assert drawn["keep_out"].spheres[0].size.x == pytest.approx(2 * s.safety.keep_out_radius)
    assert drawn["corridor"].cylinders[0].size.z == pytest.approx(s.safety.corridor_range)


def test_the_bridge_and_its_client_leave_the_flight_as_it_was(flown):
    summary, _seen, plain = flown
    with_it = np.load(Path(summary["run_dir"]) / "record.npz")
    without = np.load(Path(plain["run_dir"]) / "record.npz")
    assert set(with_it.files) == set(without.files)
    for name in set(with_it.files) - {"latency"}:  # the wall-clock latency is the one column that may differ
        np.testing.assert_array_equal(with_it[name], without[name], err_msg=name)


def test_a_wrong_foxglove_address_is_one_sentence():
    proc = run_cli("run", "docking", "--foxglove", "localhost")
    assert proc.returncode == 2 and "--foxglove 'localhost' is not HOST:PORT" in proc.stderr
