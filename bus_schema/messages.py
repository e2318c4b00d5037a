"""The bus contract: one msgspec Struct per stream, ``k`` (plant step) and ``t`` (simulated seconds) first.

Keys are ``adpdock/<vehicle>/<stream>``. Lengths are the scenario's units (km for ``paper``, m for
``docking``); accelerations are length/s². Matrices travel row-major as flat lists with their shape
checked on decoding. Decoding validates types, lengths, finiteness and ranges; :func:`decode` turns any
failure into :class:`InvalidMessageError` with a sentence naming what was wrong.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from enum import IntEnum, StrEnum
from typing import Annotated, Any

import msgspec

SCHEMA_VERSION = 1
# simulated seconds between two messages of a downlink stream (the controller's telemetry, truth/downlink): what a
# watcher on the ground needs, at a tenth of a per-step stream's deliveries at 100 Hz
DOWNLINK_PERIOD_S = 0.1


def downlink_every(dt: float) -> int:
    """Steps of ``dt`` between two downlink messages."""
    return max(1, round(DOWNLINK_PERIOD_S / dt))


# Every float on the bus is finite: the bounds reject NaN and ±inf during decoding.
FINITE_LIMIT = 1e15  # the largest magnitude any number on the bus may have: beyond it a message is invalid
Finite = Annotated[float, msgspec.Meta(ge=-FINITE_LIMIT, le=FINITE_LIMIT)]
Step = Annotated[int, msgspec.Meta(ge=0)]
Seconds = Annotated[float, msgspec.Meta(ge=0.0, le=1e9)]
Vec3 = Annotated[list[Finite], msgspec.Meta(min_length=3, max_length=3)]
Vec6 = Annotated[list[Finite], msgspec.Meta(min_length=6, max_length=6)]
Mat6 = Annotated[list[Finite], msgspec.Meta(min_length=36, max_length=36)]  # 6×6 row-major
Name = Annotated[str, msgspec.Meta(pattern=r"^[A-Za-z0-9_-]{1,32}$")]
Text = Annotated[str, msgspec.Meta(max_length=2000)]
ModeIndex = Annotated[int, msgspec.Meta(ge=0, le=4)]  # a Mode
ParamName = Annotated[str, msgspec.Meta(pattern=r"^[A-Z][A-Z0-9_]{0,15}$")]  # a MAVLink param_id: ≤ 16 chars


class Mode(IntEnum):
    """The controller's mode (services/controller/core.py says when each is entered)."""

    STANDBY = 0
    EXPLORE = 1
    TRACK = 2
    SAFE = 3
    ABORT = 4  # the retreat from the chief, then SAFE held until an operator resumes


class Severity(IntEnum):
    INFO = 0
    WARNING = 1
    ERROR = 2


class EventCode(StrEnum):
    """What an event is about, for programs (the summary, expectations); its text is for people."""

    NONE = ""
    MODE = "mode"  # the controller's mode changed
    GAINS_ACCEPTED = "gains_accepted"  # the controller validated and took gains (version)
    GAINS_REFUSED = "gains_refused"  # the controller refused gains (version)
    LEARNER_REFUSED = "learner_refused"  # a learning window gave no gains
    PLANT_CHANGE = "plant_change"  # the learner's value function no longer fits fresh data
    MODEL_MISMATCH = "model_mismatch"  # the estimator's innovations over a learning window fail their χ² test
    SAFETY = "safety"  # the run-time assurance filter engaged or released


MODES = tuple(m.name for m in Mode)  # names by value: scenario keys and ground tools speak these
SEVERITIES = tuple(s.name.lower() for s in Severity)


@dataclass(frozen=True)
class EventRecord:
    """What a core has to tell the operator; its node publishes it as an :class:`Event` with its step and time."""

    severity: Severity
    text: str
    code: EventCode = EventCode.NONE
    version: int = 0  # the gains version it is about (0: none)

    @classmethod
    def info(cls, text: str, code: EventCode = EventCode.NONE, version: int = 0) -> EventRecord:
        return cls(Severity.INFO, text, code, version)

    @classmethod
    def warning(cls, text: str, code: EventCode = EventCode.NONE, version: int = 0) -> EventRecord:
        return cls(Severity.WARNING, text, code, version)

    @classmethod
    def error(cls, text: str, code: EventCode = EventCode.NONE, version: int = 0) -> EventRecord:
        return cls(Severity.ERROR, text, code, version)


class Message(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """Base: every stream's message carries the plant step k and simulated time t, then its schema version."""


class Measurement(Message, frozen=True):
    """sensor: the relative-position measurement of step k, and what the actuators held before it."""

    k: Step
    t: Seconds
    position: Vec3 | None  # length units; None on plant steps between sensor samples
    thrust_prev: Vec3  # length/s², the command the thrusters held over [t_{k−1}, t_k) (zeros at k = 0)
    schema: int = SCHEMA_VERSION


class Range(Message, frozen=True):
    """range: an independent rangefinder's distance to the chief at step k, for the abort monitor alone (no fault of
    the relative-position sensor reaches it)."""

    k: Step
    t: Seconds
    range: Annotated[float, msgspec.Meta(ge=0.0, le=FINITE_LIMIT)]  # length units
    schema: int = SCHEMA_VERSION


class Exostate(Message, frozen=True):
    """exostate: v of the exosystem v̇ = Ev (references and disturbances), measured."""

    k: Step
    t: Seconds
    v: Annotated[list[Finite], msgspec.Meta(min_length=1, max_length=64)]
    schema: int = SCHEMA_VERSION


class Truth(Message, frozen=True):
    """truth: the plant's true relative state, for evaluation and recording only (no flight service reads it).
    truth/downlink: the same every downlink period (``DOWNLINK_PERIOD_S``), for the ground's and the live view's
    watching: a subscriber to the per-step stream costs the plant a delivery every step."""

    k: Step
    t: Seconds
    x: Vec6  # [x, y, z, ẋ, ẏ, ż], length and length/s
    e: Vec3  # the true tracking error e = Cx + Fv, length
    schema: int = SCHEMA_VERSION


class StateEstimate(Message, frozen=True):
    """estimate: the filtered relative state x̂_k|k and its covariance."""

    k: Step
    t: Seconds
    x: Vec6
    P: Mat6  # row-major, (length, length/s)²
    measured: bool  # a measurement was fused at this step
    schema: int = SCHEMA_VERSION

    def __post_init__(self) -> None:
        for i, p in enumerate(self.variances()):
            if p < 0:
                raise ValueError(f"covariance diagonal P[{i},{i}] = {p} is negative")

    def variances(self) -> list[float]:
        """diag P: every seventh entry of the row-major 6×6."""
        return self.P[::7]


class ThrustCommand(Message, frozen=True):
    """cmd/thrust: the thrust acceleration to hold over [t_k, t_{k+1})."""

    k: Step
    t: Seconds
    u: Vec3  # length/s² per axis, already saturated
    mode: ModeIndex
    intervened: bool = False  # the run-time assurance filter changed the controller's command
    schema: int = SCHEMA_VERSION


class GainSet(Message, frozen=True):
    """gains: a learned controller u = −K x + L v with its provenance; version increases by one per release."""

    k: Step
    t: Seconds
    version: Annotated[int, msgspec.Meta(ge=1)]
    K: Annotated[list[Finite], msgspec.Meta(min_length=18, max_length=18)]  # 3×6 row-major
    L: Annotated[list[Finite], msgspec.Meta(min_length=3, max_length=192)]  # 3×q row-major
    P: Mat6
    q: Annotated[int, msgspec.Meta(ge=1, le=64)]
    rank: Annotated[int, msgspec.Meta(ge=0)]
    rank_required: Annotated[int, msgspec.Meta(ge=1)]
    window_k0: Step
    window_k1: Step
    algorithm: Annotated[str, msgspec.Meta(pattern=r"^(vi|pi)$")]
    converged: bool
    schema: int = SCHEMA_VERSION
    # ‖ΔL‖_F/‖L‖_F at 1σ of the estimator's uncertainty of the window's disturbance; −1: the window gave none
    L_uncertainty: Annotated[float, msgspec.Meta(ge=-1, le=1e15)] = -1.0

    def __post_init__(self) -> None:
        if len(self.L) != 3 * self.q:
            raise ValueError(f"L has {len(self.L)} entries; 3×q needs {3 * self.q}")
        if self.window_k1 <= self.window_k0:
            raise ValueError("the data window must end after it starts")


TRACE_MAX = 4000  # VI evaluations a trace keeps (evenly thinned beyond): enough for a figure, one message


class ViTrace(Message, frozen=True):
    """learner/trace: the value matrices P_k of one learning's value iteration, published with its gains, so that
    a report (from the run folder or a recording) can plot |P_k − P*| against k as the paper does."""

    k: Step
    t: Seconds
    version: Annotated[int, msgspec.Meta(ge=1)]  # the gains release these iterations produced
    evaluations: Annotated[list[Step], msgspec.Meta(max_length=TRACE_MAX)]  # k of each kept P_k
    P: Annotated[list[Finite], msgspec.Meta(max_length=36 * TRACE_MAX)]  # the kept P_k, each 6×6 row-major
    schema: int = SCHEMA_VERSION

    def __post_init__(self) -> None:
        if len(self.P) != 36 * len(self.evaluations):
            raise ValueError(f"{len(self.evaluations)} evaluations need {36 * len(self.evaluations)} P entries")


class LearnerStatus(Message, frozen=True):
    """learner/status: where the learner is: collecting, learning, published or refused; extended when its gains were
    too uncertain and the window grew (window_k1 is the new end); checked after each check of the release's value
    function on fresh data (learning.monitor_s)."""

    k: Step
    t: Seconds
    state: Annotated[str, msgspec.Meta(pattern=r"^(waiting|collecting|learning|published|refused|extended|checked)$")]
    progress: Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]  # fraction of the window collected
    evaluations: Annotated[int, msgspec.Meta(ge=0)]  # evaluations of the VI map so far
    message: Text
    window_k0: Step = 0  # the window this status is about
    window_k1: Step = 0
    residual: Annotated[float, msgspec.Meta(ge=0.0, le=1e15)] = 0.0  # |P_k − P_k−1|/ε_k of the last VI evaluation
    # the step at which the learner next checks its release on fresh data (0: it is not watching): a lockstep
    # controller waits there for the check, whose re-learn opens from the step it is at
    check_k: Step = 0
    schema: int = SCHEMA_VERSION


class RelearnRequest(Message, frozen=True):
    """learner/request: learn again over steps k0..k1 (the controller asks when an operator commands re-learn)."""

    k: Step
    t: Seconds
    window_k0: Step
    window_k1: Step
    schema: int = SCHEMA_VERSION

    def __post_init__(self) -> None:
        if self.window_k1 <= self.window_k0:
            raise ValueError("the data window must end after it starts")


class ControllerTelemetry(Message, frozen=True):
    """telemetry: the controller's view, decimated to a downlink rate (a network bus has no free subscriber)."""

    k: Step
    t: Seconds
    x: Vec6  # the estimate x̂ the command was computed from
    sigma: Vec6  # its standard deviations √diag(P)
    v: Annotated[list[Finite], msgspec.Meta(min_length=1, max_length=64)]  # the exostate
    u: Vec3  # the command held over [t_k, t_k+1)
    mode: ModeIndex
    gains_version: Annotated[int, msgspec.Meta(ge=0)]  # 0 while no gains are held
    interventions: Annotated[int, msgspec.Meta(ge=0)] = 0  # commands the run-time assurance filter changed so far
    aborts: Annotated[int, msgspec.Meta(ge=0)] = 0  # retreats so far (the monitor's, operators', a fault's nearby)
    schema: int = SCHEMA_VERSION


class ControllerMode(Message, frozen=True):
    """controller/mode: the mode machine's state, published on every change and once a second."""

    k: Step
    t: Seconds
    mode: ModeIndex
    reason: Text
    schema: int = SCHEMA_VERSION


class AbortVerdict(Message, frozen=True):
    """abort/verdict: the independent abort monitor's judgement of step k, from the estimate and the command of
    that step; the controller heeds it two of the monitor's periods later, so a lockstep run is exact."""

    k: Step
    t: Seconds
    abort: bool  # a retreat begun after the reaction time would come within the margin of the keep-out sphere
    closest: Finite  # how close that retreat would come to the sphere's surface, scenario length
    mode: ModeIndex  # the controller's mode the command was given in
    reason: Text = ""  # why the retreat is ordered when not for ``closest`` (the rangefinder disagrees), or ""
    schema: int = SCHEMA_VERSION


class Event(Message, frozen=True):
    """events: something an operator should read (mode changes, refusals, invalid messages, faults)."""

    k: Step
    t: Seconds
    source: Name
    severity: Annotated[int, msgspec.Meta(ge=0, le=2)]  # a Severity
    text: Text
    code: EventCode = EventCode.NONE  # what it is about, for programs
    version: Annotated[int, msgspec.Meta(ge=0)] = 0  # the gains version it is about (0: none)
    schema: int = SCHEMA_VERSION


class Heartbeat(Message, frozen=True):
    """heartbeat/<service>: a liveliness token alone does not catch a hung process; a counting beat does."""

    k: Step  # the last plant step the service handled
    uptime_s: Seconds  # wall-clock seconds since the service started (every other message's t is simulated time)
    service: Name
    seq: Annotated[int, msgspec.Meta(ge=0)]
    pid: Annotated[int, msgspec.Meta(ge=0)]
    invalid: Annotated[int, msgspec.Meta(ge=0)]  # invalid messages dropped so far
    schema: int = SCHEMA_VERSION


class ParamTable(Message, frozen=True):
    """params: every parameter with its value and allowed range; published on each change, seq counts changes."""

    seq: Annotated[int, msgspec.Meta(ge=0)]
    names: list[ParamName]
    values: list[Finite]
    minimums: list[Finite]
    maximums: list[Finite]
    schema: int = SCHEMA_VERSION

    def __post_init__(self) -> None:
        n = len(self.names)
        if not (len(self.values) == len(self.minimums) == len(self.maximums) == n):
            raise ValueError(f"{n} names need as many values, minimums and maximums")
        if len(set(self.names)) != n:
            raise ValueError("parameter names must be unique")


class ParamSet(Message, frozen=True):
    """Query to params/set: change one parameter."""

    name: ParamName
    value: Finite
    source: Name  # who asks (recorded in the event)
    schema: int = SCHEMA_VERSION


class ParamSetResult(Message, frozen=True):
    """Reply from params/set: the value now held (the old one when refused) and why it was refused."""

    name: ParamName
    accepted: bool
    value: Finite
    seq: Annotated[int, msgspec.Meta(ge=0)]
    reason: Text
    schema: int = SCHEMA_VERSION


class OperatorCommand(Message, frozen=True):
    """Query to controller/command: abort to SAFE (held there), resume from it, or explore and learn again."""

    command: Annotated[str, msgspec.Meta(pattern=r"^(abort|resume|relearn)$")]
    source: Name
    schema: int = SCHEMA_VERSION


class CommandResult(Message, frozen=True):
    """Reply from controller/command."""

    command: Annotated[str, msgspec.Meta(pattern=r"^(abort|resume|relearn)$")]
    result: Annotated[str, msgspec.Meta(pattern=r"^(accepted|denied|temporarily_rejected)$")]
    reason: Text
    schema: int = SCHEMA_VERSION


class SmoothRequest(Message, frozen=True):
    """Query to estimator/smoothed: the fixed-interval smoothed trajectory over steps k0..k1."""

    k0: Step
    k1: Step
    schema: int = SCHEMA_VERSION


class SmoothedTrajectory(Message, frozen=True):
    """Reply from estimator/smoothed: x̂ at k0..k1 (row-major (N+1)×6) and the held inputs u (N×3), with the
    filter's consistency over the window: the mean normalized innovation squared per degree of freedom of the
    ``fused`` measurements (1 when its model fits the vehicle), and the mean motion its model was smoothed with."""

    k0: Step
    k1: Step
    x: list[Finite]
    u: list[Finite]
    schema: int = SCHEMA_VERSION
    nis: Annotated[float, msgspec.Meta(ge=0, le=1e15)] = 0.0
    fused: Step = 0
    mean_motion: Annotated[float, msgspec.Meta(ge=0, le=1e3)] = 0.0  # the filter's model's, as smoothed (0: none)
    refitted: bool = False  # that mean motion was fitted to the data, the nominal one having failed the χ² test
    # How uncertain the smoothed disturbance is, shared by the whole window: at steps d_steps the error of ẋ's
    # disturbance term D v is F_s z, z ~ N(0, I), with d_factor the F_s row-major (S×6×c). Empty: not estimated.
    d_steps: list[Step] = []
    d_factor: list[Finite] = []

    def __post_init__(self) -> None:
        n = self.k1 - self.k0
        if n < 1 or len(self.x) != 6 * (n + 1) or len(self.u) != 3 * n:
            raise ValueError(f"a window of {n} steps needs {6 * (n + 1)} state and {3 * n} input entries")
        if any(not self.k0 <= k <= self.k1 for k in self.d_steps):
            raise ValueError(f"every d_steps entry must lie in the window {self.k0}..{self.k1}")
        if (len(self.d_factor) % (6 * len(self.d_steps)) if self.d_steps else self.d_factor):
            raise ValueError(f"d_factor has {len(self.d_factor)} entries: a multiple of 6 per d_steps entry "
                             f"({len(self.d_steps)})")


# stream name (the last part of the key) -> message type
STREAMS: dict[str, type[Message]] = {
    "sensor": Measurement,
    "exostate": Exostate,
    "truth": Truth,
    "truth/downlink": Truth,
    "estimate": StateEstimate,
    "cmd/thrust": ThrustCommand,
    "gains": GainSet,
    "learner/status": LearnerStatus,
    "learner/trace": ViTrace,
    "controller/mode": ControllerMode,
    "events": Event,
    "heartbeat/<service>": Heartbeat,
    "learner/request": RelearnRequest,
    "telemetry": ControllerTelemetry,
    "params": ParamTable,
    "abort/estimate": StateEstimate,  # the estimate of every abort-monitor period, for the monitor alone
    "abort/command": ThrustCommand,  # the command of every abort-monitor period, for the monitor alone
    "abort/verdict": AbortVerdict,
    "range": Range,  # the independent rangefinder's, every abort-monitor period, for the monitor alone
}
# query key -> (request, reply); params/get takes an empty payload
QUERIES: dict[str, tuple[type[Message] | None, type[Message]]] = {
    "estimator/smoothed": (SmoothRequest, SmoothedTrajectory),
    "params/get": (None, ParamTable),
    "params/set": (ParamSet, ParamSetResult),
    "controller/command": (OperatorCommand, CommandResult),
}


@dataclass
class Outputs:
    """What one input made a core say: bus messages (stream, message) in the order to publish them, events, and
    the inputs it counted specially (table, stream) or dropped as invalid (stream, reason). Its node publishes
    them (``Node.emit``)."""

    messages: list[tuple[str, Message]] = field(default_factory=list)
    events: list[EventRecord] = field(default_factory=list)
    notes: list[tuple[str, str]] = field(default_factory=list)
    rejects: list[tuple[str, str]] = field(default_factory=list)


@dataclass(frozen=True)
class Role:
    """What one process does on the bus, by stream name (relative to adpdock/<vehicle>/): declared once in the
    service's ``spec.py``; its node subscribes and serves from it, and the router's access-control list is built
    from it (``deploy/security/roles.py``)."""

    publishes: tuple[str, ...] = ()
    subscribes: tuple[str, ...] = ()
    serves: tuple[str, ...] = ()  # queryables
    asks: tuple[str, ...] = ()  # queries


_VEHICLE = re.compile(r"^[A-Za-z0-9_-]{1,32}$")


class InvalidMessageError(ValueError):
    """A payload that does not decode as its stream's message; the text names the key and the reason."""


def check_vehicle(vehicle: str) -> str:
    if not _VEHICLE.match(vehicle):
        raise ValueError(f"vehicle id {vehicle!r} must be 1–32 letters, digits, '-' or '_'")
    return vehicle


def key(vehicle: str, stream: str) -> str:
    """The Zenoh key of a stream: adpdock/<vehicle>/<stream>."""
    return f"adpdock/{check_vehicle(vehicle)}/{stream}"


_encoder = msgspec.msgpack.Encoder()
# every message type on the bus, streams and query payloads alike
MESSAGE_TYPES: tuple[type[Message], ...] = tuple(sorted(
    {*STREAMS.values(), *(t for pair in QUERIES.values() for t in pair if t is not None)}, key=lambda t: t.__name__))
_decoders = {t: msgspec.msgpack.Decoder(t) for t in MESSAGE_TYPES}


def encode(msg: Message) -> bytes:
    return _encoder.encode(msg)


def decode(payload: bytes, kind: type[Message], where: str) -> Any:
    """Decode ``payload`` as ``kind``; raises InvalidMessageError naming ``where`` (the key) and the reason."""
    try:
        msg = _decoders[kind].decode(payload)
    except (msgspec.ValidationError, msgspec.DecodeError) as exc:
        raise InvalidMessageError(f"invalid {kind.__name__} on {where}: {exc}") from None
    if msg.schema != SCHEMA_VERSION:
        raise InvalidMessageError(f"invalid {kind.__name__} on {where}: schema {msg.schema}, "
                                  f"this build speaks {SCHEMA_VERSION}")
    return msg


def message_schema(kind: type[Message]) -> bytes:
    """One message type's JSON Schema document, its definitions inline: what a recording or a live view gives a
    tool (Foxglove) to read that type's JSON by."""
    (body,), defs = msgspec.json.schema_components([kind], ref_template="#/$defs/{name}")
    return json.dumps({**defs[kind.__name__], "$defs": defs} if "$ref" in body else body).encode()


def json_schema() -> dict[str, Any]:
    """JSON Schema of every message, for outside tools: {"streams": {stream: ref}, "$defs": {...}}."""
    types = list(MESSAGE_TYPES)
    schemas, components = msgspec.json.schema_components(types, ref_template="#/$defs/{name}")
    refs = dict(zip(types, schemas, strict=True))

    def ref(t: type[Message] | None) -> dict[str, Any] | None:
        return None if t is None else refs[t]

    return {
        "title": "adpdock bus contract",
        "schema_version": SCHEMA_VERSION,
        "key_template": "adpdock/<vehicle>/<stream>",
        "streams": {name: refs[t] for name, t in STREAMS.items()},
        "queries": {name: {"request": ref(req), "reply": ref(rep)} for name, (req, rep) in QUERIES.items()},
        "$defs": components,
    }
