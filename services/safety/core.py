"""Run-time assurance: the constraints that keep the deputy off the chief, and the filter every command passes.

The chief's centre is the origin of the relative frame (x radial, y along-track, z cross-track); r and ṙ are the
deputy's position and velocity, the first and last three states. The constraints (the scenario's [safety]):

* **keep-out**: ‖r‖ ≥ ρ, a sphere about the chief;
* **corridor**: inside the range r_c the deputy is inside the cone of half-angle θ about the docking axis a
  (a unit vector from the chief's centre out through its port): r·a ≥ ‖r‖ cos θ;
* **speed**: ‖ṙ‖ ≤ ν₀ + ν₁‖r‖, the speed limit that shrinks with range of Dunlap, Hibbard, Mote and Hobbs,
  "Comparing Run Time Assurance Approaches for Safe Spacecraft Docking", IEEE Control Systems Letters 6, 2022
  (ν₀ = 0.2 m/s, ν₁ = 4n̄ in 3-D; ν₁ = 2n̄ in their 2-D case);
* **thrust**: |u_i| ≤ the controller's per-axis thrust limit;
* **passive safety**: outside the corridor's range (and ``passive_range``), the thrust-free drift from the state
  (the nominal CW model) does not enter the keep-out sphere within a horizon: were the thrusters to fail now, the
  deputy would miss the chief. Inside r_c, where a final approach is never passively safe, the corridor takes
  over; a scenario with no corridor marks its final approach with ``passive_range``.

**The filter** (``SafetyFilter``) changes the desired command as little as possible, min ½‖u − u_d‖², subject
to one control barrier function constraint per active constraint and the thrust box. Keep-out and corridor have
relative degree two in u, so they enter as exponential CBFs, ḧ + (α₁+α₂)ḣ + α₁α₂h ≥ 0 (α₁ = α₂ = α, the
``barrier_rate``); the speed limit has relative degree one, ḣ + αh ≥ 0. h's derivatives use the nominal CW
drift for the mean motion the vehicle holds, as the estimator does (no J2, no unknown drag); the filter acts on
the estimate, never the truth. Passive safety is a first-order CBF on h = min over the horizon of the drift's
distance minus ρ: the drift from x is Φ(τ)x, so at the closest sample τ* (unit direction n̂ from the chief)
ḣ = n̂ᵀṙ(τ*) + n̂ᵀΦ_rv(τ*) u (the envelope theorem: the minimum moves with its own point), and the row is
n̂ᵀΦ_rv(τ*) u ≥ −α h − n̂ᵀṙ(τ*). A command moves the closest approach through the velocity it adds, so the
row steers the drift off the sphere long before the deputy is near it. Each CBF row has a slack, weighed 1e6
against the command's change: where the thrust box cannot keep a constraint the QP is still solved, keeps it as
nearly as the thrusters allow, and the result says so (``unkept``).

**Why quadprog** (Goldfarb–Idnani, dense, active set): the QP has three unknowns plus one slack per CBF row,
and its matrix changes every step. Measured here on 2,000 random problems of this shape: quadprog 26 µs p50,
85 µs p99; DAQP 34 / 76 µs; Clarabel 255 / 420 µs; OSQP 750 / 1,270 µs. The sparse solvers pay a new
factorisation every step; the issue's target is 200 µs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated

import msgspec
import numpy as np
import quadprog
from msgspec import Meta

from numerics.kron import Array

CONSTRAINTS = ("keep_out", "corridor", "speed", "passive_safety")
SLACK_WEIGHT = 1e6  # a unit of slack (in h's units) against a unit of command change: keep the constraint first
UNKEPT = 1e-9  # slack beyond this: the thrust box could not keep the constraint this step
# Points of the drift over the horizon, for the filter and the judge alike: 600 s in 3 s steps, where the
# closest approach of a drift at 0.1 m/s moves 0.3 m between two (50 points, 12 s apart, moved it 1.2 m)
PASSIVE_SAMPLES = 201
MARGIN_CHUNK = 4096  # states judged at once: the drifts of a chunk take 19 MB
# The filter limits the estimate's speed; the truth's may be faster by the estimate's error. Holding the limit this
# many σ inside keeps the truth under it wherever the estimator is consistent (the 3σ band it is judged by).
SPEED_SIGMAS = 3.0
CORRIDOR_REACH = 1.5  # inside the cone the wall's barrier acts from this multiple of r_c inward
ABORT_PERIOD_S = 0.1  # the abort monitor judges every this long (rounded to whole command holds)
ABORT_LAG_PERIODS = 2  # its verdict is heeded this many periods after the step judged. Lockstep waits for it: with
# one period that wait cost ~8 % against no wait at all (two 150 s flights each, noisy); with two, 3 %, inside noise


class SafetyLimits(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """The scenario's [safety] section: the constraints, and whether the filter enforces them."""

    enabled: Annotated[bool, Meta(description="the run-time assurance filter acts on every command")] = False
    keep_out_radius: Annotated[float, Meta(ge=0, description="radius ρ of the keep-out sphere about the chief's "
                                                             "centre, scenario length (0: none)")] = 0.0
    docking_axis: Annotated[list[float], Meta(min_length=3, max_length=3,
                                              description="direction from the chief's centre out through its "
                                                          "port (normalised)")] = msgspec.field(
        default_factory=lambda: [0.0, -1.0, 0.0])
    corridor_half_angle_deg: Annotated[float, Meta(gt=0, lt=90, description="half-angle θ of the approach "
                                                                            "cone, degrees")] = 20.0
    corridor_range: Annotated[float, Meta(ge=0, description="inside this range the deputy must be inside the "
                                                            "cone, scenario length (0: no corridor)")] = 0.0
    speed_base: Annotated[float, Meta(ge=0, description="ν₀ of the speed limit ‖ṙ‖ ≤ ν₀ + ν₁‖r‖, scenario "
                                                        "length/s (0 with ν₁ 0: no limit)")] = 0.0
    speed_slope: Annotated[float, Meta(ge=0, description="ν₁ of the speed limit, 1/s")] = 0.0
    passive_horizon_s: Annotated[float, Meta(ge=0, description="passive safety: outside corridor_range and "
                                                               "passive_range the thrust-free drift may not enter "
                                                               "the keep-out sphere within this long, s (0: none)")
                                 ] = 0.0
    passive_range: Annotated[float, Meta(ge=0, description="passive safety is asked only outside this range too, "
                                                           "scenario length: the final approach to a port near "
                                                           "the sphere cannot be passively safe, and a corridor's "
                                                           "range marks it where there is one")] = 0.0
    barrier_rate: Annotated[float, Meta(gt=0, description="α of the barrier constraints, 1/s: how fast the "
                                                          "filter lets a constraint's margin close")] = 0.1
    disturbance_bound: Annotated[float, Meta(ge=0, description="an acceleration the filter and the abort monitor "
                                                               "hold out against in any direction, beyond the "
                                                               "command (a thruster stuck open, unmodelled "
                                                               "drag), scenario length/s² (0: none)")] = 0.0
    abort: Annotated[bool, Meta(description="the independent abort monitor runs (its own process): it orders the "
                                            "retreat when one begun after the reaction time would come within "
                                            "abort_margin of the keep-out sphere")] = False
    abort_margin: Annotated[float, Meta(ge=0, description="the retreat's predicted closest approach to the keep-out "
                                                          "sphere's surface below which the monitor aborts, "
                                                          "scenario length")] = 0.1
    abort_reaction_s: Annotated[float, Meta(gt=0, description="how long the monitor assumes the command it judged "
                                                              "is held before a retreat starts, s (at least "
                                                              "three of its periods)")] = 1.0
    abort_horizon_s: Annotated[float, Meta(gt=0, le=3600, description="how far ahead the monitor predicts the "
                                                                      "retreat and its drift, s")] = 120.0
    retreat_speed: Annotated[float, Meta(ge=0, description="the retreat an abort flies (the monitor's or an "
                                                           "operator's): full thrust straight away from the chief "
                                                           "until moving away at this speed, then SAFE held until "
                                                           "an operator resumes, scenario length/s (0: no retreat, "
                                                           "an abort holds SAFE at once)")] = 0.0
    escape_range: Annotated[float, Meta(ge=0, description="inside this range of the chief a fault that would send "
                                                          "the controller to SAFE starts the retreat instead: near "
                                                          "the chief an approach is not resumed after an anomaly, "
                                                          "scenario length (0: never; needs retreat_speed)")] = 0.0

    @property
    def axis(self) -> Array:
        a = np.asarray(self.docking_axis, dtype=float)
        return a / np.linalg.norm(a)

    @property
    def speeds(self) -> bool:
        return self.speed_base > 0 or self.speed_slope > 0

    @property
    def passives(self) -> bool:
        """Passive safety is declared (it needs a sphere to miss)."""
        return self.passive_horizon_s > 0 and self.keep_out_radius > 0

    @property
    def passive_from(self) -> float:
        """The range outside which passive safety is asked: beyond the corridor's and passive_range."""
        return max(self.corridor_range, self.passive_range, self.keep_out_radius)

    def check(self) -> str | None:
        """Why the section cannot be flown, or None (what msgspec's bounds cannot say)."""
        if not np.all(np.isfinite(self.docking_axis)) or np.linalg.norm(self.docking_axis) == 0:
            return "safety.docking_axis must be a non-zero direction"
        if self.corridor_range and self.corridor_range <= self.keep_out_radius:
            return "safety.corridor_range must exceed safety.keep_out_radius (the corridor leads into the sphere)"
        if self.escape_range > 0 and self.retreat_speed <= 0:
            return "safety.escape_range needs a safety.retreat_speed: the retreat is what a fault near the chief starts"
        if self.abort and self.retreat_speed <= 0:
            return "safety.abort needs a safety.retreat_speed: the retreat is what the monitor orders"
        if self.abort and self.keep_out_radius <= 0:
            return "safety.abort needs a safety.keep_out_radius: the monitor guards the keep-out sphere"
        least = (ABORT_LAG_PERIODS + 1) * ABORT_PERIOD_S
        if self.abort and self.abort_reaction_s < least:
            return (f"safety.abort_reaction_s must be at least {least:g} s: the monitor's period and the "
                    f"{ABORT_LAG_PERIODS} after it before the controller heeds its verdict")
        return None


@dataclass(frozen=True)
class Retreat:
    """The collision-avoidance manoeuvre an abort flies: full thrust straight away from the chief (within the
    per-axis thrust box) until the deputy moves away at ``speed``. The line from the chief is fixed when the
    retreat starts. Along V-bar (docking's axis) the coast that follows drifts below the chief and clears it."""

    speed: float
    axis: Array  # the direction at the chief's centre, where the line from it is undefined
    escape_range: float = 0.0  # inside it a fault starts the retreat (0: never)

    @classmethod
    def of(cls, limits: SafetyLimits) -> Retreat | None:
        return cls(limits.retreat_speed, limits.axis, limits.escape_range) if limits.retreat_speed > 0 else None

    def direction(self, r: Array) -> Array:
        dist = float(np.linalg.norm(r))
        return np.asarray(r, dtype=float) / dist if dist > 0 else self.axis

    @staticmethod
    def thrust(d: Array, thrust_limit: float) -> Array:
        return thrust_limit * d / np.max(np.abs(d))

    def burn_s(self, d: Array, v: Array, thrust_limit: float, against: float = 0.0) -> float:
        """How long the thrust lasts from velocity v, with ``against`` of it pushed back (the drift's own
        acceleration neglected: tens of seconds against an orbit of an hour and a half)."""
        return max(0.0, (self.speed - float(d @ v)) / (float(d @ self.thrust(d, thrust_limit)) - against))


def cw_transition(n: float, t: Array) -> Array:
    """The CW state transition matrices Φ(t) (len(t), 6, 6): the thrust-free drift, x(t) = Φ(t) x(0)."""
    s, c = np.sin(n * t), np.cos(n * t)
    Phi = np.zeros((len(t), 6, 6))
    Phi[:, 0, 0], Phi[:, 0, 3], Phi[:, 0, 4] = 4 - 3 * c, s / n, 2 * (1 - c) / n
    Phi[:, 1, 0], Phi[:, 1, 1] = 6 * (s - n * t), 1
    Phi[:, 1, 3], Phi[:, 1, 4] = -2 * (1 - c) / n, (4 * s - 3 * n * t) / n
    Phi[:, 2, 2], Phi[:, 2, 5] = c, s / n
    Phi[:, 3, 0], Phi[:, 3, 3], Phi[:, 3, 4] = 3 * n * s, c, 2 * s
    Phi[:, 4, 0], Phi[:, 4, 3], Phi[:, 4, 4] = 6 * n * (c - 1), -2 * s, 4 * c - 3
    Phi[:, 5, 2], Phi[:, 5, 5] = -n * s, c
    return Phi


def margins(limits: SafetyLimits, x: Array, n: float) -> dict[str, Array]:
    """Each constraint's margin at states x (N, 6), in its own units (< 0: violated; NaN where it does not
    apply): keep-out ‖r‖ − ρ, corridor r·a − ‖r‖cos θ inside r_c, speed ν₀ + ν₁‖r‖ − ‖ṙ‖, passive safety the
    closest the thrust-free drift comes over the horizon minus ρ, outside r_c."""
    x = np.atleast_2d(x)
    r, v = x[:, :3], x[:, 3:]
    dist = np.linalg.norm(r, axis=1)
    out: dict[str, Array] = {}
    if limits.keep_out_radius > 0:
        out["keep_out"] = dist - limits.keep_out_radius
    if limits.corridor_range > 0:
        cone = r @ limits.axis - dist * math.cos(math.radians(limits.corridor_half_angle_deg))
        out["corridor"] = np.where(dist <= limits.corridor_range, cone, np.nan)
    if limits.speeds:
        out["speed"] = limits.speed_base + limits.speed_slope * dist - np.linalg.norm(v, axis=1)
    if limits.passives:
        to_r = drift_samples(limits.passive_horizon_s, n)[:, :3, :].reshape(-1, 6)  # positions (samples·3, 6)
        closest = np.empty(len(x))
        for i in range(0, len(x), MARGIN_CHUNK):  # one product per chunk, not an einsum over every state
            drift = (to_r @ x[i:i + MARGIN_CHUNK].T).reshape(PASSIVE_SAMPLES, 3, -1)
            closest[i:i + MARGIN_CHUNK] = np.sqrt(np.einsum("sin,sin->sn", drift, drift)).min(axis=0)
        outside = dist > limits.passive_from
        out["passive_safety"] = np.where(outside, closest - limits.keep_out_radius, np.nan)
    return out


def drift_samples(horizon_s: float, n: float) -> Array:
    """Φ(τ) at the passive-safety samples over the horizon, (PASSIVE_SAMPLES, 6, 6): the thrust-free drift at
    each τ is this times the state. The judge and the filter look at the same points."""
    return cw_transition(n, np.linspace(0.0, horizon_s, PASSIVE_SAMPLES))


def judged(limits: SafetyLimits, t: Array, x: Array, n: float) -> dict[str, dict[str, float | int | None]]:
    """Each declared constraint over a flight's states x at times t: its smallest margin where it applies (None:
    it never did), the steps that broke it and when it was first broken (None: never)."""
    out: dict[str, dict[str, float | int | None]] = {}
    for name, m in margins(limits, x, n).items():
        applies = ~np.isnan(m)
        broken = applies & (m < 0)
        out[name] = {"min_margin": float(np.min(m[applies])) if applies.any() else None,
                     "violated_steps": int(broken.sum()),
                     "first_violation_s": float(t[np.argmax(broken)]) if broken.any() else None}
    return out


@dataclass(frozen=True)
class Filtered:
    """One command through the filter: what the thrusters get, the constraints the desired command would have
    broken (empty: it passed unchanged), and those the thrust limits could not keep."""

    u: Array
    active: tuple[str, ...]
    unkept: tuple[str, ...]

    @property
    def intervened(self) -> bool:
        return bool(self.active)


Vec = tuple[float, float, float]


def _dot(a: Vec, b: Vec) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


class SafetyFilter:
    """The CBF quadratic program of the module docstring, for the vehicle's nominal mean motion ``n`` and a
    command held ``hold_s`` seconds."""

    def __init__(self, limits: SafetyLimits, n: float, hold_s: float) -> None:
        self.limits, self.n, self.hold_s = limits, n, hold_s
        self.axis: Vec = tuple(float(c) for c in limits.axis)  # type: ignore[assignment]
        self.cos = math.cos(math.radians(limits.corridor_half_angle_deg))
        # The drift at the horizon's samples, fixed by n: Φ(τ) (samples, 6, 6); the squared distance of every sample
        # in one product, ‖Φ_r(τ)x‖² = vec(Φ_rᵀΦ_r)·vec(xxᵀ) (samples, 36), a third of the time the drift's positions
        # and their norms took; and Φ_rv as plain floats (see passive_row)
        self.drift = drift_samples(limits.passive_horizon_s, n)
        r = self.drift[:, :3, :]
        self.drift_gram = np.ascontiguousarray(np.einsum("sji,sjk->sik", r, r).reshape(PASSIVE_SAMPLES, 36))
        self.drift_rv = r[:, :, 3:].tolist()
        self._programs: dict[int, tuple[Array, Array]] = {}  # see _program

    def rows(self, x: Array, thrust_limit: float, speed_sigma: float = 0.0) -> list[tuple[str, Vec, float]]:
        """The barrier constraints at the estimate x as rows g·u ≥ b: (constraint, g, b). Each is tightened by
        what one hold of full thrust can add between two commands (the barriers hold at the command steps); the
        speed limit also by SPEED_SIGMAS of the estimate's speed error, ``speed_sigma`` (RMS of its velocity error).
        Plain floats: on 3-vectors numpy's per-call overhead was most of the filter's time."""
        lim, n, alpha = self.limits, self.n, self.limits.barrier_rate
        rx, ry, rz, vx, vy, vz = (float(c) for c in x[:6])
        r, v = (rx, ry, rz), (vx, vy, vz)
        a0 = (3 * n * n * rx + 2 * n * vy, -2 * n * vx, -n * n * rz)  # the drift's acceleration: r'' = a0 + u
        speed2 = vx * vx + vy * vy + vz * vz
        dv = math.sqrt(3) * thrust_limit * self.hold_s  # speed one hold can add
        margin = 0.5 * dv * self.hold_s + math.sqrt(speed2) * self.hold_s  # and distance
        dist = math.sqrt(rx * rx + ry * ry + rz * rz)
        out: list[tuple[str, Vec, float]] = []
        if dist == 0:
            return out  # at the chief's centre no direction is defined; nothing the filter can do
        rhat = (rx / dist, ry / dist, rz / dist)
        d_dist = _dot(rhat, v)  # d‖r‖/dt
        curv = (speed2 - d_dist**2) / dist  # ‖r‖'' = rhat·r'' + curv

        delta = lim.disturbance_bound  # the worst disturbance d, ‖d‖ ≤ δ, takes g·d = −‖g‖δ from each row

        def outside(name: str, radius: float) -> tuple[str, Vec, float]:
            """Stay outside the ball of this radius: h = ‖r‖ − radius,
            h'' = rhat·(a0 + u + d) + curv ≥ −2α h' − α² h."""
            h = dist - radius - margin
            return name, rhat, -(_dot(rhat, a0) + curv + 2 * alpha * d_dist + alpha**2 * h) + delta

        if lim.keep_out_radius > 0:
            out.append(outside("keep_out", lim.keep_out_radius))
        if lim.corridor_range > 0:
            # The safe set is the union of the cone and the outside of the ball of radius r_c: outside the cone
            # the barrier is the ball (the deputy slides along it to the cone, the one way in); inside the cone,
            # near or within r_c, it is the cone's wall.
            a, cos = self.axis, self.cos
            h_cone = _dot(r, a) - dist * cos
            if h_cone < 0:
                out.append(outside("corridor", lim.corridor_range))
            elif dist <= CORRIDOR_REACH * lim.corridor_range:
                h, dh = h_cone - margin, _dot(v, a) - cos * d_dist
                g = (a[0] - cos * rhat[0], a[1] - cos * rhat[1], a[2] - cos * rhat[2])  # h'' = g·(a0 + u) − cos·curv
                out.append(("corridor", g, -(_dot(g, a0) - cos * curv + 2 * alpha * dh + alpha**2 * h)
                            + delta * math.sqrt(_dot(g, g))))
        if lim.passives and dist > lim.passive_from:
            row = self.passive_row(np.asarray(x[:6], dtype=float), dv, alpha, delta)
            if row is not None:
                out.append(row)
        if lim.speeds:
            cap = max(0.0, lim.speed_base + lim.speed_slope * dist - dv - SPEED_SIGMAS * speed_sigma)
            h = cap**2 - speed2
            # h' = 2 cap ν₁ ‖r‖' − 2 v·(a0 + u) ≥ −α h  ⇔  −2v·u ≥ −α h − 2 cap ν₁ ‖r‖' + 2 v·a0
            out.append(("speed", (-2 * vx, -2 * vy, -2 * vz),
                        -alpha * h - 2 * cap * lim.speed_slope * d_dist + 2 * _dot(v, a0)
                        + 2 * delta * math.sqrt(speed2)))
        return out

    def _program(self, k: int) -> tuple[Array, Array]:
        """The QP's matrices for k barrier rows, all but the rows' gradients fixed by k: unknowns z = (u, s),
        ½‖u − u_d‖² + ½ w‖s‖² s.t. g_i·u + s_i ≥ b_i, s ≥ 0, −limit ≤ u ≤ limit. (H, Cᵀ) as quadprog takes them,
        Cᵀ a fresh copy for the caller to fill (built once per k: assembling them each time was a quarter of an
        intervening command's time)."""
        if k not in self._programs:
            H = np.diag(np.concatenate([np.ones(3), np.full(k, SLACK_WEIGHT)]))
            C = np.zeros((2 * k + 6, 3 + k))
            C[:k, 3:] = C[k:2 * k, 3:] = np.eye(k)  # each row's slack, and the slack's own s ≥ 0
            C[2 * k:2 * k + 3, :3], C[2 * k + 3:, :3] = -np.eye(3), np.eye(3)  # the thrust box
            self._programs[k] = (H, np.ascontiguousarray(C.T))
        H, CT = self._programs[k]
        return H, CT.copy()

    def passive_row(self, x: Array, dv: float, alpha: float, delta: float) -> tuple[str, Vec, float] | None:
        """Passive safety's row (module docstring): at the drift's closest sample τ*, g = n̂ᵀΦ_rv(τ*) is what a
        velocity change does to the closest distance. Tightened by what one hold's velocity (dv) moves it; None
        when the drift passes through the chief's centre, where no direction is defined."""
        j = int((self.drift_gram @ (x[:, None] * x).ravel()).argmin())  # the closest sample τ*
        px, py, pz, vx, vy, vz = (self.drift[j] @ x).tolist()  # the drift's position and velocity at τ*
        dist = math.sqrt(px * px + py * py + pz * pz)
        if dist == 0:
            return None
        n0, n1, n2 = px / dist, py / dist, pz / dist
        # g = n̂ᵀΦ_rv(τ*) in plain floats: on 3-vectors numpy's per-call overhead was half the row's time
        r0, r1, r2 = self.drift_rv[j]
        g = (n0 * r0[0] + n1 * r1[0] + n2 * r2[0], n0 * r0[1] + n1 * r1[1] + n2 * r2[1],
             n0 * r0[2] + n1 * r1[2] + n2 * r2[2])
        gn = math.sqrt(_dot(g, g))
        h = dist - self.limits.keep_out_radius - gn * dv
        closing = n0 * vx + n1 * vy + n2 * vz  # n̂ᵀṙ(τ*): ~0 at a minimum inside the horizon
        return "passive_safety", g, -alpha * h - closing + delta * gn

    def filter(self, x: Array, u_desired: Array, thrust_limit: float, speed_sigma: float = 0.0) -> Filtered:
        """The command nearest ``u_desired`` that keeps every barrier constraint within the thrust box, at the
        estimate x whose speed is uncertain by ``speed_sigma`` (see rows)."""
        u_d = np.clip(np.asarray(u_desired, dtype=float), -thrust_limit, thrust_limit)
        rows = self.rows(x, thrust_limit, speed_sigma)
        ud = tuple(float(c) for c in u_d)
        broken = [(name, g, b) for name, g, b in rows if _dot(g, ud) < b]
        if not broken:
            return Filtered(u_d, (), ())  # the desired command keeps every constraint: nothing to solve
        k = len(rows)
        H, CT = self._program(k)
        CT[:3, :k] = np.array([g for _name, g, _b in rows]).T  # the rows' gradients; the rest is fixed by k
        a = np.zeros(3 + k)
        a[:3] = u_d
        b = np.zeros(2 * k + 6)
        b[:k] = [b for _name, _g, b in rows]
        b[2 * k:] = -thrust_limit
        z = quadprog.solve_qp(H, a, CT, b)[0]
        u = np.clip(z[:3], -thrust_limit, thrust_limit)  # the solver's last ulp outside the box
        unkept = tuple(name for (name, _g, _b), s in zip(rows, z[3:], strict=True) if s > UNKEPT)
        return Filtered(u, tuple(name for name, _g, _b in broken), unkept)
