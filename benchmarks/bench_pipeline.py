"""Benchmark of the multi-process flight software over Zenoh on this machine, beside its in-process baseline.

* lockstep: simulated seconds per wall second of `adpdock run` (four processes, real Zenoh on loopback) and
  of the in-process loop over the same cores and scenario, measured in the same run, and their ratio;
* latency: in real-time mode at 100 Hz, wall time from the plant publishing step k's measurement to the
  plant holding command k (measurement → estimator → controller → plant), p50 and p99, and deadline misses;
* the MAVLink bridge's cost: the same two runs again with the bridge on and MAVProxy connected as the ground
  station, beside the runs without it (lockstep speed ratio, real-time latency).

    python benchmarks/bench_pipeline.py [--json] [--lockstep-s S] [--realtime-s S]
"""

from __future__ import annotations

import argparse
import json
import os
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


class GroundStation:
    """MAVProxy on udpin:127.0.0.1:<port>, headless, ended on exit."""

    def __init__(self, folder: Path) -> None:
        import socket
        import subprocess

        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.bind(("127.0.0.1", 0))
            self.port = sock.getsockname()[1]
        self.proc = subprocess.Popen(
            [sys.executable, str(Path(sys.executable).parent / "mavproxy.py"), f"--master=udpin:127.0.0.1:{self.port}",
             f"--state-basedir={folder}", "--aircraft=bench", "--cmd=set param_ftp 0"],
            stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=folder)

    def __enter__(self) -> GroundStation:
        return self

    def cpu_s(self) -> float:
        """MAVProxy's CPU time so far (user + system), from /proc."""
        fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def __exit__(self, *exc: object) -> None:
        import subprocess

        self.proc.stdin.write(b"exit\n")
        self.proc.stdin.flush()
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def realtime_latency(run: dict) -> dict:
    lat = np.load(Path(run["run_dir"]) / "record.npz")["latency"]
    ok = lat[np.isfinite(lat)]
    return {"steps": int(lat.size), "deadline_misses": int(lat.size - ok.size),
            "latency_ms_p50": 1e3 * float(np.percentile(ok, 50)), "latency_ms_p99": 1e3 * float(np.percentile(ok, 99)),
            "latency_ms_max": 1e3 * float(ok.max())}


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
        with GroundStation(Path(tmp)) as gcs:
            link = f"udpout:127.0.0.1:{gcs.port}"
            cpu0 = gcs.cpu_s()
            bus_mav = run_mission(s, duration_s=args.lockstep_s, runs_dir=Path(tmp), mavlink=link)
            mavproxy_cpu = gcs.cpu_s() - cpu0
            rt_mav = run_mission(s, duration_s=args.realtime_s, realtime=True, runs_dir=Path(tmp), mavlink=link)
        rt_report, rt_mav_report = realtime_latency(rt), realtime_latency(rt_mav)
    floor = raw_zenoh_round_trip()
    multi_mav = args.lockstep_s / (bus_mav["wall_s"] - bus_mav["startup_s"])
    report = {
        "machine": machine(),
        "scenario": "docking",
        "rate_hz": s.sample_rate_hz,
        "lockstep": {"simulated_s": args.lockstep_s, "multi_process_x_realtime": multi,
                     "in_process_x_realtime": in_process, "ratio_multi_to_in_process": multi / in_process,
                     "startup_s": bus["startup_s"], "step_latency_ms_p50": 1e3 * float(np.median(lock_lat))},
        "raw_zenoh_round_trip_ms": {"p50": 1e3 * float(np.median(floor)), "p99": 1e3 * float(np.percentile(floor, 99))},
        "realtime": {"wall_s": args.realtime_s, **rt_report},
        "lockstep_cpu_s": bus["cpu_s"],
        "mavlink": {"lockstep_x_realtime": multi_mav, "ratio_to_without": multi_mav / multi,
                    "lockstep_cpu_s": {**bus_mav["cpu_s"], "mavproxy": mavproxy_cpu},
                    "realtime": rt_mav_report,
                    "p99_ratio_to_without": rt_mav_report["latency_ms_p99"] / rt_report["latency_ms_p99"],
                    "messages_sent": sum(v for k, v in (rt_mav["mavlink"] or {}).items() if k.startswith("sent_"))},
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
        mv = report["mavlink"]
        print(f"with the MAVLink bridge and MAVProxy connected: lockstep {mv['lockstep_x_realtime']:.1f}× real time "
              f"({mv['ratio_to_without']:.3f} of without); real time p50 {mv['realtime']['latency_ms_p50']:.3f} ms, "
              f"p99 {mv['realtime']['latency_ms_p99']:.3f} ms ({mv['p99_ratio_to_without']:.2f}× without), "
              f"{mv['realtime']['deadline_misses']} deadline misses, {mv['messages_sent']} MAVLink messages sent")
        cpu = ", ".join(f"{k} {v:.1f}" for k, v in mv["lockstep_cpu_s"].items())
        print(f"CPU seconds over the lockstep run with the bridge: {cpu} (without it: "
              + ", ".join(f"{k} {v:.1f}" for k, v in report["lockstep_cpu_s"].items()) + ")")
        z = report["raw_zenoh_round_trip_ms"]
        print(f"baseline: raw Zenoh round trip (2 hops, 120 B, no codec) p50 {z['p50']:.3f} ms, p99 {z['p99']:.3f} ms; "
              f"one plant step is 3 hops")
    return 0


if __name__ == "__main__":
    sys.exit(main())
