"""The bus contract: round trips, every class of invalid payload named, the JSON Schema, and a seeded fuzz."""

from __future__ import annotations

import contextlib
import math

import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bus_schema.messages import (
    MESSAGE_TYPES,
    QUERIES,
    SCHEMA_VERSION,
    STREAMS,
    Event,
    GainSet,
    InvalidMessageError,
    Measurement,
    SmoothedTrajectory,
    StateEstimate,
    ThrustCommand,
    decode,
    encode,
    json_schema,
    key,
)

EXAMPLES = [
    Measurement(k=3, t=0.03, position=[1.0, 2.0, 3.0], thrust_prev=[0.0, 0.01, 0.0]),
    Measurement(k=4, t=0.04, position=None, thrust_prev=[0.0, 0.01, 0.0]),
    StateEstimate(k=3, t=0.03, x=[1.0] * 6, P=[0.0] * 36, measured=True),
    ThrustCommand(k=3, t=0.03, u=[0.01, 0.0, -0.01], mode=1),
    GainSet(k=9, t=1.0, version=1, K=[0.1] * 18, L=[0.2] * 9, P=[1.0] * 36, q=3, rank=57, rank_required=57,
            window_k0=0, window_k1=9, algorithm="vi", converged=True),
    Event(k=1, t=0.0, source="controller", severity=0, text="mode STANDBY -> EXPLORE"),
]


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip_is_exact(msg):
    assert decode(encode(msg), type(msg), "adpdock/deputy/x") == msg


def raw(**fields):
    return msgspec.msgpack.encode(fields)


@pytest.mark.parametrize(("payload", "kind", "reason"), [
    (b"\xc1garbage", Measurement, "malformed"),
    (raw(k=1, t=0.0, position=[1.0, math.nan, 0.0], thrust_prev=[0, 0, 0]), Measurement, "$.position[1]"),
    (raw(k=1, t=0.0, position=[1.0, math.inf, 0.0], thrust_prev=[0, 0, 0]), Measurement, "<= 1000000000000000.0"),
    (raw(k=1, t=0.0, position=[1.0, 2.0], thrust_prev=[0, 0, 0]), Measurement, "length >= 3"),
    (raw(k=-1, t=0.0, position=None, thrust_prev=[0, 0, 0]), Measurement, "$.k"),
    (raw(k=1, t=0.0, position=None, thrust_prev=[0, 0, 0], extra=1), Measurement, "unknown field"),
    (raw(k=1, t=0.0, position=None, thrust_prev=[0, 0, 0], schema=99), Measurement, "schema 99"),
    (raw(k=1, t=0.0, u=[0, 0, 0], mode=7), ThrustCommand, "$.mode"),
    (raw(k=1, t=0.0, x=[0.0] * 6, P=[-1.0] + [0.0] * 35, measured=True), StateEstimate, "negative"),
    (raw(k=9, t=1.0, version=1, K=[0.1] * 18, L=[0.2] * 8, P=[1.0] * 36, q=3, rank=1, rank_required=1, window_k0=0,
         window_k1=9, algorithm="vi", converged=True), GainSet, "3×q needs 9"),
    (raw(k=9, t=1.0, version=1, K=[0.1] * 18, L=[0.2] * 9, P=[1.0] * 36, q=3, rank=1, rank_required=1, window_k0=0,
         window_k1=9, algorithm="dqn", converged=True), GainSet, "$.algorithm"),
    (raw(k0=2, k1=3, x=[0.0] * 12, u=[0.0] * 3, d_steps=[4], d_factor=[0.0] * 6), SmoothedTrajectory,
     "in the window 2..3"),
    (raw(k0=2, k1=3, x=[0.0] * 12, u=[0.0] * 3, d_steps=[2, 3], d_factor=[0.0] * 9), SmoothedTrajectory,
     "a multiple of 6 per d_steps entry"),
    (raw(k0=2, k1=3, x=[0.0] * 12, u=[0.0] * 3, d_factor=[0.0] * 6), SmoothedTrajectory,
     "a multiple of 6 per d_steps entry"),
])
def test_invalid_payloads_are_named(payload, kind, reason):
    with pytest.raises(InvalidMessageError) as err:
        decode(payload, kind, "adpdock/deputy/sensor")
    assert "adpdock/deputy/sensor" in str(err.value) and reason in str(err.value)


def test_keys_are_namespaced_by_vehicle():
    assert key("deputy-2", "cmd/thrust") == "adpdock/deputy-2/cmd/thrust"
    with pytest.raises(ValueError, match="vehicle id"):
        key("a/b", "truth")


def test_json_schema_covers_every_stream():
    schema = json_schema()
    assert set(schema["streams"]) == set(STREAMS) and set(schema["queries"]) == set(QUERIES)
    props = schema["$defs"]["Measurement"]["properties"]
    assert list(props)[:2] == ["k", "t"]  # k and t first, as the contract says
    assert schema["$defs"]["ThrustCommand"]["properties"]["u"]["minItems"] == 3


@settings(max_examples=10_000)
@given(st.binary(max_size=300), st.sampled_from(MESSAGE_TYPES))
def test_fuzzed_payloads_decode_or_are_rejected_never_crash(payload, kind):
    with contextlib.suppress(InvalidMessageError):
        decode(payload, kind, "adpdock/deputy/fuzz")


# Values that break naive decoders: non-finite floats, huge and negative numbers, wrong types, deep lists.
SCALAR = (st.none() | st.booleans() | st.integers(min_value=-2**63, max_value=2**64 - 1)
          | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=40))
WILD = SCALAR | st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=40) | st.lists(SCALAR, max_size=8)


@st.composite
def near_miss(draw):
    """A msgpack map with the message's own field names (so decoding reaches the checks), values anywhere."""
    kind = draw(st.sampled_from(MESSAGE_TYPES))
    fields = draw(st.lists(st.sampled_from([*kind.__struct_fields__, "extra"]), unique=True))
    body = {name: draw(WILD) for name in fields}
    if draw(st.booleans()):
        body["schema"] = SCHEMA_VERSION
    return kind, msgspec.msgpack.encode(body)


@settings(max_examples=3_000)
@given(near_miss())
def test_near_miss_messages_are_rejected_with_a_reason_or_decode_valid(case):
    """No decoder raises anything but InvalidMessageError; what decodes re-encodes to an equal message."""
    kind, payload = case
    try:
        msg = decode(payload, kind, "adpdock/deputy/fuzz")
    except InvalidMessageError as exc:
        assert str(exc).startswith(f"invalid {kind.__name__} on adpdock/deputy/fuzz: ")
        return
    assert decode(encode(msg), kind, "x") == msg
