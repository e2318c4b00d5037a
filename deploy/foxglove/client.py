"""A minimal client of the Foxglove WebSocket protocol (``foxglove.sdk.v1``), as the Foxglove app speaks it: what
the tests and the bench connect to the Foxglove bridge with. It takes the server's info and advertised channels,
subscribes to some, and yields each message data frame as (topic, log time ns, payload)."""

from __future__ import annotations

import asyncio
import base64
import json
import struct
from collections.abc import AsyncIterator
from typing import Any

SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01  # the binary opcode of a message on a subscription
HEADER = struct.Struct("<BIQ")  # opcode, subscription id, log time (ns)


async def connect(url: str, timeout_s: float) -> Any:
    """A connection to the server at ``url``, retried until it serves or ``timeout_s`` passes."""
    import websockets

    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while True:
        try:
            return await websockets.connect(url, subprotocols=[SUBPROTOCOL], max_size=None)
        except OSError:
            if loop.time() > end:
                raise
            await asyncio.sleep(0.1)


async def channels(ws: Any, wanted: set[str], timeout_s: float) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    """(serverInfo, topic -> advertised channel), read until every topic in ``wanted`` is advertised."""
    info: dict[str, Any] = {}
    found: dict[str, dict[str, Any]] = {}
    while not wanted <= set(found):
        msg = json.loads(await asyncio.wait_for(ws.recv(), timeout_s))
        if msg["op"] == "serverInfo":
            info = msg
        elif msg["op"] == "advertise":
            found.update({c["topic"]: c for c in msg["channels"]})
    return info, found


async def subscribe(ws: Any, found: dict[str, dict[str, Any]], topics: list[str],
                    timeout_s: float) -> AsyncIterator[tuple[str, int, bytes]]:
    """Subscribe to ``topics`` and yield their messages as they come, until none comes for ``timeout_s``."""
    ids = {i + 1: topic for i, topic in enumerate(topics)}
    await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
        {"id": i, "channelId": found[topic]["id"]} for i, topic in ids.items()]}))
    while True:
        frame = await asyncio.wait_for(ws.recv(), timeout_s)
        if isinstance(frame, bytes) and frame[0] == MESSAGE_DATA:
            _op, sub, log_time = HEADER.unpack_from(frame)
            yield ids[sub], log_time, frame[HEADER.size:]


def protobuf_class(channel: dict[str, Any]) -> Any:
    """The message class of an advertised protobuf channel, built from the FileDescriptorSet it carries."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"])).file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))
