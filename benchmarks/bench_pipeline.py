"""Benchmark of the multi-process flight software over Zenoh on this machine, beside its in-process baseline.

* lockstep: simulated seconds per wall second of `adpdock run` (four processes, real Zenoh on loopback) and
  of the in-process loop over the same cores and scenario, measured in the same run, and their ratio;
* latency: in real-time mode at 100 Hz, wall time from the plant publishing step k's measurement to the
  plant holding command k (measurement → estimator → controller → plant), p50 and p99, and deadline misses.

    python benchmarks/bench_pipeline.py [--json] [--lockstep-s S] [--realtime-s S]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.bench_learn import machine
from deploy.closed_loop import fly_mission
from deploy.launcher import free_port, run_mission
from deploy.scenario import load_scenario


def raw_zenoh_round_trip(samples: int = 3000) -> np.ndarray:
    """Round trips of 120 bytes to a raw Zenoh echo process (no codec, no runtime): the floor under every hop."""
    import subprocess
    import threading

    import zenoh

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    echo = subprocess.Popen([sys.executable, str(Path(__file__).with_name("zenoh_echo.py")), endpoint],
                            stdin=subprocess.PIPE)
    got = threading.Event()
    times = []
    with zenoh.open(conf) as session:
        sub = session.declare_subscriber("bench/echo/back", lambda _sample: got.set())
        pub = session.declare_publisher("bench/echo/out", express=True)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:  # until the echo answers
            got.clear()
            pub.put(b"x" * 120)
            if got.wait(0.2):
                break
        for _ in range(samples):
            got.clear()
            start = time.perf_counter()
            pub.put(b"x" * 120)
            got.wait(1.0)
            times.append(time.perf_counter() - start)
        sub.undeclare()
        pub.undeclare()
    echo.stdin.close()
    echo.wait(timeout=10)
    return np.array(times[100:])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--lockstep-s", type=float, default=100.0, help="simulated seconds of the lockstep run")
    parser.add_argument("--realtime-s", type=float, default=30.0, help="wall seconds of the real-time run")
    args = parser.parse_args()
    s = load_scenario("docking")
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        fly_mission(s, duration_s=args.lockstep_s)
        in_process = args.lockstep_s / (time.perf_counter() - start)
        bus = run_mission(s, duration_s=args.lockstep_s, runs_dir=Path(tmp))
        lockstep_wall = bus["wall_s"] - bus["startup_s"]
        multi = args.lockstep_s / lockstep_wall
        lock_lat = np.load(Path(bus["run_dir"]) / "record.npz")["latency"]
        rt = run_mission(s, duration_s=args.realtime_s, realtime=True, runs_dir=Path(tmp))
        lat = np.load(Path(rt["run_dir"]) / "record.npz")["latency"]
    ok = lat[np.isfinite(lat)]
    floor = raw_zenoh_round_trip()
    report = {
        "machine": machine(),
        "scenario": "docking",
        "rate_hz": s.sample_rate_hz,
        "lockstep": {"simulated_s": args.lockstep_s, "multi_process_x_realtime": multi,
                     "in_process_x_realtime": in_process, "ratio_multi_to_in_process": multi / in_process,
                     "startup_s": bus["startup_s"], "step_latency_ms_p50": 1e3 * float(np.median(lock_lat))},
        "raw_zenoh_round_trip_ms": {"p50": 1e3 * float(np.median(floor)), "p99": 1e3 * float(np.percentile(floor, 99))},
        "realtime": {"wall_s": args.realtime_s, "steps": int(lat.size), "deadline_misses": int(lat.size - ok.size),
                     "latency_ms_p50": 1e3 * float(np.percentile(ok, 50)),
                     "latency_ms_p99": 1e3 * float(np.percentile(ok, 99)),
                     "latency_ms_max": 1e3 * float(ok.max())},
    }
    if args.json:
        json.dump(report, sys.stdout, indent=1)
        print()
    else:
        m, ls, r = report["machine"], report["lockstep"], report["realtime"]
        print(f"adpdock pipeline benchmark — {m['cpu']}, {m['cores']} cores; docking at {s.sample_rate_hz:g} Hz")
        print(f"lockstep: multi-process {ls['multi_process_x_realtime']:.1f}× real time, in-process "
              f"{ls['in_process_x_realtime']:.0f}× (ratio {ls['ratio_multi_to_in_process']:.3f}); "
              f"step round trip p50 {ls['step_latency_ms_p50']:.3f} ms; start-up {ls['startup_s']:.1f} s")
        print(f"real time: {r['steps']} steps, measurement → command latency p50 {r['latency_ms_p50']:.3f} ms, "
              f"p99 {r['latency_ms_p99']:.3f} ms, max {r['latency_ms_max']:.3f} ms, "
              f"{r['deadline_misses']} deadline misses")
        z = report["raw_zenoh_round_trip_ms"]
        print(f"baseline: raw Zenoh round trip (2 hops, 120 B, no codec) p50 {z['p50']:.3f} ms, p99 {z['p99']:.3f} ms; "
              f"one plant step is 3 hops")
    return 0


if __name__ == "__main__":
    sys.exit(main())
