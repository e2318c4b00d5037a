"""The commands that fly the flight software: ``run`` (one vehicle or a fleet), ``faults``, ``report``; their
arguments checked into one-sentence usage errors."""

from __future__ import annotations

import argparse
import os
import re
import sys
import time
from collections.abc import Callable
from pathlib import Path

from deploy.commands.output import LiveLine, print_json
from deploy.scenario import ScenarioError, builtin_names, load_scenario
from deploy.security.roles import Keys


def run(args: argparse.Namespace) -> int:
    from bus_schema.messages import check_vehicle
    from deploy.run.launcher import compose_refusal, run_mission

    scenario = load_scenario(args.scenario)
    try:
        check_vehicle(args.vehicle)
    except ValueError as exc:
        raise ScenarioError(f"--vehicle: {exc}") from None
    if args.duration is not None and args.duration <= 0:
        raise ScenarioError("--duration must be a positive number of simulated seconds")
    if not 1 <= args.vehicles <= MAX_VEHICLES:
        raise ScenarioError(f"--vehicles must be a whole number from 1 to {MAX_VEHICLES}")
    refusal = compose_refusal(scenario, args.netns) if args.compose else None
    if refusal:
        raise ScenarioError(refusal)
    if args.vehicles > 1:
        return _run_fleet(args, scenario)
    if args.mavlink is not None:
        check_mavlink_url(args.mavlink)
    if args.foxglove is not None:
        foxglove_address(args.foxglove)
    if args.mavlink_passphrase_file:
        check_passphrase_file(args.mavlink_passphrase_file, args.mavlink)
    args.secure = args.secure or args.netns
    keys = secure_keys(args, Path(args.runs_dir) / f"keys-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}")
    summary = _launch(args, lambda progress: run_mission(
        scenario, duration_s=args.duration, realtime=args.realtime or None, vehicle=args.vehicle,
        runs_dir=Path(args.runs_dir), on_progress=progress, mavlink=args.mavlink, record=args.record, secure=keys,
        router=args.router, netns=args.netns, compose=args.compose,
        foxglove=foxglove_address(args.foxglove) if args.foxglove is not None else None,
        signing_passphrase_file=str(Path(args.mavlink_passphrase_file).resolve())
        if args.mavlink_passphrase_file else ""))
    if summary is None:
        return 1
    if args.json:
        print_json(summary)
    else:
        print_run_summary(summary)
    return 0


def _launch(args: argparse.Namespace, fly: Callable[[Callable[[str], None]], dict]) -> dict | None:
    """Fly (a run or a fleet) with a live line, then write each run's report unless --no-report. A run that could
    not be carried out is one line on stderr and None."""
    from deploy.run.processes import LaunchError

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
        from deploy.analysis.report import report_run

        for r in result.get("runs", [result]):  # a fleet's runs, or the one run
            line.update(f"writing the report of {Path(r['run_dir']).name}")
            r["report"] = str(report_run(Path(r["run_dir"])))
        line.close()
    return result


MAX_VEHICLES = 16  # five processes each: 80 processes is more than a small flight computer runs


def _run_fleet(args: argparse.Namespace, scenario) -> int:
    """``adpdock run --vehicles N``: N vehicles on one bus, each its own namespace (adpdock/<vehicle>-i/)."""
    from bus_schema.messages import check_vehicle
    from deploy.run.ground import latency_ms_text
    from deploy.run.launcher import fleet_ids, run_fleet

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
        realtime=args.realtime or None, record=args.record, compose=args.compose, on_progress=progress))
    if fleet is None:
        return 1
    if args.json:
        print_json(fleet)
        return 0
    print(f"adpdock run {scenario.name} --vehicles {fleet['vehicles']}: one bus, {fleet['wall_s']:.1f} s wall")
    for r in fleet["runs"]:
        docked = f"docked at {r['docked_at_s']:.1f} s" if r["docked"] else "not docked"
        print(f"  {Path(r['run_dir']).name}: {docked}, final mode {r['mode']}"
              + (f", report {r['report']}" if r.get("report") else ""))
    if "latency_ms_p99" in fleet:
        print(f"  measurement → command latency over every vehicle and step: p50 {latency_ms_text(fleet, 'p50')}, "
              f"p99 {latency_ms_text(fleet, 'p99')}; {fleet['deadline_misses']} deadline misses in {fleet['steps']} "
              "steps (each counted as its deadline)")
    print(f"  CPU per vehicle {fleet['cpu_s_per_vehicle']:.1f} s ({fleet['cpu_per_sim_s_per_vehicle']:.3f} s per "
          "simulated second)")
    return 0


def report(args: argparse.Namespace) -> int:
    from deploy.analysis.report import default_out, gains_table, load, write_report

    path = Path(args.path)
    data = load(path)
    html_path = write_report(data, Path(args.out) if args.out else default_out(path))
    table = gains_table(data)
    if args.json:
        print_json({"report": str(html_path), "figures": sorted(p.name for p in html_path.parent.glob("*.png")),
                     "gains": table})
        return 0
    print(f"adpdock report {data.scenario.name}: {html_path}")
    for name, row in table.items():
        rel = "not learned" if row["relative_error"] is None else f"{row['relative_error']:.2e} relative"
        print(f"  {name} against the oracle: {rel}")
    return 0


MAVLINK_URL = re.compile(r"^(udpout|udpin|udp|tcp|tcpin):[A-Za-z0-9.\-]+:(\d{1,5})$")


def foxglove_address(text: str) -> tuple[str, int]:
    """--foxglove HOST:PORT as (host, port); a usage error names what is wrong."""
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ScenarioError(f"--foxglove {text!r} is not HOST:PORT; give e.g. 127.0.0.1:8765 (Foxglove's default)")
    return host, int(port)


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


def safety_line(safety: dict | None) -> str:
    """The declared [safety] constraints as the run met them on the truth, in one line ("" if none declared)."""
    judged = (safety or {}).get("constraints")
    if not judged:
        return ""
    said = [f"{name} broken at {v['violated_steps']} steps from t = {v['first_violation_s']:.1f} s"
            if v["violated_steps"] else f"{name} held" for name, v in judged.items()]
    retreat = (f"retreat from t = {safety['retreat_at_s']:.1f} s" if safety.get("retreat_at_s") is not None
               else "no retreat")
    return (f"safety (filter {'on' if safety['enabled'] else 'off'}, abort monitor "
            f"{'on' if safety.get('abort_monitor') else 'off'}): {', '.join(said)}; "
            f"{safety['intervened_steps']} steps flown on a changed command; {retreat}")


def print_run_summary(r: dict) -> None:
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
    if said := safety_line(r.get("safety")):
        print(f"  {said}")
    for name in r["messages"]:
        bad = sum(r["invalid"][name].values())
        pid = r["pids"].get(name, "hosted")  # --compose: the flight services are nodes of one host process
        print(f"  {name:<15} pid {pid:<7} published {sum(r['messages'][name].values()):>7}, "
              f"invalid received {bad}")
    if r.get("mavlink"):
        link = r["mavlink"]
        sent = sum(v for k, v in link.items() if k.startswith("sent_"))
        heard = sum(v for k, v in link.items() if k.startswith("received_"))
        dropped = link.get("dropped_bad", 0) + link.get("dropped_unauthenticated", 0)
        print(f"  MAVLink: sent {sent}, received {heard}, dropped {dropped} (bad or unsigned); "
              f"log {Path(r['run_dir']) / 'mavlink.tlog'}")
    if r.get("foxglove") is not None:
        fx = r["foxglove"]
        print(f"  Foxglove: {fx['scene'].get('updates', 0)} scene updates served; {fx['skipped'].get('estimate', 0)} "
              f"estimate steps not taken in and {sum(fx['thinned'].values())} messages not sent on (thinned to its "
              "rate; the bus is not slowed)")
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


def faults(args: argparse.Namespace) -> int:
    """Fly each fault scenario and check its expectations; exit 1 if any fails."""
    from deploy.analysis.closed_loop import needs_bus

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
                from deploy.analysis.closed_loop import fly_mission

                r = fly_mission(s)
            else:
                from deploy.run.launcher import run_mission
                from deploy.run.processes import LaunchError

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
        print_json(results)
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


def secure_keys(args: argparse.Namespace, run_folder_keys: Path) -> Keys | None:
    """The credentials a --secure run uses, checked; None without --secure. Usage errors are ScenarioErrors."""
    from deploy.security.keys import KeysError, init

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
