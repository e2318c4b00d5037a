"""The commands beside a flight: ``learn`` one window, ``bench``, ``montecarlo``, ``keys init``, ``units``,
``schema``."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from deploy.commands.output import LiveLine, format_matrix, print_json
from deploy.scenario import ScenarioError, load_scenario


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


def montecarlo(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from deploy.analysis.montecarlo import LEARNED_WITHIN, STATISTICS, Wide, campaign, default_spread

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
    if args.disperse == "wide":
        if any(v is not None for v in (args.position_sigma, args.velocity_sigma, args.noise_scale)):
            raise ScenarioError("--disperse wide draws the start, R, disturbance and sensor itself; drop "
                                "--position-sigma, --velocity-sigma and --noise-scale")
        spread = Wide()
    stamp = f"{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
    line = LiveLine(enabled=sys.stderr.isatty() and not args.json, delay_s=0.0)
    try:
        report = campaign(scenario, args.runs, args.seed, spread, only=args.run, workers=args.workers,
                          out_dir=Path(args.runs_dir) / f"montecarlo-{scenario.name}-{stamp}", on_progress=line.update)
    finally:
        line.close()
    if args.json:
        print_json(report)
        return 0
    ok = sum(r["success"] for r in report["runs"])
    print(f"adpdock montecarlo {scenario.name}: {report['count']} run{'s' if report['count'] > 1 else ''} over "
          f"{report['workers']} workers in {report['wall_s']:.1f} s, seed {report['seed']}")
    print(f"  success (docked, expectations met): {100 * report['success_rate']:.0f} % ({ok} of {report['count']})")
    print(f"  learned within {100 * LEARNED_WITHIN:g} % and docked: {100 * report['learned_and_docked_rate']:.0f} %")
    for cause, count in report["failures"].items():
        print(f"    {count} × {cause}")
    print(f"  {'statistic':<12} {'median':>10} {'p95':>10}")
    for name in STATISTICS:
        st = report[name]
        cells = ["—" if st[k] is None else f"{st[k]:.3g}" for k in ("median", "p95")]
        print(f"  {name:<12} {cells[0]:>10} {cells[1]:>10}   (of {st['defined_in']} runs)")
    print(f"  every run's seed and dispersion: {report['folder']}/campaign.json; fly run I alone again with "
          f"adpdock montecarlo {args.scenario} --seed {report['seed']}"
          f"{' --disperse wide' if args.disperse == 'wide' else ''} --run I")
    return 0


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
