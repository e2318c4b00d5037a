"""The ``adpdock`` command.

Usage errors and scenarios that cannot run end in one line on stderr and exit code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NoReturn

import numpy as np

from deploy.scenario import ScenarioError, builtin_names, load_scenario
from deploy.security import Keys

DEFAULT_MAVLINK_URL = "udpout:127.0.0.1:14550"  # where ground tools listen

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    """argparse that reports a usage error in one line naming the fix."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: {message} (see {self.prog} --help)\n")


class LiveLine:
    """A single status line on a terminal's stderr, shown only once a command has run for a second."""

    def __init__(self, enabled: bool, delay_s: float = 1.0) -> None:
        self.enabled = enabled
        self.start = time.monotonic()
        self.delay_s = delay_s
        self.last = 0.0
        self.shown = False

    def update(self, text: str) -> None:
        now = time.monotonic()
        if not self.enabled or now - self.start < self.delay_s or now - self.last < 0.1:
            return
        self.last = now
        self.shown = True
        sys.stderr.write(f"\r\033[K{text}")
        sys.stderr.flush()

    def close(self) -> None:
        """Clear the line; calling it again does nothing."""
        if self.shown:
            self.shown = False
            sys.stderr.write("\r\033[K")
            sys.stderr.flush()


def _print_json(obj: object) -> None:
    """--json: one JSON document and nothing else on stdout."""
    json.dump(obj, sys.stdout)
    sys.stdout.write("\n")


def _format_matrix(M: np.ndarray, indent: str = "    ") -> str:
    return "\n".join(indent + " ".join(f"{x:+.6f}" for x in row) for row in M)


def _print_summary(report: dict) -> None:
    ref = report["reference"]
    ok = "converged" if report["converged"] else "NOT CONVERGED"
    print(f"adpdock learn {report['scenario']}: {report['algorithm']} with the {report['step']} step, {ok}")
    print(f"  {report['stop_reason']}")
    print(f"  iterations {report['iterations']}, evaluations {report['evaluations']}, resets {report['resets']}"
          + (f", policy-iteration steps {report['pi_iterations']}" if report["pi_iterations"] is not None else ""))
    print(f"  rank condition: {report['rank']} of {report['rank_required']} required, over {report['intervals']} "
          "intervals")
    mb = ref["model_based_vi"]
    print(f"  model-based VI (Algorithm 1, same step): {mb['evaluations']} evaluations, "
          f"{'converged' if mb['converged'] else 'not converged'}")
    print("  learned K:")
    print(_format_matrix(np.array(report["K"])))
    print("  learned L:")
    print(_format_matrix(np.array(report["L"])))
    print("  oracle L*:")
    print(_format_matrix(np.array(ref["L"])))
    err, rel = report["errors"], report["relative_errors"]
    print("  max |learned - oracle|:  " + ", ".join(f"{k} {err[k]:.2e} ({rel[k]:.2e} relative)" for k in err))
    print(f"  elapsed {report['elapsed_s']:.2f} s")


def _cmd_learn(args: argparse.Namespace) -> int:
    from deploy.learn import learn  # imported here so that `adpdock --help` stays instant

    scenario = load_scenario(args.scenario)
    line = LiveLine(enabled=sys.stderr.isatty())

    def progress(evaluations: int, _P: np.ndarray, residual: float) -> None:
        line.update(f"learning: {evaluations}/{scenario.learning.max_evaluations} evaluations, |ΔP|/ε = {residual:.3g}")

    try:
        outcome = learn(scenario, callback=progress, on_stage=line.update)
    finally:
        line.close()
    report = outcome.as_json()
    if args.json:
        _print_json(report)
    else:
        _print_summary(report)
    if not report["converged"]:
        sys.stderr.write(f"adpdock learn: warning: value iteration did not converge: {report['stop_reason']}\n")
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from bus_schema.messages import check_vehicle
    from deploy.launcher import run_mission

    scenario = load_scenario(args.scenario)
    try:
        check_vehicle(args.vehicle)
    except ValueError as exc:
        raise ScenarioError(f"--vehicle: {exc}") from None
    if args.duration is not None and args.duration <= 0:
        raise ScenarioError("--duration must be a positive number of simulated seconds")
    if not 1 <= args.vehicles <= MAX_VEHICLES:
        raise ScenarioError(f"--vehicles must be a whole number from 1 to {MAX_VEHICLES}")
    if args.vehicles > 1:
        return _run_fleet(args, scenario)
    if args.mavlink is not None:
        check_mavlink_url(args.mavlink)
    if args.mavlink_passphrase_file:
        check_passphrase_file(args.mavlink_passphrase_file, args.mavlink)
    args.secure = args.secure or args.netns
    keys = secure_keys(args, Path(args.runs_dir) / f"keys-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}")
    summary = _launch(args, lambda progress: run_mission(
        scenario, duration_s=args.duration, realtime=args.realtime or None, vehicle=args.vehicle,
        runs_dir=Path(args.runs_dir), on_progress=progress, mavlink=args.mavlink, record=args.record, secure=keys,
        router=args.router, netns=args.netns,
        signing_passphrase_file=str(Path(args.mavlink_passphrase_file).resolve())
        if args.mavlink_passphrase_file else ""))
    if summary is None:
        return 1
    if args.json:
        _print_json(summary)
    else:
        _print_run_summary(summary)
    return 0


def _launch(args: argparse.Namespace, fly: Callable[[Callable[[str], None]], dict]) -> dict | None:
    """Fly (a run or a fleet) with a live line, then write each run's report unless --no-report. A run that could
    not be carried out is one line on stderr and None."""
    from deploy.launcher import LaunchError

    line = LiveLine(enabled=sys.stderr.isatty() and not args.json, delay_s=0.0)
    try:
        result = fly(line.update)
    except LaunchError as exc:
        line.close()  # before the message, so the live line does not overwrite it
        sys.stderr.write(f"adpdock run: {exc}\n")
        return None
    finally:
        line.close()
    if not args.no_report:
        from deploy.report import report_run

        for r in result.get("runs", [result]):  # a fleet's runs, or the one run
            line.update(f"writing the report of {Path(r['run_dir']).name}")
            r["report"] = str(report_run(Path(r["run_dir"])))
        line.close()
    return result


MAX_VEHICLES = 16  # five processes each: 80 processes is more than a small flight computer runs


def _run_fleet(args: argparse.Namespace, scenario) -> int:
    """``adpdock run --vehicles N``: N vehicles on one bus, each its own namespace (adpdock/<vehicle>-i/)."""
    from bus_schema.messages import check_vehicle
    from deploy.launcher import fleet_ids, run_fleet

    alone = [flag for flag, on in (("--mavlink", args.mavlink is not None), ("--secure", args.secure),
                                   ("--netns", args.netns), ("--router", args.router)) if on]
    if alone:
        raise ScenarioError(f"{alone[0]} flies one vehicle; drop it or --vehicles")
    try:
        check_vehicle(fleet_ids(args.vehicle, args.vehicles)[-1])
    except ValueError as exc:
        raise ScenarioError(f"--vehicle {args.vehicle!r} is too long a prefix for {args.vehicles} vehicles ({exc})") \
            from None
    fleet = _launch(args, lambda progress: run_fleet(
        scenario, args.vehicles, vehicle=args.vehicle, runs_dir=Path(args.runs_dir), duration_s=args.duration,
        realtime=args.realtime or None, record=args.record, on_progress=progress))
    if fleet is None:
        return 1
    if args.json:
        _print_json(fleet)
        return 0
    print(f"adpdock run {scenario.name} --vehicles {fleet['vehicles']}: one bus, {fleet['wall_s']:.1f} s wall")
    for r in fleet["runs"]:
        docked = f"docked at {r['docked_at_s']:.1f} s" if r["docked"] else "not docked"
        print(f"  {Path(r['run_dir']).name}: {docked}, final mode {r['mode']}"
              + (f", report {r['report']}" if r.get("report") else ""))
    if "latency_ms_p99" in fleet:
        print(f"  measurement → command latency over every vehicle: p50 {fleet['latency_ms_p50']:.3f} ms, "
              f"p99 {fleet['latency_ms_p99']:.3f} ms; {fleet['deadline_misses']} deadline misses in {fleet['steps']} "
              "steps")
    print(f"  CPU per vehicle {fleet['cpu_s_per_vehicle']:.1f} s ({fleet['cpu_per_sim_s_per_vehicle']:.3f} s per "
          "simulated second)")
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from deploy.report import default_out, gains_table, load, write_report

    path = Path(args.path)
    data = load(path)
    html_path = write_report(data, Path(args.out) if args.out else default_out(path))
    table = gains_table(data)
    if args.json:
        _print_json({"report": str(html_path), "figures": sorted(p.name for p in html_path.parent.glob("*.png")),
                     "gains": table})
        return 0
    print(f"adpdock report {data.scenario.name}: {html_path}")
    for name, row in table.items():
        rel = "not learned" if row["relative_error"] is None else f"{row['relative_error']:.2e} relative"
        print(f"  {name} against the oracle: {rel}")
    return 0


MAVLINK_URL = re.compile(r"^(udpout|udpin|udp|tcp|tcpin):[A-Za-z0-9.\-]+:(\d{1,5})$")


def check_mavlink_url(url: str) -> None:
    """A MAVLink link adpdock can open: udpout/udpin/tcp/tcpin:HOST:PORT or a serial device (/dev/…[,baud])."""
    m = MAVLINK_URL.match(url)
    if url.startswith("/dev/") or (m and 0 < int(m.group(2)) < 65536):
        return
    raise ScenarioError(f"--mavlink {url!r} is not a link; give udpout:HOST:PORT (the ground tool listens there, "
                        "e.g. udpout:127.0.0.1:14550), udpin:HOST:PORT, tcp:HOST:PORT or a serial device")


def check_passphrase_file(path: str, url: str | None) -> None:
    if url is None:
        raise ScenarioError("--mavlink-passphrase-file signs the MAVLink link; add --mavlink as well")
    try:
        text = Path(path).read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"--mavlink-passphrase-file {path}: cannot read it ({exc})") from None
    if not text:
        raise ScenarioError(f"--mavlink-passphrase-file {path} is empty; write the signing passphrase in it")


def _print_run_summary(r: dict) -> None:
    print(f"adpdock run {r['scenario']}: {r['sim_s']:g} s simulated in {r['wall_s']:.1f} s wall "
          f"(start-up {r['startup_s']:.1f} s), final mode {r['mode']}")
    if r["K"] is None:
        print("  no gains were learned")
    else:
        rel = r["relative_errors"]
        print(f"  learned gains vs the oracle: K {rel['K']:.2e}, L {rel['L']:.2e} relative")
    docked = f"docked at t = {r['docked_at_s']:.1f} s" if r["docked"] else "NOT docked"
    print(f"  {docked}; final tracking error {r['final_tracking_error']:.4g}, relative speed "
          f"{r['final_relative_speed']:.3g}, delta-v {r['delta_v']:.4g}")
    for name in r["messages"]:
        bad = sum(r["invalid"][name].values())
        print(f"  {name:<14} pid {r['pids'][name]:<7} published {sum(r['messages'][name].values()):>7}, "
              f"invalid received {bad}")
    if r.get("mavlink"):
        link = r["mavlink"]
        sent = sum(v for k, v in link.items() if k.startswith("sent_"))
        heard = sum(v for k, v in link.items() if k.startswith("received_"))
        dropped = link.get("dropped_bad", 0) + link.get("dropped_unauthenticated", 0)
        print(f"  MAVLink: sent {sent}, received {heard}, dropped {dropped} (bad or unsigned); "
              f"log {Path(r['run_dir']) / 'mavlink.tlog'}")
    for name, restarts in r["restarts"].items():
        for x in restarts:
            print(f"  restarted {name} at t = {x['at_s']:.2f} s: {x['reason']} (new pid {x['pid']})")
    for name, tables in r["bus_faults"].items():
        print(f"  bus faults on {name}'s messages: " + ", ".join(
            f"{what} {n} on {stream}" for what, streams in tables.items() for stream, n in streams.items()))
    if r["resent"]:
        print(f"  lockstep steps sent again (a command came late): {r['resent'].get('sensor', 0)}")
    for event in r["events"]:
        print(f"  event: {event}")
    print(f"  run folder: {r['run_dir']}")
    if r.get("report"):
        print(f"  report: {r['report']}")


def _cmd_faults(args: argparse.Namespace) -> int:
    """Fly each fault scenario and check its expectations; exit 1 if any fails."""
    from deploy.closed_loop import needs_bus

    names = args.scenarios or [n for n in builtin_names() if n.startswith("fault-")]
    scenarios = [load_scenario(n) for n in names]  # every one validated before the first flies
    for s in scenarios:
        if not s.expectations:
            raise ScenarioError(f"scenario {s.name} declares no [[expect]]; add what the run must show")
        if args.in_process and args.scenarios and needs_bus(s):
            raise ScenarioError(f"scenario {s.name} injects {needs_bus(s)}, which needs the services on the bus; "
                                "drop --in-process")
    skipped = [s.name for s in scenarios if args.in_process and needs_bus(s)]
    scenarios = [s for s in scenarios if s.name not in skipped]
    line = LiveLine(enabled=sys.stderr.isatty() and not args.json, delay_s=0.0)
    results = []
    try:
        for i, s in enumerate(scenarios):
            line.update(f"[{i + 1}/{len(scenarios)}] {s.name}")
            if args.in_process:
                from deploy.closed_loop import fly_mission

                r = fly_mission(s)
            else:
                from deploy.launcher import LaunchError, run_mission

                try:
                    r = run_mission(s, runs_dir=Path(args.runs_dir), on_progress=lambda text, i=i, s=s: line.update(
                        f"[{i + 1}/{len(scenarios)}] {s.name}: {text}"))
                except LaunchError as exc:  # a run that could not finish fails its scenario; the suite goes on
                    r = {"faults": [f.kind for f in s.faults], "passed": False, "messages": None, "recorded": None,
                         "expectations": [{"name": "the run completes", "passed": False, "observed": str(exc)}]}
            results.append({"scenario": s.name, "kind": ", ".join(r["faults"]) or "none", "passed": r["passed"],
                            "expectations": r["expectations"],
                            # per service and stream; None in-process (no bus) and, for recorded, without --record
                            "published": r.get("messages"), "recorded": r.get("recorded")})
    finally:
        line.close()
    if args.json:
        _print_json(results)
    else:
        width = max(len(r["scenario"]) for r in results)
        kinds = max(len(r["kind"]) for r in results)
        for r in results:
            print(f"{r['scenario']:<{width}}  {r['kind']:<{kinds}}  {'PASS' if r['passed'] else 'FAIL'}")
            for e in r["expectations"]:
                print(f"{'':<{width}}    {'ok  ' if e['passed'] else 'FAIL'} {e['name']}: {e['observed']}")
        failed = sum(not r["passed"] for r in results)
        print(f"{len(results) - failed} of {len(results)} fault scenarios passed"
              + (f"; {len(skipped)} skipped, they need the bus: {', '.join(skipped)}" if skipped else ""))
    return 0 if all(r["passed"] for r in results) else 1


def _cmd_bench(args: argparse.Namespace) -> int:
    from deploy.bench import SECTIONS, markdown, render, run_bench

    if args.render:
        try:
            report = json.loads(Path(args.render).read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ScenarioError(f"--render {args.render}: cannot read it as JSON ({exc}); give the file adpdock "
                                "bench --json wrote") from None
        if not isinstance(report, dict) or "machine" not in report or not set(report) & set(SECTIONS):
            raise ScenarioError(f"--render {args.render} is not the output of adpdock bench --json")
        try:
            written = render(report, Path(args.out))
        except (KeyError, TypeError) as exc:
            raise ScenarioError(f"--render {args.render}: a section lacks {exc}; it was written by another version "
                                "of adpdock bench, measure again") from None
        print(f"adpdock bench: wrote {', '.join(str(p) for p in written)}")
        return 0
    unknown = [name for name in args.only or () if name not in SECTIONS]
    if unknown:
        raise ScenarioError(f"--only {unknown[0]} is no section; choose from {', '.join(SECTIONS)}")
    line = LiveLine(enabled=sys.stderr.isatty() and not args.json, delay_s=0.0)
    try:
        report = run_bench(args.quick, tuple(s for s in SECTIONS if not args.only or s in args.only),
                           on_progress=line.update)
    finally:
        line.close()
    if args.json:
        _print_json(report)
    else:
        sys.stdout.write(markdown(report))
    return 0


def _cmd_montecarlo(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from deploy.montecarlo import STATISTICS, campaign, default_spread

    scenario = load_scenario(args.scenario)
    if args.runs < 1:
        raise ScenarioError("--runs must be a positive whole number")
    if args.run is not None and not args.run >= 0:
        raise ScenarioError("--run must be a run's index (0, 1, …) from campaign.json")
    if args.workers is not None and args.workers < 1:
        raise ScenarioError("--workers must be a positive whole number")
    spread = default_spread(scenario)
    if args.position_sigma is not None:
        spread = replace(spread, position_sigma=args.position_sigma)
    if args.velocity_sigma is not None:
        spread = replace(spread, velocity_sigma=args.velocity_sigma)
    if args.noise_scale is not None:
        lo, hi = args.noise_scale
        if not 0 <= lo <= hi:
            raise ScenarioError("--noise-scale LO HI needs 0 <= LO <= HI")
        spread = replace(spread, noise_scale=(lo, hi))
    if spread.position_sigma < 0 or spread.velocity_sigma < 0:
        raise ScenarioError("--position-sigma and --velocity-sigma must not be negative")
    stamp = f"{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
    line = LiveLine(enabled=sys.stderr.isatty() and not args.json, delay_s=0.0)
    try:
        report = campaign(scenario, args.runs, args.seed, spread, only=args.run, workers=args.workers,
                          out_dir=Path(args.runs_dir) / f"montecarlo-{scenario.name}-{stamp}", on_progress=line.update)
    finally:
        line.close()
    if args.json:
        _print_json(report)
        return 0
    ok = sum(r["success"] for r in report["runs"])
    print(f"adpdock montecarlo {scenario.name}: {report['count']} run{'s' if report['count'] > 1 else ''} over "
          f"{report['workers']} workers in {report['wall_s']:.1f} s, seed {report['seed']}")
    print(f"  success (docked, expectations met): {100 * report['success_rate']:.0f} % ({ok} of {report['count']})")
    print(f"  {'statistic':<12} {'median':>10} {'p95':>10}")
    for name in STATISTICS:
        st = report[name]
        cells = ["—" if st[k] is None else f"{st[k]:.3g}" for k in ("median", "p95")]
        print(f"  {name:<12} {cells[0]:>10} {cells[1]:>10}   (of {st['defined_in']} runs)")
    print(f"  every run's seed and dispersion: {report['folder']}/campaign.json; fly run I alone again with "
          f"adpdock montecarlo {args.scenario} --seed {report['seed']} --run I")
    return 0


def _cmd_keys_init(args: argparse.Namespace) -> int:
    from deploy.keys import KeysError, init

    try:
        keys = init(Path(args.dir), tls=args.tls)
    except KeysError as exc:
        raise ScenarioError(str(exc)) from None
    made = sorted(p.name for p in keys.root.iterdir())
    print(f"adpdock keys init: {len(made)} files in {keys.root} (mode 0600): {', '.join(made)}")
    return 0


def secure_keys(args: argparse.Namespace, run_folder_keys: Path) -> Keys | None:
    """The credentials a --secure run uses, checked; None without --secure. Usage errors are ScenarioErrors."""
    from deploy.keys import KeysError, init

    if not args.secure:
        if args.keys or args.tls or args.router:
            raise ScenarioError("--keys, --tls and --router go with --secure; add --secure")
        return None
    if args.router and not re.match(r"^(tcp|tls)/[A-Za-z0-9.\-]+:\d{1,5}$", args.router):
        raise ScenarioError(f"--router {args.router!r} is not an endpoint like tcp/127.0.0.1:7447 or "
                            "tls/127.0.0.1:7447")
    if args.router and args.router.startswith("tls/") != args.tls:
        raise ScenarioError("--router must be a tls/ endpoint with --tls, and a tcp/ one without it")
    if args.keys:
        keys = Keys(Path(args.keys))
        if not keys.dictionary.exists():
            raise ScenarioError(f"--keys {args.keys} holds no credentials; make them with adpdock keys init "
                                f"{args.keys}{' --tls' if args.tls else ''}")
        if args.tls and not keys.tls:
            raise ScenarioError(f"--keys {args.keys} holds no certificates; make them with adpdock keys init DIR --tls")
        return keys
    try:
        return init(run_folder_keys, tls=args.tls)
    except KeysError as exc:
        raise ScenarioError(f"--secure: {exc}") from None


def _cmd_units(args: argparse.Namespace) -> int:
    from deploy.units import render

    written = render(Path(args.dir), args.python)
    print(f"adpdock units: {len(written)} files in {args.dir}: {', '.join(p.name for p in written)}")
    return 0


def _cmd_schema(args: argparse.Namespace) -> int:
    from bus_schema.messages import json_schema

    json.dump(json_schema(), sys.stdout, indent=1)
    sys.stdout.write("\n")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="adpdock", description="Autonomous docking flight software that learns its own "
                                                 "optimal controller from data.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    learn = sub.add_parser("learn", help="simulate a learning window in-process, learn K and L, compare with "
                                         "the oracle")
    learn.add_argument("scenario", help=f"a built-in scenario ({', '.join(builtin_names())}) or a .toml path")
    learn.add_argument("--json", action="store_true", help="print one JSON object and nothing else on stdout")
    learn.set_defaults(func=_cmd_learn)
    run = sub.add_parser("run", help="fly the scenario with every service as its own process over Zenoh")
    run.add_argument("scenario", help=f"a built-in scenario ({', '.join(builtin_names())}) or a .toml path")
    run.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    run.add_argument("--realtime", action="store_true", help="pace the plant by the wall clock (HIL mode)")
    run.add_argument("--duration", type=float, help="simulated seconds to fly (default: the scenario's run.duration_s)")
    run.add_argument("--vehicle", default="deputy", help="vehicle id; every key is adpdock/<vehicle>/…")
    run.add_argument("--vehicles", type=int, default=1, metavar="N",
                     help="fly N vehicles at once on one bus, ids <vehicle>-1 … <vehicle>-N, each with its own "
                          "processes and run folder")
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
                          "checks every message against the access-control list (deploy/security.py)")
    run.add_argument("--keys", metavar="DIR", help="--secure: the credentials of `adpdock keys init DIR` (default: "
                                                   "fresh ones in the runs folder)")
    run.add_argument("--tls", action="store_true", help="--secure: mutual TLS between every process and the router")
    run.add_argument("--router", metavar="ENDPOINT",
                     help="--secure: where the router listens (default tcp/127.0.0.1 or tls/127.0.0.1 on a free port)")
    run.add_argument("--netns", action="store_true",
                     help="every service on a host of its own: a network namespace reaching the router over a veth "
                          "pair (needs root or CAP_NET_ADMIN; implies --secure)")
    run.add_argument("--no-report", action="store_true",
                     help="skip the report (figures and report.html in the run folder) written after the run")
    run.set_defaults(func=_cmd_run)
    report = sub.add_parser("report", help="figures and one HTML page from a run folder or an MCAP recording")
    report.add_argument("path", help="a run folder of adpdock run, or a recording.mcap of adpdock run --record")
    report.add_argument("--out", metavar="DIR", help="where to write (default: <run folder>/report, or "
                                                     "<recording>-report beside a recording)")
    report.add_argument("--json", action="store_true", help="print one JSON object and nothing else on stdout")
    report.set_defaults(func=_cmd_report)
    keys = sub.add_parser("keys", help="credentials for --secure runs")
    keys_sub = keys.add_subparsers(dest="keys_command", required=True, parser_class=_Parser)
    keys_init = keys_sub.add_parser("init", help="make a password per process (and with --tls a CA and a certificate "
                                                 "per process), each file mode 0600")
    keys_init.add_argument("dir", help="an empty or new folder")
    keys_init.add_argument("--tls", action="store_true", help="also a CA and per-process certificates (openssl)")
    keys_init.set_defaults(func=_cmd_keys_init)
    units = sub.add_parser("units", help="write systemd unit templates (adpdock-<service>@.service, instance = "
                                         "vehicle id) for this checkout into DIR")
    units.add_argument("dir", help="where to write them (then copy to /etc/systemd/system)")
    units.add_argument("--python", default=sys.executable, help="the interpreter the units run (default: this one)")
    units.set_defaults(func=_cmd_units)
    faults = sub.add_parser("faults", help="fly fault scenarios and check the expected responses (exit 1 on a "
                                           "failure)")
    faults.add_argument("scenarios", nargs="*", metavar="SCENARIO",
                        help="fault scenarios (default: every built-in fault-* scenario) or .toml paths")
    faults.add_argument("--json", action="store_true", help="print one JSON list and nothing else on stdout")
    faults.add_argument("--in-process", action="store_true",
                        help="fly the same cores in one process (a quick check; the default flies every service "
                             "as its own process over Zenoh)")
    faults.add_argument("--runs-dir", default="runs", help="where run folders are written (default: runs)")
    faults.set_defaults(func=_cmd_faults)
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
    bench.set_defaults(func=_cmd_bench)
    mc = sub.add_parser("montecarlo", help="fly a scenario many times, dispersed (seeds, initial state, sensor "
                                           "noise), in-process over every core; statistics and every run saved")
    mc.add_argument("scenario", help=f"a built-in scenario ({', '.join(builtin_names())}) or a .toml path")
    mc.add_argument("--runs", type=int, default=20, help="how many runs (default 20)")
    mc.add_argument("--seed", type=int, default=1, help="the campaign seed: run i's dispersion comes from it and i")
    mc.add_argument("--run", type=int, metavar="I", help="fly only run I of the campaign again (with --seed)")
    mc.add_argument("--workers", type=int, help="worker processes (default: one per core)")
    mc.add_argument("--position-sigma", type=float, help="1σ per initial position axis, scenario units (default "
                                                         "5 %% of the initial range)")
    mc.add_argument("--velocity-sigma", type=float, help="1σ per initial velocity axis (default: 5 %% of the range "
                                                         "over the learning window)")
    mc.add_argument("--noise-scale", type=float, nargs=2, metavar=("LO", "HI"),
                    help="sensor σ is scaled by a uniform factor in [LO, HI] (default 0.5 2)")
    mc.add_argument("--json", action="store_true", help="print one JSON object and nothing else on stdout")
    mc.add_argument("--runs-dir", default="runs", help="where the campaign folder is written (default: runs)")
    mc.set_defaults(func=_cmd_montecarlo)
    schema = sub.add_parser("schema", help="print the JSON Schema of every bus message")
    schema.set_defaults(func=_cmd_schema)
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
