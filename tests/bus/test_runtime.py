"""The node runtime on real Zenoh: garbage on a subscribed key is dropped, counted and reported one event per
message, valid messages still arrive (in order), and the node keeps serving; for callback subscriptions and for
drained ones alike."""

from __future__ import annotations

import numpy as np
import pytest

from bus_schema.messages import Event, Heartbeat, Measurement, encode
from bus_schema.runtime import BusConfig, Node
from deploy.run.processes import free_port
from tests.support import wait_until


@pytest.mark.parametrize("drained", [False, True], ids=["callback", "drained"])
def test_every_rejected_payload_is_counted_and_reported_and_valid_ones_still_arrive(drained):
    rng = np.random.default_rng(11)
    hub = f"tcp/127.0.0.1:{free_port()}"
    payloads, valid = [], 0
    for k in range(2000):
        if rng.uniform() < 0.3:
            payloads.append(encode(Measurement(k=k, t=k * 0.01, position=[1.0, 2.0, 3.0], thrust_prev=[0.0] * 3)))
            valid += 1
        else:  # random bytes, or a valid message cut short, or one with a byte flipped
            good = encode(Measurement(k=k, t=1.0, position=None, thrust_prev=[0.0] * 3))
            choice = rng.integers(3)
            if choice == 0:
                payloads.append(rng.bytes(int(rng.integers(0, 200))))
            elif choice == 1:
                payloads.append(good[: int(rng.integers(0, len(good) - 1))])
            else:
                flipped = bytearray(good)
                flipped[-1] ^= 0xFF  # the last field (schema) becomes 0xFF-ish: a wrong schema version or garbage
                payloads.append(bytes(flipped))
    received: list[Measurement] = []
    events: list[Event] = []
    beats: list[Heartbeat] = []
    with Node("listener", "deputy", BusConfig(listen=(hub,)), quiet=True) as listener, \
            Node("fuzzer", "deputy", BusConfig(connect=(hub,)), quiet=True) as fuzzer:
        if drained:
            listener.subscribe_drained("sensor", Measurement, received.append)
        else:
            listener.subscribe("sensor", Measurement, received.append)

        def handled() -> int:  # a drained subscription is handled when its owner looks
            listener.drain()
            return len(received) + listener.invalid_total()

        fuzzer.subscribe("events", Event, lambda e: events.append(e))
        fuzzer.subscribe("heartbeat/listener", Heartbeat, lambda b: beats.append(b))
        listener.ready()
        wait_until(lambda: not fuzzer.wait_for(["listener"], 0.2), 30, "the listener live")
        pub = fuzzer.session.declare_publisher(fuzzer.key("sensor"))
        wait_until(lambda: pub.matching_status.matching, 30, "the subscription seen by the publisher")
        for p in payloads:
            pub.put(p)
        invalid = len(payloads) - valid
        wait_until(lambda: handled() == len(payloads), 60, "every payload handled")
        # The count is exact and reaches the ground in every heartbeat; the events themselves are best-effort
        # (DROP: a flood of garbage must not let its reports slow the service), each numbered once.
        wait_until(lambda: beats and beats[-1].invalid == invalid, 30, "the heartbeat counting every rejection")
        assert len(received) == valid and listener.invalid_total() == invalid
        assert [m.k for m in received] == sorted(m.k for m in received)
        assert events and all("dropped invalid message" in e.text and "adpdock/deputy/sensor" in e.text
                              for e in events)
        counts = [int(e.text.split("#")[1].split(" ")[0]) for e in events]
        assert len(set(counts)) == len(counts) and set(counts) <= set(range(1, invalid + 1))
        pub.put(encode(Measurement(k=9999, t=99.99, position=None, thrust_prev=[0.0] * 3)))
        wait_until(lambda: handled() and received[-1].k == 9999, 10, "the listener still serving")
        pub.undeclare()


def test_the_estimator_joins_late_and_predicts_through_lost_messages(tmp_path):
    """A real estimator process: its first message is step 100 (it joined a running plant), then steps 106..
    arrive after 101..105 were lost; it estimates on, and says what it did."""
    from bus_schema.messages import StateEstimate
    from deploy.scenario import load_scenario
    from deploy.scenario.configs import service_configs
    from tests.support import ServiceProcess

    hub = f"tcp/127.0.0.1:{free_port()}"
    cfg = service_configs(load_scenario("docking"), steps=10).estimator
    estimates: list[StateEstimate] = []
    events: list[Event] = []
    with Node("plant", "deputy", BusConfig(listen=(hub,)), quiet=True) as plant, \
            ServiceProcess("services.estimator", cfg, tmp_path, hub):
        plant.subscribe("estimate", StateEstimate, estimates.append)
        plant.subscribe("events", Event, events.append)
        plant.ready()
        wait_until(lambda: not plant.wait_for(["estimator"], 0.2), 30, "the estimator live")
        for k in [100, *range(106, 111)]:
            plant.publish("sensor", Measurement(k=k, t=k * 0.01, position=[1.0, -30.0, 0.5],
                                                thrust_prev=[0.0] * 3))
        wait_until(lambda: estimates and estimates[-1].k == 110, 20, "the estimate of step 110")
        wait_until(lambda: any("no sensor message for steps 101..105" in e.text for e in events), 10, "the gap said")
    assert [e.k for e in estimates] == [100, 106, 108, 110]  # lockstep: the command steps' (configs.command_steps)
    np.testing.assert_allclose(estimates[-1].x[:3], [1.0, -30.0, 0.5], atol=1e-3)
