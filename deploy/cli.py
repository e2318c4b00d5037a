"""The ``adpdock`` command.

Usage errors and scenarios that cannot run end in one line on stderr and exit code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from typing import NoReturn

import numpy as np

from deploy.scenario import ScenarioError, builtin_names, load_scenario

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
        if self.shown:
            sys.stderr.write("\r\033[K")
            sys.stderr.flush()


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
        line.update(f"learning: {evaluations}/{scenario.max_evaluations} evaluations, |ΔP|/ε = {residual:.3g}")

    try:
        outcome = learn(scenario, callback=progress, on_stage=line.update)
    finally:
        line.close()
    report = outcome.as_json()
    if args.json:
        json.dump(report, sys.stdout)
        sys.stdout.write("\n")
    else:
        _print_summary(report)
    if not report["converged"]:
        sys.stderr.write(f"adpdock learn: warning: value iteration did not converge: {report['stop_reason']}\n")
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
    return parser


def main(argv: Sequence[str] | None = None) -> int:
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
