"""The recorder on real processes: an MCAP file with a JSON Schema per message type and every message as JSON,
as many per key as were published (reliable streams exactly; best-effort ones may drop under load)."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

from mcap.reader import make_reader

from bus_schema.messages import Truth
from bus_schema.runtime import RELIABLE_STREAMS, BusConfig, Node
from deploy.launcher import free_port, run_mission
from deploy.scenario import load_scenario
from services.recorder.core import read_messages, stream_of
from tests.support import children_of, fly, wait_until


def test_a_recorded_run_holds_every_message_with_its_schema(tmp_path):
    r = run_mission(load_scenario("docking"), duration_s=20.0, runs_dir=tmp_path, record=True)
    published: dict[str, int] = {}
    for counts in r["messages"].values():
        for stream, n in counts.items():
            published[stream] = published.get(stream, 0) + n
    recorded = r["recorded"]
    assert r["recording"] == {"path": str(Path(r["run_dir"]) / "recording.mcap"), "flush_interval_s": 0.2}
    for stream, n in published.items():
        if stream in RELIABLE_STREAMS or stream in ("sensor", "exostate", "estimate"):
            assert recorded.get(stream) == n, (stream, n, recorded)
        else:
            assert 0.99 * n <= recorded.get(stream, 0) <= n, (stream, n, recorded)
    counted: dict[str, int] = {}
    truth = []
    with open(Path(r["run_dir"]) / "recording.mcap", "rb") as fh:
        reader = make_reader(fh)
        for schema, channel, message in reader.iter_messages():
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
    interval (0.2 s of wall time: here under 1,000 steps at lockstep speed). The launcher reports the death."""
    s = load_scenario("docking")
    port = free_port()
    thread, result = fly(s, duration_s=120.0, runs_dir=tmp_path, hub_port=port, record=True)
    truth: list[Truth] = []
    with Node("watch", "deputy", BusConfig(connect=(f"tcp/127.0.0.1:{port}",)), quiet=True) as watch:
        watch.subscribe("truth", Truth, truth.append)
        wait_until(lambda: truth and truth[-1].k > 2000, 120, "20 s flown")
        recorder = next(pid for pid in children_of(os.getpid())
                        if b"services.recorder" in Path(f"/proc/{pid}/cmdline").read_bytes())
        os.kill(recorder, signal.SIGKILL)
        k_kill = truth[-1].k
    thread.join(timeout=60)
    assert not thread.is_alive()  # the run ends on the death (restarting a service is not built yet)
    assert "service recorder exited with code -9 during the run" in str(result["error"])
    path = next(tmp_path.glob("*/recording.mcap"))
    messages = read_messages(str(path))
    recorded_truth = [m["k"] for key, kind, m in messages if key == "adpdock/deputy/truth"]
    # a prefix in order; truth is best-effort on the bus (DROP under congestion), so a few may be missing
    assert recorded_truth == sorted(set(recorded_truth)) and len(recorded_truth) >= 0.99 * (recorded_truth[-1] + 1)
    assert k_kill - recorded_truth[-1] < 1000, (k_kill, recorded_truth[-1])
