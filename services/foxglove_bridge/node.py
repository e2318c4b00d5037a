"""The Foxglove bridge: ``python -m services.foxglove_bridge``, a live view of the bus in Foxglove.

It listens to its vehicle's streams (a read-only role: it publishes nothing but its heartbeat) and serves the
Foxglove WebSocket protocol (foxglove-sdk) on ``host:port``:

* every stream as a channel ``/<stream>`` with its JSON Schema from the bus contract, the message as JSON;
* ``/scene`` and ``/tf``: the approach in the chief's Hill frame (:class:`services.scene.core.Scene`) in
  Foxglove's well-known SceneUpdate and FrameTransforms, drawn from the controller's telemetry (the estimate,
  its σ, the exostate and the command) and the plant's truth/downlink, both at 10 Hz simulated;
* ``/log``: the flight software's events as Foxglove Log messages, and what the bridge itself has to say.

It is an onlooker and must not slow the flight. On a bus every subscriber costs each publisher a delivery, so the
per-step streams (sensor, exostate, truth, estimate, cmd/thrust) are subscribed only while a client watches their
channel, and then thinned by Zenoh to ``stream_hz`` a wall-clock second before they reach this process; the scene
and the layout take the downlink streams (telemetry, truth/downlink) instead. Every subscription drops its oldest
sample if the bridge falls behind (it never holds Zenoh's delivery back), each stream goes out at most ``stream_hz``
times a second and the scene ``scene_hz``. What that thins is counted (the estimates' steps never taken in, the
messages not sent on) and said once per stream on ``/log``. Streams that carry changes (events, mode, gains, the
learner's status, parameters) go out whole. Nothing is encoded for a channel no client subscribes to, and the
scene is not drawn while nobody watches it or its transforms: with no client the bridge only keeps the scene's
state.
"""

from __future__ import annotations

import dataclasses
import queue
import sys
import threading
import time
from typing import NoReturn

import foxglove
import msgspec
from foxglove import Channel, Schema
from foxglove.channels import FrameTransformsChannel, LogChannel, SceneUpdateChannel
from foxglove.messages import Log, LogLevel, Timestamp

from bus_schema.messages import STREAMS, Event, Message, Severity, key, message_schema
from bus_schema.runtime import Node, become_onlooker, bus_config, load_config, log, service_main
from services.foxglove_bridge.spec import HEARTBEATS, ROLE, SERVICE, FoxgloveBridgeConfig
from services.scene.core import SCENE_TOPIC, TRANSFORMS_TOPIC, Scene

PER_STEP = ("sensor", "exostate", "truth", "estimate", "cmd/thrust")  # taken in only while watched
WHOLE = ("events", "controller/mode", "gains", "learner/status", "learner/request", "params")  # never thinned
CAPACITY = 4096  # samples a subscription holds between two drains before it drops the oldest
# How often the bridge looks at what came when nothing did: a view at scene_hz needs no finer, and each wake-up is
# CPU the flight's cores lose (from 2 ms to this, with has_sinks below, the idle bridge's CPU in a 60 s lockstep
# flight fell from 1.1–1.2 s to 0.65–0.71 s, its start-up included)
DRAIN_S = 0.02
SERVER_STOP_S = 1.0  # how long the server's stop is waited for, once the node has closed
LEVELS = {"info": LogLevel.Info, "warning": LogLevel.Warning, "error": LogLevel.Error}  # Severity's names, lower


def _now() -> Timestamp:
    ns = time.time_ns()
    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


class Watchers:
    """Which topics the connected clients subscribe to, told by the server's threads, read by the bridge's."""

    def __init__(self) -> None:
        self.changes: queue.SimpleQueue[tuple[str, int, bool]] = queue.SimpleQueue()
        self.by_topic: dict[str, set[int]] = {}

    def on_subscribe(self, client, channel) -> None:
        self.changes.put((channel.topic, client.id, True))

    def on_unsubscribe(self, client, channel) -> None:
        self.changes.put((channel.topic, client.id, False))

    def watched(self) -> set[str]:
        """The topics watched now, after the changes told so far."""
        while True:
            try:
                topic, client, on = self.changes.get_nowait()
            except queue.Empty:
                return {topic for topic, clients in self.by_topic.items() if clients}
            clients = self.by_topic.setdefault(topic, set())
            if on:
                clients.add(client)
            else:
                clients.discard(client)


def run(args) -> int:
    cfg: FoxgloveBridgeConfig = load_config(args.config, FoxgloveBridgeConfig)
    become_onlooker()
    ctx = foxglove.Context()  # this bridge's own channels and sinks, not the SDK's global ones
    watchers = Watchers()
    try:
        server = foxglove.start_server(name=f"adpdock {args.vehicle}", host=cfg.host, port=cfg.port, context=ctx,
                                       server_listener=watchers)
    except Exception as exc:  # the SDK raises its own error types: a port in use is one
        raise ValueError(f"cannot serve Foxglove on {cfg.host}:{cfg.port} ({exc}); choose another --foxglove "
                         "HOST:PORT") from None
    log(SERVICE, "info", "serving Foxglove", url=f"ws://{cfg.host}:{server.port}")
    topics = {stream: "/heartbeat" if stream == HEARTBEATS else f"/{stream}" for stream in STREAMS}
    channels = {stream: Channel(topics[stream], message_encoding="json", context=ctx,
                                schema=Schema(name=kind.__name__, encoding="jsonschema", data=message_schema(kind)))
                for stream, kind in STREAMS.items()}
    scene_ch = SceneUpdateChannel(SCENE_TOPIC, context=ctx)
    tf_ch = FrameTransformsChannel(TRANSFORMS_TOPIC, context=ctx)
    log_ch = LogChannel("/log", context=ctx)
    scene = Scene(cfg.scene)
    feeds = {"telemetry": scene.on_telemetry, "truth/downlink": scene.on_truth}
    last_sent: dict[str, float] = {}
    last_k: list[int] = []  # the last estimate's step
    said: set[tuple[str, str]] = set()
    # what Zenoh lets through of a per-step stream, once this bridge takes it in at all
    bus = dataclasses.replace(bus_config(args), downsample=tuple((key(args.vehicle, s), cfg.stream_hz)
                                                                 for s in PER_STEP))

    with Node(SERVICE, args.vehicle, bus, role=ROLE) as node:
        def say(level: str, text: str) -> None:
            log_ch.log(Log(timestamp=_now(), level=LEVELS[level], message=text, name=SERVICE))

        def thinned(stream: str, why: str, n: int = 1) -> None:
            for _ in range(n):
                node.note(why, stream)
            if (stream, why) not in said:
                said.add((stream, why))
                say("info", f"{topics[stream]}: " + (
                    f"thinned to at most {cfg.stream_hz:g} a second (the bus carries more)" if why == "thinned" else
                    "steps not taken in (thinned in Zenoh, or dropped as the oldest when this bridge fell behind)")
                    + "; the bus is not slowed")

        def on(stream: str):
            feed = feeds.get(stream)

            def handler(msg: Message) -> None:
                if feed is not None:
                    feed(msg)
                if stream == "estimate":  # one a step on the bus: each gap is steps this bridge never took in
                    if last_k and msg.k > last_k[0] + 1:
                        thinned(stream, "skipped", msg.k - last_k[0] - 1)
                    last_k[:] = [msg.k]
                if isinstance(msg, Event):
                    say(Severity(msg.severity).name.lower(), f"[{msg.source}] {msg.text}")
                channel = channels[stream]
                if not channel.has_sinks():  # nobody watches it: not encoded, not thinned
                    return
                if stream not in WHOLE:
                    now = time.monotonic()
                    if now - last_sent.get(stream, -1e9) < 1.0 / cfg.stream_hz:
                        thinned(stream, "thinned")
                        return
                    last_sent[stream] = now
                channel.log(msgspec.json.encode(msg))
            return handler

        def take(stream: str) -> None:
            node.subscribe_drained("heartbeat/*" if stream == HEARTBEATS else stream, STREAMS[stream], on(stream),
                                   CAPACITY, lossy=True)

        for stream in STREAMS:
            if stream not in PER_STEP:
                take(stream)
        taken: set[str] = set()
        node.ready()
        next_scene, drawn_k = time.monotonic(), -1
        while not node.stop.is_set():
            watched = watchers.watched()
            wanted = {s for s in PER_STEP if topics[s] in watched}
            for stream in wanted - taken:
                take(stream)
                node.note("watched", stream)
            for stream in taken - wanted:
                node.unsubscribe_drained(stream)
            taken = wanted
            if not node.drain():
                node.stop.wait(DRAIN_S)
            watching = scene_ch.has_sinks() or tf_ch.has_sinks()  # else the scene is not drawn at all
            if watching and time.monotonic() >= next_scene and scene.k is not None and scene.k != drawn_k:
                next_scene, drawn_k = time.monotonic() + 1.0 / cfg.scene_hz, scene.k
                scene_ch.log(scene.update())
                tf_ch.log(scene.transforms())
                node.note("scene", "updates")
    # The server stops once the node has closed, its counts written, and is waited for no longer than
    # SERVER_STOP_S: under the whole suite's load a bridge (niced, on one core) once lost its counts at a stop,
    # and the SDK's stop was the one call it made before writing them (not confirmed as the slow one).
    stopping = threading.Thread(target=server.stop, name=f"{SERVICE}-server-stop", daemon=True)
    stopping.start()
    stopping.join(SERVER_STOP_S)
    return 0


def main(argv: list[str] | None = None) -> NoReturn:
    service_main(SERVICE, run, argv, __doc__.splitlines()[0])


if __name__ == "__main__":
    sys.exit(main())
