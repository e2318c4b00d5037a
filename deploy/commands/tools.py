"""The commands beside a flight: ``learn`` one window, ``bench``, ``montecarlo``, ``keys init``, ``units``,
``schema``."""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path

import numpy as np

from deploy.commands.output import LiveLine, format_matrix, print_json
from deploy.scenario import ScenarioError, load_scenario, scenario_json


def print_learn_summary(report: dict) -> None:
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
    print(format_matrix(np.array(report["K"])))
    print("  learned L:")
    print(format_matrix(np.array(report["L"])))
    print("  oracle L*:")
    print(format_matrix(np.array(ref["L"])))
    err, rel = report["errors"], report["relative_errors"]
    print("  max |learned - oracle|:  " + ", ".join(f"{k} {err[k]:.2e} ({rel[k]:.2e} relative)" for k in err))
    print(f"  elapsed {report['elapsed_s']:.2f} s")


def learn(args: argparse.Namespace) -> int:
    from deploy.analysis.learn import learn  # imported here so that `adpdock --help` stays instant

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
        print_json(report)
    else:
        print_learn_summary(report)
    if not report["converged"]:
        sys.stderr.write(f"adpdock learn: warning: value iteration did not converge: {report['stop_reason']}\n")
    return 0


def bench(args: argparse.Namespace) -> int:
    from deploy.analysis.bench import SECTION, SECTIONS, markdown, render, run_bench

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
    long = [name for name in args.only or () if args.quick and not SECTION[name].in_quick]
    if long:
        raise ScenarioError(f"--only {long[0]} is not measured with --quick (it is long by nature); drop --quick")
    line = LiveLine(enabled=sys.stderr.isatty() and not args.json, delay_s=0.0)
    try:
        report = run_bench(args.quick, tuple(s for s in SECTIONS if not args.only or s in args.only),
                           on_progress=line.update)
    finally:
        line.close()
    if args.json:
        print_json(report)
    else:
        sys.stdout.write(markdown(report))
    return 0


CLUSTER_URL = re.compile(r"^(tcp|tls)://[A-Za-z0-9.\-\[\]:]+:\d{1,5}$")


def montecarlo(args: argparse.Namespace) -> int:
    import logging

    from deploy.analysis.engine import EngineError
    from deploy.analysis.montecarlo import Folder, fly, plan

    if args.cluster is not None:
        if not CLUSTER_URL.match(args.cluster):
            raise ScenarioError(f"--cluster {args.cluster!r} must be a Dask scheduler's address, tcp://HOST:PORT")
        if args.workers is not None:
            raise ScenarioError("--workers sizes the embedded cluster; a --cluster has its own workers: drop one")
    if args.workers is not None and args.workers < 1:
        raise ScenarioError("--workers must be a positive whole number")
    logging.getLogger("distributed").setLevel(logging.ERROR)  # a lost worker is reported here, not as a log line
    line = LiveLine(enabled=sys.stderr.isatty() and not args.json, delay_s=0.0)
    if args.resume is not None:
        given = [flag for flag, value in (
            ("a scenario", args.scenario), ("--runs", args.runs), ("--seed", args.seed), ("--run", args.run),
            ("--bus", args.bus or None), ("--position-sigma", args.position_sigma),
            ("--velocity-sigma", args.velocity_sigma), ("--noise-scale", args.noise_scale),
            ("--disperse", None if args.disperse == "around" else args.disperse)) if value is not None]
        if given:
            raise ScenarioError(f"--resume finishes the campaign its folder plans; drop {given[0]}")
        folder = Folder(Path(args.resume))
        folder.plan()  # a folder that is no campaign's is said before any engine starts
    else:
        if args.scenario is None:
            raise ScenarioError("give a scenario to campaign, or --resume CAMPAIGN_DIR")
        scenario = load_scenario(args.scenario)
        runs = 20 if args.runs is None else args.runs
        if runs < 1:
            raise ScenarioError("--runs must be a positive whole number")
        if args.run is not None and not args.run >= 0:
            raise ScenarioError("--run must be a run's index (0, 1, …) from campaign.json")
        spread = _spread(args, scenario)
        seed = 1 if args.seed is None else args.seed
        planned = plan(scenario, runs, seed, spread, only=args.run, bus=args.bus)
        stamp = f"{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
        out = Path(args.runs_dir) / f"montecarlo-{scenario.name}-{stamp}"
        folder = Folder(out)
        folder.write_plan(planned, scenario_json(scenario))
        if not args.json:
            print(f"adpdock montecarlo {scenario.name}: campaign folder {out} (resume a stopped campaign with "
                  f"adpdock montecarlo --resume {out})", flush=True)
    try:
        report = fly(folder, workers=args.workers, cluster=args.cluster, on_progress=lambda p: line.update(p.text()))
    except EngineError as exc:
        line.close()
        sys.stderr.write(f"adpdock montecarlo: {exc}\n")
        return 1
    except KeyboardInterrupt:
        line.close()
        sys.stderr.write(f"adpdock montecarlo: interrupted; the runs finished are kept in {folder.path}: finish "
                         f"the campaign with adpdock montecarlo --resume {folder.path}\n")
        return 130
    finally:
        line.close()
    if args.json:
        print_json(report)
        return 0
    print_campaign(report)
    return 0


def _spread(args: argparse.Namespace, scenario):
    """The campaign's spread: --disperse wide, else the scenario's [[dispersion]], else the default around its
    start (shaped by --position-sigma, --velocity-sigma, --noise-scale)."""
    from deploy.analysis.montecarlo import Wide, around

    shaping = [flag for flag, value in (("--position-sigma", args.position_sigma),
                                        ("--velocity-sigma", args.velocity_sigma),
                                        ("--noise-scale", args.noise_scale)) if value is not None]
    if args.disperse == "wide":
        if shaping:
            raise ScenarioError(f"--disperse wide draws the start, R, disturbance and sensor itself; drop {shaping[0]}")
        return Wide()
    if scenario.dispersion:
        if shaping:
            raise ScenarioError(f"scenario {scenario.name} declares its [[dispersion]]; drop {shaping[0]} (or change "
                                "the scenario's tables)")
        return scenario.dispersion
    if args.noise_scale is not None and not 0 <= args.noise_scale[0] <= args.noise_scale[1]:
        raise ScenarioError("--noise-scale LO HI needs 0 <= LO <= HI")
    if any(v is not None and v < 0 for v in (args.position_sigma, args.velocity_sigma)):
        raise ScenarioError("--position-sigma and --velocity-sigma must not be negative")
    return around(scenario, args.position_sigma, args.velocity_sigma,
                  tuple(args.noise_scale) if args.noise_scale is not None else (0.5, 2.0))


def print_campaign(report: dict) -> None:
    from deploy.analysis.montecarlo import FIGURE, LEARNED_WITHIN, STATISTICS, TABLE

    n, ok = report["count"], sum(bool(r["success"]) for r in report["runs"])
    lo, hi = report["success_ci95"]
    engine = report["engine"]
    where = "an embedded cluster" if engine["cluster"] == "local" else f"the cluster at {engine['cluster']}"
    print(f"adpdock montecarlo {report['scenario']}: {n} run{'s' if n > 1 else ''}"
          f"{' on the bus' if report['bus'] else ''} over {where} ({engine['workers']} workers), "
          f"{report['wall_s']:.1f} s this session, seed {report['seed']}")
    print(f"  success (docked, expectations met): {100 * report['success_rate']:.1f} % ({ok} of {n}; 95 % "
          f"interval {100 * lo:.1f}–{100 * hi:.1f} %)")
    print(f"  learned within {100 * LEARNED_WITHIN:g} % and docked: {100 * report['learned_and_docked_rate']:.1f} %")
    for cause, count in report["failures"].items():
        print(f"    {count} × {cause}")
    print(f"  {'statistic':<16} {'median':>10} {'p95':>10}")
    for name in STATISTICS:
        st = report[name]
        cells = ["—" if st[k] is None else f"{st[k]:.3g}" for k in ("median", "p95")]
        print(f"  {name:<16} {cells[0]:>10} {cells[1]:>10}   (of {st['defined_in']} runs)")
    if report["workers_lost"]:
        print(f"  {report['workers_lost']} worker{'s' if report['workers_lost'] > 1 else ''} lost; runs "
              f"{', '.join(map(str, report['rescheduled']))} rescheduled (each reported once)")
    print(f"  {report['folder']}: campaign.json (every run's seed and dispersion), {TABLE}, {FIGURE}; fly run I "
          f"alone again with adpdock montecarlo {report['scenario']} --seed {report['seed']} --run I")


def keys_init(args: argparse.Namespace) -> int:
    from deploy.security.keys import KeysError, init

    try:
        keys = init(Path(args.dir), tls=args.tls)
    except KeysError as exc:
        raise ScenarioError(str(exc)) from None
    made = sorted(p.name for p in keys.root.iterdir())
    print(f"adpdock keys init: {len(made)} files in {keys.root} (mode 0600): {', '.join(made)}")
    return 0


def units(args: argparse.Namespace) -> int:
    from deploy.run.units import render

    written = render(Path(args.dir), args.python)
    print(f"adpdock units: {len(written)} files in {args.dir}: {', '.join(p.name for p in written)}")
    return 0


def schema(args: argparse.Namespace) -> int:
    from bus_schema.messages import json_schema

    json.dump(json_schema(), sys.stdout, indent=1)
    sys.stdout.write("\n")
    return 0
