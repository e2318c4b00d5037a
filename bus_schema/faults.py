"""Bus faults: what a congested, lossy or corrupting link does to the messages on one key.

Applied where a node publishes (:meth:`bus_schema.runtime.Node.publish`), so every subscriber of the key sees the
same fault, and in simulated time (the publisher's ``sim_t``), so a scenario declares them like world faults:

    message_loss     a ``fraction`` of the messages on ``key`` are never sent
    message_delay    every message on ``key`` is sent ``delay_s`` + U(0, ``jitter_s``) wall seconds late
                     (jitter may reorder them)
    message_garbage  a ``fraction`` of the messages on ``key`` are sent as bytes that no decoder accepts
    gains_corrupt    every gains release is sent with L times ``L_scale`` and K times ``K_scale``: well formed,
                     finite, converged, so the controller's checks pass it (a release corrupted between the
                     learner and the controller, or a learner wrong in a way it cannot see)

Pure and seeded: the same seed, service and sequence of publishes give the same faults.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Annotated, Literal

import msgspec
import numpy as np
from msgspec import Meta

from bus_schema.messages import STREAMS, GainSet, decode, encode

FAULTABLE = tuple(s for s in STREAMS if "<" not in s)  # a fault names one stream, not a family of them
# A byte that msgpack never uses as a type tag: a payload starting with it can never decode as a message.
_NEVER_MSGPACK = b"\xc1"


class BusFault(msgspec.Struct, forbid_unknown_fields=True, frozen=True, kw_only=True, tag_field="kind"):
    """One declared bus fault on the stream ``key`` (e.g. "sensor"), active over [at, at + duration): one Struct
    per kind, its ``kind`` the tag."""

    key: Literal[FAULTABLE]
    at: Annotated[float, Meta(ge=0)]
    duration: Annotated[float, Meta(gt=0)] | None = None  # s; None: to the end of the run (JSON has no infinity)

    @property
    def kind(self) -> str:
        return self.__struct_config__.tag

    def active(self, stream: str, t: float) -> bool:
        return stream == self.key and self.at <= t and (self.duration is None or t < self.at + self.duration)


class MessageLoss(BusFault, tag="message_loss"):
    fraction: Annotated[float, Meta(ge=0, le=1)]


class MessageDelay(BusFault, tag="message_delay"):
    delay_s: Annotated[float, Meta(ge=0, le=10)]
    jitter_s: Annotated[float, Meta(ge=0, le=10)]


class MessageGarbage(BusFault, tag="message_garbage"):
    fraction: Annotated[float, Meta(ge=0, le=1)]


class GainsCorrupt(BusFault, tag="gains_corrupt"):
    key: Literal["gains"] = "gains"
    L_scale: float = 1.0
    K_scale: float = 1.0

    def corrupt(self, payload: bytes) -> bytes:
        g = decode(payload, GainSet, "gains")
        return encode(msgspec.structs.replace(g, K=[self.K_scale * k for k in g.K], L=[self.L_scale * v for v in g.L]))


AnyBusFault = MessageLoss | MessageDelay | MessageGarbage | GainsCorrupt  # what a plan decodes
KINDS: dict[str, type[BusFault]] = {c.__struct_config__.tag: c for c in AnyBusFault.__args__}
BUS_FAULTS = tuple(KINDS)


class BusFaultPlan(msgspec.Struct, forbid_unknown_fields=True, frozen=True):
    """What every node of a run reads from ``--bus-faults FILE``."""

    faults: list[AnyBusFault]
    seed: int = 0


@dataclass(frozen=True)
class Delivery:
    """What to do with one publish: send ``payload`` (None: lose it) after ``delay_s``; ``fault`` names what
    was done to it, if anything."""

    payload: bytes | None
    delay_s: float = 0.0
    fault: str | None = None  # "lost", "delayed", "garbled" or "corrupted"


class BusFaults:
    """Decides each publish's fate. One per node; the random stream is the run's seed and the service's name."""

    def __init__(self, plan: BusFaultPlan, service: str) -> None:
        self.faults = plan.faults
        self.rng = np.random.default_rng([plan.seed, zlib.crc32(service.encode())])

    def apply(self, stream: str, t: float, payload: bytes) -> Delivery:
        delay = 0.0
        fault = None
        for f in self.faults:
            if not f.active(stream, t):
                continue
            if f.kind == "message_loss" and self.rng.uniform() < f.fraction:
                return Delivery(None, fault="lost")
            if f.kind == "message_garbage" and self.rng.uniform() < f.fraction:
                payload = _NEVER_MSGPACK + self.rng.bytes(max(0, len(payload) - 1))
                fault = "garbled"
            elif f.kind == "gains_corrupt":
                payload = f.corrupt(payload)
                fault = "corrupted"
            elif f.kind == "message_delay":
                delay += f.delay_s + f.jitter_s * self.rng.uniform()
                fault = fault or "delayed"
        return Delivery(payload, delay, fault)
