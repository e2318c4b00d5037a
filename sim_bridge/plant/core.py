"""The plant core: exact propagation of the relative state and the exostate under a held thrust input.

Pure: no clock and no bus. ``step`` advances one sample period with u held constant over it (zero-order
hold), by the matrix exponential of :func:`sim_bridge.model.zoh_discretise`, so the truth it produces has
no integration error for the learner to mistake for dynamics.
"""

from __future__ import annotations

import numpy as np

from numerics.kron import Array
from sim_bridge.model import OutputRegulationModel, finite_thrust, zoh_discretise


class Plant:
    """z = [x; v] advanced by z ← Φ z + Γ u every ``dt`` seconds."""

    def __init__(self, model: OutputRegulationModel, dt: float, x0: Array, v0: Array) -> None:
        n, m, _, q = model.dims
        x0, v0 = np.asarray(x0, dtype=float), np.asarray(v0, dtype=float)
        if x0.shape != (n,) or v0.shape != (q,):
            raise ValueError(f"initial state must have {n} entries and initial exostate {q}; "
                             f"got {x0.shape[0]} and {v0.shape[0]}")
        self.model = model
        self.n, self.m = n, m
        self.dt = dt
        self.Phi, self.Gamma = zoh_discretise(model, dt)
        self.z = np.concatenate([x0, v0])
        self.k = 0

    @property
    def x(self) -> Array:
        return self.z[: self.n].copy()

    @property
    def v(self) -> Array:
        return self.z[self.n :].copy()

    @property
    def t(self) -> float:
        return self.k * self.dt

    def change_dynamics(self, A: Array) -> None:
        """The spacecraft's own dynamics change (a dynamics fault): propagate with A from the next step on."""
        m = self.model
        self.model = OutputRegulationModel(A=np.asarray(A, dtype=float), B=m.B, C=m.C, D=m.D, E=m.E, F=m.F)
        self.Phi, self.Gamma = zoh_discretise(self.model, self.dt)

    def step(self, u: Array) -> None:
        """Hold ``u`` over [t_k, t_{k+1}) and advance to step k+1."""
        u = finite_thrust(u, self.m)
        self.z = self.Phi @ self.z + self.Gamma @ u
        self.k += 1


class PositionSensor:
    """Relative position with white Gaussian noise of σ per axis, every ``every``-th step; velocity is not measured.

    Seeded, so the same seed gives the same noise sequence.
    """

    def __init__(self, sigma: float, every: int, seed: int) -> None:
        if sigma < 0 or every < 1:
            raise ValueError("sensor noise σ must be ≥ 0 and the sensor must measure every ≥ 1 steps")
        self.sigma = sigma
        self.every = every
        self.rng = np.random.default_rng(seed)

    def measure(self, k: int, x: Array) -> Array | None:
        """The measured position at step k, or None on the steps between sensor samples."""
        if k % self.every:
            return None
        return x[:3] + self.sigma * self.rng.standard_normal(3)


class RangeSensor:
    """An independent rangefinder: the distance to the chief, ‖r‖, with white Gaussian noise σ, every ``every``-th
    step (the abort monitor's period). Its own seeded noise and hardware: no fault of the position sensor reaches it."""

    def __init__(self, sigma: float, every: int, seed: int) -> None:
        if sigma <= 0 or every < 1:
            raise ValueError("a rangefinder needs σ > 0 and a period of ≥ 1 steps")
        self.sigma, self.every = sigma, every
        self.rng = np.random.default_rng(seed)

    def measure(self, k: int, x: Array) -> float | None:
        """The measured range at step k, or None between its samples."""
        if k % self.every:
            return None
        return max(0.0, float(np.linalg.norm(x[:3])) + self.sigma * float(self.rng.standard_normal()))
