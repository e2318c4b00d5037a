"""Kalman filtering and fixed-interval smoothing of the relative state from position measurements.

The filter is filterpy's KalmanFilter with the held thrust command as control input, x_{k+1} = F x_k + G u_k,
on one of three process models:

* ``"kinematic"``: a double integrator per axis — no orbital knowledge at all;
* ``"cw"``: the nominal Clohessy–Wiltshire model for a given mean motion (no J2): flight software may know
  its nominal orbit; the learner still never sees a model;
* ``"cw_j2"``: the same with the orbit's J2 as Schweighart–Sedwick's linear model has it (c = √(1+s) for the
  orbit's s): the nominal orbit's linear model, as the oracle solves it.

With ``efficiency_sigma`` > 0 the filter also estimates each thruster axis's efficiency η (the acceleration
delivered per unit commanded, nominally 1), a random walk of density ``efficiency_noise`` (0: constant):
x_{k+1} = F x_k + G diag(u_k) η_k. The input is known, so the model stays linear, with a transition matrix that
changes with u. A gated measurement reopens the efficiencies' uncertainty. A thruster that loses thrust then
shows as η moving from 1, instead of as a model error that gates every measurement; the learner, which sees
only commanded thrust, learns the changed B from the states this filter reconstructs.

With ``disturbance_sigma`` > 0 it also estimates the unknown acceleration d = D v the exosystem drives (the
differential drag, the J2 forcing, a port's sway coupling), by the internal model principle: whatever D is, each
axis's d_i is a signal of the exosystem's modes, so the filter carries a copy of the exosystem per axis,
ξ̇_i = E' ξ_i, d_i = 1ᵀξ_i (E' = E, with a constant mode added when E has none, for a drag), each ξ a random walk
of density ``disturbance_noise`` on top. The estimator knows E as the operator states it (as it knows the
nominal orbit); it never knows D. Without it the process noise has to cover d, and a constant drag then walks
the along-track estimate out of its band (and the smoother hands the learner a trajectory pulled toward the
nominal model).

With ``isolate_sensor_steps`` a run of gated measurements that is one constant offset, out of a track that held
the vehicle, is taken for a step of the sensor and corrected from then on, instead of re-initialising on it (see
STEP_SIGMAS).

With ``fading`` the navigation filter watches its innovations for a bias, the mark of a model that is wrong, and
once they show one it widens each prediction's covariance by what the bias says is missing (see FADING_WINDOW),
so that its band holds what the model misses; once their spread outgrows what the declared sensor σ allows, it
estimates the sensor's noise (R) from them (see NOISE_BOUND). The learner's windows are then smoothed by a copy
that does neither (MeasurementStream, advance): smoothing the faded filter handed the learner windows that learned
nothing (K 20 % and L 8.3× off on docking, not docked), and the refit's χ² test must see the model as it is.

The smoother is the Rauch–Tung–Striebel backward pass *with the input* in the prediction,
x_{k+1|k} = F x_{k|k} + G u_k. filterpy 2.0's ``rts_smoother`` predicts with F x alone; on a thrusting
vehicle that made its output two orders of magnitude worse than the filter's (shared/NOTES.md).
"""

from __future__ import annotations

import copy
import math
from collections import deque
from collections.abc import Callable, Iterable
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from itertools import islice
from typing import Any

import numpy as np
import scipy.linalg

from bus_schema.messages import EventRecord, Measurement, Outputs, SmoothedTrajectory, StateEstimate
from numerics.discretise import zoh
from numerics.kron import Array
from numerics.metrics import nis_fits
from numerics.relative_motion import cw_state_matrix

MODELS = ("kinematic", "cw", "cw_j2")
ORBITAL = ("cw", "cw_j2")  # the models with a mean motion (that a refit can fit)
DISTURBANCE_SAMPLES = 16  # steps of a window at which the disturbance's uncertainty is handed to the learner
# The adaptive fading Kalman filter (after Xia, Rao, Ying and Shen, "Adaptive fading Kalman filter with an
# application", Automatica 30(8), 1994). A filter whose model is wrong (a wrong mean motion, a lost thruster, a
# changed mass) is too sure of itself: its velocity errors walk out of its band long before its NIS shows anything
# (on fault-mean-motion-error they were 15σ while the mean NIS over 100 measurements stayed under 1.3). What such
# an error does show is a bias: innovations that stay on one side. So the filter keeps, over about the last
# FADING_WINDOW fused measurements (exponentially weighted, b = 1/FADING_WINDOW; the first FADING_SETTLE, its prior
# settling, left out), its innovations' mean m and second moment C. Against their own spread Σ = C − m mᵀ,
# (2/b − 1) mᵀΣ⁻¹m is χ²(3) for white innovations of any size, so a noisier sensor is not taken for a model error.
# Once it exceeds FADING_BIAS (p = 1.6e-5) the model is shown wrong, and from then on each measurement's predicted
# covariance P is scaled by λ = 1 + β / tr(H P Hᵀ + R), β = |m|² − tr Σ / (2/b − 1) the mean's energy beyond what
# white innovations leave in it: a step toward what the bias says is missing, repeated while it lasts. Measured
# in-process, and not kept: Xia's λ = tr(C − R) / tr(H P Hᵀ) took a noisier sensor's R for missing process noise
# (fault-sensor-noise then did not dock); the full step λ = 1 + β / tr(H P Hᵀ) overshot (thrust-loss's velocity
# error at the port 2–5× the plain filter's, and the learner's watch asked for a re-learn there), though its
# bands held more (99.1–99.9 % on the plant changes against 98.2–98.7 %). A filter whose model fits never fades
# and flies as before, bit for bit: paper's never fades; docking's fades at 12 s, its first test (what its model
# misses there is not measured).
FADING_WINDOW = 60
FADING_SETTLE = 60
FADING_BIAS = 25.0
FADING_SAMPLES = 2.0 * FADING_WINDOW - 1.0  # 2/b − 1: the running mean's variance is the innovations' over this
FADED = "the innovations stay biased"  # how the estimator's event says it began to fade
SENSOR_STEPPED = "the sensor stepped"  # ... and that it took a sensor's step for its bias (see STEP_SIGMAS)
# ... and a sensor noisier than it declares (innovations white but larger than S says): their spread against S,
# tr(S⁻¹Σ)/3, is a running NIS per degree of freedom (variance (2/3)/(2/b − 1) when consistent); beyond 5σ of it
# R is estimated as what the spread shows beyond the prediction's part, diag(Σ − H P Hᵀ), never below the declared.
NOISE_BOUND = 1.0 + 5.0 * math.sqrt(2.0 / 3.0 / FADING_SAMPLES)
UNKNOWN_VARIANCE = 1e12  # the covariance of an estimate before the first position: nothing known (finite on the bus)
# A sensor that steps (a calibration jump) against a filter that lost the vehicle. After max_rejections gated
# measurements in a row the filter used to re-initialise on the sensor, which for a sensor step meant flying on its
# bias (0.5 m off the port on fault-sensor-bias, every error outside its band from then on). The two differ:
# * in the gated innovations y_j = z_j − H x̂_j|j−1 against the coasting prediction. A step is one constant offset b
#   from the first of them (a vehicle cannot jump); a lost filter's grow as its prediction walks away. Each y_j
#   about b is weighed against C_j = R + H (P_j − P_1) Hᵀ, the sensor's noise and what the coast has added to the
#   prediction's covariance since the first (the part of P_j common to all of them moves them together, as b);
#   b is their C⁻¹-weighted mean and their scatter Σ (y_j − b)ᵀ C_j⁻¹ (y_j − b) must be χ²(3(N − 1)) within
#   STEP_SIGMAS of its mean;
# * in the STEP_BEFORE measurements fused just before: a held vehicle's, their d² summed within STEP_SIGMAS of
#   χ²(3 STEP_BEFORE)'s mean. A leak's (fault-thruster-leak) had d² of 7–31 each while its gated ones scattered
#   like a step's: taken for steps, they took the deputy into the sphere.
# Then b is the sensor's bias: every later measurement is corrected by it. After that b is a consider parameter
# (Schmidt): position-only measurements cannot refine it (a constant offset of the position is all but a motion of
# the CW model), so the filter runs on, conditioned on it, and the covariance it reports carries b's own, the
# coasting prediction's position covariance plus R / N. A bias that creeps in is beyond this (and beyond any
# position-only sensor). Only the navigation filter decides; the learner's smoothing filter takes its finding
# (advance): one sensor, one finding (a variant with neither that nor the look before had the smoothing filter take
# thrust-loss's gated run for a 6.7 cm step, and its re-learned K came out 7.4e-2 from the optimum, not 4.0e-4).
STEP_SIGMAS = 5.0
STEP_BEFORE = 5


def process_model(model: str, mean_motion: float, j2_s: float = 0.0) -> tuple[Array, Array]:
    """Continuous-time (A, B) of the estimator's process model; B = [0; I3] maps thrust acceleration. ``j2_s`` is
    Schweighart–Sedwick's s of the orbit, used by "cw_j2" only (the plant's own matrix, cw_state_matrix)."""
    if model in ORBITAL:
        A = cw_state_matrix(mean_motion, j2_s if model == "cw_j2" else 0.0)
    elif model == "kinematic":
        A = np.zeros((6, 6))
        A[:3, 3:] = np.eye(3)
    else:
        raise ValueError(f"unknown estimator model {model!r}; choose one of {', '.join(MODELS)}")
    return A, np.vstack([np.zeros((3, 3)), np.eye(3)])


def disturbance_model(E: Array) -> tuple[Array, Array]:
    """(E', h): the per-axis copy of the exosystem that generates the unknown acceleration, d_i = hᵀξ_i with
    ξ̇_i = E'ξ_i. E' is E with a constant mode added when E has none; h = 1 must make (E', hᵀ) observable, which
    holds when no mode repeats (the learner's rank condition asks the same of the exostates)."""
    E = np.atleast_2d(np.asarray(E, dtype=float))
    if not np.any(np.isclose(np.linalg.eigvals(E), 0.0, atol=1e-12)):
        E = scipy.linalg.block_diag(np.zeros((1, 1)), E)
    h = np.ones(E.shape[0])
    observability = np.vstack([h @ np.linalg.matrix_power(E, i) for i in range(E.shape[0])])
    if np.linalg.matrix_rank(observability) < E.shape[0]:
        raise ValueError("the exosystem's modes repeat, so a disturbance they drive cannot be told apart per mode; "
                         "set estimator.disturbance_sigma = 0")
    return E, h


def white_acceleration_noise(A: Array, B: Array, dt: float, q: float) -> Array:
    """Discrete process covariance ∫₀^dt e^{Aτ} B q Bᵀ e^{Aᵀτ} dτ: white acceleration of density q entering
    where thrust does (Van Loan)."""
    n = A.shape[0]
    big = np.block([[-A, B @ B.T * q], [np.zeros((n, n)), A.T]]) * dt
    ex = scipy.linalg.expm(big)
    Phi = ex[n:, n:].T
    Qd = Phi @ ex[:n, n:]
    return 0.5 * (Qd + Qd.T)


@dataclass(frozen=True)
class Estimate:
    k: int
    x: Array  # (6,) filtered state
    P: Array  # (6, 6) its covariance
    measured: bool  # a measurement was fused at this step
    rejected: str = ""  # why this step's measurement was not fused (the innovation gate), or ""
    efficiency: Array | None = None  # (3,) estimated thrust efficiency per axis (None: not estimated)


@dataclass(frozen=True)
class SmoothedWindow:
    """The fixed-interval smoothed states over steps k0..k1 and the inputs held between them."""

    k0: int
    x: Array  # (N+1, 6)
    P: Array | None  # (N+1, 6, 6), when asked for
    u: Array  # (N, 3): u_k held over [t_k, t_{k+1})
    # The mean normalized innovation squared per degree of freedom, yᵀS⁻¹y / 3, over the measurements fused in the
    # window (0 when none was): 1 when the filter's model and noise describe the vehicle, above when they do not
    # (a wrong mean motion, a missing disturbance, a kinematic model), and then the smoothed states carry the
    # filter's model rather than the vehicle's (NIS, Bar-Shalom's consistency test).
    nis: float
    fused: int  # measurements fused in the window
    # How uncertain the window's disturbance is (see RelativeStateEstimator.disturbance_factor): at the window's
    # steps d_steps (from k0), the error of the disturbance term D v of ẋ is d_factor[s] z, z ~ N(0, I). None when
    # the filter does not estimate the disturbance.
    d_steps: Array | None = None  # (S,)
    d_factor: Array | None = None  # (S, 6, c)


class RelativeStateEstimator:
    """One filter step per plant step: predict with the command held over the last step, update when measured.

    Keeps the history of filtered and predicted moments so that any window of it can be smoothed.
    """

    def __init__(self, *, dt: float, model: str, mean_motion: float, sigma: float, accel_noise: float,
                 j2_s: float = 0.0,
                 initial_position_sigma: float, initial_velocity_sigma: float, history: int,
                 gate: float = math.inf, max_rejections: int = 10, efficiency_sigma: float = 0.0,
                 efficiency_noise: float = 0.0, disturbance_sigma: float = 0.0,
                 disturbance_noise: float = 0.0, exosystem: Array | None = None, fading: bool = False,
                 isolate_sensor_steps: bool = False) -> None:
        A, B = process_model(model, mean_motion, j2_s)
        self.F, self.G = zoh(A, B, dt)
        self.dt = dt
        self.efficiency = efficiency_sigma > 0  # the augmented filter: [x; η; ξ], η and ξ each when estimated
        self.disturbance = disturbance_sigma > 0
        self.d_at = 9 if self.efficiency else 6  # where ξ starts in the filter's state
        nd = 0
        if self.disturbance:
            Ed, h = disturbance_model(np.zeros((1, 1)) if exosystem is None else exosystem)
            nd = 3 * Ed.shape[0]
            # [ẋ; ξ̇] = [[A, B (I3⊗hᵀ)], [0, I3⊗E']] [x; ξ]: one exponential gives the step's F, its ξ column
            # (the disturbance's effect over the step, exact for d driven by the modes) and ξ's own transition.
            M = np.zeros((6 + nd, 6 + nd))
            M[:6, :6], M[:6, 6:] = A, B @ np.kron(np.eye(3), h[None, :])
            M[6:, 6:] = np.kron(np.eye(3), Ed)
            Phi = scipy.linalg.expm(M * dt)
            self.Gamma_xi, self.Phi_xi = Phi[:6, 6:], Phi[6:, 6:]
            self.modes, self.readout = Ed, h
        dim = self.d_at + nd
        self.dim = dim
        # filterpy (and with it scipy.stats, 0.4–0.9 s here) is imported where a filter is built, not where this
        # module is: the scenario loader, and with it every adpdock command, reads this module and builds no filter
        from filterpy.kalman import KalmanFilter

        self.kf = KalmanFilter(dim_x=dim, dim_z=3, dim_u=3)
        # with the efficiencies the thrust enters through the transition matrix, set each step
        G_in = np.vstack([self.G, np.zeros((dim - 6, 3))])
        self.T0 = self._coast()  # constant but for the thrust's columns: built once, copied where u enters
        self.kf.F, self.kf.B = self.T0, np.zeros((dim, 3)) if self.efficiency else G_in
        self.kf.H = np.hstack([np.eye(3), np.zeros((3, dim - 3))])
        self.kf.R = sigma**2 * np.eye(3)
        Q = white_acceleration_noise(A, B, dt, accel_noise**2)
        self.kf.Q = scipy.linalg.block_diag(Q, *([efficiency_noise**2 * dt * np.eye(3)] if self.efficiency else []),
                                            *([disturbance_noise**2 * dt * np.eye(nd)] if self.disturbance else []))
        self.P_initial = np.diag([initial_position_sigma**2] * 3 + [initial_velocity_sigma**2] * 3
                                 + [efficiency_sigma**2] * (3 if self.efficiency else 0)
                                 + [disturbance_sigma**2] * nd)
        self.k = -1  # the last step filtered; −1 before the first measurement
        # Innovation gate: a measurement whose squared Mahalanobis distance d² = yᵀS⁻¹y exceeds ``gate`` (χ², 3
        # degrees of freedom) is an outlier and not fused. After ``max_rejections`` in a row the filter, not the
        # sensor, is more likely wrong (a real jump): it re-initialises at the measurement.
        self.gate, self.max_rejections = gate, max_rejections
        self.rejections = 0  # in a row
        # the gated innovations in a row with their predicted position covariance (y, H P Hᵀ), and the sensor's
        # bias taken from them (see STEP_SIGMAS): its estimate b, subtracted from every measurement, and b's
        # covariance, added to the reported position covariance
        self.isolate_sensor_steps = isolate_sensor_steps
        self._gated: list[tuple[Array, Array]] = []
        self._fused_d2: deque[float] = deque(maxlen=STEP_BEFORE)  # the last fused measurements' d²
        self.sensor_offset = np.zeros(3)
        self.offset_cov = np.zeros((3, 3))
        self.sensor_steps = 0  # how many steps have been taken into sensor_offset
        # −2 log p(z | model) up to a constant, summed over the fused measurements: Σ (yᵀS⁻¹y + log det S), what the
        # mean-motion refit minimises (the prediction-error form of the Gaussian likelihood).
        self.neg_log_likelihood = 0.0
        # One record per step, oldest dropped in O(1): (u_{k−1}, x_k|k−1, P_k|k−1, x_k|k, P_k|k, d²_k), d² the
        # fused measurement's normalized innovation squared (NaN when none was fused).
        self._history: deque[tuple[Array, Array, Array, Array, Array, float]] = deque(maxlen=history)
        # The adaptive fading (see FADING_WINDOW): the fused innovations' running mean and second moment C, how
        # many have entered them, and whether their test has failed (then each measurement's prediction fades).
        self.fading = fading
        self.innovation_cov = np.zeros((3, 3))
        self.innovation_mean = np.zeros(3)
        self.innovations = 0
        self.faded = False
        self.noisy = False  # the spread has failed its test against S: R is estimated from it
        self.R_declared = self.kf.R.copy()

    @property
    def started(self) -> bool:
        return self.k >= 0

    def _coast(self) -> Array:
        """The transition matrix with no thrust: F, with the efficiencies [[F, 0], [0, I]] (η held), with the
        disturbance model [[F, Γ_ξ], [0, Φ_ξ]]."""
        T = np.eye(self.dim)
        T[:6, :6] = self.F
        if self.disturbance:
            T[:6, self.d_at:], T[self.d_at:, self.d_at:] = self.Gamma_xi, self.Phi_xi
        return T

    def _transition(self, u: Array) -> Array:
        """With the efficiencies, the step's transition matrix: the coast's with G diag(u) in the thrust's place
        (without them the thrust enters through B, and F is the coast's)."""
        T = self.T0.copy()
        T[:6, 6:9] = self.G * np.asarray(u, dtype=float)
        return T

    def _transitions(self, u: Array) -> Array:
        """The transition matrices of the steps with inputs ``u`` (N, 3), stacked (N, dim, dim)."""
        T = np.repeat(self.T0[None], len(u), axis=0)
        if self.efficiency:
            T[:, :6, 6:9] = self.G[None] * u[:, None, :]
        return T

    def step(self, k: int, u_prev: Array, z: Array | None) -> Estimate:
        """Advance to step k: predict with ``u_prev`` (held over [t_{k−1}, t_k)), then fuse ``z`` if given.

        The first measurement initialises the position (velocity zero with its prior σ); before it, the
        estimator has nothing to say and raises ValueError.
        """
        if self.started and k != self.k + 1:
            raise ValueError(f"estimator expected step {self.k + 1}, got {k}")
        if not self.started:
            if z is None:
                raise ValueError("the estimator starts at its first measurement")
            self.kf.x = np.concatenate([z, np.zeros(3), np.ones(3) if self.efficiency else [],
                                        np.zeros(self.dim - self.d_at)])
            self.kf.P = self.P_initial.copy()
            u_prev = np.zeros(3)
        elif self.efficiency:
            self.kf.F = self._transition(u_prev)  # the thrust enters through F: x += G diag(u) η
            self.kf.predict()
        else:
            self.kf.predict(u=u_prev)
        if z is not None and self.started and self.faded:
            self._fade()
        prior = (np.asarray(u_prev, dtype=float).copy(), self.kf.x.copy(), self.kf.P.copy())
        rejected = ""
        d2 = math.nan
        if z is not None and self.started:
            z = z - self.sensor_offset
            y = z - self.kf.H @ self.kf.x
            S = self.kf.H @ self.kf.P @ self.kf.H.T + self.kf.R
            d2 = float(y @ np.linalg.solve(S, y))
            log_det_S = float(np.linalg.slogdet(S)[1])
            if d2 > self.gate:
                self.rejections += 1
                self._gated.append((y, self.kf.P[:3, :3].copy()))
                if self.efficiency:
                    # The model, not the sensor, may be what went wrong: a thruster that lost thrust looks like
                    # this. Reopen the efficiencies' uncertainty so the next measurements can move them. (Reopening
                    # the velocity's too was tried: on thrust-loss it re-learned K to 5e-3 instead of 4e-4.)
                    self.kf.P[6:9, :] = self.kf.P[:, 6:9] = 0.0
                    self.kf.P[6:9, 6:9] = self.P_initial[6:9, 6:9]
                P_eta = self.kf.P[6:9, 6:9].copy()
                if self.rejections <= self.max_rejections:
                    rejected = f"innovation d² = {d2:.3g} beyond the gate {self.gate:g} ({self.rejections} in a row)"
                    z = None
                elif (step := self._sensor_step()) is not None:  # the sensor stepped: fuse this one corrected
                    b, cov = step
                    self.sensor_offset, self.offset_cov = self.sensor_offset + b, self.offset_cov + cov
                    self.sensor_steps += 1
                    z, y = z - b, y - b
                    d2 = float(y @ np.linalg.solve(S, y))
                    self.rejections, self._gated = 0, []
                else:  # the filter is lost, not the sensor: start again from the measurement
                    self.kf.x = np.concatenate([z, self.kf.x[3:]])
                    self.kf.P = self.P_initial.copy()
                    if self.efficiency:  # what was learned of the thrusters is not what went wrong
                        self.kf.P[6:9, 6:9] = P_eta
                    rejected = f"re-initialised at the measurement after {self.max_rejections} gated in a row"
                    self.rejections, self._gated = 0, []
                    d2 = math.nan  # the lost filter's innovation says nothing of the restarted one
            else:
                self.rejections, self._gated = 0, []
            if z is not None and math.isfinite(d2):  # fused: its innovation enters the model's likelihood
                self.neg_log_likelihood += d2 + log_det_S
                self._fused_d2.append(d2)
        if z is not None:
            self.kf.update(z)
            if self.fading and math.isfinite(d2):  # after the update: what it finds acts from the next measurement
                self._track_innovation(y, S)
        self.k = k
        x, P = self.kf.x.copy(), self.kf.P.copy()
        self._history.append((*prior, x, P, d2 if z is not None else math.nan))  # a gated one was not fused
        P_out = P[:6, :6]
        if self.sensor_steps:  # conditioned on the sensor's bias: what is not known of it is the position's too
            P_out = P_out.copy()
            P_out[:3, :3] += self.offset_cov
        return Estimate(k=k, x=x[:6], P=P_out, measured=z is not None, rejected=rejected,
                        efficiency=x[6:9] if self.efficiency else None)

    def _sensor_step(self) -> tuple[Array, Array] | None:
        """The sensor's step (b, its covariance) if the gated innovations in a row are one constant offset (see
        STEP_SIGMAS), else None."""
        if not self.isolate_sensor_steps or len(self._fused_d2) < STEP_BEFORE:
            return None
        healthy = STEP_BEFORE * 3  # the d² fused just before, χ²(3 STEP_BEFORE) when the filter held the vehicle
        if sum(self._fused_d2) > healthy + STEP_SIGMAS * math.sqrt(2.0 * healthy):
            return None
        P_first = self._gated[0][1]
        infos = [np.linalg.inv(self.kf.R + P - P_first) for _, P in self._gated]
        b = np.linalg.solve(sum(infos), sum(W @ y for W, (y, _) in zip(infos, self._gated, strict=True)))
        scatter = sum(float((y - b) @ W @ (y - b)) for W, (y, _) in zip(infos, self._gated, strict=True))
        dof = 3 * (len(self._gated) - 1)
        if scatter > dof + STEP_SIGMAS * math.sqrt(2.0 * dof):
            return None
        return b, self.kf.P[:3, :3] + self.kf.R / len(self._gated)

    def _track_innovation(self, y: Array, S: Array) -> None:
        """Fold a fused innovation into the running mean and C; the first time the mean fails its test, fade; the
        first time their spread fails its own, estimate the sensor's noise from then on."""
        self.innovations += 1
        if self.innovations <= FADING_SETTLE:
            return
        b = 1.0 / FADING_WINDOW if self.innovations > FADING_SETTLE + 1 else 1.0
        self.innovation_cov += b * (np.outer(y, y) - self.innovation_cov)
        self.innovation_mean += b * (y - self.innovation_mean)
        if self.innovations < FADING_SETTLE + FADING_WINDOW:
            return
        m = self.innovation_mean
        spread = self.innovation_cov - np.outer(m, m)
        if not self.faded:
            # the running mean against the innovations' own spread (not S, which a noisier sensor outgrows): ~ χ²(3)
            self.faded = float(m @ np.linalg.solve(spread, m)) * FADING_SAMPLES > FADING_BIAS
        # the spread (not C: a bias is the model's) against what S says it should be, per degree of freedom
        self.noisy = self.noisy or float(np.trace(np.linalg.solve(S, spread))) / 3.0 > NOISE_BOUND
        if self.noisy:  # R = what the spread shows beyond the prediction's part, never below the declared σ
            self.kf.R = np.diag(np.maximum(np.diag(self.R_declared), np.diag(spread - (S - self.kf.R))))

    @property
    def adapting(self) -> bool:
        """Its prediction fades or its R is estimated: no longer the filter the learner's windows need."""
        return self.faded or self.noisy

    def _fade(self) -> None:
        """Scale the predicted covariance by λ = 1 + β / tr(H P Hᵀ + R) (see FADING_WINDOW), from the innovations
        before this measurement."""
        if self.innovations < FADING_SETTLE + FADING_WINDOW:  # one that starts faded (MeasurementStream._refit) waits
            return
        m = self.innovation_mean
        spread = np.trace(self.innovation_cov) - m @ m
        bias = m @ m - spread / FADING_SAMPLES  # the mean's energy beyond what white noise leaves in it
        if bias > 0.0:
            self.kf.P = (1.0 + bias / (np.trace(self.kf.P[:3, :3]) + np.trace(self.kf.R))) * self.kf.P

    def fork(self) -> RelativeStateEstimator:
        """A copy that goes on from here without fading and with the declared R: the smoothing filter, when this one
        starts to adapt. The history's records are shared (never changed in place); the copy keeps it, this filter
        keeps none."""
        twin = copy.copy(self)
        twin.kf = copy.deepcopy(self.kf)
        twin._gated, twin._fused_d2 = list(self._gated), deque(self._fused_d2, maxlen=STEP_BEFORE)
        twin.fading = twin.faded = twin.noisy = False
        twin.isolate_sensor_steps = False  # what the sensor did is the navigation filter's to find (advance)
        twin.kf.R = self.R_declared.copy()  # its running statistics, shared, are never read: it does not adapt
        self._history = deque(maxlen=1)
        return twin

    def smooth(self, k0: int, k1: int, *, covariance: bool = False) -> SmoothedWindow:
        """RTS smoothing of steps k0..k1 with the input in the prediction (see the module docstring). The learner
        takes the states alone; the smoothed covariances (half the backward pass) only with ``covariance``."""
        first = self.k - len(self._history) + 1
        if not self._history or k0 < first or k1 > self.k or k1 <= k0:
            raise ValueError(f"cannot smooth steps {k0}..{k1}: the history holds {max(first, 0)}..{self.k}")
        window = list(islice(self._history, k0 - first, k1 - first + 1))
        u, xp, Pp, xf, Pf, d2 = (np.array(column) for column in zip(*window, strict=True))
        fused = d2[np.isfinite(d2)]
        u, xp, Pp = u[1:], xp[1:], Pp[1:]  # the prediction into step i+1, with the input held before it
        xs, Ps = xf.copy(), Pf.copy() if covariance else None
        # x_{i+1|i} = F_i x_{i|i} + G u_i is what the filter predicted; the gains C_i = P_i|i F_iᵀ P_{i+1|i}⁻¹ need
        # nothing of the backward pass, so they are solved all at once (a step's own solve each was most of it)
        F = self._transitions(u)
        C = np.linalg.solve(Pp.transpose(0, 2, 1), (Pf[:-1] @ F.transpose(0, 2, 1)).transpose(0, 2, 1))
        C = C.transpose(0, 2, 1)
        for i in range(len(xf) - 2, -1, -1):
            xs[i] = xf[i] + C[i] @ (xs[i + 1] - xp[i])
            if Ps is not None:
                Ps[i] = Pf[i] + C[i] @ (Ps[i + 1] - Pp[i]) @ C[i].T
        d_steps, d_factor = self.disturbance_factor(Pf[-1], len(xf)) if self.disturbance else (None, None)
        return SmoothedWindow(k0=k0, x=xs[:, :6], P=None if Ps is None else Ps[:, :6, :6], u=u,
                              nis=float(fused.mean()) / 3.0 if fused.size else 0.0, fused=int(fused.size),
                              d_steps=d_steps, d_factor=d_factor)

    def disturbance_factor(self, P_last: Array, samples: int) -> tuple[Array, Array]:
        """How uncertain the smoothed disturbance d = hᵀξ is over a window of ``samples`` steps ending where the
        filter's covariance is ``P_last``: (steps from the window's start, factors F_s) with the error of the
        disturbance term of ẋ at those steps F_s z, z ~ N(0, I).

        Every interval of the window carries the same error of ξ: the smoothing filter holds the modes constant,
        so ξ_j = Φ^{j−N} ξ_N, and at the last step the smoothed covariance is the filtered one. No resampling of
        the window's intervals sees such an error, and it is what limits a slow, noisy sensor's gains: on a wide
        approach (1 Hz, σ 9.3 cm, the plain CW model) the smoother's ξ missed the drag by 1.1e-7 m/s², which alone
        moved the learned L by 2.58 % (the learned L was 2.58 % off), and this factor's 1σ was 1.9 %. The
        disturbance enters where thrust does (the filter's B = [0; I3]). ``DISTURBANCE_SAMPLES`` steps, at least four
        per mode, sample the window evenly: the learner fits D's error to them."""
        Sigma = P_last[self.d_at:, self.d_at:]
        w, V = np.linalg.eigh(0.5 * (Sigma + Sigma.T))
        root = V * np.sqrt(np.clip(w, 0.0, None))  # Σ_ξ = root rootᵀ
        modes = self.modes.shape[0]
        steps = np.unique(np.linspace(0, samples - 1, max(DISTURBANCE_SAMPLES, 4 * modes)).round().astype(int))
        factor = np.zeros((len(steps), 6, root.shape[1]))
        for i, j in enumerate(steps):
            back = self.readout @ scipy.linalg.expm(self.modes * self.dt * (j - (samples - 1)))  # hᵀ e^{E'(t_j − t_N)}
            factor[i, 3:] = np.kron(np.eye(3), back[None, :]) @ root
        return steps, factor


# The mean-motion refit (MeasurementStream.smoothed): the range it searches, as shares of the nominal mean motion;
# how closely (in its logarithm); and how much better than the current one a fit must explain the window, in
# −2 log-likelihood: a χ² of one degree of freedom, so 25 is 5σ.
REFIT_RANGE = (0.5, 2.0)
REFIT_XTOL = 1e-5
REFIT_LR = 25.0
# The NIS that starts the search: lower than the learner's flag (NIS_SIGMAS), because a false alarm costs only the
# search, the fit being adopted only by REFIT_LR. fault-mean-motion-error's window under the safety filter, whose
# bent exploration shows the error less: NIS 1.108 over 1,201 measurements, inside the 5σ bound 1.118 (1.180 without
# the filter); the nominal docking's 0.994.
REFIT_NIS_SIGMAS = 3.0
Filters = tuple[RelativeStateEstimator, "RelativeStateEstimator | None"]  # the navigation filter, the smoothing one
Rebuild = Callable[[float, "int | None"], Filters]  # the filters at a mean motion, with a history length (None: theirs)
Step = tuple[int, Array, "Array | None"]  # what a filter step is fed: k, the thrust held before it, the position


def advance(filters: Filters, k: int, u: Array, z: Array | None) -> tuple[Filters, Estimate]:
    """One step of the navigation filter and of the smoothing one (when there is one: the same steps, so that any
    window the navigation filter has is smoothable). A lone navigation filter that has begun to adapt (to fade, or
    to estimate R) forks first: the learner's windows are smoothed by its copy that does neither, so they still
    carry (and their χ² test still shows) what the model is; the navigation filter adapts so that its band holds
    what the model and the declared σ miss."""
    nav, smoother = filters
    if smoother is None and nav.adapting:
        smoother = nav.fork()
    sensor_steps = nav.sensor_steps
    est = nav.step(k, u, z)
    if smoother is not None:
        if nav.sensor_steps > sensor_steps:  # the same sensor: the navigation filter's finding is the smoother's
            smoother.sensor_offset, smoother.offset_cov = nav.sensor_offset, nav.offset_cov
            smoother.sensor_steps = nav.sensor_steps
        smoother.step(k, u, z)
    return (nav, smoother), est


class NotFilteredYetError(Exception):
    """A smoothing window that ends past the step the filter is at: a normal race with the learner."""


class MeasurementStream:
    """The estimator's per-message step, run by its node and by the in-process runner alike: a measurement of any
    step in, the estimate to publish out.

    It starts at the first position it hears, whatever its step (a restarted estimator joins a running plant),
    and predicts through steps whose messages were lost. A repeated measurement of the step it is at (the
    lockstep plant sends a step again when its command is late) is answered with the same estimate again; an
    older one is late and dropped. Both are counted (``duplicates``, ``late``), neither is invalid.

    Every ``abort_every``-th step's estimate also goes on abort/estimate, the abort monitor's own feed (0: no
    monitor): it judges one step in that many, and taking in every step's estimate was most of its cost. Only
    every ``publish_every``-th goes on estimate (configs.command_steps: in lockstep the controller's command
    steps); ``last`` is every step's."""

    def __init__(self, estimator: RelativeStateEstimator, smoother: RelativeStateEstimator | None = None, *,
                 mean_motion: float = 0.0, rebuild: Rebuild | None = None, abort_every: int = 0,
                 publish_every: int = 1) -> None:
        self.estimator = estimator
        self.abort_every, self.publish_every = abort_every, publish_every
        # The filter whose history the learner's windows are smoothed from: the navigation filter itself, or a second
        # one fed the same measurements that holds the disturbance's modes constant (see spec.build_stream).
        self.smoother = smoother
        self.last: StateEstimate | None = None  # the estimate of the step the filter is at
        # The mean-motion refit (see :meth:`smoothed`): the filters rebuilt at another mean motion, and what they
        # were fed, so that they can be fed it again. None: the model has no mean motion to fit (kinematic), or the
        # scenario turned it off.
        self.nominal_mean_motion = self.mean_motion = mean_motion
        self.rebuild = rebuild
        self.record: deque[Step] = deque(
            maxlen=(smoother or estimator)._history.maxlen if rebuild is not None else 0)

    def _step(self, k: int, thrust_prev: Array, z: Array | None) -> Estimate:
        (self.estimator, self.smoother), est = advance((self.estimator, self.smoother), k, thrust_prev, z)
        if self.rebuild is not None:
            self.record.append((k, thrust_prev, z))
        return est

    def on_measurement(self, msg: Measurement) -> Outputs:
        out = Outputs()
        f = self.estimator
        if f.started and msg.k <= f.k:
            if msg.k == f.k and self.last is not None:
                out.notes.append(("duplicates", "sensor"))
                self._publish(self.last, out)
            else:
                out.notes.append(("late", "sensor"))
            return out
        thrust_prev = np.array(msg.thrust_prev)
        if f.started and msg.k > f.k + 1:
            # Lost messages: predict through the steps they held, with the thrust held before this one (commands
            # are held for several steps, so that is the best guess the bus leaves).
            first = f.k + 1
            for j in range(first, msg.k):
                self._step(j, thrust_prev, None)
            out.events.append(EventRecord.warning(f"no sensor message for steps {first}..{msg.k - 1}: predicted "
                                                  "through them"))
        z = None if msg.position is None else np.array(msg.position)
        if not f.started and z is None:
            # Joined between sensor samples (a restart): nothing is known yet, and the estimate says so, so that
            # the controller commands this step (zero thrust: SAFE or STANDBY) and the plant moves on to the step
            # that brings a position.
            out.notes.append(("before first position", "sensor"))
            self.last = StateEstimate(k=msg.k, t=msg.t, x=[0.0] * 6, measured=False,
                                      P=np.diag([UNKNOWN_VARIANCE] * 6).reshape(-1).tolist())
            self._publish(self.last, out)
            return out
        if not f.started and msg.k > 0:
            out.events.append(EventRecord.warning(f"estimator started at step {msg.k} (t = {msg.t:.2f} s): "
                                                  "initialised from this measurement"))
        faded, noisy, sensor_steps = f.faded, f.noisy, f.sensor_steps
        try:
            est = self._step(msg.k, thrust_prev, z)
        except ValueError as exc:
            out.rejects.append(("sensor", str(exc)))
            return out
        if self.estimator.faded and not faded:
            out.events.append(EventRecord.warning(
                f"{FADED} (t = {msg.t:.2f} s): the estimator's model misses something, so its "
                "covariance now fades to match them; the learner's windows are smoothed without fading"))
        if self.estimator.noisy and not noisy:
            sigma = np.sqrt(np.diag(self.estimator.kf.R))
            out.events.append(EventRecord.warning(
                f"the innovations are larger than the sensor's declared σ says (t = {msg.t:.2f} s): the estimator "
                f"now estimates its noise from them (σ {', '.join(f'{v:.3g}' for v in sigma)}); the learner's "
                "windows keep the declared σ"))
        if self.estimator.sensor_steps > sensor_steps:
            b, sigma = self.estimator.sensor_offset, np.sqrt(np.diag(self.estimator.offset_cov))
            out.events.append(EventRecord.warning(
                f"{SENSOR_STEPPED} (t = {msg.t:.2f} s): {self.estimator.max_rejections + 1} gated measurements in a "
                f"row were one constant offset, which no motion makes; every later measurement is corrected by its "
                f"bias ({', '.join(f'{v:.3g}' for v in b)}; σ {', '.join(f'{v:.2g}' for v in sigma)}), and the "
                "estimate's covariance carries that σ"))
        if est.rejected:
            out.events.append(EventRecord.warning(f"measurement of step {msg.k} (t = {msg.t:.2f} s): {est.rejected}"))
        self.last = StateEstimate(k=msg.k, t=msg.t, x=est.x.tolist(), P=est.P.reshape(-1).tolist(),
                                  measured=est.measured)
        self._publish(self.last, out)
        return out

    def _publish(self, est: StateEstimate, out: Outputs) -> None:
        if est.k % self.publish_every == 0:
            out.messages.append(("estimate", est))
        if self.abort_every and est.k % self.abort_every == 0:
            out.messages.append(("abort/estimate", est))

    def smoothed(self, k0: int, k1: int, lock: AbstractContextManager[Any] | None = None) -> SmoothedTrajectory:
        """estimator/smoothed: the RTS-smoothed window [k0, k1]; NotFilteredYetError before k1 is filtered, ValueError
        for a window it no longer (or never) holds. ``lock``: what guards the stream against the measurements (the
        node's); held while the stream is read or changed, not while a refit searches.

        A window whose innovations fail their χ² test says the filter's model is not the vehicle's, and its
        smoothed states would then carry the model, not the data (on fault-mean-motion-error the learner learned
        the nominal model's gains, 1.3× farther from the true optimum than the nominal model's own). The one
        parameter of the CW model is the mean motion, so it is fitted to the window by maximum likelihood; a fit
        that beats the current one by the likelihood ratio REFIT_LR is adopted: the filters are rebuilt at it and fed
        again what they were fed, and the window is smoothed anew. A model error that is not a mean motion is not
        mended this way; the window then still fails its test, and the learner says so."""
        guard = lock or nullcontext()
        with guard:
            if self.estimator.k < k1:
                raise NotFilteredYetError(f"step {k1} not filtered yet (at step {self.estimator.k})")
            w = (self.smoother or self.estimator).smooth(k0, k1)
            if self.rebuild is None or nis_fits(w.nis, w.fused, REFIT_NIS_SIGMAS):
                return self._trajectory(w)
            record, current, faded = list(self.record), self.mean_motion, self.estimator.faded
        # The search and the rebuilt filters' catching up run on a copy, so that in real time the navigation filter
        # answers the measurements meanwhile (fault-mean-motion-error: 11 passes over the 120 s window, one over the
        # history; 2.9 s of the 6.1 s flight).
        refit = self._refit(record, k0, k1, current, faded)
        with guard:
            if refit is not None:
                self._adopt(*refit)
            return self._trajectory((self.smoother or self.estimator).smooth(k0, k1))

    def _trajectory(self, w: SmoothedWindow) -> SmoothedTrajectory:
        return SmoothedTrajectory(k0=w.k0, k1=w.k0 + len(w.u), x=w.x.reshape(-1).tolist(), u=w.u.reshape(-1).tolist(),
                                  nis=w.nis, fused=w.fused, mean_motion=self.mean_motion,
                                  refitted=self.mean_motion != self.nominal_mean_motion,
                                  d_steps=[] if w.d_steps is None else (w.k0 + w.d_steps).tolist(),
                                  d_factor=[] if w.d_factor is None else w.d_factor.reshape(-1).tolist())

    @staticmethod
    def _feed(filters: Filters, steps: Iterable[Step]) -> Filters:
        """Step ``filters`` through ``steps`` (see advance); they start at the first measurement."""
        for k, u, z in steps:
            if filters[0].started or z is not None:
                filters = advance(filters, k, u, z)[0]
        return filters

    def _refit(self, record: list[Step], k0: int, k1: int, current: float,
               faded: bool) -> tuple[float, Filters, int] | None:
        """The maximum-likelihood mean motion over the window (a bounded Brent search on its logarithm, each value one
        pass of the smoothing filter over the window's measurements, started afresh at its first), with the filters
        rebuilt at it and fed ``record``, and the last step they were fed; None when it does not beat ``current`` by
        REFIT_LR."""
        import scipy.optimize  # only a window that fails its test is refitted: most flights never need it

        assert self.rebuild is not None
        rebuild = self.rebuild
        window = [step for step in record if k0 <= step[0] <= k1]

        def nll(mean_motion: float) -> float:
            estimator, smoother = rebuild(mean_motion, 1)
            f = smoother or estimator
            f.fading = False  # the likelihood of the model as it is, not as a fading filter stretches it
            self._feed((f, None), window)
            return f.neg_log_likelihood

        lo, hi = (math.log(self.nominal_mean_motion * r) for r in REFIT_RANGE)
        fit = scipy.optimize.minimize_scalar(lambda ln: nll(math.exp(ln)), bounds=(lo, hi), method="bounded",
                                             options={"xatol": REFIT_XTOL})
        if nll(current) - fit.fun <= REFIT_LR:
            return None
        mean_motion = math.exp(fit.x)
        nav, smoother = rebuild(mean_motion, None)
        nav.faded = faded  # a fitted model is not one shown right: a filter that had faded goes on fading
        filters = self._feed((nav, smoother), record)
        return mean_motion, filters, record[-1][0]

    def _adopt(self, mean_motion: float, filters: Filters, fed: int) -> None:
        """Fly on with the refitted filters: fed first the steps that came while they were being built."""
        filters = self._feed(filters, [step for step in self.record if step[0] > fed])
        (self.estimator, self.smoother), self.mean_motion = filters, mean_motion
