"""The runtime every process on the bus shares: one way to open a session, publish, subscribe and stop.

* Peer mode on loopback by default, multicast scouting off, endpoints from the command line.
* A liveliness token ``adpdock/<vehicle>/alive/<service>`` and a counting heartbeat
  ``adpdock/<vehicle>/heartbeat/<service>``: a hung process keeps its token for the lease, the beat stops.
* Subscriptions decode and validate; garbage is dropped, counted, logged and reported as an event naming
  the key and the reason, and the service keeps running.
* Commands, gains, re-learn requests and parameters publish with congestion control BLOCK (lossless); the
  per-step streams with DROP, so that a hung subscriber cannot stall the plant, over a 16-batch transmit queue
  that a subscriber lagging for a moment does not overflow (a normal run loses nothing, the recorder shows).
* A run's bus faults (``--bus-faults FILE``: loss, delay, garbage on a key) are applied here, in ``publish``,
  and counted per stream in the ``lost``, ``delayed`` and ``garbled`` tables.
* SIGTERM and SIGINT end the main loop; the session is always closed (Zenoh hangs at exit otherwise).
* Logs are JSON lines on stderr.

Zenoh callbacks run on Zenoh's threads; services hand work to their main thread through a queue.
"""

from __future__ import annotations

import contextlib
import heapq
import itertools
import json
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NoReturn

import zenoh

from bus_schema.faults import BusFaultPlan, BusFaults
from bus_schema.messages import (
    QUERIES,
    Event,
    EventCode,
    Heartbeat,
    InvalidMessageError,
    Message,
    Outputs,
    Role,
    Severity,
    decode,
    encode,
    key,
)

HEARTBEAT_PERIOD_S = 0.2
# Undeclaring waits for running callbacks (Zenoh ≥ 1.8): never wait forever. A whole stop, SIGTERM to exit,
# measured 0.03–0.12 s here; a process must end within 2 s of its SIGTERM (tests/bus/test_stops.py), its counts
# written first.
TEARDOWN_TIMEOUT_S = 1.0
# lossless: BLOCK, not DROP (the abort monitor's feed too: a lockstep controller waits for each of its verdicts)
RELIABLE_STREAMS = ("cmd/thrust", "gains", "learner/request", "params", "abort/estimate", "abort/command")
TX_QUEUE_BATCHES = 16  # Zenoh's largest transmit queue per link and priority
DRAIN_CAPACITY = 8192  # samples a drained subscription holds: 2.7 s of a 100 Hz stream at 30× real time
# The niceness of an onlooker (the MAVLink and Foxglove bridges: never in the control loop, never hosted with a
# flight service): under load the flight services go first, and a flood on a ground link cannot delay the loop
ONLOOKER_NICE = 10
# A process that hosts one service hands all of Zenoh's runtimes to one worker thread (its defaults: two for rx,
# one each for tx, net, acc and app): it handles one message at a time and pays only for the hand-offs between
# threads. Measured here over four alternated pairs of 40 s lockstep docking flights: 2.7-3.1 s of the services'
# CPU against 3.2-3.7 s, 2.2-2.6 s of wall against 2.5-3.5 s. Not in a process with several sessions: with it in
# every process, 16 composed vehicles and the launcher's 16 ground sessions deadlocked at the end of a fleet run
# (every thread waiting, the one runtime thread idle). Set by service_main; a user's own ZENOH_RUNTIME is kept.
ONE_SERVICE_RUNTIME = ("(rx: (handover: app), tx: (handover: app), net: (handover: app), acc: (handover: app), "
                       "app: (worker_threads: 1))")


@dataclass(frozen=True)
class BusConfig:
    """Where a process meets the bus. Default: peer on loopback, no multicast scouting."""

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    faults: BusFaultPlan | None = None  # the run's bus faults, applied to what this process publishes
    config_file: str = ""  # a Zenoh configuration file (a client of a secure router): it decides mode and endpoints
    counts_file: str = ""  # where the node writes its message counts as it stops (JSON, atomically); "": nowhere
    # key expression -> the most messages a second this session takes in on it (Zenoh's ingress downsampling: the
    # rest are dropped in Zenoh, before any reaches Python); for an onlooker that needs a view, not every sample
    downsample: tuple[tuple[str, float], ...] = ()

    def zenoh_config(self) -> zenoh.Config:
        if self.config_file:
            try:
                conf = zenoh.Config.from_file(self.config_file)
            except Exception as exc:  # zenoh raises its own error type; the text says what is wrong
                raise ConfigError(f"Zenoh configuration {self.config_file} is invalid: {exc}") from None
        else:
            conf = zenoh.Config()
            conf.insert_json5("mode", json.dumps(self.mode))
            conf.insert_json5("scouting/multicast/enabled", "false")
            conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
            conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        # Room for 16 batches (default 2) per link before a best-effort (DROP) message is dropped: a subscriber
        # that falls behind for a moment (the recorder, under a lockstep run's load) then loses nothing, and one
        # that hangs still cannot hold its publisher back longer than the drop wait (1 ms).
        conf.insert_json5("transport/link/tx/queue/size/data", str(TX_QUEUE_BATCHES))
        if self.downsample:
            conf.insert_json5("downsampling", json.dumps([{
                "flows": ["ingress"], "messages": ["put"],
                "rules": [{"key_expr": k, "freq": hz} for k, hz in self.downsample]}]))
        return conf

    def open(self) -> zenoh.Session:
        """A session on this bus; BusUnavailableError in one sentence when it cannot be opened (no router there,
        or it refused these credentials)."""
        conf = self.zenoh_config()
        try:
            return zenoh.open(conf)
        except Exception as exc:  # zenoh.ZError; its text ends in a source location, kept out of the sentence
            reason = str(exc).split(" at /")[0].strip()
            raise BusUnavailableError(f"cannot join the bus ({reason}); is the router up, and are the "
                                      "credentials this process was given on its list?") from None


COMMON_PUBLISHES = ("events",)  # every node reports; its heartbeat and liveliness token are added per name


def covers(pattern: str, stream: str) -> bool:
    """Whether a ROLE's stream pattern (a name, ``prefix/*`` or ``**``) covers a stream."""
    return pattern in (stream, "**") or (pattern.endswith("/*") and stream.startswith(pattern[:-1])
                                          and "/" not in stream[len(pattern) - 1:])


def log(service: str, level: str, message: str, **fields: Any) -> None:
    """One structured log line (JSON) on stderr."""
    record = {"ts": round(time.time(), 6), "service": service, "level": level, "msg": message, **fields}
    sys.stderr.write(json.dumps(record, default=str) + "\n")
    sys.stderr.flush()


def become_onlooker() -> None:
    """Lower this process below the flight services (``ONLOOKER_NICE``) and keep it to one core, the last it may
    use, so that the control loop has the others to itself. Niceness alone did not keep a flood off the loop: a
    runnable onlooker on every core still delayed the services it shared them with. Measured beside real-time
    docking at 100 Hz with 10,000 hostile MAVLink messages a second: the flooded p99 1.40 and 1.54 ms with the
    bridge on one core, 4.65 and 3.75 ms without (quiet 1.42–2.11 and 1.75–1.86 ms)."""
    os.nice(ONLOOKER_NICE)
    cores = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {max(cores)})


@dataclass
class Counters:
    received: dict[str, int] = field(default_factory=dict)
    invalid: dict[str, int] = field(default_factory=dict)
    published: dict[str, int] = field(default_factory=dict)
    extra: dict[str, dict[str, int]] = field(default_factory=dict)  # a service's own tables (the bridge's link)

    def bump(self, table: dict[str, int], name: str) -> None:
        table[name] = table.get(name, 0) + 1

    def note(self, table: str, name: str) -> None:
        """Count one in a service's own table (created on first use)."""
        self.bump(self.extra.setdefault(table, {}), name)


class QueryRefusedError(Exception):
    """A query answered with a refusal (its text says why); raised by a serving handler to refuse one."""


class NoAnswerError(QueryRefusedError):
    """Nobody answered the query in time: the serving service is not (yet) on the bus."""


_NODES: list[Node] = []  # the nodes of this process not yet closed (a composed host stops them all at once)
_SHARED = threading.Event()  # set by a host of several services: CPU time is the process's, not a node's


def stop_all_nodes() -> None:
    """Stop every node of this process (a composed host's SIGTERM)."""
    for node in list(_NODES):
        node.stop.set()


def share_process() -> None:
    """This process hosts several services: their counts leave out CPU time, which is the host's to report."""
    _SHARED.set()


def nodes() -> list[Node]:
    """The nodes of this process not yet closed."""
    return list(_NODES)


class Node:
    """A service's presence on the bus. Use as a context manager so the session is always closed."""

    def __init__(self, service: str, vehicle: str, bus: BusConfig, *, role: Role | None = None,
                 quiet: bool = False) -> None:
        self.service = service
        self.role = role  # what the service's spec.py declares it does on the bus; None: anything (tests, ground)
        self.quiet = quiet  # embedded (the launcher's ground session, tests): no logs, no signal handlers
        self.ready_cpu_s = 0.0  # CPU time when it declared itself ready (0: never)
        self.vehicle = vehicle
        self.counters = Counters()
        self.stop = threading.Event()
        self.last_k = 0
        self.sim_t = 0.0
        self._lock = threading.Lock()
        self._started = time.monotonic()
        self._keys: dict[str, zenoh.KeyExpr] = {}  # stream -> its key, parsed once
        self._subscribers: list[Any] = []  # subscribers and queryables, undeclared on close
        self._drained: list[tuple[str, type[Message], Callable[[Message], None], Any]] = []  # see subscribe_drained
        self._token: Any = None
        self._faults = None if bus.faults is None else BusFaults(bus.faults, service)
        self._counts_file = bus.counts_file
        self._delayed: list[tuple[float, int, str, bytes]] = []  # (due, seq, stream, payload): a heap
        self._delay_wake = threading.Condition(self._lock)
        self._delay_seq = itertools.count()
        self._delayer: threading.Thread | None = None
        # Callbacks need the GIL while the main loop computes; a short switch interval keeps them prompt.
        sys.setswitchinterval(0.0005)
        self.session = bus.open()
        self._beat_key = zenoh.KeyExpr(self.key(f"heartbeat/{service}"))
        self._beat_seq = 0
        self._beat = threading.Thread(target=self._heartbeat, name=f"{service}-heartbeat", daemon=True)
        self._beat.start()
        if not quiet and threading.current_thread() is threading.main_thread():
            # A service process ends its loop on SIGTERM/SIGINT; an embedding program (the launcher's
            # ground session, a test) keeps its own signal handling.
            for sig in (signal.SIGTERM, signal.SIGINT):
                signal.signal(sig, lambda *_: self.stop.set())
        _NODES.append(self)
        self._log("info", "started", vehicle=vehicle, pid=os.getpid())

    def ready(self) -> None:
        """Declare the liveliness token: call once every subscription is in place, so that a live token
        means the service hears its inputs (declarations travel in order on a session's links)."""
        # A first beat before the token: whoever sees the service live has heard it beat, so a process that hangs
        # at once is judged by its silence too (the watchers judge only services they have heard; measured: a
        # learner stopped 0.07 s into its flight, before its first periodic beat, was never found hung)
        self._send_beat()
        self._token = self.session.liveliness().declare_token(self.key(f"alive/{self.service}"))
        self.ready_cpu_s = time.process_time()  # start-up (imports, session) apart from the flight's own CPU

    def wait_for(self, services: list[str], timeout_s: float) -> list[str]:
        """Block until the named services are live (or the node is stopped); returns those still missing."""
        deadline = time.monotonic() + timeout_s
        missing = list(services)
        while missing and not self.stop.is_set() and time.monotonic() < deadline:
            live = {str(r.ok.key_expr).rsplit("/", 1)[-1]
                    for r in self.session.liveliness().get(self.key("alive/*"), timeout=1.0) if r.ok}
            missing = [s for s in services if s not in live]
            if missing:
                self.stop.wait(0.05)
        return missing

    def __enter__(self) -> Node:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def key(self, stream: str) -> str:
        return key(self.vehicle, stream)

    def publish(self, stream: str, msg: Message) -> None:
        """Publish on adpdock/<vehicle>/<stream>, through the run's bus faults if it has any."""
        payload = encode(msg)
        if self._faults is not None:
            with self._lock:  # the fault plan's random stream is shared by every publishing thread
                delivery = self._faults.apply(stream, self.sim_t, payload)
                if delivery.fault is not None:
                    self.counters.note(delivery.fault, stream)
            if delivery.payload is None:
                return
            if delivery.delay_s > 0:
                self._send_later(stream, delivery.payload, delivery.delay_s)
                return
            payload = delivery.payload
        self._put(stream, payload)

    def _put(self, stream: str, payload: bytes) -> None:
        """Send now, BLOCK for the reliable streams.

        A session put, not a declared publisher: measured with Zenoh 1.10.2, a router's access-control list
        passes only the first message of a declared publisher and drops the rest (express or not, DROP or
        BLOCK), while session puts on the same key all pass.
        """
        where = self._keys.get(stream)
        if where is None:
            self._declared(stream, "publishes", *COMMON_PUBLISHES, f"heartbeat/{self.service}")
            where = self._keys.setdefault(stream, zenoh.KeyExpr(self.key(stream)))
        block = stream in RELIABLE_STREAMS
        self.session.put(where, payload, express=True,
                         congestion_control=zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP)
        with self._lock:
            self.counters.bump(self.counters.published, stream)

    def _send_later(self, stream: str, payload: bytes, delay_s: float) -> None:
        """A delayed message waits on one thread, in due order (jitter may reorder a stream, as links do)."""
        with self._lock:
            heapq.heappush(self._delayed, (time.monotonic() + delay_s, next(self._delay_seq), stream, payload))
            if self._delayer is None:
                self._delayer = threading.Thread(target=self._deliver_delayed, name=f"{self.service}-delay",
                                                 daemon=True)
                self._delayer.start()
            self._delay_wake.notify()

    def _deliver_delayed(self) -> None:
        while not self.stop.is_set():
            with self._lock:
                wait = self._delayed[0][0] - time.monotonic() if self._delayed else 0.2
                if wait > 0:
                    self._delay_wake.wait(wait)
                    continue
                _due, _seq, stream, payload = heapq.heappop(self._delayed)
            self._put(stream, payload)

    def subscribe(self, stream: str, kind: type[Message], handler: Callable[[Message], None]) -> None:
        """Call ``handler`` with each valid message on the stream, on a Zenoh thread; invalid ones are dropped and
        reported."""
        self._declared(stream, "subscribes")

        def on_sample(sample: zenoh.Sample) -> None:
            self._deliver(stream, kind, handler, sample)

        self._subscribers.append(self.session.declare_subscriber(self.key(stream), on_sample))

    def subscribe_drained(self, stream: str, kind: type[Message], handler: Callable[[Message], None],
                          capacity: int = DRAIN_CAPACITY, *, lossy: bool = False) -> None:
        """Like :meth:`subscribe`, but Zenoh queues the samples in a channel and ``handler`` runs on the thread
        that calls :meth:`drain`. For a per-step stream a service needs in batches, not at once (the ground's
        truth, the learner's exostates): a Python callback per sample wakes a thread of the process every step.
        A full channel holds Zenoh's receiving thread back, so ``capacity`` is sized for the steps between two
        drains; with ``lossy`` (an onlooker that must never slow the bus) a full channel drops its oldest."""
        self._declared(stream, "subscribes")
        handlers = zenoh.handlers.RingChannel if lossy else zenoh.handlers.FifoChannel
        sub = self.session.declare_subscriber(self.key(stream), handlers(capacity))
        self._subscribers.append(sub)
        self._drained.append((stream, kind, handler, sub))

    def unsubscribe_drained(self, stream: str) -> None:
        """Undo :meth:`subscribe_drained` (what it still holds is dropped); on the thread that drains."""
        for entry in [d for d in self._drained if d[0] == stream]:
            self._drained.remove(entry)
            self._subscribers.remove(entry[3])
            entry[3].undeclare()

    def drain(self) -> int:
        """Handle what the drained subscriptions hold, stream by stream in arrival order; returns how many. A stop
        ends it between two samples: a backlog left at a stop is of no use, and must not hold the stop back (a
        process ends within 2 s of its SIGTERM)."""
        n = 0
        for stream, kind, handler, sub in self._drained:
            while not self.stop.is_set() and (sample := sub.try_recv()) is not None:
                self._deliver(stream, kind, handler, sample)
                n += 1
        return n

    def _deliver(self, stream: str, kind: type[Message], handler: Callable[[Message], None],
                 sample: zenoh.Sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), kind, str(sample.key_expr))
        except InvalidMessageError as exc:
            self.reject(stream, str(exc))
            return
        with self._lock:
            self.counters.bump(self.counters.received, stream)
        handler(msg)

    def serve(self, stream: str, handler: Callable[[Message | None], Message]) -> None:
        """Answer queries on adpdock/<vehicle>/<stream> (one of QUERIES) with ``handler(request)``.

        A request that does not decode, or that the handler finds invalid (ValueError), is rejected like any
        garbage input; a handler raising QueryRefusedError answers with that reason without counting it as invalid.
        """
        self._declared(stream, "serves")
        request_kind, _reply_kind = QUERIES[stream]
        where = self.key(stream)

        def on_query(query: zenoh.Query) -> None:
            try:
                request = None if request_kind is None else decode(
                    query.payload.to_bytes() if query.payload else b"", request_kind, where)
                reply = handler(request)
            except QueryRefusedError as exc:
                query.reply_err(str(exc).encode())
                return
            except (InvalidMessageError, ValueError) as exc:
                self.reject(stream, str(exc))
                query.reply_err(str(exc).encode())
                return
            query.reply(where, encode(reply))

        self._subscribers.append(self.session.declare_queryable(where, on_query))

    def query(self, stream: str, request: Message | None, timeout_s: float) -> Any:
        """Ask adpdock/<vehicle>/<stream> (one of QUERIES) and return the decoded answer.

        Raises QueryRefusedError with the server's reason, NoAnswerError when nobody answered within ``timeout_s``,
        InvalidMessageError when the answer does not decode.
        """
        self._declared(stream, "asks")
        _request_kind, reply_kind = QUERIES[stream]
        where = self.key(stream)
        payload = None if request is None else encode(request)
        for reply in self.session.get(where, payload=payload, timeout=timeout_s):
            if reply.ok:
                return decode(reply.ok.payload.to_bytes(), reply_kind, where)
            raise QueryRefusedError(reply.err.payload.to_bytes().decode(errors="replace"))
        raise NoAnswerError(f"no answer on {where} within {timeout_s:g} s")

    def _declared(self, stream: str, what: str, *also: str) -> None:
        """A stream the service's ROLE does not name under ``what`` is a programming error: the router's
        access-control list, built from the same ROLE, would deny it."""
        if self.role is None:
            return
        if not any(covers(pattern, stream) for pattern in (*getattr(self.role, what), *also)):
            raise ValueError(f"{self.service} {what} {stream!r}, which its ROLE (spec.py) does not declare")

    def subscribe_queue(self, stream: str, kind: type[Message], inbox: queue.Queue) -> None:
        """Valid messages of a stream, tagged with the stream name, into ``inbox`` for the main thread."""
        self.subscribe(stream, kind, lambda msg: inbox.put((stream, msg)))

    def note(self, table: str, stream: str) -> None:
        """Count one message of ``stream`` in one of the service's own tables (``duplicates``, ``late``, …)."""
        with self._lock:
            self.counters.note(table, stream)

    def reject(self, stream: str, reason: str) -> None:
        """Count a dropped input and tell the operator which key and why."""
        with self._lock:
            self.counters.bump(self.counters.invalid, stream)
            count = self.counters.invalid[stream]
        self._log("warning", "dropped invalid message", key=self.key(stream), reason=reason, count=count)
        self.event(Severity.WARNING, f"dropped invalid message #{count} on {self.key(stream)}: {reason}")

    def event(self, severity: Severity, text: str, code: EventCode = EventCode.NONE, version: int = 0) -> None:
        self.publish("events", Event(k=self.last_k, t=self.sim_t, source=self.service, severity=int(severity),
                                     text=text[:2000], code=code, version=version))

    def emit(self, out: Outputs, clock: str | None = None) -> None:
        """Publish what a core said: its counts, then its events (stamped with the step the node is at), then its
        messages in order. A message on the ``clock`` stream moves the node to its step and time before it goes
        out (the controller's commands: what its later events and its bus faults are timed by)."""
        for table, stream in out.notes:
            self.note(table, stream)
        for stream, reason in out.rejects:
            self.reject(stream, reason)
        for r in out.events:
            self.event(r.severity, r.text, r.code, r.version)
        for stream, msg in out.messages:
            if stream == clock:
                self.last_k, self.sim_t = msg.k, msg.t
            self.publish(stream, msg)

    def announce(self, text: str, timeout_s: float = 5.0) -> None:
        """An event sent once the node has met the running plant on the bus: a restarted service's first
        words would otherwise go out before anyone's subscriptions have reached it."""
        self.wait_for(["plant"], timeout_s)
        self._log("info", text)
        self.event(Severity.INFO, text)

    def invalid_total(self) -> int:
        with self._lock:
            return sum(self.counters.invalid.values())

    def _heartbeat(self) -> None:
        while not self.stop.wait(HEARTBEAT_PERIOD_S):
            self._send_beat()

    def _send_beat(self) -> None:
        with self._lock:
            invalid = sum(self.counters.invalid.values())
            seq, self._beat_seq = self._beat_seq, self._beat_seq + 1
        beat = Heartbeat(k=self.last_k, uptime_s=time.monotonic() - self._started, service=self.service, seq=seq,
                         pid=os.getpid(), invalid=invalid)
        self.session.put(self._beat_key, encode(beat))

    def counts(self) -> dict[str, dict[str, int]]:
        with self._lock:
            return {"received": dict(self.counters.received), "invalid": dict(self.counters.invalid),
                    "published": dict(self.counters.published), **self.counters.extra}

    def close(self) -> None:
        """Stop, report the counts, then tear the session down within TEARDOWN_TIMEOUT_S.

        The counts are logged first so that a teardown that wedges cannot lose them; the teardown runs on a
        helper thread because undeclaring blocks until in-flight callbacks return, and a run once lost a
        controller to a shutdown that never finished.
        """
        self.stop.set()
        with contextlib.suppress(ValueError):  # closed twice
            _NODES.remove(self)
        self._beat.join(timeout=0.5)  # it wakes on the stop; a put it is in cannot hold the stop back
        cpu = ({"cpu_s": None, "cpu_ready_s": None} if _SHARED.is_set() else
               {"cpu_s": round(time.process_time(), 3), "cpu_ready_s": round(self.ready_cpu_s, 3)})
        counts = {**cpu, **self.counts()}
        self._log("info", "stopped", **counts)
        if self._counts_file:  # replaced whole: a restarted service's counts replace its predecessor's
            try:
                write_atomic(self._counts_file, json.dumps(counts).encode())
            except OSError as exc:
                self._log("warning", "counts not written", path=self._counts_file, reason=exc.strerror)
        finished = threading.Event()

        def teardown() -> None:
            try:
                for sub in self._subscribers:
                    sub.undeclare()
                if self._token is not None:
                    self._token.undeclare()
                self.session.close()
                finished.set()
            except zenoh.ZError as exc:  # measured with 16 vehicles' ground sessions in one process, under load
                self._log("warning", "Zenoh teardown failed; leaving it", reason=str(exc).split(" at /")[0])

        threading.Thread(target=teardown, name=f"{self.service}-teardown", daemon=True).start()
        if not finished.wait(TEARDOWN_TIMEOUT_S):
            self._log("warning", "Zenoh teardown did not finish; leaving it", timeout_s=TEARDOWN_TIMEOUT_S)

    def _log(self, level: str, message: str, **fields: Any) -> None:
        if not self.quiet:
            log(self.service, level, message, **fields)


def write_atomic(path: str, data: bytes) -> None:
    """Write so that a reader (or a restart after a crash mid-write) sees the old file or the new one, never
    half of one: a temporary file, flushed to disk, renamed over the old."""
    tmp = f"{path}.tmp"
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def bus_arguments(parser: Any) -> None:
    """The command-line options every node takes (argparse)."""
    parser.add_argument("--vehicle", default="deputy", help="vehicle id: keys are adpdock/<vehicle>/…")
    parser.add_argument("--mode", choices=("peer", "client", "router"), default="peer", help="Zenoh mode")
    parser.add_argument("--listen", action="append", default=[], help="Zenoh endpoint to listen on (repeatable)")
    parser.add_argument("--connect", action="append", default=[], help="Zenoh endpoint to connect to (repeatable)")
    parser.add_argument("--config", required=True, help="the service's JSON configuration (written by adpdock run)")
    parser.add_argument("--zenoh-config", default="", metavar="FILE",
                        help="a Zenoh configuration file (e.g. a client of a secure router, written by adpdock run "
                             "--secure); it replaces --mode, --listen and --connect")
    parser.add_argument("--bus-faults", default="", metavar="FILE",
                        help="the run's bus faults (JSON, written by adpdock run) to apply to what this node publishes")
    parser.add_argument("--counts", default="", metavar="FILE",
                        help="write the node's message counts and CPU time to FILE (JSON) as it stops")


def bus_config(args: Any) -> BusConfig:
    faults = load_config(args.bus_faults, BusFaultPlan) if args.bus_faults else None
    return BusConfig(mode=args.mode, listen=tuple(args.listen), connect=tuple(args.connect), faults=faults,
                     config_file=args.zenoh_config, counts_file=args.counts)


class BusUnavailableError(RuntimeError):
    """No session could be opened: the text says why."""


class ConfigError(ValueError):
    """A service configuration that does not decode; the message names the field."""


def load_config(path: str, kind: type) -> Any:
    """Decode a service's JSON configuration file into ``kind`` (a msgspec Struct)."""
    import msgspec

    try:
        with open(path, "rb") as fh:
            return msgspec.json.decode(fh.read(), type=kind)
    except OSError as exc:
        raise ConfigError(f"cannot read configuration {path}: {exc.strerror}") from None
    except (msgspec.ValidationError, msgspec.DecodeError) as exc:
        raise ConfigError(f"configuration {path} is invalid: {exc}") from None


def service_main(service: str, run: Callable[[Any], int], argv: list[str] | None = None,
                 description: str = "") -> NoReturn:
    """Parse the common node arguments and run ``run(args)``; configuration errors exit 2 in one line."""
    import argparse

    class Parser(argparse.ArgumentParser):
        def error(self, message: str) -> Any:
            self.exit(2, f"{self.prog}: {message} (see --help)\n")

    parser = Parser(prog=f"python -m {service}", description=description)
    bus_arguments(parser)
    args = parser.parse_args(argv)
    os.environ.setdefault("ZENOH_RUNTIME", ONE_SERVICE_RUNTIME)  # read as this process's first session opens
    try:
        code = run(args)
    except (ConfigError, ValueError) as exc:
        sys.stderr.write(f"{service}: {exc}\n")
        code = 2
    except BusUnavailableError as exc:
        sys.stderr.write(f"{service}: {exc}\n")
        code = 1
    # Everything is written and the session closed (or abandoned after its deadline): end the process now,
    # so that no Zenoh thread left behind can keep it from exiting.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
