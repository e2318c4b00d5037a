"""The ``adpdock`` command.

Usage errors and scenarios that cannot run end in one line on stderr and exit code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import signal
import sys
from collections.abc import Sequence
from typing import NoReturn

from deploy.commands import flight, tools
from deploy.scenario import ScenarioError, builtin_names

DEFAULT_MAVLINK_URL = "udpout:127.0.0.1:14550"  # where ground tools listen
FOXGLOVE_DEFAULT = "127.0.0.1:8765"  # Foxglove's own default port for a WebSocket connection

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    """argparse that reports a usage error in one line naming the fix."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="adpdock", description="Autonomous docking flight software that learns its own "
                                                 "optimal controller from data.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    learn = sub.add_parser("learn", help="simulate a learning window in-process, learn K and L, compare with "
                                         "the oracle")
    learn.add_argument("scenario", help=f"a built-in scenario ({', '.join(builtin_names())}) or a .toml path")
    learn.add_argument("--json", action="store_true", help="print one JSON object and nothing else on stdout")
    learn.set_defaults(func=tools.learn)
    run = sub.add_parser("run", help="fly the scenario with every service as its own process over Zenoh")
    run.add_argument("scenario", help=f"a built-in scenario ({', '.join(builtin_names())}) or a .toml path")
    run.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    run.add_argument("--realtime", action="store_true", help="pace the plant by the wall clock (HIL mode)")
    run.add_argument("--duration", type=float, help="simulated seconds to fly (default: the scenario's run.duration_s)")
    run.add_argument("--vehicle", default="deputy", help="vehicle id; every key is adpdock/<vehicle>/…")
    run.add_argument("--vehicles", type=int, default=1, metavar="N",
                     help="fly N vehicles at once on one bus, ids <vehicle>-1 … <vehicle>-N, each with its own "
                          "processes and run folder")
    run.add_argument("--compose", action="store_true",
                     help="host each vehicle's flight services (params, estimator, controller, learner) in one "
                          "process, each still its own Zenoh node; the plant, bridge and recorder apart")
    run.add_argument("--runs-dir", default="runs", help="where run folders are written (default: runs)")
    run.add_argument("--record", action="store_true",
                     help="also run the recorder: every message on every key into recording.mcap (Foxglove opens "
                          "it); it costs CPU on a small machine, see the README")
    run.add_argument("--mavlink", nargs="?", const=DEFAULT_MAVLINK_URL, metavar="LINK",
                     help=f"run the MAVLink bridge to ground tools on LINK (default {DEFAULT_MAVLINK_URL})")
    run.add_argument("--mavlink-passphrase-file", metavar="FILE",
                     help="sign the MAVLink link with the key MAVProxy derives from the passphrase in FILE "
                          "(sha256); unsigned commands and parameter writes are then dropped")
    run.add_argument("--secure", action="store_true",
                     help="through a Zenoh router that authenticates every process (its own user and password) and "
                          "checks every message against the access-control list (deploy/security/roles.py)")
    run.add_argument("--keys", metavar="DIR", help="--secure: the credentials of `adpdock keys init DIR` (default: "
                                                   "fresh ones in the runs folder)")
    run.add_argument("--tls", action="store_true", help="--secure: mutual TLS between every process and the router")
    run.add_argument("--router", metavar="ENDPOINT",
                     help="--secure: where the router listens (default tcp/127.0.0.1 or tls/127.0.0.1 on a free port)")
    run.add_argument("--netns", action="store_true",
                     help="every service on a host of its own: a network namespace reaching the router over a veth "
                          "pair (needs root or CAP_NET_ADMIN; implies --secure)")
    run.add_argument("--foxglove", nargs="?", const=FOXGLOVE_DEFAULT, metavar="HOST:PORT",
                     help="serve a live view to Foxglove (the Foxglove bridge: every stream, the 3-D scene, events) on "
                          f"HOST:PORT (default {FOXGLOVE_DEFAULT}); open it in Foxglove as a WebSocket connection")
    run.add_argument("--no-report", action="store_true",
                     help="skip the report (figures and report.html in the run folder) written after the run")
    run.set_defaults(func=flight.run)
    report = sub.add_parser("report", help="figures and one HTML page from a run folder or an MCAP recording")
    report.add_argument("path", help="a run folder of adpdock run, or a recording.mcap of adpdock run --record")
    report.add_argument("--out", metavar="DIR", help="where to write (default: <run folder>/report, or "
                                                     "<recording>-report beside a recording)")
    report.add_argument("--json", action="store_true", help="print one JSON object and nothing else on stdout")
    report.set_defaults(func=flight.report)
    keys = sub.add_parser("keys", help="credentials for --secure runs")
    keys_sub = keys.add_subparsers(dest="keys_command", required=True, parser_class=_Parser)
    keys_init = keys_sub.add_parser("init", help="make a password per process (and with --tls a CA and a certificate "
                                                 "per process), each file mode 0600")
    keys_init.add_argument("dir", help="an empty or new folder")
    keys_init.add_argument("--tls", action="store_true", help="also a CA and per-process certificates (openssl)")
    keys_init.set_defaults(func=tools.keys_init)
    units = sub.add_parser("units", help="write systemd unit templates (adpdock-<service>@.service, instance = "
                                         "vehicle id) for this checkout into DIR")
    units.add_argument("dir", help="where to write them (then copy to /etc/systemd/system)")
    units.add_argument("--python", default=sys.executable, help="the interpreter the units run (default: this one)")
    units.set_defaults(func=tools.units)
    faults = sub.add_parser("faults", help="fly fault scenarios and check the expected responses (exit 1 on a "
                                           "failure)")
    faults.add_argument("scenarios", nargs="*", metavar="SCENARIO",
                        help="fault scenarios (default: every built-in fault-* scenario) or .toml paths")
    faults.add_argument("--json", action="store_true", help="print one JSON list and nothing else on stdout")
    faults.add_argument("--in-process", action="store_true",
                        help="fly the same cores in one process (a quick check; the default flies every service "
                             "as its own process over Zenoh)")
    faults.add_argument("--runs-dir", default="runs", help="where run folders are written (default: runs)")
    faults.set_defaults(func=flight.faults)
    bench = sub.add_parser("bench", help="measure every performance figure beside its baseline (ratios); "
                                         "--render writes BENCHMARKS.md from a saved --json")
    bench.add_argument("--quick", action="store_true", help="fewer points and shorter flights (about half the "
                                                            "full run's 4–5 min here)")
    bench.add_argument("--json", action="store_true", help="print one JSON object and nothing else on stdout")
    bench.add_argument("--only", nargs="+", metavar="SECTION", help="measure only these sections")
    bench.add_argument("--render", metavar="JSON", help="measure nothing: write BENCHMARKS.md and its plots from "
                                                        "this saved adpdock bench --json")
    bench.add_argument("--out", default="BENCHMARKS.md", help="with --render: the Markdown file to write (plots go "
                                                              "to benchmarks/ beside it; default BENCHMARKS.md)")
    bench.set_defaults(func=tools.bench)
    mc = sub.add_parser("montecarlo", help="fly a scenario many times, dispersed (its [[dispersion]] tables, or "
                                           "seeds, initial state and sensor noise), over a Dask cluster; "
                                           "statistics and every run saved as it finishes")
    mc.add_argument("scenario", nargs="?",
                    help=f"a built-in scenario ({', '.join(builtin_names())}) or a .toml path")
    mc.add_argument("--runs", type=int, help="how many runs (default 20)")
    mc.add_argument("--seed", type=int, help="the campaign seed: run i's dispersion comes from it and i (default 1)")
    mc.add_argument("--run", type=int, metavar="I", help="fly only run I of the campaign again (with --seed)")
    mc.add_argument("--workers", type=int, help="worker processes of the embedded cluster (default: one per core)")
    mc.add_argument("--cluster", metavar="tcp://HOST:PORT",
                    help="run on this Dask scheduler and its workers (`dask scheduler`, `dask worker ADDRESS` on "
                         "each machine, every one with adpdock installed) instead of an embedded cluster")
    mc.add_argument("--bus", action="store_true",
                    help="fly each run as the flight software's processes on real Zenoh on its worker (own ports, "
                         "namespace and run folder): every scenario, bus and process faults included")
    mc.add_argument("--resume", metavar="CAMPAIGN_DIR",
                    help="finish a stopped campaign: fly only the runs its folder does not hold yet")
    mc.add_argument("--position-sigma", type=float, help="1σ per initial position axis, scenario units (default "
                                                         "5 %% of the initial range)")
    mc.add_argument("--velocity-sigma", type=float, help="1σ per initial velocity axis (default: 5 %% of the range "
                                                         "over the learning window)")
    mc.add_argument("--noise-scale", type=float, nargs=2, metavar=("LO", "HI"),
                    help="sensor σ is scaled by a uniform factor in [LO, HI] (default 0.5 2)")
    mc.add_argument("--disperse", choices=("around", "wide"), default="around",
                    help="around: the scenario's [[dispersion]], or seeds, initial state and sensor σ near its own "
                         "(default); wide: every run a different mission, start range 30–300 m, R over four "
                         "decades, disturbance 0.1–10×, sensor σ 1 mm–10 cm at 1–50 Hz (the rates that divide the "
                         "sample rate)")
    mc.add_argument("--json", action="store_true", help="print one JSON object and nothing else on stdout")
    mc.add_argument("--runs-dir", default="runs", help="where the campaign folder is written (default: runs)")
    mc.set_defaults(func=tools.montecarlo)
    schema = sub.add_parser("schema", help="print the JSON Schema of every bus message")
    schema.set_defaults(func=tools.schema)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    # Ctrl-C stops a run cleanly even when started from a shell that ignores SIGINT for what it runs in the
    # background (no job control): Python leaves an inherited "ignore" in place, and the run would go on.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ScenarioError as exc:
        sys.stderr.write(f"adpdock {args.command}: {exc}\n")
        return EXIT_USAGE
    except KeyboardInterrupt:
        sys.stderr.write(f"adpdock {args.command}: interrupted\n")
        return 130


if __name__ == "__main__":
    sys.exit(main())
