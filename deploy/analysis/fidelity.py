"""What learning bought: the learned gains beside three designed without learning, each judged against the
optimum of the plant as flown.

* ``learned``: what the learner released;
* ``no_model``: the optimum of a double integrator (A = [[0, I], [0, 0]], D = 0) with the scenario's Q, R, E, F:
  what needs no orbital knowledge at all;
* ``nominal``: the optimum of the scenario's nominal CW+J2 model, before any plant change (what a designer
  holding the model flies);
* ``identified``: least squares on the same window the learner learned from (x_{k+1} = Φ x_k + Γ u_k + Ψ v_k,
  turned into A, B, D by the matrix logarithm of the sampled system), then the ARE and the regulator
  equations: the indirect-adaptive competitor.

Each entry: ``K_rel_fro`` = ‖K − K*‖_F / ‖K*‖_F (``L_rel_fro`` likewise), ``K_worst_entry`` = max |ΔK_ij| / |K*_ij|
over the entries at least 1 % of K*'s largest (``L_worst_entry``), and ``cost``: gain_cost on the plant as
flown, with ``suboptimality`` = cost / optimal cost − 1 (infinite when the closed loop is unstable).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import scipy.linalg

from deploy.scenario import Scenario, changed_model
from numerics.kron import Array
from services.learner.core import Trajectory
from sim_bridge.model import OutputRegulationModel
from sim_bridge.oracle import Optimum, OracleError, gain_cost, optimum

SIGNIFICANT = 0.01  # worst_entry looks at entries at least this share of the largest
CONTROLLERS = ("learned", "no_model", "nominal", "identified")


def rel_fro(G: Array, G_star: Array) -> float:
    return float(np.linalg.norm(G - G_star) / np.linalg.norm(G_star))


def worst_entry(G: Array, G_star: Array) -> float:
    """The largest relative error over the entries that matter (at least 1 % of the largest)."""
    big = np.abs(G_star) >= SIGNIFICANT * np.abs(G_star).max()
    return float(np.max(np.abs(G - G_star)[big] / np.abs(G_star)[big]))


def double_integrator(s: Scenario) -> OutputRegulationModel:
    """The plant a designer with no orbital model assumes: free masses, no disturbance."""
    n, m = 6, 3
    A = np.block([[np.zeros((3, 3)), np.eye(3)], [np.zeros((3, 6))]])
    B = np.vstack([np.zeros((3, m)), np.eye(m)])
    C = np.hstack([np.eye(3), np.zeros((3, 3))])
    return OutputRegulationModel(A=A, B=B, C=C, D=np.zeros((n, s.E.shape[0])), E=s.E, F=s.F)


def identify(traj: Trajectory, E: Array, C: Array, F: Array) -> OutputRegulationModel:
    """A, B, D fitted by least squares to the sampled window (commands held over each step, the exosystem's E
    known as the learner's designer knows it), through the logarithm of the sampled system
    [[Φ, Γ, Ψ], [0, I, 0], [0, 0, e^{E dt}]] = exp([[A, B, D], [0, 0, 0], [0, 0, E]] dt)."""
    x, u, v = traj.x, traj.u, traj.v
    dt = float(traj.t[1] - traj.t[0])
    n, m, q = x.shape[1], u.shape[1], v.shape[1]
    regressors = np.hstack([x[:-1], u, v[:-1]])
    theta, *_ = np.linalg.lstsq(regressors, x[1:], rcond=None)
    Phi, Gamma, Psi = theta[:n].T, theta[n:n + m].T, theta[n + m:].T
    sampled = np.block([[Phi, Gamma, Psi],
                        [np.zeros((m, n)), np.eye(m), np.zeros((m, q))],
                        [np.zeros((q, n + m)), scipy.linalg.expm(E * dt)]])
    generator = np.real(scipy.linalg.logm(sampled)) / dt
    return OutputRegulationModel(A=generator[:n, :n], B=generator[:n, n:n + m], C=C, D=generator[:n, n + m:],
                                 E=E, F=F)


def entry(K: Array, L: Array, best: Optimum, plant: OutputRegulationModel, s: Scenario,
          best_cost: float) -> dict[str, Any]:
    c = gain_cost(plant, s.Q, s.R, K, L)["cost"]
    return {"K_rel_fro": rel_fro(K, best.K), "L_rel_fro": rel_fro(L, best.L),
            "K_worst_entry": worst_entry(K, best.K), "L_worst_entry": worst_entry(L, best.L),
            "cost": c, "suboptimality": c / best_cost - 1.0 if math.isfinite(c) else math.inf}


def designed(model: OutputRegulationModel, s: Scenario) -> Optimum | str:
    """The optimum a designer holding ``model`` computes, or why there is none."""
    try:
        return optimum(model, s.Q, s.R, s.Qbar, s.Rbar)
    except (OracleError, ValueError, np.linalg.LinAlgError) as exc:
        return str(exc)


def identified(window: Trajectory | None, s: Scenario, C: Array) -> Optimum | str:
    """The indirect-adaptive design from the learner's window (C: what tracking means), or why there is none."""
    if window is None:
        return "no learning window was kept"
    try:
        model = identify(window, s.E, C, s.F)
    except (ValueError, np.linalg.LinAlgError) as exc:  # ModelError: a fit with a non-finite entry
        return f"identification failed: {exc}"
    return designed(model, s)


def fidelity(s: Scenario, K: Array | None, L: Array | None, window: Trajectory | None) -> dict[str, Any]:
    """The four controllers against the optimum of the plant as flown (scenario.changed_model: the plant changes
    that last to the end included). A controller that could not be designed (or was not learned) is None, with
    the reason under ``why``."""
    plant = changed_model(s)
    best = designed(plant, s)
    if isinstance(best, str):  # e.g. a thruster that delivers nothing: no gains regulate that plant
        return {"against": "the optimum of the plant as flown", "why": {"optimum": best},
                **{name: None for name in CONTROLLERS}}
    best_cost = gain_cost(plant, s.Q, s.R, best.K, best.L)["cost"]
    nominal = s.model()
    candidates: dict[str, Optimum | tuple[Array, Array] | str] = {
        "learned": (K, L) if K is not None and L is not None else "nothing was learned",
        "no_model": designed(double_integrator(s), s),
        "nominal": designed(nominal, s),
        "identified": identified(window, s, nominal.C),
    }
    out: dict[str, Any] = {"against": "the optimum of the plant as flown", "why": {}}
    for name, c in candidates.items():
        if isinstance(c, str):
            out[name], out["why"][name] = None, c
        else:
            G = (c.K, c.L) if isinstance(c, Optimum) else c
            out[name] = entry(np.asarray(G[0]), np.asarray(G[1]), best, plant, s, best_cost)
    return out
