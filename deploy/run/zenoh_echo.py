"""`python -m deploy.run.zenoh_echo ENDPOINT`: the raw Zenoh echo under adpdock bench's latency baseline.

Bytes in, the same bytes out, no decoding: what a hop costs without the codec and the services."""

import json
import sys

import zenoh

conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
with zenoh.open(conf) as session:
    pub = session.declare_publisher("bench/echo/back", express=True)
    sub = session.declare_subscriber("bench/echo/out", lambda sample: pub.put(sample.payload.to_bytes()))
    sys.stdin.read()  # until the benchmark closes our stdin
    sub.undeclare()
    pub.undeclare()
