"""The value-iteration loop shared by Algorithm 1 (model-based) and Algorithm 2 (data-driven).

Both algorithms iterate

    P̃_{k+1} = P_k + ε_k G(P_k),     G(P) = H(P) + Q − K(P)ᵀ R K(P),

where H(P) = AᵀP + PA and K(P) = R⁻¹BᵀP come from the model (Algorithm 1) or from a least-squares
solve on data (Algorithm 2). G is the Riccati residual, so the iteration is an explicit Euler
integration of the Riccati flow dP/ds = G(P), whose stable fixed point is the ARE solution P*.
Leaving the reset set B_r sends P back to P0 with the next, larger set.

Two step rules:

* ``"paper"``: ε_k = 1/(k+1), the paper's ε_k = 1/k counted from k = 1, with the paper's reset sets
  B_r = {P ⪰ 0, |P| ≤ b(r+1)}. After k steps the flow has run for only ln k, so on slowly converging
  weights it cannot meet a tight threshold in any practical number of iterations; the result then says
  so (``converged = False``).
* ``"adaptive"``: ε_k is chosen each step so that the residual changes by at most a fixed fraction
  ``rtol`` of itself along the step, |G(P̃) − G(P)| ≤ 2·rtol·|G(P)|. This is the Euler/Heun
  difference of an ODE solver, measured relative to the residual instead of P (in Frobenius norms,
  which only steer the step): it keeps every step inside Euler's stability region of the linearised
  flow, so no scenario needs its own step, and lets the step grow freely while the flow is smooth.
  It needs no stabilising initial gain, like the paper's rule, since it only follows the same flow
  faster. Its reset sets grow geometrically, B_r = {P ⪰ 0, |P| ≤ b·10^r}: with the adaptive step a
  reset only says |P*| lies beyond the bound, and a linear growth would climb from P0 once per b of
  |P*| (|P*| ≈ 1e3 from b = 10 took ~100 resets), so no scenario needs b measured into place.

The stop rule is the paper's, |P_k − P_{k−1}|/ε_{k−1} = |G(P_{k−1})| in the induced 2-norm, made
scale-free: |G(P)| < threshold · |Q + KᵀRK|. Along the flow the linearisation at P* is the closed
loop's Lyapunov operator, whose image of P* is Q + K*ᵀRK*, so the ratio is about |P − P*|/|P*|: one
threshold serves R over many decades, states in metres or kilometres, fast and slow weightings. Every
evaluation of the map (one least-squares product and update in Algorithm 2) is counted, rejected
adaptive trials included.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from numerics.kron import Array

# (P) -> (G(P), K(P)): the Riccati residual and the gain K = R⁻¹BᵀP, however they are obtained.
ViMap = Callable[[Array], tuple[Array, Array]]
# (evaluations so far, current P, current relative residual) -> None; for progress and figures.
ViCallback = Callable[[int, Array, float], None]

STEP_RULES = ("adaptive", "paper")


@dataclass(frozen=True)
class ViResult:
    """Where value iteration stopped and why."""

    P: Array
    K: Array
    iterations: int  # accepted updates P_k -> P_{k+1}, resets included
    evaluations: int  # calls of the VI map
    resets: int  # times P left B_r and restarted from P0
    residual: float  # |G(P)| / |Q + KᵀRK| at the returned P: the paper's |P_k − P_{k−1}|/ε_{k−1}, relative
    converged: bool
    stop_reason: str
    residual_history: Array = field(repr=False)  # the relative residual at every accepted k


_SYEVD = scipy.linalg.lapack.get_lapack_funcs("syevd", (np.zeros(1),))


def eigenvalues(M: Array) -> Array:
    """The eigenvalues of a symmetric matrix, ascending: LAPACK's syevd, as numpy's eigvalsh calls it, without the
    wrapper (half of its 8.4 µs on a 6×6 here; value iteration asks ~2.5 times per evaluation)."""
    w, _v, info = _SYEVD(M, compute_v=0, lower=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"the eigenvalue solve did not converge (LAPACK syevd info {info})")
    return w


def spectral_norm(M: Array) -> float:
    """Induced 2-norm of a symmetric matrix, the paper's |·|: its largest absolute eigenvalue."""
    if not np.isfinite(M).all():
        return float("inf")
    w = eigenvalues(M)
    return float(max(-w[0], w[-1]))


def reset_bound_after(resets: int, bound: float, step: str) -> float:
    """The radius of B_r after r resets: the paper's b(r+1) with its step rule, b·10^r with the adaptive one."""
    return bound * (resets + 1) if step == "paper" else bound * 10.0 ** resets


def reset_set_violation(P: Array, bound: float) -> str | None:
    """Why P ∉ B_r = {P ⪰ 0, |P| ≤ bound}: ``"bound"``, ``"psd"``, or None when P ∈ B_r."""
    if not np.isfinite(P).all():
        return "bound"
    eig = eigenvalues(P)
    if eig[-1] > bound or -eig[0] > bound:
        return "bound"
    if eig[0] < -1e-12 * max(1.0, eig[-1]):
        return "psd"
    return None


def value_iteration(
    vi_map: ViMap,
    P0: Array,
    *,
    Q: Array,
    R: Array,
    threshold: float,
    step: str = "adaptive",
    reset_bound: float = 10.0,
    max_evaluations: int = 100_000,
    rtol: float = 0.5,
    callback: ViCallback | None = None,
) -> ViResult:
    """Iterate P ← P + ε G(P) from ``P0`` until |G(P)| < ``threshold``.

    Args:
        vi_map: P (n×n) -> (G(P) n×n, K(P) m×n).
        P0: symmetric positive definite n×n start, the paper's P0.
        Q, R: the costs, which scale the stop rule.
        threshold: the relative stop rule |G(P)| < threshold · |Q + KᵀRK| (see the module docstring).
        step: ``"adaptive"`` or ``"paper"`` (ε_k = 1/(k+1)); see the module docstring.
        reset_bound: b, the radius of B_0 (the paper uses b = 10).
        max_evaluations: cap on map evaluations; reaching it returns ``converged = False``.
        rtol: fraction of the residual that one adaptive step may change it by (0 < rtol < 1).
    Returns:
        A :class:`ViResult`; ``stop_reason`` names the cap and the residual left if it did not converge.
    """
    if step not in STEP_RULES:
        raise ValueError(f"unknown step rule {step!r}; choose one of {', '.join(STEP_RULES)}")
    if not 0.0 < rtol < 1.0:
        raise ValueError(f"rtol must lie in (0, 1), got {rtol}")
    P0 = np.array(P0, dtype=float)

    def relative(G: Array, K: Array) -> float:
        return spectral_norm(G) / max(spectral_norm(Q + K.T @ R @ K), np.finfo(float).tiny)

    G0, K0 = vi_map(P0)
    evaluations = 1
    P, G, K = P0, G0, K0
    res = relative(G, K)
    # The first adaptive step moves P by rtol of its own size: scale-free, no per-scenario tuning.
    h_start = rtol * spectral_norm(P0) / max(spectral_norm(G0), np.finfo(float).tiny)
    h = h_start
    k = resets = 0
    history = [res]

    def done(converged: bool, reason: str) -> ViResult:
        return ViResult(P, K, k, evaluations, resets, res, converged, reason, np.asarray(history))

    reported = 0  # the callback hears each evaluation once: a reset or a halved step evaluates nothing new
    while True:
        if callback is not None and evaluations > reported:
            callback(evaluations, P, res)
            reported = evaluations
        if res < threshold:
            return done(True, f"|P_k − P_k−1|/ε = {res:.3g} |Q + KᵀRK| < threshold {threshold:g} after {evaluations} "
                              "evaluations")
        if evaluations >= max_evaluations:
            return done(
                False,
                f"stopped at the cap of {max_evaluations} evaluations with |P_k − P_k−1|/ε = {res:.3g} "
                f"|Q + KᵀRK|, above the threshold {threshold:g}"
                + (
                    "; the paper's ε_k = 1/k runs the Riccati flow for only ln k, use learning.step = \"adaptive\""
                    if step == "paper"
                    else "; raise learning.max_evaluations or loosen learning.threshold"
                ),
            )
        eps = 1.0 / (k + 1) if step == "paper" else h
        P_try = P + eps * G
        P_try = 0.5 * (P_try + P_try.T)
        violation = reset_set_violation(P_try, reset_bound_after(resets, reset_bound, step))
        if violation == "psd" and step == "adaptive":
            # The exact flow stays in the PSD cone; leaving it only says the step was too long.
            h *= 0.5
            continue
        if violation is not None:
            # Algorithm 1/2, line "if P̃ ∉ B_r": restart from P0 with a larger set.
            resets += 1
            k += 1
            P, G, K, res = P0, G0, K0, relative(G0, K0)
            h = h_start
            history.append(res)
            continue
        G_try, K_try = vi_map(P_try)
        evaluations += 1
        if step == "adaptive":
            # Frobenius norms: the ratio only steers the step, and they cost a tenth of an eigensolve.
            change = float(np.linalg.norm(G_try - G))
            allowed = 2.0 * rtol * float(np.linalg.norm(G))
            if not np.isfinite(change) or change > allowed:
                h *= max(0.2, 0.9 * allowed / change) if np.isfinite(change) and change > 0 else 0.2
                continue
            h *= min(2.0, 0.9 * allowed / change) if change > 0 else 2.0
        P, G, K = P_try, G_try, K_try
        res = relative(G, K)
        k += 1
        history.append(res)


# (dP) -> (H(dP), K(dP)): the map's linear parts, H = AᵀP + PA and K = R⁻¹BᵀP, however they are obtained. The VI
# map is G(P) = H(P) + Q − K(P)ᵀRK(P), so they also give its Jacobian.
LinearParts = Callable[[Array], tuple[Array, Array]]

# The linearly-implicit step's control: a step is taken when P stays PSD and the relative residual grows by at most
# IMPLICIT_ALLOW; the step then grows by IMPLICIT_GROW, and a refused one shrinks by IMPLICIT_SHRINK.
IMPLICIT_ALLOW, IMPLICIT_GROW, IMPLICIT_SHRINK = 1.5, 2.0, 0.25


def implicit_value_iteration(
    vi_map: ViMap,
    linear: LinearParts,
    P0: Array,
    *,
    Q: Array,
    R: Array,
    threshold: float,
    max_evaluations: int = 10_000,
    callback: ViCallback | None = None,
) -> ViResult:
    """The same Riccati flow dP/ds = G(P) from ``P0``, integrated by the linearly-implicit (Rosenbrock) Euler step
    P ← P + (I − h J)⁻¹ h G(P), J the flow's Jacobian at P: dP ↦ H(dP) − K(dP)ᵀRK − KᵀRK(dP).

    Why: explicit Euler is stable on a mode λ of the linearised flow only for |1 + hλ| < 1, and where the closed
    loop is lightly damped (a very costly thrust, poles near the orbit's ±i n̄) the flow's modes sit near the
    imaginary axis, so the step must be tiny: measured on a wide approach with R = 6e11, the adaptive explicit
    rule oscillated about |P| ≈ 2e9 for 100,000 evaluations, the residual still 25 %. This step is A-stable, so it
    follows the flow with steps the flow's own curvature allows (the same window: 65 steps to 3e-11), and as
    h → ∞ it becomes the Newton step of the ARE, the Kleinman policy iteration, without needing a stabilising
    gain to start: h grows only while P stays PSD and the residual does not run away. No reset sets: a step that
    would leave the PSD cone is refused and shortened instead. The fixed point is the explicit rule's."""
    n = P0.shape[0]
    basis = []  # the symmetric unit matrices E_ij, and the linear parts on them: J is assembled from these
    for i in range(n):
        for j in range(i, n):
            E = np.zeros((n, n))
            E[i, j] = E[j, i] = 1.0
            basis.append((E, *linear(E)))
    iu = np.triu_indices(n)
    Hs = np.array([H for _E, H, _dK in basis])  # (b, n, n): the parts that do not depend on K, stacked
    dKs = np.array([dK for _E, _H, dK in basis])  # (b, m, n)

    def jacobian(K: Array) -> Array:
        # every basis matrix at once: H − dKᵀRK − KᵀR dK, stacked (a Python loop over b matrices cost 0.2 ms)
        J = Hs - (dKs.transpose(0, 2, 1) @ R) @ K - (K.T @ R) @ dKs
        return J[:, iu[0], iu[1]].T

    def relative(G: Array, K: Array) -> float:
        return spectral_norm(G) / max(spectral_norm(Q + K.T @ R @ K), np.finfo(float).tiny)

    P = np.array(P0, dtype=float)
    G, K = vi_map(P)
    evaluations, k = 1, 0
    res = relative(G, K)
    history = [res]
    h = 0.5 * spectral_norm(P) / max(spectral_norm(G), np.finfo(float).tiny)
    # The step solves for the upper triangle of ΔP; the basis's E_ij carry both (i, j) and (j, i).
    to_matrix = np.array([E for E, _H, _dK in basis])
    J: Array | None = None
    while True:
        if callback is not None:
            callback(evaluations, P, res)
        if res < threshold:
            return ViResult(P, K, k, evaluations, 0, res, True,
                            f"|G(P)| = {res:.3g} |Q + KᵀRK| < threshold {threshold:g} after {k} linearly-implicit "
                            "steps", np.asarray(history))
        if evaluations >= max_evaluations:
            return ViResult(P, K, k, evaluations, 0, res, False,
                            f"linearly-implicit steps stopped at the cap of {max_evaluations} evaluations with "
                            f"|G(P)| = {res:.3g} |Q + KᵀRK|, above the threshold {threshold:g}", np.asarray(history))
        if J is None:
            J = jacobian(K)  # once per accepted step: a refused step shortens h at the same P
        dp = np.linalg.solve(np.eye(J.shape[0]) - h * J, h * G[iu])
        P_try = P + np.tensordot(dp, to_matrix, axes=1)
        P_try = 0.5 * (P_try + P_try.T)
        if reset_set_violation(P_try, np.inf) is not None:
            h *= IMPLICIT_SHRINK
            continue
        G_try, K_try = vi_map(P_try)
        evaluations += 1
        res_try = relative(G_try, K_try)
        if not np.isfinite(res_try) or res_try > IMPLICIT_ALLOW * res:
            h *= IMPLICIT_SHRINK
            continue
        P, G, K, res = P_try, G_try, K_try, res_try
        J = None
        k += 1
        history.append(res)
        h *= IMPLICIT_GROW
