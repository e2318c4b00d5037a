"""The consistency section: how much of the estimator's error its own 3σ holds, on the built-in nominal scenarios,
the plant changes and two sensor faults, each flown in-process twice in the same run: with the estimator's fading
and noise estimate (the default) and without them (the baseline: the filter as it was, its model and its sensor's
declared σ trusted however wrong)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from deploy.analysis.bench.common import Say, Section, Sizes, fmt, table, target
from deploy.analysis.bench.fidelity import worst
from deploy.analysis.closed_loop import fly_mission
from deploy.scenario import Scenario, derive, load_scenario
from services.estimator.core import FADED

WITHIN = 0.99  # issue 15: at least 99 % of the estimation errors inside the estimator's 3σ, every built-in


def _flight(s: Scenario) -> dict[str, Any]:
    r = fly_mission(s)
    faded = next((e for e in r["events"] if FADED in e), None)
    return {"within_3sigma": r["estimator"]["within_3sigma"], "docked": r["docked"], "passed": r["passed"],
            "learned": worst(r["fidelity"].get("learned")),
            "faded_at_s": None if faded is None else float(faded.split("t = ", 1)[1].split(" s", 1)[0])}


def consistency(sz: Sizes, say: Say, _runs_dir: Path) -> dict[str, Any]:
    rows = []
    for name in sz.consistency_scenarios:
        s = load_scenario(name)
        say(f"{name} with fading")
        faded = _flight(s)
        say(f"{name} without")
        plain = _flight(derive(s, {"estimator.fading": False}))
        rows.append({"scenario": name, "fading": faded, "no_fading": plain})
    inside = [row["fading"]["within_3sigma"] for row in rows]
    lowest = None if None in inside or not inside else min(inside)
    return {"rows": rows,
            "target": {"what": f"at least {100 * WITHIN:g} % of the estimation errors inside 3σ, every scenario",
                       "value": lowest, "limit": WITHIN, "met": lowest is not None and lowest >= WITHIN}}


def _pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:.2f} %"


def consistency_table(r: dict[str, Any]) -> tuple[str, list[str], list[str]]:
    return ("Each scenario flown in-process twice in this run: the share of the estimation errors (every state, "
            "every step the estimator knew something) inside its own 3σ, with the estimator's fading and its "
            "estimate of the sensor's noise (estimator.fading, the default) and without them; when it began to fade "
            "(its events say when it began to estimate the noise); whether it docked and met its expectations; the "
            "learned gains' worse relative Frobenius error (K or L) against the plant as flown.",
            table(["scenario", "inside 3σ, fading", "without", "faded at", "docked / passed", "learned, fading",
                   "learned, without"],
                  [[row["scenario"], _pct(row["fading"]["within_3sigma"]), _pct(row["no_fading"]["within_3sigma"]),
                    "never" if row["fading"]["faded_at_s"] is None else f"{row['fading']['faded_at_s']:.1f} s",
                    f"{'yes' if row['fading']['docked'] else 'no'} / {'yes' if row['fading']['passed'] else '**no**'}",
                    fmt(row["fading"]["learned"], ".2g"), fmt(row["no_fading"]["learned"], ".2g")]
                   for row in r["rows"]]),
            ["", target(r["target"])])


CONSISTENCY = Section("consistency", consistency, consistency_table)
