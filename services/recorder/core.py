"""What the recorder writes: one MCAP channel per key, its message type's JSON Schema, the message as JSON.

The bus speaks msgpack; Foxglove decodes JSON (and protobuf, ROS), so each message is re-encoded as JSON against
the schema of its stream. Records go straight to the file, unchunked: whatever was flushed before a crash is a
readable prefix (the summary section is missing then; a streaming reader does not need it).
"""

from __future__ import annotations

import json
from typing import IO, Any

import msgspec
from mcap.exceptions import EndOfFile
from mcap.records import Channel, Metadata, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

from bus_schema.messages import STREAMS, Message, decode, message_schema

METADATA = "adpdock"  # the metadata record: the vehicle and the scenario (name and table, JSON) of the run


def stream_of(key: str, vehicle: str) -> str | None:
    """The stream name of a key adpdock/<vehicle>/<stream>, as STREAMS names it (heartbeats share one), or None."""
    prefix = f"adpdock/{vehicle}/"
    if not key.startswith(prefix):
        return None
    stream = key[len(prefix):]
    if stream.startswith("heartbeat/"):
        return "heartbeat/<service>"
    return stream if stream in STREAMS else None


class Recording:
    """An MCAP file being written; ``add`` takes one payload as it came off the bus."""

    def __init__(self, fh: IO[bytes], metadata: dict[str, str] | None = None) -> None:
        self.fh = fh
        self.writer = Writer(fh, use_chunking=False, enable_crcs=True)
        self.writer.start(profile="", library="adpdock")
        if metadata:  # first, so that even a recording cut short says what was flown
            self.writer.add_metadata(METADATA, metadata)
        self.schemas: dict[str, int] = {}
        self.channels: dict[str, int] = {}
        self.sequence: dict[str, int] = {}
        self.recorded: dict[str, int] = {}  # per stream
        self.drawn: dict[str, int] = {}  # per scene topic

    def _channel(self, key: str, stream: str, kind: type[Message]) -> int:
        channel = self.channels.get(key)
        if channel is None:
            schema = self.schemas.get(kind.__name__)
            if schema is None:
                schema = self.writer.register_schema(kind.__name__, "jsonschema", message_schema(kind))
                self.schemas[kind.__name__] = schema
            channel = self.writer.register_channel(key, "json", schema, {"stream": stream})
            self.channels[key] = channel
        return channel

    def add(self, key: str, stream: str, payload: bytes, when_ns: int) -> Message:
        """Record one message heard at wall time ``when_ns`` (ns since the epoch) and return it; raises
        InvalidMessageError for a payload that is not its stream's message."""
        kind = STREAMS[stream]
        msg = decode(payload, kind, key)
        channel = self._channel(key, stream, kind)
        now = when_ns
        seq = self.sequence.get(key, 0)
        self.sequence[key] = seq + 1
        self.writer.add_message(channel, log_time=now, data=msgspec.json.encode(msg), publish_time=now, sequence=seq)
        self.recorded[stream] = self.recorded.get(stream, 0) + 1
        return msg

    def add_foxglove(self, topic: str, message: Any, when_ns: int) -> None:
        """Record one of Foxglove's well-known messages (the scene's SceneUpdate, FrameTransforms) under its own
        protobuf schema, so that a recording opens in Foxglove with a 3-D panel."""
        channel = self.channels.get(topic)
        if channel is None:
            schema = message.get_schema()
            sid = self.schemas.get(schema.name)
            if sid is None:
                sid = self.schemas[schema.name] = self.writer.register_schema(schema.name, schema.encoding, schema.data)
            channel = self.channels[topic] = self.writer.register_channel(topic, schema.encoding, sid)
        seq = self.sequence.get(topic, 0)
        self.sequence[topic] = seq + 1
        self.writer.add_message(channel, log_time=when_ns, data=message.encode(), publish_time=when_ns, sequence=seq)
        self.drawn[topic] = self.drawn.get(topic, 0) + 1

    def flush(self) -> None:
        self.fh.flush()

    def finish(self) -> None:
        self.writer.finish()
        self.fh.flush()


def read_messages(path: str) -> list[tuple[str, str, dict]]:
    """(key, message type, message as a dict) for every message in a recording, in order. A recording whose
    writer was killed ends in a partial record: everything before it is returned."""
    return read_recording(path)[0]


def read_recording(path: str) -> tuple[list[tuple[str, str, dict]], dict[str, str]]:
    """The messages (as :func:`read_messages`) and the adpdock metadata ({} in a recording without it); the
    scene's protobuf topics are Foxglove's to read and left out."""
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, int, str]] = {}
    out = []
    metadata: dict[str, str] = {}
    with open(path, "rb") as fh:
        try:
            for record in StreamReader(fh).records:
                if isinstance(record, Metadata) and record.name == METADATA:
                    metadata = dict(record.metadata)
                elif isinstance(record, Schema):
                    schemas[record.id] = record.name
                elif isinstance(record, Channel):
                    channels[record.id] = (record.topic, record.schema_id, record.message_encoding)
                elif isinstance(record, McapMessage):
                    topic, schema_id, encoding = channels[record.channel_id]
                    if encoding == "json":
                        out.append((topic, schemas[schema_id], json.loads(record.data)))
        except EndOfFile:
            pass  # the tail the writer did not finish
    return out, metadata


SCENE_EVERY_S = 0.1  # simulated seconds between two recorded scene updates (the live bridge paces by the wall)


class SceneTopics:
    """The 3-D scene drawn from what the recorder records, written into the same recording."""

    def __init__(self, settings: Any, recording: Recording) -> None:
        from services.scene.core import SCENE_TOPIC, TRANSFORMS_TOPIC, Scene  # foxglove-sdk, only when drawn

        self.scene, self.recording = Scene(settings), recording
        self.topics = (SCENE_TOPIC, TRANSFORMS_TOPIC)
        self.feeds = {"estimate": self.scene.on_estimate, "truth": self.scene.on_truth,
                      "cmd/thrust": self.scene.on_command, "exostate": self.scene.on_exostate}
        self.next_t = 0.0

    def on(self, stream: str, msg: Message, when_ns: int) -> None:
        feed = self.feeds.get(stream)
        if feed is None:
            return
        feed(msg)
        if stream == "estimate" and msg.t >= self.next_t - 1e-9:
            self.next_t = msg.t + SCENE_EVERY_S
            self.recording.add_foxglove(self.topics[0], self.scene.update(), when_ns)
            self.recording.add_foxglove(self.topics[1], self.scene.transforms(), when_ns)
