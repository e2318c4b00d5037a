"""The Foxglove bridge: ``python -m services.foxglove_bridge``, a live view of the bus in Foxglove.

It listens to every stream of its vehicle (a read-only role: it publishes nothing but its heartbeat) and serves
the Foxglove WebSocket protocol (foxglove-sdk) on ``host:port``:

* every stream as a channel ``/<stream>`` with its JSON Schema from the bus contract, the message as JSON;
* ``/scene`` and ``/tf``: the approach in the chief's Hill frame (:class:`services.scene.core.Scene`) in
  Foxglove's well-known SceneUpdate and FrameTransforms;
* ``/log``: the flight software's events as Foxglove Log messages, and what the bridge itself has to say.

It is an onlooker: its subscriptions drop their oldest sample when it falls behind (they never hold Zenoh's
delivery back, so the control loop never waits for it), and each stream goes out at most ``stream_hz`` times a
wall-clock second (the scene ``scene_hz``); what that thins is counted per stream and said once on ``/log``.
Streams that carry changes, not samples (events, mode, gains, the learner's status, parameters), go out whole.
"""

from __future__ import annotations

import sys
import time
from typing import NoReturn

import foxglove
import msgspec
from foxglove import Channel, Schema
from foxglove.channels import FrameTransformsChannel, LogChannel, SceneUpdateChannel
from foxglove.messages import Log, LogLevel, Timestamp

from bus_schema.messages import STREAMS, Event, Message, Severity, message_schema
from bus_schema.runtime import Node, bus_config, load_config, log, service_main
from services.foxglove_bridge.spec import HEARTBEATS, ROLE, SERVICE, FoxgloveBridgeConfig
from services.scene.core import SCENE_TOPIC, TRANSFORMS_TOPIC, Scene

WHOLE = ("events", "controller/mode", "gains", "learner/status", "learner/request", "params")  # never thinned
CAPACITY = 4096  # samples a subscription holds between two drains before it drops the oldest
DRAIN_S = 0.002
LEVELS = {"info": LogLevel.Info, "warning": LogLevel.Warning, "error": LogLevel.Error}  # Severity's names, lower


def _now() -> Timestamp:
    ns = time.time_ns()
    return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)


def run(args) -> int:
    cfg: FoxgloveBridgeConfig = load_config(args.config, FoxgloveBridgeConfig)
    ctx = foxglove.Context()  # this bridge's own channels and sinks, not the SDK's global ones
    try:
        server = foxglove.start_server(name=f"adpdock {args.vehicle}", host=cfg.host, port=cfg.port, context=ctx)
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
    feeds = {"estimate": scene.on_estimate, "truth": scene.on_truth, "cmd/thrust": scene.on_command,
             "exostate": scene.on_exostate}
    last_sent: dict[str, float] = {}
    last_k: list[int] = []  # the last estimate's step
    said: set[tuple[str, str]] = set()

    with Node(SERVICE, args.vehicle, bus_config(args), role=ROLE) as node:
        def say(level: str, text: str) -> None:
            log_ch.log(Log(timestamp=_now(), level=LEVELS[level], message=text, name=SERVICE))

        def thinned(stream: str, why: str, n: int = 1) -> None:
            for _ in range(n):
                node.note(why, stream)
            if (stream, why) not in said:
                said.add((stream, why))
                say("info", f"{topics[stream]}: " + (
                    f"thinned to at most {cfg.stream_hz:g} a second (the bus carries more)" if why == "thinned" else
                    "this bridge fell behind and its subscription dropped the oldest") + "; the bus is not slowed")

        def on(stream: str):
            feed = feeds.get(stream)

            def handler(msg: Message) -> None:
                if feed is not None:
                    feed(msg)
                if stream == "estimate":  # one a step: a gap is what the lossy subscription dropped
                    if last_k and msg.k > last_k[0] + 1:
                        thinned(stream, "dropped", msg.k - last_k[0] - 1)
                    last_k[:] = [msg.k]
                if stream not in WHOLE:
                    now = time.monotonic()
                    if now - last_sent.get(stream, -1e9) < 1.0 / cfg.stream_hz:
                        thinned(stream, "thinned")
                        return
                    last_sent[stream] = now
                channels[stream].log(msgspec.json.encode(msg))
                if isinstance(msg, Event):
                    say(Severity(msg.severity).name.lower(), f"[{msg.source}] {msg.text}")
            return handler

        for stream, kind in STREAMS.items():
            node.subscribe_drained("heartbeat/*" if stream == HEARTBEATS else stream, kind, on(stream), CAPACITY,
                                   lossy=True)
        node.ready()
        next_scene, drawn_k = time.monotonic(), -1
        while not node.stop.is_set():
            if not node.drain():
                node.stop.wait(DRAIN_S)
            if time.monotonic() >= next_scene and scene.estimate is not None and scene.estimate.k != drawn_k:
                next_scene, drawn_k = time.monotonic() + 1.0 / cfg.scene_hz, scene.estimate.k
                scene_ch.log(scene.update())
                tf_ch.log(scene.transforms())
                node.note("scene", "updates")
        server.stop()
    return 0


def main(argv: list[str] | None = None) -> NoReturn:
    service_main(SERVICE, run, argv, __doc__.splitlines()[0])


if __name__ == "__main__":
    sys.exit(main())
