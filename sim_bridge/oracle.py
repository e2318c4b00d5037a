"""The model-based optimum that the learner is judged against.

P* solves the ARE AᵀP + PA + Q − PBR⁻¹BᵀP = 0 (paper eq. ARE), K* = R⁻¹BᵀP*, (X*, U*) solve Problem 1
(the regulator equations XE = AX + BU + D, 0 = CX + F, at least Tr(XᵀQ̄X + UᵀR̄U)), and L* = U* + K*X*
(eq. Li*). Algorithm 1 (model-based VI) runs on the same value-iteration driver as the learner.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from numerics.kron import Array, vec
from numerics.lsq import InconsistentConstraintsError, equality_constrained_least_squares
from numerics.value_iteration import ViCallback, ViResult, value_iteration
from sim_bridge.model import OutputRegulationModel


class OracleError(ValueError):
    """The model-based problem has no solution: not stabilisable, or the regulator equations are unsolvable."""


@dataclass(frozen=True)
class Optimum:
    """The model-based optimal feedback-feedforward controller u* = −K* x + L* v."""

    P: Array
    K: Array
    X: Array
    U: Array
    L: Array


def riccati_residual(A: Array, B: Array, Q: Array, R: Array, P: Array) -> Array:
    """AᵀP + PA + Q − PBR⁻¹BᵀP: zero at the ARE solution, the VI update direction elsewhere."""
    PB = P @ B
    return A.T @ P + P @ A + Q - PB @ np.linalg.solve(R, PB.T)


def solve_are(A: Array, B: Array, Q: Array, R: Array) -> Array:
    """Stabilising solution P* of the ARE, by scipy; raises OracleError when (A, B) is not stabilisable."""
    try:
        P = scipy.linalg.solve_continuous_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise OracleError(f"the ARE has no stabilising solution ({exc}): check that (A, B) is stabilisable "
                          "and (A, √Q) detectable") from exc
    closed = A - B @ np.linalg.solve(R, B.T @ P)
    if np.max(np.linalg.eigvals(closed).real) >= 0:
        raise OracleError("the ARE solution does not stabilise A − BK*: (A, B) is not stabilisable")
    return 0.5 * (P + P.T)


def regulator_equations(model: OutputRegulationModel, Qbar: Array, Rbar: Array) -> tuple[Array, Array]:
    """Problem 1: the (X, U) solving XE = AX + BU + D, 0 = CX + F with the least Tr(XᵀQ̄X + UᵀR̄U).

    In vec form the constraints are (Eᵀ⊗I_n − I_q⊗A) vecX − (I_q⊗B) vecU = vec D and (I_q⊗C) vecX = −vec F.
    """
    A, B, C, D, E, F = model.A, model.B, model.C, model.D, model.E, model.F
    n, m, p, q = model.dims
    Iq = np.eye(q)
    M = np.block([
        [np.kron(E.T, np.eye(n)) - np.kron(Iq, A), -np.kron(Iq, B)],
        [np.kron(Iq, C), np.zeros((p * q, m * q))],
    ])
    b = np.concatenate([vec(D), -vec(F)])
    G = scipy.linalg.block_diag(np.kron(Iq, scipy.linalg.sqrtm(Qbar).real), np.kron(Iq, scipy.linalg.sqrtm(Rbar).real))
    try:
        z = equality_constrained_least_squares(G, np.zeros(G.shape[0]), M, b)
    except InconsistentConstraintsError as exc:
        raise OracleError(f"the regulator equations XE = AX + BU + D, CX + F = 0 are unsolvable ({exc}): "
                          "an exosystem frequency is a transmission zero of (A, B, C) (Assumption 4)") from exc
    X = z[: n * q].reshape(n, q, order="F")
    U = z[n * q:].reshape(m, q, order="F")
    return X, U


def optimum(model: OutputRegulationModel, Q: Array, R: Array, Qbar: Array, Rbar: Array) -> Optimum:
    """P*, K*, X*, U*, L* for the model (scipy's ARE and Problem 1)."""
    P = solve_are(model.A, model.B, Q, R)
    K = np.linalg.solve(R, model.B.T @ P)
    X, U = regulator_equations(model, Qbar, Rbar)
    return Optimum(P=P, K=K, X=X, U=U, L=U + K @ X)


def model_based_vi(model: OutputRegulationModel, Q: Array, R: Array, P0: Array, *, threshold: float, step: str,
                   reset_bound: float = 10.0, max_evaluations: int = 100_000,
                   callback: ViCallback | None = None) -> ViResult:
    """Algorithm 1: P̃_{k+1} = P_k + ε_k (P_kA + AᵀP_k + Q − P_kBR⁻¹BᵀP_k) with the B_r resets."""
    A, B = model.A, model.B

    def vi_map(P: Array) -> tuple[Array, Array]:
        return riccati_residual(A, B, Q, R, P), np.linalg.solve(R, B.T @ P)

    return value_iteration(vi_map, P0, Q=Q, R=R, threshold=threshold, step=step, reset_bound=reset_bound,
                           max_evaluations=max_evaluations, callback=callback)


def gain_cost(model: OutputRegulationModel, Q: Array, R: Array, K: Array, L: Array) -> dict[str, float]:
    """What u = −Kx + Lv costs on ``model``: the LQR cost trace P_K (P_K solves the closed loop's Lyapunov equation
    with Q + KᵀRK; the expected cost from x̄0 ~ N(0, I)), and the steady tracking error per unit exostate,
    ‖C X_K + F‖₂ with X_K the steady state x = X_K v of the closed loop (0 for the optimal L). Infinite when
    A − BK is not Hurwitz."""
    Acl = model.A - model.B @ K
    if np.max(np.linalg.eigvals(Acl).real) >= 0:
        return {"cost": math.inf, "tracking_error_gain": math.inf}
    P_K = scipy.linalg.solve_continuous_lyapunov(Acl.T, -(Q + K.T @ R @ K))
    # steady state: X E = Acl X + B L + D
    X_K = scipy.linalg.solve_sylvester(Acl, -model.E, -(model.B @ L + model.D))
    return {"cost": float(np.trace(P_K)), "tracking_error_gain": float(np.linalg.norm(model.C @ X_K + model.F, 2))}
