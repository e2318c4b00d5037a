"""The recorder process: ``python -m services.recorder``.

Subscribes to adpdock/<vehicle>/** and writes every valid message into ``path`` (MCAP, JSON messages with their
JSON Schemas, so Foxglove opens it; with a scene configured, also the 3-D scene ``/scene`` and ``/tf`` in
Foxglove's well-known schemas every SCENE_EVERY_S of simulated time, so it opens with a 3-D panel), flushing
every ``flush_interval_s``: a recorder killed mid-run leaves a readable file that lacks at most the last
interval. Invalid payloads are dropped, counted and reported like in
every service. It logs per stream what it recorded when it stops. A restarted recorder never overwrites: it
writes ``<name>.1.mcap``, ``<name>.2.mcap``, … beside the first file.
"""

from __future__ import annotations

import sys
import time
from typing import NoReturn

import zenoh

from bus_schema.messages import InvalidMessageError
from bus_schema.runtime import Node, bus_config, load_config, log, service_main
from services.recorder.core import Recording, SceneTopics, stream_of
from services.recorder.spec import ROLE, SERVICE, RecorderConfig, next_free

QUEUE = 100_000  # samples waiting for the file; a full queue holds Zenoh's delivery back (nothing is dropped here)

def run(args) -> int:
    cfg: RecorderConfig = load_config(args.config, RecorderConfig)
    path = next_free(cfg.path)
    with open(path, "xb") as fh, Node(SERVICE, args.vehicle, bus_config(args), role=ROLE) as node:
        if path != cfg.path:
            log(SERVICE, "info", "restarted: recording to a new file", path=path)
        recording = Recording(fh, {"vehicle": node.vehicle, **({"scenario": cfg.scenario} if cfg.scenario else {})})
        draw = SceneTopics(cfg.scene, recording) if cfg.scene is not None else None

        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            stream = stream_of(key, node.vehicle)
            if stream is None:
                return  # not a stream of ours (query replies travel apart from subscriptions)
            when = time.time_ns()
            try:
                msg = recording.add(key, stream, sample.payload.to_bytes(), when)
            except InvalidMessageError as exc:
                node.reject(stream, str(exc))
                return
            if draw is not None:
                draw.on(stream, msg, when)

        # A channel, drained by this thread: Zenoh's threads then queue samples without taking the GIL for a
        # Python callback each, which is what a subscriber to every key mostly pays for.
        subscriber = node.session.declare_subscriber(node.key("**"), zenoh.handlers.FifoChannel(QUEUE))
        node.ready()
        next_flush = time.monotonic() + cfg.flush_interval_s
        while not node.stop.is_set():
            sample = subscriber.try_recv()
            if sample is None:
                node.stop.wait(0.002)
            else:
                on_sample(sample)
            if time.monotonic() >= next_flush:
                next_flush += cfg.flush_interval_s
                recording.flush()
        # What arrived before the stop. Said before and after: a recorder once lost its counts at a stop under the
        # whole suite's load (niced, on one core), and its log then says whether this drain was where it was.
        log(SERVICE, "info", "stop heard: recording what is queued")
        started, drained = time.monotonic(), 0
        while (sample := subscriber.try_recv()) is not None:
            on_sample(sample)
            drained += 1
        log(SERVICE, "info", "queue recorded", samples=drained, seconds=round(time.monotonic() - started, 3))
        # Not undeclared here: the node's teardown closes the session, under its deadline. Under the whole suite's
        # load a recorder once logged nothing after its flight and was SIGKILLed 10 s into its stop, its counts
        # unwritten; this undeclare was the one call it made that can block outside that deadline (not confirmed).
        recording.finish()
        node.counters.extra["recorded"] = dict(recording.recorded)
        if recording.drawn:
            node.counters.extra["drawn"] = dict(recording.drawn)
    return 0


def main(argv: list[str] | None = None) -> NoReturn:
    service_main(SERVICE, run, argv, __doc__.splitlines()[0])


if __name__ == "__main__":
    sys.exit(main())
