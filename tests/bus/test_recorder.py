"""The recorder on real processes: an MCAP file with a JSON Schema per message type and every message as JSON,
exactly as many per key as were published; a killed recorder is restarted into a new file and the old one reads
back up to its last flush."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

from mcap.reader import make_reader

from bus_schema.messages import Truth
from bus_schema.runtime import BusConfig, Node
from deploy.run.launcher import run_mission
from deploy.run.processes import free_port
from deploy.scenario import load_scenario
from services.recorder.core import read_messages, stream_of
from tests.support import cmdline, descendants_of, fly, wait_until


def test_a_recorded_run_holds_every_message_with_its_schema(tmp_path):
    r = run_mission(load_scenario("docking"), duration_s=20.0, runs_dir=tmp_path, record=True)
    published: dict[str, int] = {}
    for counts in r["messages"].values():
        for stream, n in counts.items():
            published[stream] = published.get(stream, 0) + n
    recorded = r["recorded"]
    assert recorded is not None, (r["killed_at_stop"], r["stop_s"], r["exit_codes"])  # its counts were written
    path = str(Path(r["run_dir"]) / "recording.mcap")
    assert r["recording"] == {"path": path, "files": [path], "flush_interval_s": 0.2}
    # every key, the best-effort ones too (heartbeats are the liveliness beat, counted by nobody: only recorded)
    assert {k: n for k, n in recorded.items() if k != "heartbeat/<service>"} == published
    assert recorded["heartbeat/<service>"] > 0
    counted: dict[str, int] = {}
    truth = []
    with open(Path(r["run_dir"]) / "recording.mcap", "rb") as fh:
        reader = make_reader(fh)
        for schema, channel, message in reader.iter_messages():
            if channel.topic in ("/scene", "/tf"):  # the 3-D scene, in Foxglove's schemas (tests/bus/test_foxglove.py)
                assert schema.encoding == channel.message_encoding == "protobuf"
                continue
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            body = json.loads(message.data)
            document = json.loads(schema.data)
            assert set(body) <= set(document["properties"]), (schema.name, body)
            stream = stream_of(channel.topic, "deputy")
            counted[stream] = counted.get(stream, 0) + 1
            if stream == "truth":
                truth.append(body)
    assert counted == recorded
    assert truth[0]["k"] == 0 and truth[0]["x"][1] == -30.0  # the docking start, 30 m behind


def test_a_killed_recorder_leaves_a_readable_file_missing_at_most_its_last_flush(tmp_path):
    """SIGKILL mid-run: the file reads back up to the last flush, and what is missing is bounded by the flush
    interval (0.2 s of wall time: here under 1,000 steps at lockstep speed). The supervisor starts the recorder
    again, into recording.1.mcap, and the run goes on to its end."""
    s = load_scenario("docking")
    port = free_port()
    thread, result = fly(s, duration_s=60.0, runs_dir=tmp_path, hub_port=port, record=True)
    truth: list[Truth] = []
    with Node("watch", "deputy", BusConfig(connect=(f"tcp/127.0.0.1:{port}",)), quiet=True) as watch:
        watch.subscribe("truth", Truth, truth.append)
        wait_until(lambda: truth and truth[-1].k > 2000, 120, "20 s flown")
        recorder = next(pid for pid in descendants_of(os.getpid())
                        if b"services.recorder" in cmdline(pid))
        os.kill(recorder, signal.SIGKILL)
        k_kill = truth[-1].k
    thread.join(timeout=120)
    assert not thread.is_alive() and "error" not in result, result.get("error")
    assert [r["reason"] for r in result["restarts"]["recorder"]] == ["exited with code -9"]
    first, second = (Path(p) for p in result["recording"]["files"])
    assert (first.name, second.name) == ("recording.mcap", "recording.1.mcap")
    recorded_truth = [m["k"] for key, kind, m in read_messages(str(first)) if key == "adpdock/deputy/truth"]
    # every step up to the last flush, in order
    assert recorded_truth == list(range(recorded_truth[-1] + 1))
    assert k_kill - recorded_truth[-1] < 1000, (k_kill, recorded_truth[-1])
    after = [m["k"] for key, kind, m in read_messages(str(second)) if key == "adpdock/deputy/truth"]
    assert after[-1] == 5999 and after == sorted(after)  # the restarted recorder heard the run to its end
