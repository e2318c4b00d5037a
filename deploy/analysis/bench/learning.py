"""The learner's sections: gains against sensor noise, the VI step rules, the learner against the ARE, and how
the learner scales with n and q."""

from __future__ import annotations

import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np

from deploy.analysis.bench.common import Say, Section, Sizes, errors, fmt, median_time, table, target
from deploy.analysis.closed_loop import fly_mission, gains_report
from deploy.analysis.learn import fly_learning_window, learn_from
from deploy.scenario import Scenario, derive, load_scenario
from deploy.scenario.configs import service_configs
from numerics.discretise import zoh
from numerics.kron import Array
from numerics.metrics import relative_error
from numerics.value_iteration import value_iteration
from services.learner.core import (
    LearningError,
    LeastSquares,
    Trajectory,
    data_matrices,
    interval_integrals,
    theta,
    value_iteration_from_data,
    vi_map_from_data,
)
from services.learner.spec import learn_window
from sim_bridge.oracle import optimum, solve_are


def learning_vs_noise(sz: Sizes, say: Say, _runs_dir: Path) -> dict[str, Any]:
    """The docking mission flown in-process to the end of its window at each σ; learned from the window's filtered
    estimates, from its smoothed ones (what the flight software does) and, as the baseline, from its true states.
    The exploration uses no feedback (K0 = 0), so the flown trajectory is the same at every σ."""
    base = load_scenario("docking")
    best = optimum(base.model(), base.Q, base.R, base.Qbar, base.Rbar)  # σ changes the sensor, not the plant
    k0, k1 = base.window_steps()
    rows = []
    for i, sigma in enumerate(sz.sigmas):
        say(f"σ = {sigma:g} ({i + 1}/{len(sz.sigmas)})")
        # the filtered estimates never converge: they run VI to its cap, which a test may lower
        s = derive(base, {"sensor.sigma": sigma, **({"learning.max_evaluations": sz.learning_cap}
                                                   if sz.learning_cap else {})})
        r = fly_mission(s, duration_s=(k1 + 2) * s.dt)
        log = r["log"]
        cfg = service_configs(s, steps=k1 + 2).learner

        def from_states(x: Array, s: Scenario = s, log: dict = log, cfg: Any = cfg) -> dict[str, Any]:
            traj = Trajectory(t=log["t"][k0:k1 + 1], x=x[k0:k1 + 1], u=log["u"][k0:k1], v=log["v"][k0:k1 + 1],
                              hold=s.learning.samples_per_command)
            try:
                lc = learn_window(cfg, traj)
            except LearningError as exc:
                return {"K": None, "L": None, "max": None, "refused": str(exc)}
            return errors(lc.K, lc.L, best)

        smoothed = errors(None if r["K"] is None else np.array(r["K"]),
                           None if r["L"] is None else np.array(r["L"]), best)
        exact = from_states(log["x"])
        rows.append({"sigma": sigma, "filtered": from_states(log["x_hat"]), "smoothed": smoothed, "exact": exact,
                     "smoothed_over_exact": None if smoothed["max"] is None else smoothed["max"] / exact["max"]})
    at = next((r for r in rows if r["sigma"] == base.sensor.sigma), None)
    met = at is not None and at["smoothed"]["max"] is not None and at["smoothed"]["max"] <= 0.01
    return {"scenario": "docking", "unit": "m", "docking_sigma": base.sensor.sigma, "rows": rows,
            "target": {"what": "smoothed-state learning within 1 % of the oracle at the docking σ",
                       "value": None if at is None else at["smoothed"]["max"], "limit": 0.01, "met": met}}


def _window(s: Scenario) -> tuple[Any, Any, Any]:
    """The scenario's learning window with exact states, its data matrices and the VI map built from them."""
    traj = fly_learning_window(s)
    ints = interval_integrals(traj, s.learning.interval_steps)
    dm0 = data_matrices(ints, np.zeros((6, s.E.shape[0])))  # X_0 = 0: the VI loop's data
    ls0 = LeastSquares(theta(dm0, s.R))
    return traj, ints, vi_map_from_data(ls0, dm0.delta, 6, 3, s.Q, s.R)[0]


def vi(sz: Sizes, say: Say, _runs_dir: Path) -> dict[str, Any]:
    """On the paper's scenario: the paper's ε_k = 1/k run to its cap, then the adaptive step to the accuracy the
    paper's step reached (relative ‖P − P*‖), and to the learner's own threshold."""
    s = load_scenario("paper")
    best = optimum(s.model(), s.Q, s.R, s.Qbar, s.Rbar)
    say("paper: flying the window")
    _traj, _ints, vi_map = _window(s)

    def solve(step: str, cap: int, callback: Any = None) -> Any:
        return value_iteration(vi_map, s.P0, Q=s.Q, R=s.R, threshold=s.learning.threshold, step=step,
                               reset_bound=s.learning.reset_bound, max_evaluations=cap, callback=callback)

    say(f"paper step: up to {sz.paper_cap} evaluations")
    paper_s, paper = median_time(lambda: solve("paper", sz.paper_cap), 1)
    accuracy = relative_error(paper.P, best.P)
    reached: list[int] = []

    def watch(k: int, P: Array, _res: float) -> None:
        if not reached and relative_error(P, best.P) <= accuracy:
            reached.append(k)

    say("adaptive step")
    full_s, fast = median_time(lambda: solve("adaptive", s.learning.max_evaluations), sz.repeats)
    solve("adaptive", s.learning.max_evaluations, watch)
    same = reached[0] if reached else None
    same_s = median_time(lambda: solve("adaptive", same), sz.repeats)[0] if same else None
    return {"scenario": "paper",
            "paper": {"evaluations": paper.evaluations, "converged": paper.converged, "wall_s": paper_s,
                      "relative_P_error": accuracy},
            "fast": {"evaluations_to_same_accuracy": same, "wall_s_to_same_accuracy": same_s,
                     "evaluations_to_threshold": fast.evaluations, "wall_s_to_threshold": full_s,
                     "relative_P_error_at_threshold": relative_error(fast.P, best.P), "converged": fast.converged},
            "ratio_evaluations": None if same is None else paper.evaluations / same,
            "ratio_wall": None if same_s is None else paper_s / same_s}


def learner_vs_are(sz: Sizes, say: Say, _runs_dir: Path) -> dict[str, Any]:
    """The data-driven VI solve (what replaces the ARE) and the whole learning step (integrals, the least squares
    of every basis matrix X_j, Problem 1 from data), each over scipy's ARE on the same model."""
    rows = []
    for name in ("paper", "docking"):
        say(name)
        s = load_scenario(name)
        model = s.model()
        traj, ints, vi_map = _window(s)
        are_s, _ = median_time(lambda model=model, s=s: solve_are(model.A, model.B, s.Q, s.R), max(sz.repeats, 50))
        vi_s, _ = median_time(lambda vi_map=vi_map, s=s: value_iteration(
            vi_map, s.P0, Q=s.Q, R=s.R, threshold=s.learning.threshold, step=s.learning.step,
            reset_bound=s.learning.reset_bound, max_evaluations=s.learning.max_evaluations), sz.repeats)
        # a median of sz.repeats (20 in the full bench): one learning step's time moves ±30 % here
        total_s, lc = median_time(lambda s=s, traj=traj: learn_from(s, traj), sz.repeats)
        rows.append({"scenario": name, "are_s": are_s, "vi_solve_s": vi_s, "learn_total_s": total_s,
                     "vi_solve_over_are": vi_s / are_s, "learn_total_over_are": total_s / are_s,
                     "intervals": ints.intervals, "evaluations": lc.vi.evaluations, **{
                         f"relative_{k}_error": v
                         for k, v in gains_report(lc.K, lc.L, optimum(model, s.Q, s.R, s.Qbar, s.Rbar))[
                             "relative_errors"].items()}})
    worst = max(r["vi_solve_over_are"] for r in rows)
    whole = max(r["learn_total_over_are"] for r in rows)
    return {"rows": rows, "target": {"what": "the learner's VI solve within 10× of the ARE solve", "value": worst,
                                     "limit": 10.0, "met": worst <= 10.0},
            "target_total": {"what": f"the whole learning step within {LEARN_OVER_ARE:g}× the ARE, paper and docking",
                             "value": whole, "limit": LEARN_OVER_ARE, "met": whole <= LEARN_OVER_ARE}}


LEARN_24_S, LEARN_24_MB = 1.0, 100.0  # the targets for the learner at n = 24
LEARN_OVER_ARE = 50.0  # and for the whole learning step over the ARE


def synthetic_problem(n: int, q: int, seed: int = 0) -> tuple[Trajectory, dict[str, Array], Array, Array]:
    """A plant of n states (n/2 lightly damped oscillators, CW-like: position outputs, a thruster per axis) and an
    exosystem of q states (oscillators at distinct frequencies, a constant when q is odd), flown with a multi-tone
    exploration and no feedback for twice the intervals the rank condition needs. Returns the window, the
    learner's matrices, and the plant's A and B (for the ARE baseline)."""
    rng = np.random.default_rng(seed)
    m = p = n // 2
    omega = rng.uniform(0.05, 0.5, m)
    A = np.block([[np.zeros((m, m)), np.eye(m)], [-np.diag(omega**2), -np.diag(rng.uniform(0.0, 0.05, m))]])
    A[m:, :m] += 0.01 * rng.standard_normal((m, m))  # couplings between the axes
    A -= max(0.0, np.linalg.eigvals(A).real.max() + 0.02) * np.eye(n)  # stable: a long window stays bounded
    B = np.vstack([np.zeros((m, m)), np.eye(m)])
    E = np.zeros((q, q))
    for i, w in enumerate(np.linspace(0.2, 1.5, q // 2)):
        E[2 * i, 2 * i + 1], E[2 * i + 1, 2 * i] = w, -w
    C = np.hstack([np.eye(p), np.zeros((p, m))])
    F = rng.standard_normal((p, q))
    dt, hold, interval_steps = 0.05, 2, 10
    intervals = 2 * (n * (n + 1) // 2 + (m + q) * n)
    steps = intervals * interval_steps
    Phi, Gamma = zoh(np.block([[A, np.zeros((n, q))], [np.zeros((q, n)), E]]), np.vstack([B, np.zeros((q, m))]), dt)
    freqs = rng.uniform(0.1, 3.0, (12, m))
    phases = rng.uniform(0, 2 * np.pi, (12, m))
    z = np.empty((steps + 1, n + q))
    z[0] = np.concatenate([rng.standard_normal(n), np.ones(q)])
    u = np.empty((steps, m))
    for k in range(steps):
        if k % hold == 0:
            t = k * dt
            command = 0.5 * np.sin(freqs * t + phases).sum(axis=0)
        u[k] = command
        z[k + 1] = Phi @ z[k] + Gamma @ command
    traj = Trajectory(t=np.arange(steps + 1) * dt, x=z[:, :n], u=u, v=z[:, n:], hold=hold)
    return traj, {"C": C, "F": F, "Q": np.eye(n), "R": np.eye(m), "Qbar": np.eye(n), "Rbar": np.eye(m),
                  "interval_steps": interval_steps}, A, B


def scale_learner(sz: Sizes, say: Say, _runs_dir: Path) -> dict[str, Any]:
    """Algorithm 2 on synthetic plants as n grows (q = 2) and as q grows (n = 6): the whole learning step's wall
    time and peak memory (tracemalloc, a second run), the gains' error against the ARE's, and the ARE's time."""
    rows = []
    for n, q in [*((n, 2) for n in sz.learner_n), *((6, q) for q in sz.learner_q if q != 2), *sz.learner_nq]:
        say(f"n = {n}, q = {q}")
        traj, mats, A, B = synthetic_problem(n, q)

        def learn(traj: Trajectory = traj, mats: dict = mats, n: int = n) -> Any:
            return value_iteration_from_data(traj, **mats, P0=np.eye(n), threshold=1e-9, step="adaptive",
                                             reset_bound=10.0, max_evaluations=20_000)

        learn_s, lc = median_time(learn, 1)
        tracemalloc.start()
        learn()
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        are_s, P = median_time(lambda A=A, B=B, mats=mats: solve_are(A, B, mats["Q"], mats["R"]), 20)
        K_star = np.linalg.solve(mats["R"], B.T @ P)
        rows.append({"n": n, "m": n // 2, "q": q, "intervals": lc.intervals, "unknowns": lc.rank_required,
                     "evaluations": lc.vi.evaluations, "converged": lc.vi.converged, "learn_s": learn_s,
                     "peak_mb": peak / 2**20, "are_s": are_s, "learn_over_are": learn_s / are_s,
                     "relative_K_error": relative_error(lc.K, K_star)})
    big = next((r for r in rows if r["n"] == 24 and r["q"] == 2), None)
    out: dict[str, Any] = {"rows": rows}
    if big is not None:
        out["target"] = {"what": f"learner at n = 24 within {LEARN_24_S:g} s and {LEARN_24_MB:g} MB (time shown)",
                         "value": big["learn_s"], "limit": LEARN_24_S,
                         "met": big["learn_s"] <= LEARN_24_S and big["peak_mb"] <= LEARN_24_MB}
    return out


def learning_vs_noise_table(r: dict[str, Any]) -> tuple[str, list[str], list[str]]:
    return (
        "Max relative gain error (K and L) of the docking scenario's learned controller against the oracle, "
        "learning from the window's filtered estimates and from its RTS-smoothed ones; the baseline learns "
        "from the same window's true states.",
        table(["sensor σ [m]", "filtered K", "filtered L", "smoothed K", "smoothed L", "exact (baseline)",
                "smoothed ÷ exact"],
               [[f"{row['sigma']:g}", fmt(row["filtered"]["K"]), fmt(row["filtered"]["L"]),
                 fmt(row["smoothed"]["K"]), fmt(row["smoothed"]["L"]), fmt(row["exact"]["max"]),
                 fmt(row["smoothed_over_exact"], ".2g")] for row in r["rows"]]),
        ["", target(r["target"])])


def learning_vs_noise_plot(r: dict[str, Any], plt: Any) -> Any:
    sig = [row["sigma"] for row in r["rows"]]
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for key, label in (("filtered", "filtered estimates"), ("smoothed", "smoothed estimates"),
                       ("exact", "true states (baseline)")):
        ax.loglog(sig, [np.nan if row[key]["max"] is None else row[key]["max"] for row in r["rows"]], "o-",
                  label=label)
    ax.axhline(r["target"]["limit"], color="r", linestyle=":", label="target 1 %")
    ax.axvline(r["docking_sigma"], color="0.5", linestyle="--", label="docking scenario's σ")
    ax.set(xlabel="sensor σ [m]", ylabel="max relative gain error (K, L)",
           title="Learned gains against the oracle, by sensor noise")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize="small", loc="center right")  # the empty band between the curves
    return fig


def vi_table(r: dict[str, Any]) -> tuple[str, list[str], list[str]]:
    p, f = r["paper"], r["fast"]
    same_ms = f["wall_s_to_same_accuracy"] and f["wall_s_to_same_accuracy"] * 1e3
    return (
        f"Data-driven VI on the `{r['scenario']}` scenario: the paper's ε_k = 1/k against the adaptive step, "
        "to the same accuracy (relative ‖P − P*‖).",
        table(["step", "evaluations", "wall", "relative ‖P − P*‖"],
               [["paper ε_k = 1/k (cap)", str(p["evaluations"]), f"{p['wall_s'] * 1e3:.1f} ms",
                 f"{p['relative_P_error']:.2e}"],
                ["adaptive, to the same accuracy", fmt(f["evaluations_to_same_accuracy"]),
                 f"{fmt(same_ms, '.2f')} ms", f"≤ {p['relative_P_error']:.2e}"],
                ["adaptive, to its threshold", str(f["evaluations_to_threshold"]),
                 f"{f['wall_s_to_threshold'] * 1e3:.2f} ms", f"{f['relative_P_error_at_threshold']:.2e}"]]),
        ["", f"Paper step ÷ adaptive step to the same accuracy: {fmt(r['ratio_evaluations'], '.0f')}× the "
             f"evaluations, {fmt(r['ratio_wall'], '.0f')}× the wall time."])


def learner_vs_are_table(r: dict[str, Any]) -> tuple[str, list[str], list[str]]:
    return (
        "The data-driven VI solve (what replaces the ARE) and the whole learning step (interval integrals, "
        "the least squares of every basis matrix X_j, Problem 1 from data), over scipy's "
        "`solve_continuous_are` on the same model (medians).",
        table(["scenario", "ARE", "VI solve", "÷ ARE", "learning step", "÷ ARE", "intervals", "rel K err",
                "rel L err"],
               [[row["scenario"], f"{row['are_s'] * 1e3:.3f} ms", f"{row['vi_solve_s'] * 1e3:.2f} ms",
                 f"{row['vi_solve_over_are']:.1f}×", f"{row['learn_total_s'] * 1e3:.0f} ms",
                 f"{row['learn_total_over_are']:.0f}×", str(row["intervals"]),
                 f"{row['relative_K_error']:.1e}", f"{row['relative_L_error']:.1e}"] for row in r["rows"]]),
        ["", target(r["target"]), "", target(r["target_total"])])


def scale_learner_table(r: dict[str, Any]) -> tuple[str, list[str], list[str]]:
    return (
        "Algorithm 2 on synthetic plants (n/2 damped, coupled oscillators with a thruster each, position "
        "outputs; q exosystem states), twice the intervals the rank condition needs, exact states. Peak "
        "memory by tracemalloc; the baseline is scipy's ARE on the same plant.",
        table(["n", "m", "q", "unknowns", "intervals", "evaluations", "learning step", "peak memory", "ARE",
                "÷ ARE", "rel K err"],
               [[str(row["n"]), str(row["m"]), str(row["q"]), str(row["unknowns"]), str(row["intervals"]),
                 str(row["evaluations"]), f"{row['learn_s'] * 1e3:.0f} ms", f"{row['peak_mb']:.1f} MB",
                 f"{row['are_s'] * 1e3:.2f} ms", f"{row['learn_over_are']:.0f}×",
                 f"{row['relative_K_error']:.1e}"] for row in r["rows"]]),
        ["", target(r["target"])] if "target" in r else [])


def scale_learner_plot(r: dict[str, Any], plt: Any) -> Any:
    rows = r["rows"]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4.2))
    for label, pick in (("n grows (q = 2)", lambda r: r["q"] == 2), ("q grows (n = 6)", lambda r: r["n"] == 6)):
        sel = sorted((r for r in rows if pick(r)), key=lambda r: r["unknowns"])
        a.loglog([r["unknowns"] for r in sel], [r["learn_s"] for r in sel], "o-", label=label)
        b.loglog([r["unknowns"] for r in sel], [r["peak_mb"] for r in sel], "o-", label=label)
    a.set(xlabel="unknowns n(n+1)/2 + (m+q)n", ylabel="learning step [s]", title="Learner time")
    b.set(xlabel="unknowns n(n+1)/2 + (m+q)n", ylabel="peak memory [MB]", title="Learner peak memory")
    for ax in (a, b):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize="small")
    return fig


LEARNING_VS_NOISE = Section("learning_vs_noise", learning_vs_noise, learning_vs_noise_table, learning_vs_noise_plot)
VI = Section("vi", vi, vi_table)
LEARNER_VS_ARE = Section("learner_vs_are", learner_vs_are, learner_vs_are_table)
SCALE_LEARNER = Section("scale_learner", scale_learner, scale_learner_table, scale_learner_plot)
