"""The fidelity section: what learning bought on the built-in nominal scenarios, each flown by the flight software
on the bus: the learned gains beside those designed with no model, with the nominal model and by least squares
on the learner's own window (deploy/analysis/fidelity.py), all against the optimum of the plant as flown."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from deploy.analysis.bench.common import Say, Section, Sizes, fmt, table, target
from deploy.analysis.fidelity import CONTROLLERS
from deploy.run.launcher import run_mission
from deploy.scenario import load_scenario

WITHIN = 0.005  # issue 15: K and L each within 0.5 % relative Frobenius of the optimum
OF_IDENTIFIED = 2.0  # issue 15: the learned gains at most twice identified's error
OVER_NO_MODEL = 20.0  # issue 15: on the approach, the learned gains at least 20× closer than no_model's


def worst(e: dict[str, Any] | None) -> float | None:
    """The larger of an entry's two relative Frobenius errors (None: no such controller)."""
    return None if e is None else max(e["K_rel_fro"], e["L_rel_fro"])


def fidelity(sz: Sizes, say: Say, runs_dir: Path) -> dict[str, Any]:
    """Each scenario flown on the bus in lockstep; its summary's fidelity and whether it docked."""
    rows = []
    for name in sz.fidelity_scenarios:
        say(f"{name} on the bus")
        r = run_mission(load_scenario(name), runs_dir=runs_dir)
        f = r["fidelity"]
        learned, identified = worst(f["learned"]), worst(f["identified"])
        rows.append({"scenario": name, "bus": True, "docked": r["docked"], "why": f["why"],
                     **{c: f[c] for c in CONTROLLERS},
                     "learned_over_identified": None if learned is None or not identified else learned / identified})
    learned = [worst(row["learned"]) for row in rows]
    worst_learned = None if None in learned else max(learned)
    ratios = [row["learned_over_identified"] for row in rows]
    worst_ratio = None if None in ratios else max(ratios)
    out: dict[str, Any] = {}
    approach = next((row for row in rows if row["scenario"] == "approach"), None)
    if approach is not None and approach["learned"] and approach["no_model"]:
        # the smaller of K's and L's no_model ÷ learned: both must be 20× closer
        gain = min(approach["no_model"][G] / max(approach["learned"][G], 1e-300) for G in ("K_rel_fro", "L_rel_fro"))
        out["target_approach"] = {"what": f"approach: learned K and L each at least {OVER_NO_MODEL:g}× closer than "
                                          "no_model's", "value": gain, "limit": OVER_NO_MODEL,
                                  "met": gain >= OVER_NO_MODEL}
    return {"rows": rows, **out,
            "target": {"what": f"K and L within {100 * WITHIN:g} % (relative Frobenius) and docked, every scenario",
                       "value": worst_learned, "limit": WITHIN,
                       "met": worst_learned is not None and worst_learned <= WITHIN and all(r["docked"] for r in rows)},
            "target_identified": {"what": f"learned error at most {OF_IDENTIFIED:g}× identified's, every scenario",
                                  "value": worst_ratio, "limit": OF_IDENTIFIED,
                                  "met": worst_ratio is not None and worst_ratio <= OF_IDENTIFIED}}


def _pair(e: dict[str, Any] | None) -> str:
    return "—" if e is None else f"{fmt(e['K_rel_fro'], '.1e')} / {fmt(e['L_rel_fro'], '.1e')}"


def fidelity_table(r: dict[str, Any]) -> tuple[str, list[str], list[str]]:
    return ("Each built-in nominal scenario flown on the bus (lockstep): the relative Frobenius error (K / L) of the "
            "learned gains and of three designed without learning, against the optimum of the plant as flown (on the "
            "nonlinear truth, the linear CW+J2 model's: the truth has no matrices). no_model: a double integrator's "
            "optimum; nominal: the nominal CW+J2 model's; identified: least squares on the learner's own window, "
            "then the ARE and the regulator equations.",
            table(["scenario", "docked", "learned", "no_model", "nominal", "identified", "learned ÷ identified"],
                  [[row["scenario"], "yes" if row["docked"] else "**no**", *(_pair(row[c]) for c in CONTROLLERS),
                    fmt(row["learned_over_identified"], ".2g")] for row in r["rows"]]),
            ["", target(r["target"]), "", target(r["target_identified"]),
             *(["", target(r["target_approach"])] if "target_approach" in r else [])])


FIDELITY = Section("fidelity", fidelity, fidelity_table)
