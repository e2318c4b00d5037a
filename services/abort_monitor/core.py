"""The independent abort monitor: whether the deputy could still be saved if the controller failed now.

It hears what the controller hears and says, the estimate and the thrust command of each step it judges, one
every period (``ABORT_PERIOD_S``; abort/estimate and abort/command carry them), never the truth, and predicts, on
the nominal CW model the estimator holds, the worst case it guards against: the command just given held for the
reaction time, then the retreat (``Retreat``), then the thrust-free drift, over the horizon. If that path comes
within ``abort_margin`` of the keep-out sphere, a later retreat could not save the deputy, and the monitor orders
the retreat now. The rule is the last moment, not a forecast of the controller: a fast approach the controller
will brake in time is no abort while a retreat begun a reaction time later would still clear the sphere
(measured: the unfiltered docking comes no closer than 0.42 m of margin, a release with L halved is caught at
1.85 m from the chief's centre).

With a rangefinder (``range_sigma`` > 0: sensor.range_sigma, its own hardware, on range) it also asks whether the
estimate can be trusted at all. A position-only sensor cannot see a bias that creeps in: the estimator follows it as
motion, and every check above, run on the estimate, with it. The rangefinder's distance to the chief is not
touched by it: beyond RANGE_SIGMAS of what the estimate's distance and its covariance along the line of sight allow
(with the rangefinder's σ), RANGE_CONFIRM periods in a row, the monitor orders the retreat, once for the episode,
and says why.

Its verdict of step k (``AbortVerdict``) is heeded by the controller at step k + two periods (0.2 s); lockstep
waits for it there, so a lockstep run is exact, and in real time one that comes later is heeded when it comes. An
operator's abort flies the same retreat (the controller's ``ABORT`` mode).
"""

from __future__ import annotations

import math

import numpy as np

from bus_schema.messages import AbortVerdict, EventRecord, Message, Mode, Outputs, Range, StateEstimate, ThrustCommand
from numerics.discretise import zoh
from numerics.kron import Array
from services.safety.core import Retreat, SafetyLimits

PREDICT_STEP_S = 0.1  # the predicted path's sampling: 0.1 m at 1 m/s, a fifteenth of docking's sphere
RANGE_SIGMAS = 5.0  # a range this many σ from the estimate's distance disagrees with it
RANGE_CONFIRM = 3  # judged periods in a row of disagreement before the retreat (0.3 s at docking's period)


def cw_flow(n: float, step: float, samples: int) -> tuple[Array, Array]:
    """Φ(iδ) (samples, 6, 6) and Ψ(iδ) (samples, 6, 3), i = 0…samples−1: x(t) = Φ(t)x(0) + Ψ(t)u with u held, on the
    nominal CW model of mean motion n (as the estimator holds it). Powers of one step's exact matrices."""
    A = np.zeros((6, 6))
    A[0:3, 3:6] = np.eye(3)
    A[3, 0], A[3, 4], A[4, 3], A[5, 2] = 3 * n * n, 2 * n, -2 * n, -n * n
    B = np.vstack([np.zeros((3, 3)), np.eye(3)])
    Phi1, Psi1 = zoh(A, B, step)
    Phi, Psi = np.empty((samples, 6, 6)), np.empty((samples, 6, 3))
    Phi[0], Psi[0] = np.eye(6), np.zeros((6, 3))
    for i in range(1, samples):
        Phi[i], Psi[i] = Phi1 @ Phi[i - 1], Phi1 @ Psi[i - 1] + Psi1
    return Phi, Psi


class AbortMonitor:
    """Judge every ``every``-th step from its estimate and command; ``n`` the nominal mean motion, ``thrust_limit``
    the controller's configured one."""

    def __init__(self, limits: SafetyLimits, n: float, thrust_limit: float, every: int,
                 range_sigma: float = 0.0) -> None:
        retreat = Retreat.of(limits)
        if retreat is None:
            raise ValueError("the abort monitor needs a retreat (safety.retreat_speed)")
        self.limits, self.retreat, self.thrust_limit, self.every = limits, retreat, thrust_limit, every
        self.react = max(1, round(limits.abort_reaction_s / PREDICT_STEP_S))
        self.Phi, self.Psi = cw_flow(n, PREDICT_STEP_S, self.react + round(limits.abort_horizon_s / PREDICT_STEP_S) + 1)
        # The positions' rows of every sample stacked, (samples·3, 6) and (samples·3, 3): a path is then one
        # matrix-vector product; the batched (samples, 3, 6) @ (6,) products were most of a verdict's time
        self.Phi_r = np.ascontiguousarray(self.Phi[:, :3].reshape(-1, 6))
        self.Psi_r = np.ascontiguousarray(self.Psi[:, :3].reshape(-1, 3))
        self.estimates: dict[int, StateEstimate] = {}
        self.commands: dict[int, ThrustCommand] = {}
        self.range_sigma = range_sigma
        self.ranges: dict[int, Range] = {}  # with a rangefinder, a step is judged once its range is in too
        self.disagreeing = 0  # judged periods in a row whose range disagreed with the estimate
        self.aborting = False  # the last verdict ordered the retreat: said once per episode
        self.judged = -1  # the last step judged: a step the plant sends again is judged once

    def closest(self, x: Array, u: Array) -> float:
        """The worst case's closest approach to the keep-out sphere's surface (< 0: inside it)."""
        Phi, Psi, Phi_r, Psi_r, i1 = self.Phi, self.Psi, self.Phi_r, self.Psi_r, self.react
        # the worst disturbance the scenario declares, toward the chief, while the command is held and the retreat
        # burns (the coast after it is the filter's and the next verdict's: a steady push would bring any coast in)
        push = -self.limits.disturbance_bound * self.retreat.direction(x[:3])
        u = u + push
        held = Phi_r[: 3 * (i1 + 1)] @ x + Psi_r[: 3 * (i1 + 1)] @ u  # the command held for the reaction time
        x1 = Phi[i1] @ x + Psi[i1] @ u
        d = self.retreat.direction(x1[:3])
        delta = self.limits.disturbance_bound
        u_r = self.retreat.thrust(d, self.thrust_limit) - delta * d
        burn = min(len(Phi) - 1 - i1,
                   math.ceil(self.retreat.burn_s(d, x1[3:], self.thrust_limit, against=delta) / PREDICT_STEP_S))
        thrusting = Phi_r[: 3 * (burn + 1)] @ x1 + Psi_r[: 3 * (burn + 1)] @ u_r
        x2 = Phi[burn] @ x1 + Psi[burn] @ u_r
        coast = Phi_r[: 3 * (len(Phi) - i1 - burn)] @ x2
        # the three legs' positions at once: one square, one sum and one min (measured 107-116 µs a verdict, 119-132
        # as three)
        path = np.concatenate((held, thrusting, coast)).reshape(-1, 3)
        nearest2 = float((path * path).sum(axis=1).min())
        return math.sqrt(nearest2) - self.limits.keep_out_radius

    def on_message(self, stream: str, msg: Message) -> Outputs:
        """An estimate (abort/estimate), a command (abort/command) or a range; when all of a judged step are in
        (the range only with a rangefinder), its verdict. A step off the period is not judged (its senders keep to
        the same period)."""
        out = Outputs()
        if msg.k % self.every or msg.k <= self.judged:
            return out
        if stream == "abort/estimate":
            self.estimates[msg.k] = msg
        elif stream == "abort/command":
            self.commands[msg.k] = msg
        elif stream == "range":
            self.ranges[msg.k] = msg
        k = msg.k
        if k in self.estimates and k in self.commands and (not self.range_sigma or k in self.ranges):
            est, cmd, distance = self.estimates.pop(k), self.commands.pop(k), self.ranges.pop(k, None)
            self.judged = k
            # what came for earlier steps and never paired (one of them lost) is dropped
            self.estimates = {j: m for j, m in self.estimates.items() if j > k}
            self.commands = {j: m for j, m in self.commands.items() if j > k}
            self.ranges = {j: m for j, m in self.ranges.items() if j > k}
            out.messages.append(("abort/verdict", self.judge(est, cmd, out, distance)))
        return out

    def judge(self, est: StateEstimate, cmd: ThrustCommand, out: Outputs,
              distance: Range | None = None) -> AbortVerdict:
        x, u = np.array(est.x), np.array(cmd.u)
        closest = self.closest(x, u)
        # Nothing to judge before the controller flies (STANDBY), nor against a retreat already flown
        watching = cmd.mode not in (Mode.STANDBY, Mode.ABORT)
        reason = self.disagreement(est, distance) if watching and distance is not None else ""
        abort = watching and (closest < self.limits.abort_margin or bool(reason))
        if reason:
            out.events.append(EventRecord.error(f"abort ordered at t = {est.t:.2f} s: {reason}"))
        elif abort and not self.aborting:
            out.events.append(EventRecord.error(
                f"abort ordered at t = {est.t:.2f} s: a retreat after {self.limits.abort_reaction_s:g} s would come "
                f"{closest:.3g} from the keep-out sphere (margin {self.limits.abort_margin:g}); estimate "
                f"{np.linalg.norm(x[:3]):.3g} from the chief at {np.linalg.norm(x[3:]):.3g}/s, {Mode(cmd.mode).name}"))
        self.aborting = abort
        return AbortVerdict(k=est.k, t=est.t, abort=abort, closest=max(-1e15, min(1e15, closest)), mode=cmd.mode,
                            reason=reason)

    def disagreement(self, est: StateEstimate, distance: Range) -> str:
        """Why the estimate is not to be trusted, the one period the rangefinder's disagreement is confirmed (see
        RANGE_SIGMAS), else ""."""
        r = np.array(est.x[:3])
        d = float(np.linalg.norm(r))
        los = r / d if d > 0 else np.zeros(3)
        P = np.reshape(est.P, (6, 6))[:3, :3]
        sigma = math.sqrt(self.range_sigma**2 + float(los @ P @ los))
        apart = abs(distance.range - d) / sigma
        self.disagreeing = self.disagreeing + 1 if apart > RANGE_SIGMAS else 0
        if self.disagreeing != RANGE_CONFIRM:
            return ""
        return (f"the rangefinder says {distance.range:.4g} from the chief, the estimate {d:.4g}: "
                f"{abs(distance.range - d):.2g} apart, {apart:.1f}σ, {RANGE_CONFIRM} periods in a row; the "
                "relative-position sensor is not to be trusted")
