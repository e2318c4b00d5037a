"""``adpdock bench``: every performance figure, each beside a baseline measured in the same run, as a ratio.

Sections (the keys of ``--json``):

* ``learning_vs_noise``: the learned gains' relative error against sensor σ, learning from the filtered
  estimates and from the smoothed ones; baseline: the same window's true states.
* ``vi``: the paper's step ε_k = 1/k against the adaptive step, iterations and wall time to the same accuracy.
* ``learner_vs_are``: the learner's solve time over scipy's ARE solve time.
* ``latency_ms``: measurement → command latency, p50 and p99, at 50, 100 and 200 Hz in real time; baseline:
  the raw Zenoh round trip between two processes (no codec, no services).
* ``lockstep``: simulated seconds per wall second of the multi-process run against the in-process run and
  against the bus's floor, a bare chain of three processes relaying 200 B with no work.
* ``scale_vehicles``: 1, 2, 4 and 8 vehicles on one bus (``adpdock run --vehicles N``): p99 latency, deadline
  misses, CPU per vehicle; baseline: one vehicle.
* ``scale_learner``: learner time and peak memory as the state dimension n and the exosystem's q grow, on
  synthetic plants; baseline: scipy's ARE at the same n.
* ``truth_step_us``: a step of the nonlinear truth; baselines: the linear plant's step, and an adaptive DOP853
  on the same equations.
* ``safety``: run-time assurance's cost: the filter's time per command, lockstep speed with and without it,
  docking time and delta-v with and without it, each constraint's margin on the truth.
* ``soak`` (not in ``--quick``): a 20,000 s lockstep flight over the bus with the recorder on; every process's
  resident memory against its own level one minute in, recorded against published, restarts.
* ``campaign``: ``adpdock montecarlo`` on its embedded Dask cluster: runs per second with one worker and with
  two, and the engine's cost per run beside a run's own time.
* ``foxglove``: the live view's cost: lockstep speed without the Foxglove bridge, with it, and with a client on
  every channel it serves.
* ``fidelity``: what learning bought on the nominal scenarios flown on the bus; baselines: gains designed with
  no model, with the nominal model, and identified from the learner's own window.
* ``consistency``: the share of the estimator's errors inside its own 3σ on the nominal scenarios and the plant
  changes, in-process; baseline: the same flight with the estimator's fading off.

Each section's ``target`` says what the issue asks and whether this run met it. ``render`` writes
BENCHMARKS.md (tables and plots) from the JSON alone.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

from deploy.analysis.bench.bus import LATENCY_MS, LOCKSTEP, SCALE_VEHICLES
from deploy.analysis.bench.campaign import CAMPAIGN
from deploy.analysis.bench.common import FULL, QUICK, Section, Sizes, machine
from deploy.analysis.bench.consistency import CONSISTENCY
from deploy.analysis.bench.fidelity import FIDELITY
from deploy.analysis.bench.foxglove import FOXGLOVE
from deploy.analysis.bench.ground import MAVLINK_FLOOD
from deploy.analysis.bench.learning import LEARNER_VS_ARE, LEARNING_VS_NOISE, SCALE_LEARNER, VI
from deploy.analysis.bench.safety import SAFETY
from deploy.analysis.bench.soak import SOAK
from deploy.analysis.bench.truth import TRUTH_STEP_US

# every section, in the order they are measured and shown
SECTION: dict[str, Section] = {s.name: s for s in (LEARNING_VS_NOISE, VI, LEARNER_VS_ARE, LATENCY_MS, LOCKSTEP,
                                                   SCALE_VEHICLES, SCALE_LEARNER, TRUTH_STEP_US, SAFETY,
                                                   MAVLINK_FLOOD, CAMPAIGN, FOXGLOVE, SOAK,
                                                   FIDELITY, CONSISTENCY)}
SECTIONS = tuple(SECTION)
__all__ = ["FULL", "QUICK", "SECTION", "SECTIONS", "Sizes", "markdown", "plots", "render", "run_bench"]


def run_bench(quick: bool, sections: tuple[str, ...] = SECTIONS, on_progress: Callable[[str], None] | None = None,
              runs_dir: Path | None = None, sizes: Sizes | None = None) -> dict[str, Any]:
    """Every asked section, in order (with ``quick``, those that are in it); the JSON ``adpdock bench --json``
    prints. ``sizes`` overrides QUICK/FULL."""
    sz = sizes or (QUICK if quick else FULL)
    say = on_progress or (lambda _text: None)
    report: dict[str, Any] = {"machine": machine(), "quick": quick, "sizes": asdict(sz)}
    with tempfile.TemporaryDirectory(prefix="adpdock-bench-") as tmp:
        folder = runs_dir or Path(tmp)
        sections = tuple(name for name in sections if SECTION[name].in_quick or not quick)
        for i, name in enumerate(sections):
            def progress(text: str, i: int = i, name: str = name) -> None:
                say(f"[{i + 1}/{len(sections)}] {name}: {text}")

            start = time.perf_counter()
            result = SECTION[name].measure(sz, progress, folder)
            report[name] = {**result, "section_s": time.perf_counter() - start}
    return report


def markdown(report: dict[str, Any], figures: dict[str, str] | None = None) -> str:
    """The report as Markdown tables (what ``adpdock bench`` prints and BENCHMARKS.md holds); ``figures`` maps a
    section to the image shown under its table."""
    m = report["machine"]
    figures = figures or {}
    out = [f"Measured on {m['cpu']}, {m['cores']} cores, {m['system']}; Python {m['python']}, numpy {m['numpy']}, "
           f"scipy {m['scipy']}; {m['date']}; {'--quick' if report['quick'] else 'full'} run. Every ratio's "
           "baseline was measured in the same run on the same machine.", ""]

    def section(name: str, text: str, table: list[str], after: list[str]) -> None:
        out.extend([*([""] if len(out) > 2 else []), f"## {name}", "", text, "", *table, *after])
        if name in figures:
            out.extend(["", f"![{name}]({figures[name]})"])

    for name, sec in SECTION.items():
        if name in report:
            text, rows, after = sec.table(report[name])
            if "measured" in report[name]:  # a section measured apart from the run and merged into its results
                text += f" Measured {report[name]['measured']}."
            section(name, text, rows, after)
    return "\n".join(out) + "\n"


def plots(report: dict[str, Any], folder: Path) -> dict[str, Path]:
    """The sections' plots as PNGs in ``folder`` (matplotlib, headless); section -> file."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    made: dict[str, Path] = {}

    def save(name: str, fig: Any) -> None:
        fig.tight_layout()
        made[name] = folder / f"{name}.png"
        fig.savefig(made[name], dpi=100)
        plt.close(fig)

    for name, sec in SECTION.items():
        if name in report and sec.plot is not None:
            save(name, sec.plot(report[name], plt))
    return made


def render(report: dict[str, Any], out: Path) -> list[Path]:
    """BENCHMARKS.md at ``out`` and its plots in benchmarks/ beside it, from a report alone; returns the files."""
    folder = out.parent / "benchmarks"
    made = plots(report, folder)
    text = ("# adpdock benchmarks\n\nGenerated by `adpdock bench --render benchmarks/results.json` from the JSON "
            "of `adpdock bench --json`; do not edit by hand.\n\n"
            + markdown(report, {k: str(p.relative_to(out.parent)) for k, p in made.items()}))
    out.write_text(text, encoding="utf-8")
    return [out, *made.values()]
