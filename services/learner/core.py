"""Data-driven value iteration for optimal output regulation (the paper's Algorithm 2), and off-policy PI.

Pure functions of sampled data: the learner never sees A, B or D. What it knows is what an operator
specifies — the output map C and F (what "tracking" means), the costs Q, R, Q̄, R̄ — and what it measures:
state x, held input u and exostate v at the sample times.

For x̄_j = x − X_j v the paper integrates d/dt(x̄ᵀP_k x̄) over intervals [t_l, t_{l+1}] (eq. VI data-driven):

    Θ_j [vecs(H_k); vec(K_{k+1}); vec((D − S(X_j))ᵀP_k)] = δ_{x̄_j} vecs(P_k),
    Θ_j = [𝕀_{x̄_j}, 2Γ_{x̄_j,u}(I_n⊗R), 2Γ_{x̄_j,v}],

with H_k = AᵀP_k + P_kA, K_{k+1} = R⁻¹BᵀP_k and S(X) = XE − AX. Θ_j is fixed over k (the paper's remark),
so its least-squares solution is one matrix applied to vecs(P_k) at every iteration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Protocol

import numpy as np
import scipy.linalg

from numerics.kron import Array, sym_size, unvec, unvecs, upper_rows, vec, vec_to_vecs, vecs, vecs_to_vec
from numerics.lsq import InconsistentConstraintsError, equality_constrained_least_squares, projection_residual
from numerics.metrics import nis_bound, nis_fits
from numerics.value_iteration import (
    LinearParts,
    ViCallback,
    ViMap,
    ViResult,
    implicit_value_iteration,
    spectral_norm,
    value_iteration,
)

ALGORITHMS = ("vi", "pi")

# Rank is judged on Θ with unit-norm columns, so that the units of x, u and v do not decide it.
RANK_RTOL = 1e-9


def model_mismatch(nis: float, fused: int) -> str | None:
    """Why the smoothed window carries the estimator's model rather than the vehicle's, or None when its
    innovations pass the χ² test (the data say nothing against the model). ``nis`` is the mean normalized
    innovation squared per degree of freedom over ``fused`` position measurements."""
    if nis_fits(nis, fused):
        return None
    bound = nis_bound(fused)
    return (f"the estimator's model does not fit the vehicle over the window: its innovations average {nis:.3g} "
            f"per degree of freedom over {fused} measurements, beyond {bound:.3g} (1 when it fits); the smoothed "
            "states follow its model, and so do gains learned from them. Check estimator.model, the orbit's mean "
            "motion and the estimator's noise")


class ValueTrace:
    """The iterates P_k of one value iteration, at most ``limit`` of them: when full, every other one is dropped
    the evaluations kept are the multiples of 2 (4, …) from then on, so they stay evenly spread over k."""

    def __init__(self, limit: int) -> None:
        self.limit, self.stride = limit, 1
        self.evaluations: list[int] = []
        self.P: list[Array] = []

    def __call__(self, evaluation: int, P: Array, _residual: float) -> None:
        if evaluation % self.stride:
            return
        if len(self.P) == self.limit:
            self.stride *= 2
            kept = [i for i, e in enumerate(self.evaluations) if e % self.stride == 0]
            self.evaluations, self.P = [self.evaluations[i] for i in kept], [self.P[i] for i in kept]
            if evaluation % self.stride:
                return
        self.evaluations.append(evaluation)
        self.P.append(np.array(P, dtype=float))


class LearningError(ValueError):
    """The data cannot give the controller: too few intervals, a failed rank condition, no convergence."""


@dataclass(frozen=True)
class Trajectory:
    """Samples of one learning window at uniform times t_0..t_N: x and v at every sample, the input u_k
    held over [t_k, t_{k+1}). ``hold`` samples share one command: u changes only every ``hold`` steps,
    as when the sensor runs ``hold`` times faster than the thrusters are commanded.
    """

    t: Array  # (N+1,) seconds
    x: Array  # (N+1, n)
    u: Array  # (N, m)
    v: Array  # (N+1, q)
    hold: int = 1
    # The estimator's uncertainty of the disturbance the window shares (SmoothedTrajectory.d_steps, .d_factor): the
    # samples it is given at, and there the error of ẋ's term D v as F_s z, z ~ N(0, I). None: not given.
    d_steps: Array | None = None  # (S,) indices into the window's samples
    d_factor: Array | None = None  # (S, n, c)

    def __post_init__(self) -> None:
        N = self.t.shape[0] - 1
        if N < 1 or self.x.shape[0] != N + 1 or self.v.shape[0] != N + 1 or self.u.shape[0] != N:
            raise LearningError(f"trajectory shapes disagree: t {self.t.shape}, x {self.x.shape}, "
                                f"u {self.u.shape}, v {self.v.shape} (u has one sample fewer)")
        if not (np.all(np.isfinite(self.x)) and np.all(np.isfinite(self.u)) and np.all(np.isfinite(self.v))):
            raise LearningError("the trajectory holds a non-finite sample")
        dt = np.diff(self.t)
        if np.any(dt <= 0) or not np.allclose(dt, dt[0], rtol=1e-9, atol=0.0):
            raise LearningError("sample times must be uniform and increasing")
        if self.hold < 1 or N % self.hold:
            raise LearningError(f"the window's {N} steps are not a whole number of holds of {self.hold}")
        held = self.u.reshape(N // self.hold, self.hold, -1)
        if np.any(held != held[:, :1]):
            raise LearningError(f"the input is not constant over each hold of {self.hold} samples")
        if (self.d_steps is None) != (self.d_factor is None) or (self.d_factor is not None and (
                self.d_factor.ndim != 3 or self.d_factor.shape[:2] != (len(self.d_steps), self.x.shape[1])
                or np.any(self.d_steps < 0) or np.any(self.d_steps > N))):
            raise LearningError("the disturbance's uncertainty does not fit the window: d_factor must be "
                                "(steps, n, columns) with every step in the window")


@dataclass(frozen=True)
class IntervalIntegrals:
    """Per-interval integrals of the joint signal z = [x; v] (everything Θ_j and δ_j are made of).

    With x̄_j = T_j z, T_j = [I_n, −X_j], each Θ_j is a linear image of these, so the h+2 data
    matrices of the algorithm cost one pass over the samples.
    """

    zz: Array  # (ρ, nz, nz): ∫ z zᵀ dτ over each interval
    zu: Array  # (ρ, nz, m):  ∫ z uᵀ dτ
    z_start: Array  # (ρ, nz): z(t_l)
    z_end: Array  # (ρ, nz):   z(t_{l+1})
    n: int
    phi: float = 0.0  # the AR(1) coefficient the data equation's rows are whitened with (0: as integrated)

    @property
    def intervals(self) -> int:
        return self.zz.shape[0]

    def whiten(self, rows: Array) -> Array:
        """Rows of a data matrix (or δ) as the generalised least squares of AR(1) residuals weighs them
        (Prais–Winsten): row_l − φ row_{l−1}, the first scaled by √(1 − φ²). Every data matrix and δ are linear in
        the rows, so whitening them all is whitening the data equation."""
        if self.phi == 0.0:
            return rows
        out = np.empty_like(rows)
        out[0] = np.sqrt(1.0 - self.phi**2) * rows[0]
        out[1:] = rows[1:] - self.phi * rows[:-1]
        return out


def hold_weights(hold: int, dt: float) -> Array:
    """Quadrature weights over the hold+1 samples of one held segment, where z is smooth.

    Composite Simpson (exact for cubics) when the segment has an even number of steps, the trapezoid
    otherwise. The input is held, so ∫ z uᵀ over the segment is (Σ w_i z_i)·uᵀ exactly as far as z is
    integrated exactly: a trapezoid on u itself would treat a held input as a ramp (that biased the
    data equation by ~0.4 %), and a rule spanning two holds would integrate across the kink in ż.
    """
    if hold % 2 == 0:
        w = np.ones(hold + 1)
        w[1:-1:2], w[2:-1:2] = 4.0, 2.0
        return w * dt / 3.0
    w = np.full(hold + 1, 1.0)
    w[1:-1] = 2.0
    return w * dt / 2.0


def interval_integrals(traj: Trajectory, interval_steps: int) -> IntervalIntegrals:
    """Integrate z zᵀ and z uᵀ over consecutive intervals of ``interval_steps`` samples.

    Each interval is a whole number of held segments, each integrated by :func:`hold_weights`.
    """
    hold = traj.hold
    if interval_steps < 1 or interval_steps % hold:
        raise LearningError(f"learning.interval_steps = {interval_steps} must be a positive multiple of the "
                            f"{hold} samples per command")
    n = traj.x.shape[1]
    z = np.hstack([traj.x, traj.v])
    dt = float(traj.t[1] - traj.t[0])
    N = z.shape[0] - 1
    rho = N // interval_steps
    if rho < 1:
        raise LearningError(f"the window holds {N} steps, fewer than one interval of {interval_steps}")
    segments = interval_steps // hold
    w_seg = hold_weights(hold, dt)
    # W[g, i]: weight of the interval's sample i in held segment g.
    W = np.zeros((segments, interval_steps + 1))
    for g in range(segments):
        W[g, g * hold : (g + 1) * hold + 1] = w_seg
    Z = z[np.arange(rho)[:, None] * interval_steps + np.arange(interval_steps + 1)]  # (ρ, s+1, nz)
    # batched matrix products, not einsum: the same sums at BLAS speed (einsum was a fifth of the paper's learning)
    zz = (Z.transpose(0, 2, 1) * W.sum(axis=0)) @ Z
    z_seg = W @ Z  # ∫ z over each held segment
    u_seg = traj.u[: rho * interval_steps : hold].reshape(rho, segments, -1)
    zu = z_seg.transpose(0, 2, 1) @ u_seg
    return IntervalIntegrals(zz=zz, zu=zu, z_start=Z[:, 0], z_end=Z[:, -1], n=n)


@dataclass(frozen=True)
class DataMatrices:
    """The paper's 𝕀_{x̄}, Γ_{x̄,x̄}, Γ_{x̄,u}, Γ_{x̄,v} and δ_{x̄} for one x̄_j (rows = intervals)."""

    I_xx: Array  # (ρ, n(n+1)/2)  ∫vecv(x̄)
    G_xx: Array  # (ρ, n²)        ∫x̄⊗x̄ (policy iteration only)
    G_xu: Array  # (ρ, n·m)       ∫x̄⊗u
    G_xv: Array  # (ρ, n·q)       ∫x̄⊗v
    delta: Array  # (ρ, n(n+1)/2) vecv(x̄(t_{l+1})) − vecv(x̄(t_l))
    n: int

    def whitened(self, ints: IntervalIntegrals) -> DataMatrices:
        """These matrices with their rows whitened as ``ints`` whitens them: what data_matrices gives on ``ints``,
        without forming them again (each is linear in its rows)."""
        return replace(self, **{name: ints.whiten(getattr(self, name))
                                for name in ("I_xx", "G_xx", "G_xu", "G_xv", "delta")})


def data_matrices(ints: IntervalIntegrals, Xj: Array) -> DataMatrices:
    """Data matrices of x̄_j = x − X_j v from the joint integrals (Kronecker rows: a⊗b = row-major a bᵀ)."""
    n = ints.n
    T = np.hstack([np.eye(n), -Xj])
    xx = T @ ints.zz @ T.T
    xv = T @ ints.zz[:, :, n:]
    xu = T @ ints.zu
    rho = ints.intervals
    xs, xe = ints.z_start @ T.T, ints.z_end @ T.T
    delta = upper_rows(np.einsum("ki,kj->kij", xe, xe)) - upper_rows(np.einsum("ki,kj->kij", xs, xs))
    w = ints.whiten
    return DataMatrices(I_xx=w(upper_rows(xx)), G_xx=w(xx.reshape(rho, -1)), G_xu=w(xu.reshape(rho, -1)),
                        G_xv=w(xv.reshape(rho, -1)), delta=w(delta), n=n)


def theta(dm: DataMatrices, R: Array) -> Array:
    """Θ_j = [𝕀_{x̄_j}, 2Γ_{x̄_j,u}(I_n⊗R), 2Γ_{x̄_j,v}] (eq. VI data-driven)."""
    return np.hstack([dm.I_xx, 2.0 * dm.G_xu @ np.kron(np.eye(dm.n), R), 2.0 * dm.G_xv])


def rank_required(n: int, m: int, q: int) -> int:
    """n(n+1)/2 + (m+q)n, the column count of Θ_j (Lemma, eq. rank)."""
    return sym_size(n) + (m + q) * n


class LeastSquares:
    """One SVD of Θ with unit-norm columns, serving both its numerical rank and Θ⁺ (the paper's pseudo-inverse).

    Scaling the columns first makes the rank independent of the units of x, u and v; singular values
    below RANK_RTOL·σ_max count as zero.
    """

    def __init__(self, M: Array) -> None:
        norms = np.linalg.norm(M, axis=0)
        self.norms = np.where(norms > 0, norms, 1.0)  # an all-zero column adds nothing to the rank
        self.U, self.s, self.Vt = np.linalg.svd(M / self.norms, full_matrices=False)
        self.rank = int(np.count_nonzero(self.s > RANK_RTOL * self.s[0])) if self.s[0] > 0 else 0

    def solve(self, rhs: Array) -> Array:
        """Least-squares solution of M y = rhs (rhs may have several columns)."""
        scale = self.s if rhs.ndim == 1 else self.s[:, None]
        norms = self.norms if rhs.ndim == 1 else self.norms[:, None]
        return self.Vt.T @ ((self.U.T @ rhs) / scale) / norms


# X_j handled together (constraints in one einsum, solves sharing their products, value changes in one product),
# and no more, so that what they hold at once stays bounded. At n = 24, q = 16 (194 X_j, each E_j 328×972) the
# learning step's peak was 2,138 MB with every X_j's factors kept, 513 MB with batches of 32, 376 MB with 16, 288 MB
# with 8 (14.8, 14.5 and 15.9 s); the built-ins have 26 at most
BATCH = 16
CACHE_BYTES = 64e6  # the per-X_j factors JointLeastSquares keeps: all of them for the built-ins (paper: ~0.5 MB)
# float64 LAPACK, called as scipy.linalg's solve_triangular, lu_solve, lu_factor and qr call it, without their wrappers
_TRTRS, _GETRS, _GETRF, _GEQRF = scipy.linalg.lapack.get_lapack_funcs(("trtrs", "getrs", "getrf", "geqrf"),
                                                                      (np.zeros(1),))


class JointLeastSquares:
    """Θ_j⁺ for every basis matrix X_j from one QR of Θ_0, instead of an SVD of each Θ_j.

    x̄_j = x − X_j v changes only how the same integrals combine: with Ŵ = W − X_jᵀH (W = (D − S(X_j))ᵀP),

        Θ_j [vecs H; vec K; vec W] = Θ_0 ỹ + Φ_v E_j ỹ,   ỹ = [vecs H; vec K; vec Ŵ],
        E_j ỹ = [vecs(−X_jᵀHX_j − ŴX_j − X_jᵀŴᵀ); −2 vec(RKX_j)],

    Φ_v = [∫vecv(v), ∫v⊗u] the q(q+1)/2 + qm integrals of v alone. Split Φ_v = Θ_0 A + B G, B an orthonormal
    basis of what Φ_v adds to the columns of Θ_0 (its columns are dependent by construction: each oscillator's
    v_c² + v_s² is constant, and the state carries the exosystem's modes). Then Θ_j ỹ = [Θ_0, B] a with
    a = [(I + AE_j) ỹ; G E_j ỹ], and Θ_j's least squares is that of [Θ_0, B] under the linear constraint
    a_2 = G (I + E_jA)⁻¹ E_j a_1: one QR of Θ_0 serves every j, and each X_j costs triangular solves with at
    most q(q+1)/2 + qm right-hand sides (the range-space method). Exact up to round-off ((QM)⁺ = M⁺Qᵀ for
    orthonormal Q; directions of Φ_v within the rank tolerance of Θ_0's columns count as theirs).

    Θ_j has full column rank when Θ_0 has and I + E_jA is invertible (``joins``); a basis matrix that fails that
    gets an SVD of its own Θ_j. At n = 24 (26 basis matrices, 1,272 intervals) the SVDs of every Θ_j took 4.3 s
    of a 5.6 s learning step and 647 MB.
    """

    def __init__(self, ints: IntervalIntegrals, theta0: Array, R: Array) -> None:
        n, m = ints.n, ints.zu.shape[2]
        q = ints.zz.shape[1] - n
        self.n, self.m, self.q, self.R = n, m, q, R
        self.cols = theta0.shape[1]
        norms = np.linalg.norm(theta0, axis=0)
        norms = np.where(norms > 0, norms, 1.0)
        Q0, R0 = scipy.linalg.qr(theta0 / norms, mode="economic", check_finite=False)  # numpy's took 15.5 ms, this 11.6
        s0 = np.linalg.svd(R0, compute_uv=False)
        self.rank = int(np.count_nonzero(s0 > RANK_RTOL * s0[0])) if s0[0] > 0 else 0
        Phi_v = ints.whiten(np.hstack([upper_rows(ints.zz[:, n:, n:]), ints.zu[:, n:, :].reshape(ints.intervals, -1)]))
        self.extra = Phi_v.shape[1]
        inside = Q0.T @ Phi_v
        self.A = scipy.linalg.solve_triangular(R0, inside) / norms[:, None] if self.full_rank else None
        norms_v = np.linalg.norm(Phi_v, axis=0)
        norms_v = np.where(norms_v > 0, norms_v, 1.0)
        U, sv, Vt = np.linalg.svd((Phi_v - Q0 @ inside) / norms_v, full_matrices=False)
        r = int(np.count_nonzero(sv > RANK_RTOL))  # against Φ_v's unit-norm columns
        self.G = sv[:r, None] * Vt[:r] * norms_v  # what Φ_v s adds outside Θ_0, in B's coordinates
        self.Q = np.hstack([Q0, U[:, :r]])
        self.Rf = scipy.linalg.block_diag(R0, np.eye(r))
        self.norms = np.concatenate([norms, np.ones(r)])
        self.theta0, self.Phi_v = theta0, Phi_v  # for the refinement's residual
        # constraint()'s constant parts: vecs of the vv part, and vec(ŴX) + vec(ŴX)ᵀ before it
        swap = np.eye(q * q)[np.arange(q * q).reshape(q, q).T.reshape(-1)]  # vec(Mᵀ) = swap · vec(M)
        self._neg_to_vecs, self._from_vecs = -vec_to_vecs(q), vecs_to_vec(n)
        self._sym_w = self._neg_to_vecs @ (np.eye(q * q) + swap)
        # Per basis matrix, what joins() and solve() both need, built once (joins is asked first, for every X_j;
        # solve then once or twice): (E_j, the LU of I + E_jA, whether it joins) and (C, Y, Ry), kept while they
        # fit in CACHE_BYTES, built again when asked for beyond that; whether each joins is always kept
        self._ok: dict[bytes, bool] = {}
        self._lu: dict[bytes, tuple[Array, Any, bool]] = {}
        self._range: dict[bytes, tuple[Array, Array, Array]] = {}
        self._cached_bytes = 0

    @property
    def full_rank(self) -> bool:
        return self.rank == self.cols

    def joins(self, Xj: Array) -> bool:
        """Whether X_j's Θ_j is served here: full column rank, by I + E_jA invertible (LAPACK's condition
        estimate of its LU factors within the rank tolerance)."""
        if not self.full_rank:
            return False
        self.factor([Xj])
        return self._ok[Xj.tobytes()]

    def factor(self, Xs: list[Array]) -> None:
        """Say of every X_j not yet seen whether it joins: its factors built BATCH at a time, kept while they fit."""
        if self.A is None:
            return
        todo = [X for X in {X.tobytes(): X for X in Xs}.values() if X.tobytes() not in self._ok]
        for at in range(0, len(todo), BATCH):
            self._factors(todo[at:at + BATCH])

    def _factors(self, Xs: list[Array]) -> list[tuple[Array, Any, bool]]:
        """(E_j, the LU factors of I + E_jA, whether they are invertible within the rank tolerance) for each of at
        most BATCH X_j: the kept ones from the cache, the others built together (their constraints in one einsum: a
        matrix product per X_j was most of their cost) and kept while within CACHE_BYTES."""
        keys = [X.tobytes() for X in Xs]
        missing = {key: X for key, X in zip(keys, Xs, strict=True) if key not in self._lu}
        built = dict(zip(missing, self._build(list(missing.values())), strict=True)) if missing else {}
        for key, X in missing.items():
            self._ok[key] = built[key][2]
            self._keep(self._lu, X, built[key])
        return [self._lu.get(key) or built[key] for key in keys]

    def _build(self, Xs: list[Array]) -> list[tuple[Array, Any, bool]]:
        Es = self.constraints(Xs)
        out = []
        for E, IEA in zip(Es, np.eye(self.extra) + Es @ self.A, strict=True):
            lu, piv, _info = _GETRF(IEA)  # lu_factor's LAPACK call, without its wrapper; singular: rcond says so
            rcond, info = scipy.linalg.lapack.dgecon(lu, np.abs(IEA).sum(axis=0).max(), norm="1")
            out.append((E, (lu, piv), bool(info == 0 and rcond > RANK_RTOL)))
        return out

    def _keep(self, cache: dict[bytes, Any], X: Array, value: tuple[Any, ...]) -> None:
        """Cache ``value`` for X_j while the caches stay within CACHE_BYTES."""
        def nbytes(v: Any) -> int:
            return v.nbytes if isinstance(v, np.ndarray) else sum(map(nbytes, v)) if isinstance(v, tuple) else 0

        size = nbytes(value)
        if self._cached_bytes + size <= CACHE_BYTES:
            cache[X.tobytes()] = value
            self._cached_bytes += size

    def _ranged(self, Xj: Array, factored: tuple[Array, Any, bool]) -> tuple[Array, Array, Array]:
        """The range-space method's C (the constraint on the scaled a), Y = Rf⁻ᵀCᵀ and Ry (YᵀY = RyᵀRy)."""
        key = Xj.tobytes()
        if key not in self._range:
            E, IEA, _ = factored
            C = np.hstack([-self.G @ self._lu_solve(IEA, E), np.eye(self.G.shape[0])]) / self.norms
            Y = self._tri(self.Rf, C.T, trans="T")
            # (YᵀY)⁻¹ = Ry⁻¹Ry⁻ᵀ; no constraint at all when Φ_v adds nothing to Θ_0's columns
            Ry = np.triu(_GEQRF(Y)[0][: Y.shape[1]]) if C.shape[0] else Y  # qr(mode="r")'s LAPACK call
            built = (C, Y, Ry)
            self._keep(self._range, Xj, built)
            return built
        return self._range[key]

    def constraints(self, Xs: list[Array]) -> Array:
        """E_j for each X_j, stacked (J, rows, cols): s as a linear map of [vecs H; vec K; vec Ŵ] (rows: vecs of the
        vv part, then vec of the vu part). The Kronecker products are written as einsums over every X_j at once:
        (Xᵀ⊗M)[a·r + c, b·s + d] = Xᵀ[a, b] M[c, d] for M of r×s."""
        n, m, q = self.n, self.m, self.q
        XT = np.stack([X.T for X in Xs])
        J = len(Xs)

        def kron(M: Array) -> Array:  # Xᵀ_j ⊗ M for every j (M: one matrix, or one per j)
            return np.einsum("jab,jcd->jacbd" if M.ndim == 3 else "jab,cd->jacbd", XT, M).reshape(
                J, q * M.shape[-2], n * M.shape[-1])

        ns = sym_size(n)
        E = np.zeros((J, self.extra, ns + m * n + q * n))
        E[:, :-q * m, :ns] = self._neg_to_vecs @ kron(XT) @ self._from_vecs  # vec(XᵀHX) = (Xᵀ⊗Xᵀ) vec H
        E[:, :-q * m, ns + m * n:] = self._sym_w @ kron(np.eye(q))  # vec(ŴX) = (Xᵀ⊗I) vec Ŵ
        E[:, -q * m:, ns:ns + m * n] = -2.0 * kron(self.R)  # vec(RKX) = (Xᵀ⊗R) vec K
        return E

    def solve(self, Xj: Array, rhs: Array) -> Array:
        """Θ_j⁺ rhs in Θ_j's own unknowns [vecs H; vec K; vec W] (rhs may have several columns)."""
        return self.solve_each([Xj], [rhs])[0]

    def solve_each(self, Xs: list[Array], rhs: list[Array]) -> list[Array]:
        """Θ_j⁺ rhs_j for every pair (X_j, rhs_j) at once: what the X_j share (Qᵀ, Rf, Θ_0) is applied to all their
        columns together, what each has of its own (E_j, C_j) to its own. On the paper's window the 26 solves of
        the disturbance blocks took 10.8 ms one by one, 5.0 ms so (with LAPACK called directly, see _tri)."""
        if len(Xs) > BATCH:  # what a batch's X_j hold at once stays bounded (n = 24, q = 16: 194 X_j)
            return [y for at in range(0, len(Xs), BATCH)
                    for y in self.solve_each(Xs[at:at + BATCH], rhs[at:at + BATCH])]
        bs = [r[:, None] if r.ndim == 1 else r for r in rhs]
        parts = [(f, self._ranged(X, f)) for X, f in zip(Xs, self._factors(Xs), strict=True)]
        ys = self._constrained_each(bs, parts)
        # one step of iterative refinement: the range-space method loses accuracy with Θ's conditioning
        # (measured on the paper's window: L 6.9e-9 from the optimum after PI, 9.8e-10 by an SVD of each Θ_j)
        fitted = np.split(self.theta0 @ np.hstack(ys), self._cuts(bs), axis=1)
        res = [b - f - self.Phi_v @ (E @ y) for b, f, y, ((E, _lu, _ok), _r) in zip(bs, fitted, ys, parts, strict=True)]
        ys = [y + dy for y, dy in zip(ys, self._constrained_each(res, parts), strict=True)]
        n, m, q = self.n, self.m, self.q
        ns = sym_size(n)
        for Xj, y in zip(Xs, ys, strict=True):
            if np.any(Xj):  # back from Ŵ to W = Ŵ + X_jᵀH, column by column
                for c in range(y.shape[1]):
                    W = unvec(y[ns + m * n:, c], q, n) + Xj.T @ unvecs(y[:ns, c], n)
                    y[ns + m * n:, c] = vec(W)
        return [y[:, 0] if r.ndim == 1 else y for y, r in zip(ys, rhs, strict=True)]

    @staticmethod
    def _tri(R: Array, b: Array, trans: str = "N") -> Array:
        """R⁻¹b (Rᵀ⁻¹b with trans "T"), R upper triangular: LAPACK's trtrs, as scipy's solve_triangular calls it,
        without the wrapper, whose checks cost more than these solves (160 calls in one solve_each of the paper's 26
        disturbance blocks took 5.6 of its 10 ms under cProfile)."""
        x, info = _TRTRS(R, b, lower=0, trans=1 if trans == "T" else 0)
        if info != 0:
            raise np.linalg.LinAlgError(f"singular triangular factor (LAPACK trtrs info {info})")
        return x

    @staticmethod
    def _lu_solve(lu: Any, b: Array) -> Array:
        """(I + E_jA)⁻¹b from its LU factors: LAPACK's getrs, as scipy's lu_solve calls it, without the wrapper."""
        x, info = _GETRS(lu[0], lu[1], b)
        if info != 0:
            raise np.linalg.LinAlgError(f"LAPACK getrs failed (info {info})")
        return x

    @staticmethod
    def _cuts(bs: list[Array]) -> Array:
        return np.cumsum([b.shape[1] for b in bs])[:-1]

    def _constrained_each(self, bs: list[Array], parts: list[Any]) -> list[Array]:
        """ỹ_j minimising ‖Θ_0 ỹ + Φ_v E_j ỹ − b_j‖ for each j: min ‖Rf a − Qᵀb‖ over the scaled a subject to
        C_j a = 0 (the range-space method), then ỹ = (I + AE_j)⁻¹ a_1 = a_1 − A (I + E_jA)⁻¹ E_j a_1."""
        cuts = self._cuts(bs)
        a = np.split(self._tri(self.Rf, self.Q.T @ np.hstack(bs)), cuts, axis=1)
        # the constraint's correction Rf⁻¹ Y (RyᵀRy)⁻¹ C a, its last solve with the shared Rf for every j at once
        pulled = [Y @ self._tri(Ry, self._tri(Ry, C @ aj, trans="T")) if C.shape[0] else np.zeros_like(aj)
                  for aj, (_f, (C, Y, Ry)) in zip(a, parts, strict=True)]
        a = [aj - dj for aj, dj in zip(a, np.split(self._tri(self.Rf, np.hstack(pulled)), cuts, axis=1), strict=True)]
        out = []
        for aj, ((E, IEA, _ok), _r) in zip(a, parts, strict=True):
            a1 = (aj / self.norms[:, None])[: self.cols]
            out.append(a1 - self.A @ self._lu_solve(IEA, E @ a1))
        return out


def tracking_basis(C: Array, F: Array) -> list[Array]:
    """X_0 = 0, X_1 with C X_1 + F = 0, and X_2..X_{h+1} whose vecs span ker(I_q⊗C), h = (n−p)q."""
    n = C.shape[1]
    q = F.shape[1]
    X1, *_ = np.linalg.lstsq(C, -F, rcond=None)
    if not np.allclose(C @ X1 + F, 0.0, atol=1e-10 * max(1.0, np.abs(F).max())):
        raise LearningError("C X + F = 0 has no solution: every reference must be reachable by the output")
    kernel = scipy.linalg.null_space(np.kron(np.eye(q), C))
    return [np.zeros((n, q)), X1] + [unvec(kernel[:, i], n, q) for i in range(kernel.shape[1])]


@dataclass(frozen=True)
class LearnedController:
    """What Algorithm 2 returns: u = −K x + L v, and how it got there."""

    K: Array
    L: Array
    P: Array
    X: Array
    U: Array
    B_hat: Array  # P⁻¹KᵀR: the input matrix as the data see it
    D_hat: Array  # the disturbance matrix as the data see it (j = 0)
    vi: ViResult
    rank: int  # min over j of rank Θ_j
    rank_required: int
    intervals: int
    # Θ_0⁺ δ_0 vecs(P): [vecs(AᵀP + PA); vec(K); vec(DᵀP)] as the window's data fit them, what the learned value
    # function predicts of any fresh data (see bellman_residual)
    prediction: Array | None = None
    pi_iterations: int | None = None  # set when algorithm = "pi"
    phi: float = 0.0  # the residuals' lag-1 correlation the data equation was whitened with (0: not whitened)
    # ‖ΔL‖_F/‖L‖_F at 1σ of the estimator's uncertainty of the window's disturbance (None: the window gave none)
    L_uncertainty: float | None = None


class Solver(Protocol):
    """Θ_j⁺ applied to a right-hand side, and Θ_j's numerical rank."""

    rank: int

    def solve(self, rhs: Array) -> Array: ...


@dataclass(frozen=True)
class BasisSolver:
    """Θ_j⁺ for one X_j through the shared :class:`JointLeastSquares` (every Θ_j has full column rank then)."""

    joint: JointLeastSquares
    Xj: Array
    rank: int

    def solve(self, rhs: Array) -> Array:
        return self.joint.solve(self.Xj, rhs)


def basis_solvers(ints: IntervalIntegrals, dm0: DataMatrices, basis: list[Array], R: Array) -> list[Solver]:
    """A least-squares solver of Θ_j for every X_j: the shared :class:`JointLeastSquares` where it serves, else an
    SVD of that Θ_j (whose rank then says whether it fails the rank condition)."""
    theta0 = theta(dm0, R)
    joint = JointLeastSquares(ints, theta0, R)
    joint.factor(basis)
    return [BasisSolver(joint, Xj, joint.cols) if joint.joins(Xj) else
            LeastSquares(theta0 if j == 0 else theta(data_matrices(ints, Xj), R)) for j, Xj in enumerate(basis)]


# Evaluations the explicit adaptive rule gets before the linearly-implicit step takes over. Every window that
# converges explicitly (the built-ins 108–276, the R sweep of tests/unit/test_value_iteration.py 40–405) needs at
# most ~400; the lightly damped ones that cannot oscillated for the whole 100,000 (31 s of a 33 s learning step on a
# wide approach, 1.4 s with the budget). Both rules stop at the same fixed point, so the budget moves time, not the
# gains: the 40 runs of the wide campaign learned bit for bit the same with it and without.
EXPLICIT_BUDGET = 10_000
WHITENING = ("ar1", "none")
PHI_MAX = 0.999  # φ → 1 would drop the first row's weight to nothing


def residual_correlation(ints: IntervalIntegrals, dm0: DataMatrices, R: Array) -> float:
    """φ, the lag-1 correlation of the data equation's residuals from one interval to the next, fitted to the window.

    The smoothed states' errors last seconds, far longer than an interval (a smoother averages over many
    measurements), so consecutive rows of Θ y = δ vecs(P) miss together and ordinary least squares weighs the window
    as if it held ρ independent rows. The residuals of δ's columns on Θ_0 (unit-norm columns, one QR) give φ: the
    median of each column's lag-1 correlation, so that no unit decides it and columns Θ_0 all but fits (white
    round-off) do not pull it down, clipped to [0, PHI_MAX]. (On approach's window the median is 0.988, the
    residual of the learned value function δ vecs(P) itself 0.985, the mean of the columns 0.70.)"""
    theta0 = theta(dm0, R)
    norms = np.linalg.norm(theta0, axis=0)
    r = projection_residual(theta0 / np.where(norms > 0, norms, 1.0), dm0.delta)
    energy = (r * r).sum(axis=0)
    lagged = (r[1:] * r[:-1]).sum(axis=0)
    used = energy > 0
    if not used.any():  # δ lies in Θ's columns: nothing is correlated
        return 0.0
    return float(np.clip(np.median(lagged[used] / energy[used]), 0.0, PHI_MAX))


def _check_rank(solvers: list[Solver], rho: int, n: int, m: int, q: int) -> int:
    required = rank_required(n, m, q)
    if rho < required:
        raise LearningError(
            f"the learning window holds {rho} intervals but the rank condition needs at least {required}: "
            "lengthen learning.duration_s or shorten learning.interval_steps")
    rank = min(ls.rank for ls in solvers)
    if rank < required:
        raise LearningError(
            f"rank condition failed: rank [𝕀, Γxu, Γxv] = {rank} < {required} required; the data do not excite "
            "every direction — lengthen learning.duration_s, add exploration tones or widen exploration.band_rad_s")
    return rank


def vi_map_from_data(ls: Solver, delta: Array, n: int, m: int, Q: Array, R: Array) -> tuple[ViMap, LinearParts]:
    """The data-driven VI map: P ↦ (H + Q − KᵀRK, K) with [vecs H; vec K; …] = Θ⁺ δ vecs(P), and its linear parts
    P ↦ (H, K).

    Θ is fixed over k, so Θ⁺δ is formed once and each evaluation is one small matrix-vector product.
    """
    M = ls.solve(delta)[: sym_size(n) + m * n]  # only H and K are needed inside the loop
    ns = sym_size(n)

    def linear(P: Array) -> tuple[Array, Array]:
        y = M @ vecs(P)
        return unvecs(y[:ns], n), unvec(y[ns:], m, n)

    def vi_map(P: Array) -> tuple[Array, Array]:
        H, K = linear(P)
        return H + Q - K.T @ R @ K, K

    return vi_map, linear


def value_iteration_from_data(
    traj: Trajectory,
    *,
    C: Array,
    F: Array,
    Q: Array,
    R: Array,
    Qbar: Array,
    Rbar: Array,
    interval_steps: int,
    P0: Array,
    threshold: float,
    step: str = "adaptive",
    reset_bound: float = 10.0,
    max_evaluations: int = 100_000,
    algorithm: str = "vi",
    whiten: str = "ar1",
    pi_initial_gain: Array | None = None,
    pi_threshold: float | None = None,
    pi_max_iterations: int = 50,
    callback: ViCallback | None = None,
) -> LearnedController:
    """Algorithm 2 on one window of data; ``algorithm = "pi"`` refines with off-policy PI afterwards.

    Returns K = K_{k*}, L = U* + K X* with (X*, U*) from Problem 1 solved on the learned S(X_j) and
    B̂ = P⁻¹KᵀR. Raises LearningError when the window is too short, the rank condition fails, PI does
    not converge or Problem 1 has no solution on the data.
    """
    if algorithm not in ALGORITHMS:
        raise LearningError(f"unknown learning.algorithm {algorithm!r}; choose one of {', '.join(ALGORITHMS)}")
    n, m, q = traj.x.shape[1], traj.u.shape[1], traj.v.shape[1]
    if whiten not in WHITENING:
        raise LearningError(f"unknown learning.whiten {whiten!r}; choose one of {', '.join(WHITENING)}")
    basis = tracking_basis(C, F)
    ints = interval_integrals(traj, interval_steps)
    dm0 = data_matrices(ints, basis[0])
    if whiten == "ar1":
        ints = replace(ints, phi=residual_correlation(ints, dm0, R))
        dm0 = dm0.whitened(ints)
    solvers = basis_solvers(ints, dm0, basis, R)
    rank = _check_rank(solvers, ints.intervals, n, m, q)
    vi_map, linear = vi_map_from_data(solvers[0], dm0.delta, n, m, Q, R)
    explicit_cap = min(max_evaluations, EXPLICIT_BUDGET) if step == "adaptive" else max_evaluations
    vi = value_iteration(vi_map, P0, Q=Q, R=R, threshold=threshold, step=step, reset_bound=reset_bound,
                         max_evaluations=explicit_cap, callback=callback)
    if not vi.converged and step == "adaptive" and vi.evaluations < max_evaluations:
        # Explicit Euler cannot follow a lightly damped flow (see implicit_value_iteration): the same flow from P0,
        # integrated A-stably. Its evaluations count on from the explicit rule's.
        implicit = implicit_value_iteration(
            vi_map, linear, P0, Q=Q, R=R, threshold=threshold, max_evaluations=max_evaluations - vi.evaluations,
            callback=None if callback is None else lambda e, P, r: callback(vi.evaluations + e, P, r))
        vi = replace(implicit, evaluations=vi.evaluations + implicit.evaluations,
                     stop_reason=f"explicit Euler stopped at the cap of {vi.evaluations} evaluations with the "
                                 f"residual {vi.residual:.3g} |Q + KᵀRK|; then {implicit.stop_reason}")
    P, K = vi.P, vi.K
    pi_iterations = None
    if algorithm == "pi":
        K_start = vi.K if pi_initial_gain is None else pi_initial_gain
        P, K, pi_iterations = policy_iteration_from_data(dm0, K_start, Q, R, threshold=pi_threshold or threshold,
                                                         max_iterations=pi_max_iterations)
    W = disturbance_blocks(solvers, value_changes(ints, basis, P), n, m, q)
    # W_j = (D − S(X_j))ᵀP, so D̂ = P⁻¹W_0ᵀ (X_0 = 0) and S(X_j) = D̂ − P⁻¹W_jᵀ.
    D_hat = np.linalg.solve(P, W[0].T)
    S = [D_hat - np.linalg.solve(P, Wj.T) for Wj in W]
    B_hat = np.linalg.solve(P, K.T @ R)
    X, U = regulator_equations_from_data(basis, S, B_hat, D_hat, Qbar, Rbar)
    L = U + K @ X
    L_uncertainty = None
    if traj.d_factor is not None:
        L_uncertainty = disturbance_uncertainty(traj.v[traj.d_steps], traj.d_factor, basis, S, B_hat, D_hat, K, L,
                                                Qbar, Rbar)
    return LearnedController(K=K, L=L, P=P, X=X, U=U, B_hat=B_hat, D_hat=D_hat, vi=vi, rank=rank,
                             rank_required=rank_required(n, m, q), intervals=ints.intervals,
                             pi_iterations=pi_iterations, phi=ints.phi, L_uncertainty=L_uncertainty,
                             prediction=solvers[0].solve(dm0.delta @ vecs(P)))


def disturbance_uncertainty(v_at: Array, factor: Array, basis: list[Array], S: list[Array], B_hat: Array,
                            D_hat: Array, K: Array, L: Array, Qbar: Array, Rbar: Array) -> float:
    """‖ΔL‖_F/‖L‖_F at 1σ of the estimator's error of the window's disturbance (``factor`` at exostates ``v_at``).

    The smoothed states carry the disturbance the estimator believes, d̂ = d + F_s z, so the data equation sees
    D + ΔD with ΔD v_s = F_s z (fitted over the samples): every W_j = (D − S(X_j))ᵀP moves by ΔDᵀP, D̂ by ΔD, and
    the learned S(X_j) and B̂ not at all. Problem 1 is linear in D̂, so each column of the factor moves L by
    L(D̂ + ΔD_c) − L, and these add in quadrature."""
    samples, n, c = factor.shape
    dD_T, *_ = np.linalg.lstsq(v_at, factor.reshape(samples, n * c), rcond=None)  # ΔD v_s = F_s[:, c], every c
    moved = regulator_equations_each(basis, S, B_hat, [D_hat + d.T for d in dD_T.reshape(-1, n, c).transpose(2, 0, 1)],
                                     Qbar, Rbar)
    total = sum(float(np.sum((U + K @ X - L) ** 2)) for X, U in moved)
    return math.sqrt(total) / float(np.linalg.norm(L))


@dataclass(frozen=True)
class BellmanCheck:
    """What fresh data say of a learned value function: the relative residual and the size of what it is relative
    to, the observed change of the value ‖δ vecs(P)‖ over the window's intervals."""

    residual: float
    observed: float


def bellman_residual(traj: Trajectory, P: Array, prediction: Array, R: Array, interval_steps: int) -> BellmanCheck:
    """How far fresh data miss a learned value function: ‖Θ y − δ vecs(P)‖ / ‖δ vecs(P)‖ over the intervals of
    ``traj``, with y the learning window's ``prediction`` for P.

    Along any trajectory of the plant the data were learned on, x(t_l+1)ᵀPx(t_l+1) − x(t_l)ᵀPx(t_l) equals Θ y
    interval by interval (whatever the input, exploring or not), so this is small up to noise; when the plant
    changes (B, A or D) it is not. No rank condition: a few seconds of tracking are enough. When the vehicle
    barely moves (held at the port) δ shrinks to the noise and so does the ratio's meaning: ``observed`` says how
    much there was to check."""
    ints = interval_integrals(traj, interval_steps)
    dm = data_matrices(ints, np.zeros((traj.x.shape[1], traj.v.shape[1])))
    observed = dm.delta @ vecs(P)
    scale = float(np.linalg.norm(observed))
    miss = float(np.linalg.norm(theta(dm, R) @ prediction - observed))
    return BellmanCheck(residual=miss / scale if scale > 0 else 0.0, observed=scale)


def value_changes(ints: IntervalIntegrals, basis: list[Array], P: Array) -> list[Array]:
    """δ_{x̄_j} vecs(P) for every X_j: x̄ᵀPx̄ at each interval's end minus at its start, x̄ = x − X_j v (all X_j in
    one product: one by one they took 3.7 ms of the paper's learning step)."""
    n = ints.n

    def quadratic(z: Array, X: Array) -> Array:  # (J, ρ): x̄_jᵀ P x̄_j at each interval's sample z
        xb = z[None, :, :n] - z[:, n:] @ X.transpose(0, 2, 1)
        return ((xb @ P) * xb).sum(axis=2)

    out: list[Array] = []
    for at in range(0, len(basis), BATCH):  # J·ρ·n at once stays bounded
        X = np.stack(basis[at:at + BATCH])
        out.extend(ints.whiten((quadratic(ints.z_end, X) - quadratic(ints.z_start, X)).T).T)
    return out


def disturbance_blocks(solvers: list[Solver], changes: list[Array], n: int, m: int, q: int) -> list[Array]:
    """(D − S(X_j))ᵀP for every X_j from the third block of Θ_j⁺ δ_j vecs(P) (``changes``), reshaped to q×n. The X_j
    the shared :class:`JointLeastSquares` serves are solved together (:meth:`JointLeastSquares.solve_each`)."""
    ys: list[Array | None] = [None] * len(solvers)
    shared = [(i, ls) for i, ls in enumerate(solvers) if isinstance(ls, BasisSolver)]
    if shared:
        solved = shared[0][1].joint.solve_each([ls.Xj for _, ls in shared], [changes[i] for i, _ in shared])
        for (i, _ls), y in zip(shared, solved, strict=True):
            ys[i] = y
    return [unvec((ls.solve(change) if y is None else y)[sym_size(n) + m * n:], q, n)
            for ls, change, y in zip(solvers, changes, ys, strict=True)]


def psd_sqrt(M: Array) -> Array:
    """The symmetric square root of a positive semi-definite weight, from its eigendecomposition (scipy's sqrtm, a
    Schur method for any matrix, took ~1 ms each; Problem 1 is solved once per learning and once per column of the
    disturbance's uncertainty)."""
    w, V = np.linalg.eigh(M)
    return (V * np.sqrt(np.clip(w, 0.0, None))) @ V.T


def regulator_equations_from_data(basis: list[Array], S: list[Array], B_hat: Array, D_hat: Array,
                                  Qbar: Array, Rbar: Array) -> tuple[Array, Array]:
    """Problem 1 on learned quantities: X = X_1 + Σ α_j X_j (so CX + F = 0 holds), S(X) = B̂U + D̂.

    S is linear, so S(X) = S(X_1) + Σ α_j S(X_j); the unknowns are α (h) and vec U (mq), and the cost
    Tr(XᵀQ̄X + UᵀR̄U) is a least-squares objective in them.
    """
    return regulator_equations_each(basis, S, B_hat, [D_hat], Qbar, Rbar)[0]


def regulator_equations_each(basis: list[Array], S: list[Array], B_hat: Array, D_hats: list[Array],
                             Qbar: Array, Rbar: Array) -> list[tuple[Array, Array]]:
    """:func:`regulator_equations_from_data` for each D̂ of ``D_hats``: only the constraint's right-hand side
    differs, so they share one solve (the disturbance's uncertainty asks for one per column of its factor: 27 on
    the paper's window, under cProfile 49 ms of a flight's 108 ms learning step when each was solved alone, 3 ms
    together)."""
    X1, kernel = basis[1], basis[2:]
    n, q = X1.shape
    m = B_hat.shape[1]
    Iq = np.eye(q)
    NX = np.column_stack([vec(Xj) for Xj in kernel]) if kernel else np.zeros((n * q, 0))
    NS = np.column_stack([vec(Sj) for Sj in S[2:]]) if kernel else np.zeros((n * q, 0))
    M = np.hstack([NS, -np.kron(Iq, B_hat)])
    b = np.column_stack([vec(D_hat - S[1]) for D_hat in D_hats])
    sqQ = np.kron(Iq, psd_sqrt(Qbar))
    sqR = np.kron(Iq, psd_sqrt(Rbar))
    G = scipy.linalg.block_diag(sqQ @ NX, sqR)
    g = np.concatenate([-sqQ @ vec(X1), np.zeros(m * q)])
    try:
        z = equality_constrained_least_squares(G, g, M, b, rtol=1e-6)
    except InconsistentConstraintsError as exc:
        raise LearningError(f"Problem 1 has no solution on the learned S(X_j) ({exc}): the data do not fit "
                            "a regulator solution; check the exosystem model and the exploration") from exc
    h = NX.shape[1]
    return [(X1 + unvec(NX @ zc[:h], n, q), unvec(zc[h:], m, q)) for zc in z.T]


def policy_iteration_from_data(dm: DataMatrices, K0: Array, Q: Array, R: Array, *, threshold: float,
                               max_iterations: int = 50) -> tuple[Array, Array, int]:
    """Off-policy PI (Jiang & Jiang 2012) on the same data, from a stabilising K0.

    For A_k = A − BK_k: d/dt(xᵀP_k x) = −xᵀ(Q + K_kᵀRK_k)x + 2(K_k x + u)ᵀRK_{k+1}x + 2vᵀ(D)ᵀP_k x, so
    [δ, −2(Γ_xx(I_n⊗K_kᵀR) + Γ_xu(I_n⊗R)), −2Γ_xv] [vecs P_k; vec K_{k+1}; vec(DᵀP_k)] = −𝕀 vecs(Q + K_kᵀRK_k).
    Stops when |P_k − P_{k−1}| < threshold. Returns (P, K, iterations).
    """
    n = dm.n
    m = K0.shape[0]
    ns = sym_size(n)
    In = np.eye(n)
    K = np.array(K0, dtype=float)
    P_prev = None
    for it in range(1, max_iterations + 1):
        lhs = np.hstack([dm.delta, -2.0 * (dm.G_xx @ np.kron(In, K.T @ R) + dm.G_xu @ np.kron(In, R)),
                         -2.0 * dm.G_xv])
        y, *_ = np.linalg.lstsq(lhs, -dm.I_xx @ vecs(Q + K.T @ R @ K), rcond=None)
        P = unvecs(y[:ns], n)
        if np.min(np.linalg.eigvalsh(P)) <= 0:
            raise LearningError(f"policy iteration produced an indefinite P at iteration {it}: the initial gain "
                                "is not stabilising; start PI from value iteration's K")
        K = unvec(y[ns : ns + m * n], m, n)
        if P_prev is not None and spectral_norm(P - P_prev) < threshold:
            return P, K, it
        P_prev = P
    raise LearningError(f"policy iteration did not converge in {max_iterations} iterations")
