"""``adpdock learn``: one learning window in-process, the learner judged against the oracle.

The same cores the bus services run, wired without a bus: the plant (``sim_bridge.plant``) flies the
exploration policy u = −K0 x + η for the window, the learner (``services.learner.core``) sees only the
sampled x, u and v, and the oracle (``sim_bridge.oracle``) computes the model-based optimum to compare.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from deploy.analysis.fidelity import fidelity
from deploy.scenario import Scenario, ScenarioError
from deploy.scenario.configs import exploration_signal, service_configs
from numerics.metrics import max_abs, relative_error
from numerics.value_iteration import ViCallback, ViResult
from services.learner.core import LearnedController, LearningError, Trajectory
from services.learner.spec import learn_window
from sim_bridge.oracle import Optimum, OracleError, model_based_vi, optimum
from sim_bridge.plant.core import Plant


def fly_learning_window(s: Scenario) -> Trajectory:
    """Exact samples of the plant under u = −K0 x + η, each command held for ``samples_per_command`` samples."""
    model = s.model()
    dt = 1.0 / s.learning.sample_rate_hz
    plant = Plant(model, dt, s.x0, s.v0)
    eta = exploration_signal(s)
    steps = s.steps
    n, m, _, q = model.dims
    x = np.empty((steps + 1, n))
    v = np.empty((steps + 1, q))
    u = np.empty((steps, m))
    x[0], v[0] = plant.x, plant.v
    command = np.zeros(m)
    for k in range(steps):
        if k % s.learning.samples_per_command == 0:
            command = -s.initial_gain @ plant.x + eta(plant.t)
        u[k] = command
        plant.step(command)
        x[k + 1], v[k + 1] = plant.x, plant.v
    return Trajectory(t=np.arange(steps + 1) * dt, x=x, u=u, v=v, hold=s.learning.samples_per_command)


def learn_from(s: Scenario, traj: Trajectory, callback: ViCallback | None = None) -> LearnedController:
    """The learner on one window, with the scenario's learner settings (C and F are the operator's, not the plant's)."""
    return learn_window(service_configs(s, steps=traj.u.shape[0]).learner, traj, callback)


def oracle_for(s: Scenario) -> tuple[Optimum, ViResult]:
    """The model-based optimum and Algorithm 1 under the same step rule and threshold as the learner."""
    model = s.model()
    try:
        best = optimum(model, s.Q, s.R, s.Qbar, s.Rbar)
    except OracleError as exc:
        raise ScenarioError(f"scenario {s.name}: {exc}") from exc
    lrn = s.learning
    vi = model_based_vi(model, s.Q, s.R, s.P0, threshold=lrn.threshold, step=lrn.step, reset_bound=lrn.reset_bound,
                        max_evaluations=lrn.max_evaluations)
    return best, vi


@dataclass(frozen=True)
class LearnOutcome:
    scenario: Scenario
    learned: LearnedController
    best: Optimum
    model_vi: ViResult
    elapsed_s: float
    window: Trajectory  # what was learned from

    def as_json(self) -> dict[str, Any]:
        """The ``adpdock learn --json`` object."""
        lc, best, vi = self.learned, self.best, self.learned.vi
        return {
            "scenario": self.scenario.name,
            "K": lc.K.tolist(),
            "L": lc.L.tolist(),
            "P": lc.P.tolist(),
            "iterations": vi.iterations,
            "evaluations": vi.evaluations,
            "resets": vi.resets,
            "converged": vi.converged,
            "stop_reason": vi.stop_reason,
            "residual": vi.residual,
            "rank": lc.rank,
            "rank_required": lc.rank_required,
            "intervals": lc.intervals,
            "whiten": self.scenario.learning.whiten,
            "phi": lc.phi,
            "L_uncertainty": lc.L_uncertainty,
            "algorithm": self.scenario.learning.algorithm,
            "pi_iterations": lc.pi_iterations,
            "step": self.scenario.learning.step,
            "reference": {
                "K": best.K.tolist(), "L": best.L.tolist(), "P": best.P.tolist(),
                "X": best.X.tolist(), "U": best.U.tolist(),
                "model_based_vi": {"iterations": self.model_vi.iterations, "evaluations": self.model_vi.evaluations,
                                   "resets": self.model_vi.resets, "converged": self.model_vi.converged},
            },
            "errors": {"K": max_abs(lc.K, best.K), "L": max_abs(lc.L, best.L), "P": max_abs(lc.P, best.P)},
            "relative_errors": {"K": relative_error(lc.K, best.K), "L": relative_error(lc.L, best.L),
                                "P": relative_error(lc.P, best.P)},
            "fidelity": fidelity(self.scenario, lc.K, lc.L, self.window),
            "elapsed_s": self.elapsed_s,
        }


def learn(s: Scenario, callback: ViCallback | None = None,
          on_stage: Callable[[str], None] | None = None) -> LearnOutcome:
    """Fly the window, learn, and compare with the oracle. Raises ScenarioError for anything the user can fix.

    ``on_stage`` hears a short line as each stage starts; ``callback`` hears every VI evaluation.
    """
    say = on_stage or (lambda _text: None)
    start = time.perf_counter()
    say("oracle: ARE, regulator equations, Algorithm 1")
    best, model_vi = oracle_for(s)  # first: an unsolvable model is the scenario's fault, said before flying
    say(f"flying the learning window: {s.steps} samples over {s.learning.duration_s:g} s")
    traj = fly_learning_window(s)
    say("learning: data matrices and the rank condition")
    try:
        learned = learn_from(s, traj, callback)
    except LearningError as exc:
        raise ScenarioError(f"scenario {s.name}: {exc}") from exc
    return LearnOutcome(s, learned, best, model_vi, time.perf_counter() - start, traj)
