"""A campaign's folder (``adpdock montecarlo``): the plan written first, every run and every lost worker appended
as it happens, and once every run is in, the table for pandas and the figure of the dispersion against the
outcome."""

from __future__ import annotations

import csv
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from deploy.analysis.engine import Lost
from deploy.scenario import Scenario, ScenarioError, scenario_from_json

PLAN, RUNS, LOST, REPORT, TABLE, FIGURE = ("plan.json", "runs.jsonl", "lost.jsonl", "campaign.json",
                                           "results.csv", "dispersion.png")
# a run's figures, the columns of results.csv before its dispersion's
FIGURES = ("success", "cause", "docked", "docked_at_s", "gain_error", "learned_rel_fro", "final_error", "delta_v",
           "mode", "wall_s", "window_s", "L_uncertainty")


class Folder:
    """A campaign folder: the plan written first, then every run and every lost worker appended as it happens,
    each line whole or (a write cut short) ignored on reading."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def write_plan(self, plan: dict[str, Any], table: str) -> None:
        self.path.mkdir(parents=True, exist_ok=True)
        (self.path / "scenario.json").write_text(table)
        (self.path / PLAN).write_text(json.dumps(plan, indent=1))

    def plan(self) -> tuple[dict[str, Any], Scenario]:
        where = self.path / PLAN
        if not where.is_file():
            raise ScenarioError(f"{self.path} holds no {PLAN}: give a folder that adpdock montecarlo wrote")
        try:
            plan = json.loads(where.read_text())
        except json.JSONDecodeError as exc:
            raise ScenarioError(f"{where} is not a campaign plan ({exc})") from None
        return plan, scenario_from_json((self.path / "scenario.json").read_text(), str(self.path / "scenario.json"))

    def _append(self, name: str, record: dict[str, Any]) -> None:
        with open(self.path / name, "a", encoding="utf-8") as f:
            f.write(json.dumps(record) + "\n")  # one write per record: a line is whole or cut short
            f.flush()
            os.fsync(f.fileno())

    def add_run(self, record: dict[str, Any]) -> None:
        self._append(RUNS, record)

    def add_lost(self, lost: Lost) -> None:
        self._append(LOST, {"worker": lost.worker, "runs": list(lost.runs), "at": time.time()})

    def _lines(self, name: str) -> list[dict[str, Any]]:
        out = []
        try:
            text = (self.path / name).read_text(encoding="utf-8")
        except FileNotFoundError:
            return out
        for line in text.splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue  # a line cut short by a stop: that run is flown again
        return out

    def runs(self) -> dict[int, dict[str, Any]]:
        """Every run recorded, by index (the first record of an index wins)."""
        out: dict[int, dict[str, Any]] = {}
        for r in self._lines(RUNS):
            out.setdefault(int(r["index"]), r)
        return out

    def lost(self) -> list[dict[str, Any]]:
        return self._lines(LOST)


def _columns(dispersion: dict[str, Any]) -> dict[str, Any]:
    """A run's dispersion as flat columns: a list's elements as key[0], key[1], … (a matrix's as key[0][1])."""
    out: dict[str, Any] = {}

    def put(name: str, value: Any) -> None:
        if isinstance(value, list):
            for j, v in enumerate(value):
                put(f"{name}[{j}]", v)
        else:
            out[name] = value

    for key, value in dispersion.items():
        put(key, value)
    return out


def write_table(path: Path, per_run: list[dict[str, Any]]) -> None:
    """results.csv: per run its index, seed, figures and dispersion (pandas.read_csv reads it as it is)."""
    rows = [{"index": r["index"], "seed": r["seed"], **{f: r.get(f) for f in FIGURES}, **_columns(r["dispersion"])}
            for r in per_run]
    names = list(dict.fromkeys(k for row in rows for k in row))
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=names)
        w.writeheader()
        w.writerows(rows)


def _scalar(value: Any) -> float | None:
    """A dispersed value as one number for a plot axis: a number itself, a vector or matrix its (Frobenius)
    norm; a whole number (a seed) None: it is no axis."""
    if isinstance(value, int):  # bool too
        return None
    a = np.asarray(value, float)
    return float(a) if a.ndim == 0 else float(np.linalg.norm(a))


def dispersion_figure(path: Path, per_run: list[dict[str, Any]]) -> None:
    """dispersion.png: each dispersed value against the learned gains' error, docked runs apart from the rest
    (a run that learned nothing is drawn at the top)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in per_run[0]["dispersion"] if _scalar(per_run[0]["dispersion"][k]) is not None]
    fig, axes = plt.subplots(1, max(1, len(keys)), figsize=(4 * max(1, len(keys)), 3.4), squeeze=False)
    errors = [r["learned_rel_fro"] for r in per_run]
    top = max([e for e in errors if e is not None] or [1.0]) * 3
    for ax, key in zip(axes[0], keys, strict=False):
        x = np.array([_scalar(r["dispersion"][key]) for r in per_run])
        y = np.array([top if e is None else e for e in errors])
        ok = np.array([bool(r["success"]) for r in per_run])
        ax.scatter(x[ok], y[ok], s=12, c="tab:green", label="docked, expectations met")
        ax.scatter(x[~ok], y[~ok], s=20, c="tab:red", marker="x", label="failed")
        ax.set_yscale("log")
        if np.all(x > 0) and x.max() > 10 * x.min():
            ax.set_xscale("log")
        ax.set_xlabel(f"‖{key}‖" if isinstance(per_run[0]["dispersion"][key], list) else key)
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].set_ylabel("learned gains' relative error")
    axes[0][0].legend(fontsize=7, loc="best")
    fig.suptitle(f"{len(per_run)} runs: dispersion against outcome", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
