"""The nonlinear truth: chief and deputy as two bodies about an oblate Earth (point mass + J2), in an inertial frame.

The linear CW+J2 model (sim_bridge/model.py) is what the oracle solves; this is what the flight software would
meet. Both spacecraft are propagated by a fixed-step classical Runge–Kutta (RK4) in the Earth-centred inertial
frame, its step at most MAX_PHASE of the orbit (one step per sample at 100 Hz), and the deputy is reported in the
chief's Hill frame (x radial, y along-track, z cross-track, the rotating frame's velocity), the frame of the linear
model. The deputy is integrated as its inertial offset
δ = r_d − r_c from the chief, with δ̈ = g(r_c + δ) − g(r_c) + thrust: the offset is metres on an orbit of
thousands of kilometres, and integrating r_d itself would lose it to round-off and tolerance.

The thrust u is held in the Hill frame over each step (the frame turns with the chief within the step), and the
scenario's disturbance D v, the exosystem's effect the learner must reject, acts there too; v follows v̇ = Ev
exactly. Lengths are the scenario's units (m for docking, km for paper); μ = n² r³ makes the chief's circular
orbit the scenario's mean motion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from numerics.kron import Array
from sim_bridge.model import OutputRegulationModel, finite_thrust

# The largest orbital phase n·h of one RK4 step. RK4's local error is O((n h)^5): at 2e-3 rad that is ~3e-14 of
# the state per step, below what the offset's own round-off allows, and energy and h_z hold to 1e-12 over a third
# of an orbit of 1 s steps (tests/flight/test_nonlinear.py). solve_ivp (DOP853 at rtol 1e-12), which it replaces,
# cost ~0.5 ms a step in set-up and Python-level calls; a fixed step needs no error control.
MAX_PHASE = 2e-3


@dataclass(frozen=True)
class Orbit:
    """The chief's orbit and the Earth, in scenario length units."""

    radius: float  # of the chief's initial circular orbit
    inclination: float  # rad
    mu: float  # gravitational parameter, length³/s²
    j2: float
    earth_radius: float


def potential(r: Array, orbit: Orbit) -> float:
    """The gravitational potential whose gradient is :func:`gravity` (for the energy invariant)."""
    rn = float(np.linalg.norm(r))
    sin2 = (r[2] / rn) ** 2
    return -orbit.mu / rn * (1.0 - orbit.j2 * (orbit.earth_radius / rn) ** 2 * 0.5 * (3.0 * sin2 - 1.0))


def cross(a: Array, b: Array) -> Array:
    """a × b of two 3-vectors (np.cross costs ten times as much on arrays this small)."""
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
        n = math.sqrt(orbit.mu / orbit.radius**3)
        self.substeps = max(1, math.ceil(n * dt / MAX_PHASE))  # RK4 steps per sample

    @property
    def t(self) -> float:
        return self.k * self.dt

    @property
    def x(self) -> Array:
        return to_hill(self.chief, self.offset)

    @property
    def v(self) -> Array:
        return self._v.copy()

    def step(self, u: Array) -> None:
        """Hold ``u`` (Hill frame) over [t_k, t_{k+1}) and advance to step k+1."""
        u = finite_thrust(u, self.m)
        # Within one step the disturbance is D v0 + t D E v0 (the exosystem's ω·dt is ~1e-3, its square negligible)
        D = self.model.D[3:]
        push0, push1 = (u + D @ self._v).tolist(), (D @ (self.model.E @ self._v)).tolist()
        y = [*self.chief.tolist(), *self.offset.tolist()]
        h = self.dt / self.substeps
        for i in range(self.substeps):
            y = rk4_step(y, i * h, h, push0, push1, self.orbit)
        self.chief, self.offset = np.array(y[:6]), np.array(y[6:])
        self._v = self.exo_step @ self._v
        self.k += 1

    def change_dynamics(self, _A: Array) -> None:
        raise ValueError("the nonlinear plant's dynamics are its orbit's; a mean_motion_error needs the linear plant")


def rk4_step(y: list[float], t: float, h: float, push0: list[float], push1: list[float],
             orbit: Orbit) -> list[float]:
    """One classical Runge–Kutta step of :func:`rhs` from time t within the sample."""
    k1 = rhs(y, t, push0, push1, orbit)
    k2 = rhs([a + 0.5 * h * b for a, b in zip(y, k1, strict=True)], t + 0.5 * h, push0, push1, orbit)
    k3 = rhs([a + 0.5 * h * b for a, b in zip(y, k2, strict=True)], t + 0.5 * h, push0, push1, orbit)
    k4 = rhs([a + h * b for a, b in zip(y, k3, strict=True)], t + h, push0, push1, orbit)
    return [a + h / 6.0 * (b1 + 2.0 * (b2 + b3) + b4) for a, b1, b2, b3, b4 in zip(y, k1, k2, k3, k4, strict=True)]


def rhs(y: list[float], t: float, push0: list[float], push1: list[float], orbit: Orbit) -> list[float]:
    """d/dt [r_c, v_c, δ, δ̇], with the Hill-frame push (thrust and disturbance) push0 + t·push1 turned into the
    inertial frame. Plain floats: on 3-vectors numpy's per-call cost is most of the work."""
    x, yy, z, vx, vy, vz, dx, dy, dz, dvx, dvy, dvz = y
    gcx, gcy, gcz = gravity(x, yy, z, orbit)
    gdx, gdy, gdz = gravity(x + dx, yy + dy, z + dz, orbit)
    # the Hill frame's unit vectors: radial r/|r|, cross-track h/|h| (h = r × v), along-track ẑ × x̂
    rn = math.sqrt(x * x + yy * yy + z * z)
    ax, ay, az = x / rn, yy / rn, z / rn
    hx, hy, hz = yy * vz - z * vy, z * vx - x * vz, x * vy - yy * vx
    hn = math.sqrt(hx * hx + hy * hy + hz * hz)
    cx, cy, cz = hx / hn, hy / hn, hz / hn
    bx, by, bz = cy * az - cz * ay, cz * ax - cx * az, cx * ay - cy * ax
    p0, p1, p2 = (push0[0] + t * push1[0], push0[1] + t * push1[1], push0[2] + t * push1[2])
    return [vx, vy, vz, gcx, gcy, gcz, dvx, dvy, dvz,
            gdx - gcx + ax * p0 + bx * p1 + cx * p2,
            gdy - gcy + ay * p0 + by * p1 + cy * p2,
            gdz - gcz + az * p0 + bz * p1 + cz * p2]


def gravity(x: float, y: float, z: float, orbit: Orbit) -> tuple[float, float, float]:
    """Point mass plus J2 (the Earth's oblateness, z the pole) at inertial position (x, y, z), on plain floats:
    on 3-vectors numpy's per-call cost is most of the work, and this runs eight times a step."""
    rn2 = x * x + y * y + z * z
    mu_r3 = orbit.mu / (rn2 * math.sqrt(rn2))
    k = 1.5 * orbit.j2 * orbit.mu * orbit.earth_radius**2 / (rn2 * rn2 * math.sqrt(rn2))
    zz = 5.0 * z * z / rn2
    return (-mu_r3 * x - k * x * (1.0 - zz), -mu_r3 * y - k * y * (1.0 - zz), -mu_r3 * z - k * z * (3.0 - zz))


def energy(state: Array, orbit: Orbit) -> float:
    """Specific orbital energy (kinetic + point-mass + J2 potential) of an inertial [r; v]: conserved without thrust."""
    return 0.5 * float(state[3:] @ state[3:]) + potential(state[:3], orbit)
