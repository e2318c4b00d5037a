"""``adpdock report``: the paper's figures and the flight's, from a run folder or an MCAP recording.

One :class:`RunData` whatever the source. A run folder holds the plant's exact record (record.npz: truth,
commanded and applied thrust, mode per step), the estimator's every estimate (estimates.npz), the value iterates
the launcher's ground session heard (vi_trace.json), the persisted gains (gains.json) and the scenario
(scenario.json). A recording holds the same streams as they crossed the bus, and the scenario in its metadata, so
an old run can be re-plotted without its folder (only the applied thrust, which never crosses the bus, is missing
then).

The figures: |P_k − P*| against the VI iteration k, the relative positions x, y, z against time, y against x,
the deputy against the chief's port (the paper's four), then thrust, the mode timeline and the estimation error
with its 3σ band. PNGs (matplotlib, headless) and one self-contained HTML page that embeds them with the
learned gains against the oracle's.
"""

from __future__ import annotations

import base64
import html
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from bus_schema.messages import Event
from deploy.analysis.closed_loop import docking_summary, relearn_report, relearn_times
from deploy.analysis.fidelity import CONTROLLERS, fidelity
from deploy.analysis.figures import figures, length_unit
from deploy.scenario import Scenario, ScenarioError, scenario_from_json
from numerics.kron import Array
from numerics.metrics import max_abs, relative_error
from services.common.persist import reload_gains
from services.learner.core import Trajectory
from services.learner.spec import load_window
from sim_bridge.faults import PLANT_CHANGES
from sim_bridge.oracle import optimum


@dataclass
class Trace:
    """One learning's value iterates: P_k at the kept evaluations k."""

    version: int
    evaluations: Array  # (N,)
    P: Array  # (N, 6, 6)


@dataclass
class RunData:
    """A flight, per plant step, and what was learned in it."""

    scenario: Scenario
    source: str  # the run folder or recording read
    t: Array  # (N,) s
    x: Array  # (N, 6) truth
    v: Array  # (N, q) exostate
    u: Array  # (N, 3) commanded thrust, held per step
    mode: Array  # (N,) index into MODES
    u_applied: Array | None = None  # (N, 3) what the thrusters delivered (run folder only)
    intervened: Array | None = None  # (N,) the run-time assurance filter changed the command (None: not known)
    est_k: Array = field(default_factory=lambda: np.zeros(0, dtype=int))  # steps with an estimate
    est_x: Array = field(default_factory=lambda: np.zeros((0, 6)))
    est_sigma: Array = field(default_factory=lambda: np.zeros((0, 6)))  # √diag P
    traces: list[Trace] = field(default_factory=list)
    releases: list[tuple[int, Array, Array]] = field(default_factory=list)  # every release: (version, K, L)
    events: list[Event] = field(default_factory=list)
    window: Trajectory | None = None  # what the last release was learned on (run folder only)

    @property
    def K(self) -> Array | None:
        """The last release's K (None: nothing learned)."""
        return self.releases[-1][1] if self.releases else None

    @property
    def L(self) -> Array | None:
        return self.releases[-1][2] if self.releases else None


FIDELITY_COLUMNS = ("K_rel_fro", "L_rel_fro", "K_worst_entry", "L_worst_entry", "cost", "suboptimality")


class ReportError(ScenarioError):
    """A path that is no run folder or recording; the text says what it lacks and how to get it."""


def load(path: Path) -> RunData:
    """A run folder of ``adpdock run`` or a recording (.mcap) of its recorder."""
    if path.is_dir():
        return load_run_dir(path)
    if path.suffix == ".mcap" and path.is_file():
        return load_recording(path)
    raise ReportError(f"{path} is neither a run folder nor an .mcap recording; give the folder adpdock run printed "
                      "or its recording.mcap")


def load_run_dir(folder: Path) -> RunData:
    for name in ("scenario.json", "record.npz"):
        if not (folder / name).is_file():
            raise ReportError(f"{folder} has no {name}; give the folder of a finished adpdock run")
    s = scenario_from_json((folder / "scenario.json").read_text(), str(folder / "scenario.json"))
    rec = np.load(folder / "record.npz")
    data = RunData(scenario=s, source=str(folder), t=rec["t"], x=rec["x"], v=rec["v"], u=rec["u"],
                   mode=rec["mode"] if "mode" in rec.files else np.zeros(len(rec["t"]), dtype=int),
                   u_applied=rec["u_applied"] if "u_applied" in rec.files else None,
                   intervened=rec["intervened"].astype(bool) if "intervened" in rec.files else None)
    if (folder / "estimates.npz").is_file():
        est = np.load(folder / "estimates.npz")
        data.est_k, data.est_x, data.est_sigma = est["k"], est["x"], est["sigma"]
    if (folder / "vi_trace.json").is_file():
        data.traces = [_trace(tr) for tr in json.loads((folder / "vi_trace.json").read_text())]
    if (folder / "releases.json").is_file():
        data.releases = [_release(g) for g in json.loads((folder / "releases.json").read_text())]
    else:  # a folder from before the ground kept every release: the persisted last one
        gains, _ignored = reload_gains(str(folder / "gains.json"))
        data.releases = [] if gains is None else [_release(msgspec.to_builtins(gains))]
    if (folder / "events.json").is_file():
        data.events = msgspec.json.decode((folder / "events.json").read_bytes(), type=list[Event])
    data.window = load_window(str(folder / "window.npz"))
    return data


def _release(g: dict[str, Any]) -> tuple[int, Array, Array]:
    return int(g["version"]), np.reshape(g["K"], (3, 6)), np.reshape(g["L"], (3, g["q"]))


def _trace(msg: dict[str, Any]) -> Trace:
    return Trace(version=int(msg["version"]), evaluations=np.array(msg["evaluations"], dtype=int),
                 P=np.reshape(np.array(msg["P"], dtype=float), (-1, 6, 6)))


def load_recording(path: Path) -> RunData:
    from mcap.exceptions import McapError

    from services.recorder.core import read_recording

    try:
        messages, metadata = read_recording(str(path))
    except (McapError, ValueError, KeyError) as exc:
        raise ReportError(f"{path} is not a readable MCAP recording ({exc}); give a recording.mcap of adpdock run "
                          "--record") from None
    if "scenario" not in metadata:
        raise ReportError(f"{path} does not say which scenario was flown (recorded before adpdock kept it); "
                          "re-plot its run folder instead")
    s = scenario_from_json(metadata["scenario"], f"the metadata of {path}")
    by_stream: dict[str, dict[int, dict]] = {}
    traces: list[Trace] = []
    releases: dict[int, tuple[int, Array, Array]] = {}
    events: list[Event] = []
    prefix = f"adpdock/{metadata.get('vehicle', '')}/"
    for key, _kind, msg in messages:
        stream = key.removeprefix(prefix)
        if stream == "learner/trace":
            traces.append(_trace(msg))
        elif stream == "gains":
            releases[msg["version"]] = _release(msg)
        elif stream == "events":
            events.append(msgspec.convert(msg, Event))
        elif stream in ("truth", "exostate", "cmd/thrust", "estimate"):
            by_stream.setdefault(stream, {})[msg["k"]] = msg  # a step sent again is the same step
    truth = by_stream.get("truth", {})
    if not truth:
        raise ReportError(f"{path} holds no truth messages; record a whole run with adpdock run --record")
    steps = np.arange(max(truth) + 1)
    x = _per_step(steps, truth, "x", 6)
    v = _per_step(steps, by_stream.get("exostate", {}), "v", s.E.shape[0])
    commands = by_stream.get("cmd/thrust", {})
    u = _per_step(steps, commands, "u", 3, hold=True)
    mode = _per_step(steps, {k: {"mode": [c["mode"]]} for k, c in commands.items()}, "mode", 1, hold=True)[:, 0]
    changed = _per_step(steps, {k: {"i": [float(c.get("intervened", False))]} for k, c in commands.items()}, "i", 1,
                        hold=True)[:, 0]
    est = by_stream.get("estimate", {})
    est_k = np.array(sorted(k for k in est if k < len(steps)), dtype=int)
    data = RunData(scenario=s, source=str(path), t=steps * s.dt, x=x, v=v, u=u, mode=mode.astype(int),
                   intervened=np.nan_to_num(changed) > 0, est_k=est_k,
                   est_x=np.array([est[k]["x"] for k in est_k]).reshape(-1, 6),
                   est_sigma=np.sqrt(np.array([np.diag(np.reshape(est[k]["P"], (6, 6))) for k in est_k])
                                     ).reshape(-1, 6),
                   traces=traces, releases=[releases[v] for v in sorted(releases)], events=events)
    return data


def _per_step(steps: Array, msgs: dict[int, dict], name: str, width: int, hold: bool = False) -> Array:
    """One row per step from messages keyed by step; a step without one is NaN, or with ``hold`` the last value
    before it (a command is held until the next; zero before the first)."""
    out = np.full((len(steps), width), 0.0 if hold else np.nan)
    last = np.zeros(width)
    for k in steps:
        if k in msgs:
            last = np.asarray(msgs[k][name], dtype=float)
            out[k] = last
        elif hold:
            out[k] = last
    return out


def gains_table(data: RunData) -> dict[str, Any]:
    """The learned gains against the oracle's: per matrix, max |learned − oracle| and relative error."""
    s = data.scenario
    best = optimum(s.model(), s.Q, s.R, s.Qbar, s.Rbar)
    rows = {}
    for name, learned, oracle in (("K", data.K, best.K), ("L", data.L, best.L)):
        rows[name] = {"learned": None if learned is None else learned.tolist(), "oracle": oracle.tolist(),
                      "max_abs_error": None if learned is None else max_abs(learned, oracle),
                      "relative_error": None if learned is None else relative_error(learned, oracle)}
    return rows


def _seconds(x: float | None) -> str:
    return "— (never)" if x is None else f"{x:.2f} s"


def _number(x: float | None) -> str:
    return "—" if x is None else f"{x:.3e}"


def _matrix_html(M: list[list[float]] | None) -> str:
    if M is None:
        return "<em>not learned</em>"
    body = "".join("<tr>" + "".join(f"<td>{v:+.6g}</td>" for v in row) + "</tr>" for row in M)
    return f"<table class='m'>{body}</table>"


def _fidelity_rows(fid: dict[str, Any]) -> str:
    """The fidelity table's rows: a controller's figures, or why it has none."""
    width = len(FIDELITY_COLUMNS)
    if "optimum" in fid["why"]:
        return f"<tr><td colspan='{width + 1}'>no optimum to judge by: {html.escape(fid['why']['optimum'])}</td></tr>"
    rows = []
    for name in CONTROLLERS:
        e = fid[name]
        cells = ("".join(f"<td>{_number(e[c])}</td>" for c in FIDELITY_COLUMNS) if e is not None
                 else f"<td colspan='{width}'>{html.escape(fid['why'][name])}</td>")
        rows.append(f"<tr><th>{name}</th>{cells}</tr>")
    return "".join(rows)


def write_report(data: RunData, out_dir: Path) -> Path:
    """The PNGs and report.html (which embeds them) in ``out_dir``; returns the HTML's path."""
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    s = data.scenario
    docking = docking_summary(s, {"t": data.t, "x": data.x, "v": data.v, "u": data.u})
    table = gains_table(data)
    sections = []
    for name, (caption, fig) in figures(data).items():
        png = out_dir / f"{name}.png"
        fig.savefig(png, dpi=110)
        plt.close(fig)
        encoded = base64.b64encode(png.read_bytes()).decode()
        sections.append(f"<figure><img alt='{name}' src='data:image/png;base64,{encoded}'>"
                        f"<figcaption>{html.escape(caption)}</figcaption></figure>")
    docked = f"docked at t = {docking['docked_at_s']:.1f} s" if docking["docked"] else "not docked"
    facts = [f"scenario <b>{html.escape(s.name)}</b>: {html.escape(s.description)}",
             f"source: {html.escape(data.source)}",
             f"{len(data.t)} steps ({len(data.t) * s.dt:g} s simulated at {s.learning.sample_rate_hz:g} Hz); {docked}; "
             f"final tracking error {docking['final_tracking_error']:.3g} {length_unit(s)}; "
             f"delta-v {docking['delta_v']:.4g} {length_unit(s)}/s"]
    gain_rows = "".join(
        f"<tr><th>{name}</th><td>{_matrix_html(r['learned'])}</td><td>{_matrix_html(r['oracle'])}</td>"
        f"<td>{_number(r['max_abs_error'])}</td><td>{_number(r['relative_error'])}</td></tr>"
        for name, r in table.items())
    fid_rows = _fidelity_rows(fidelity(s, data.K, data.L, data.window))
    relearn = ""
    if len(data.releases) > 1 or any(f.kind in PLANT_CHANGES for f in s.faults):
        rl = relearn_report(s, data.releases, *relearn_times(data.events))
        names = {"old": f"first release (v{data.releases[0][0]})" if data.releases else "first release",
                 "new": f"last release (v{data.releases[-1][0]})" if data.releases else "last release",
                 "oracle": "oracle of the changed plant", "nominal_model": "model-based gains of the nominal model"}
        rows = "".join(f"<tr><th>{names[k]}</th><td>{c['cost']:.6g}</td><td>{c['tracking_error_gain']:.3e}</td></tr>"
                       for k, c in rl["costs"].items())
        when = (f"plant change detected at t = {_seconds(rl['detected_at_s'])}, new gains taken at t = "
                f"{_seconds(rl['swapped_at_s'])}; last release against the changed plant's oracle: K "
                f"{_number(rl['relative_errors'] and rl['relative_errors']['K'])}, L "
                f"{_number(rl['relative_errors'] and rl['relative_errors']['L'])} relative")
        relearn = (f"<h2>Re-learning: what each controller costs on the changed plant</h2><p>{html.escape(when)}</p>"
                   "<table><tr><th></th><th>LQR cost trace P<sub>K</sub></th><th>steady tracking error per unit "
                   f"exostate ‖C X<sub>K</sub> + F‖</th></tr>{rows}</table>")
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>adpdock report: {html.escape(s.name)}</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:auto;padding:1em}} img{{max-width:100%}}
table{{border-collapse:collapse}} td,th{{border:1px solid #ccc;padding:3px 6px;text-align:right}}
table.m td{{border:none;font-family:monospace}} figcaption{{color:#444;margin-bottom:2em}}</style></head>
<body><h1>adpdock report: {html.escape(s.name)}</h1>
<ul>{''.join(f'<li>{f}</li>' for f in facts)}</ul>
<h2>Learned gains against the oracle (model-based optimum)</h2>
<table><tr><th></th><th>learned</th><th>oracle</th><th>max |learned − oracle|</th><th>relative error</th></tr>
{gain_rows}</table>
<h2>What learning bought: the learned gains beside gains designed without learning</h2>
<p>Each against the optimum of the plant as flown (plant changes included): relative Frobenius error, the worst
relative error over the entries at least 1 % of the largest, and what the gains cost on that plant.
<i>no_model</i>: a double integrator's optimum; <i>nominal</i>: the nominal model's; <i>identified</i>: least
squares on the learner's own window, then the ARE and the regulator equations.</p>
<table><tr><th></th>{''.join(f"<th>{c}</th>" for c in FIDELITY_COLUMNS)}</tr>{fid_rows}</table>
{relearn}
<h2>Figures</h2>
{''.join(sections)}
</body></html>
"""
    path = out_dir / "report.html"
    path.write_text(page, encoding="utf-8")
    return path


def report_run(folder: Path) -> Path:
    """The report of a run folder, into its report/ (what adpdock run writes after each run)."""
    return write_report(load_run_dir(folder), default_out(folder))


def default_out(path: Path) -> Path:
    """Where a report goes: ``<run folder>/report``, or ``<recording>-report`` beside a recording."""
    return path / "report" if path.is_dir() else path.with_name(f"{path.stem}-report")
