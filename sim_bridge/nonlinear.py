"""The nonlinear truth: chief and deputy as two bodies about an oblate Earth (point mass + J2), in an inertial frame.

The linear CW+J2 model (sim_bridge/model.py) is what the oracle solves; this is what the flight software would
meet. Both spacecraft are propagated by scipy's solve_ivp (DOP853, tight tolerances) in the Earth-centred
inertial frame, and the deputy is reported in the chief's Hill frame (x radial, y along-track, z cross-track,
the rotating frame's velocity), the frame of the linear model. The deputy is integrated as its inertial offset
δ = r_d − r_c from the chief, with δ̈ = g(r_c + δ) − g(r_c) + thrust: the offset is metres on an orbit of
thousands of kilometres, and integrating r_d itself would lose it to round-off and tolerance.

The thrust u is held in the Hill frame over each step (the frame turns with the chief within the step), and the
scenario's disturbance D v, the exosystem's effect the learner must reject, acts there too; v follows v̇ = Ev
exactly. Lengths are the scenario's units (m for docking, km for paper); μ = n² r³ makes the chief's circular
orbit the scenario's mean motion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.integrate
import scipy.linalg

from numerics.kron import Array
from sim_bridge.model import OutputRegulationModel

RTOL = 1e-12  # relative tolerance of every solve_ivp call


@dataclass(frozen=True)
class Orbit:
    """The chief's orbit and the Earth, in scenario length units."""

    radius: float  # of the chief's initial circular orbit
    inclination: float  # rad
    mu: float  # gravitational parameter, length³/s²
    j2: float
    earth_radius: float


def gravity(r: Array, orbit: Orbit) -> Array:
    """Point mass plus J2 (the Earth's oblateness, z the pole) at inertial position r."""
    x, y, z = r
    rn2 = float(r @ r)
    rn = np.sqrt(rn2)
    k = 1.5 * orbit.j2 * orbit.mu * orbit.earth_radius**2 / rn2**2.5
    zz = 5.0 * z * z / rn2
    return -orbit.mu * r / rn**3 - k * np.array([x * (1.0 - zz), y * (1.0 - zz), z * (3.0 - zz)])


def potential(r: Array, orbit: Orbit) -> float:
    """The gravitational potential whose gradient is :func:`gravity` (for the energy invariant)."""
    rn = float(np.linalg.norm(r))
    sin2 = (r[2] / rn) ** 2
    return -orbit.mu / rn * (1.0 - orbit.j2 * (orbit.earth_radius / rn) ** 2 * 0.5 * (3.0 * sin2 - 1.0))


def cross(a: Array, b: Array) -> Array:
    """a × b of two 3-vectors (np.cross costs ten times as much on arrays this small, inside every ODE step)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def hill_frame(r: Array, v: Array) -> tuple[Array, Array]:
    """The rotation R (rows: radial, along-track, cross-track unit vectors) and the frame's angular velocity ω."""
    h = cross(r, v)
    xh = r / np.sqrt(r @ r)
    zh = h / np.sqrt(h @ h)
    R = np.vstack([xh, cross(zh, xh), zh])
    return R, h / float(r @ r)


def to_hill(chief: Array, deputy_offset: Array) -> Array:
    """[ρ; ρ̇] of the deputy in the chief's Hill frame from the chief's [r; v] and the deputy's inertial [δ; δ̇]."""
    R, w = hill_frame(chief[:3], chief[3:])
    d, dv = deputy_offset[:3], deputy_offset[3:]
    return np.concatenate([R @ d, R @ (dv - cross(w, d))])


def from_hill(chief: Array, x: Array) -> Array:
    """The deputy's inertial offset [δ; δ̇] from its Hill-frame state x."""
    R, w = hill_frame(chief[:3], chief[3:])
    d = R.T @ x[:3]
    return np.concatenate([d, R.T @ x[3:] + cross(w, d)])


def circular_chief(orbit: Orbit) -> Array:
    """The chief on a circular orbit of the given radius and inclination, at the ascending node."""
    speed = np.sqrt(orbit.mu / orbit.radius)
    i = orbit.inclination
    return np.array([orbit.radius, 0.0, 0.0, 0.0, speed * np.cos(i), speed * np.sin(i)])


class TwoBodyPlant:
    """The :class:`sim_bridge.plant.core.Plant` interface (x, v, t, k, step, model) over the nonlinear truth.

    ``model`` is the linear model of the scenario: the plant uses its C, D, E and F (outputs, disturbance,
    exosystem), never its A or B."""

    def __init__(self, model: OutputRegulationModel, orbit: Orbit, dt: float, x0: Array, v0: Array) -> None:
        self.model, self.orbit, self.dt = model, orbit, dt
        self.n, self.m = model.A.shape[0], model.B.shape[1]
        self.k = 0
        self.chief = circular_chief(orbit)
        self.offset = from_hill(self.chief, np.asarray(x0, dtype=float))
        self._v = np.asarray(v0, dtype=float)
        self.exo_step = scipy.linalg.expm(model.E * dt)

    @property
    def t(self) -> float:
        return self.k * self.dt

    @property
    def x(self) -> Array:
        return to_hill(self.chief, self.offset)

    @property
    def v(self) -> Array:
        return self._v.copy()

    def rhs(self, t: float, y: Array, u: Array, v0: Array) -> Array:
        """d/dt [r_c, v_c, δ, δ̇] with u (and D v) held in the Hill frame; t is relative to the step's start."""
        rc, vc, d, dv = y[:3], y[3:6], y[6:9], y[9:]
        R, _ = hill_frame(rc, vc)
        v = v0 + t * (self.model.E @ v0)  # within one step: the exosystem's ω·dt is ~1e-3, its square negligible
        push = R.T @ (np.asarray(u) + self.model.D[3:] @ v)  # thrust and the exosystem's disturbance
        gc = gravity(rc, self.orbit)
        return np.concatenate([vc, gc, dv, gravity(rc + d, self.orbit) - gc + push])

    def step(self, u: Array) -> None:
        """Hold ``u`` (Hill frame) over [t_k, t_{k+1}) and advance to step k+1."""
        u = np.asarray(u, dtype=float)
        if u.shape != (self.m,) or not np.all(np.isfinite(u)):
            raise ValueError(f"thrust must be {self.m} finite numbers, got {u!r}")
        y0 = np.concatenate([self.chief, self.offset])
        scale = np.concatenate([np.full(6, self.orbit.radius * 1e-12), np.full(6, 1e-12)])
        # first_step: one step per sample is within the tolerances here, and skips the step-size guess's evaluations
        sol = scipy.integrate.solve_ivp(self.rhs, (0.0, self.dt), y0, method="DOP853", rtol=RTOL, atol=scale,
                                        args=(u, self._v), first_step=self.dt)
        if not sol.success:
            raise RuntimeError(f"the nonlinear plant failed to propagate step {self.k}: {sol.message}")
        y = sol.y[:, -1]
        self.chief, self.offset = y[:6], y[6:]
        self._v = self.exo_step @ self._v
        self.k += 1

    def change_dynamics(self, _A: Array) -> None:
        raise ValueError("the nonlinear plant's dynamics are its orbit's; a mean_motion_error needs the linear plant")


def energy(state: Array, orbit: Orbit) -> float:
    """Specific orbital energy (kinetic + point-mass + J2 potential) of an inertial [r; v]: conserved without thrust."""
    return 0.5 * float(state[3:] @ state[3:]) + potential(state[:3], orbit)
