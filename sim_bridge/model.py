"""The plant the paper docks: Clohessy–Wiltshire with J2 (Schweighart–Sedwick), an exosystem, exact discretisation.

    v̇ = E v,   ẋ = A x + B u + D v,   e = C x + F v          (paper eqs. exosystem, x-system, e-system)

x = [x, y, z, ẋ, ẏ, ż] in the chief's Hill frame (x radial, y along-track, z cross-track), u the thrust
acceleration on each axis. Units are the scenario's: the paper works in km and s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from numerics.discretise import zoh
from numerics.kron import Array
from numerics.relative_motion import cw_state_matrix

J2_EARTH = 1.08262668e-3  # Earth's second zonal harmonic (EGM96), dimensionless
EARTH_RADIUS_KM = 6378.137  # WGS-84 equatorial radius


class ModelError(ValueError):
    """A model that cannot be built as asked: a wrong shape or a value out of range."""


@dataclass(frozen=True)
class OutputRegulationModel:
    """The matrices of the linear output regulation problem, shapes checked on construction."""

    A: Array  # n×n
    B: Array  # n×m
    C: Array  # p×n
    D: Array  # n×q
    E: Array  # q×q
    F: Array  # p×q

    def __post_init__(self) -> None:
        n, m = self.B.shape
        q = self.E.shape[0]
        p = self.C.shape[0]
        expected = {"A": (n, n), "B": (n, m), "C": (p, n), "D": (n, q), "E": (q, q), "F": (p, q)}
        for name, shape in expected.items():
            got = getattr(self, name).shape
            if got != shape:
                raise ModelError(f"matrix {name} must be {shape[0]}×{shape[1]} (n={n}, m={m}, p={p}, q={q}); got {got}")
            if not np.all(np.isfinite(getattr(self, name))):
                raise ModelError(f"matrix {name} has a non-finite entry")

    @property
    def dims(self) -> tuple[int, int, int, int]:
        """(n, m, p, q): state, input, output and exostate dimensions."""
        return self.A.shape[0], self.B.shape[1], self.C.shape[0], self.E.shape[0]


def finite_thrust(u: Array, m: int) -> Array:
    """``u`` as ``m`` finite floats, or ValueError saying what came: the input check of both plants (the linear one
    and the nonlinear truth). ndarray's .all(), not np.all: the wrapper had cost more than a linear step."""
    u = np.asarray(u, dtype=float)
    if u.shape != (m,) or not np.isfinite(u).all():
        raise ValueError(f"thrust must be {m} finite numbers, got {u!r}")
    return u


def j2_s(reference_radius: float, inclination_rad: float, j2: float, earth_radius: float) -> float:
    """Schweighart–Sedwick s = 3 J2 Re² / (8 r_ref²) · (1 + 3 cos 2i)."""
    return 3.0 * j2 * earth_radius**2 / (8.0 * reference_radius**2) * (1.0 + 3.0 * np.cos(2.0 * inclination_rad))


def cw_j2_matrices(
    mean_motion: float,
    reference_radius: float,
    inclination_deg: float,
    *,
    j2: float = J2_EARTH,
    earth_radius: float = EARTH_RADIUS_KM,
) -> tuple[Array, Array]:
    """A and B of the paper's eqs. (xddot)–(zddot), with c = √(1+s) (numerics.relative_motion.cw_state_matrix).
    B = [0; I3]: thrust acceleration on each axis.
    """
    if mean_motion <= 0 or reference_radius <= 0:
        raise ModelError("mean motion and reference radius must be positive")
    n = mean_motion
    s = j2_s(reference_radius, np.deg2rad(inclination_deg), j2, earth_radius)
    if 1.0 + s <= 0:
        raise ModelError(f"1 + s = {1.0 + s:.3g} must be positive for c = √(1+s)")
    B = np.vstack([np.zeros((3, 3)), np.eye(3)])
    return cw_state_matrix(n, float(s)), B


def exosystem_matrix(frequencies: list[float] | Array) -> Array:
    """E = bdiag([[0, ω_i], [−ω_i, 0]]): one undamped oscillator per frequency (rad/s)."""
    blocks = [np.array([[0.0, w], [-w, 0.0]]) for w in np.asarray(frequencies, dtype=float)]
    if not blocks:
        raise ModelError("the exosystem needs at least one frequency")
    return scipy.linalg.block_diag(*blocks)


def paper_disturbance_matrix(mean_motion: float, reference_radius: float, *, j2: float = J2_EARTH,
                             earth_radius: float = EARTH_RADIUS_KM) -> Array:
    """The paper's D (6×8): the J2 forcing −3 n̄² J2 Re²/r_ref driven by exostates 3, 6 (x), 5 (y), 1, 7 (z)."""
    d = -3.0 * mean_motion**2 * j2 * earth_radius**2 / reference_radius
    D = np.zeros((6, 8))
    D[3, 2] = D[3, 5] = d
    D[4, 4] = d
    D[5, 0] = D[5, 6] = d
    return D


def paper_tracking_matrix(q: int = 8) -> Array:
    """The paper's F = [I3 0] (3×q): the deputy tracks the reference position −(v1, v2, v3)."""
    return np.hstack([np.eye(3), np.zeros((3, q - 3))])


def position_output_matrix() -> Array:
    """C = [I3 0]: the regulated output is the relative position."""
    return np.hstack([np.eye(3), np.zeros((3, 3))])


def zoh_discretise(model: OutputRegulationModel, dt: float) -> tuple[Array, Array]:
    """Exact step of the joint state z = [x; v] under a zero-order-hold input: z_{k+1} = Φ z_k + Γ u_k.

    The exosystem rides along as part of the state, z' = [[A, D], [0, E]] z + [B; 0] u, so the only error
    left is rounding.
    """
    n, m, _, q = model.dims
    Az = np.block([[model.A, model.D], [np.zeros((q, n)), model.E]])
    Bz = np.vstack([model.B, np.zeros((q, m))])
    return zoh(Az, Bz, dt)
