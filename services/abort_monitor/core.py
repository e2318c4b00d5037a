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

Its verdict of step k (``AbortVerdict``) is heeded by the controller at step k + two periods (0.2 s); lockstep
waits for it there, so a lockstep run is exact, and in real time one that comes later is heeded when it comes. An
operator's abort flies the same retreat (the controller's ``ABORT`` mode).
"""

from __future__ import annotations

import math

import numpy as np

from bus_schema.messages import AbortVerdict, EventRecord, Message, Mode, Outputs, StateEstimate, ThrustCommand
from numerics.discretise import zoh
from numerics.kron import Array
from services.safety.core import Retreat, SafetyLimits

PREDICT_STEP_S = 0.1  # the predicted path's sampling: 0.1 m at 1 m/s, a fifteenth of docking's sphere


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

    def __init__(self, limits: SafetyLimits, n: float, thrust_limit: float, every: int) -> None:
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
        """An estimate (abort/estimate) or a command (abort/command); when both of a judged step are in, its
        verdict. A step off the period is not judged (its senders keep to the same period)."""
        out = Outputs()
        if msg.k % self.every or msg.k <= self.judged:
            return out
        if stream == "abort/estimate":
            self.estimates[msg.k] = msg
        elif stream == "abort/command":
            self.commands[msg.k] = msg
        k = msg.k
        if k in self.estimates and k in self.commands:
            est, cmd = self.estimates.pop(k), self.commands.pop(k)
            self.judged = k
            # what came for earlier steps and never paired (one of the pair lost) is dropped
            self.estimates = {j: m for j, m in self.estimates.items() if j > k}
            self.commands = {j: m for j, m in self.commands.items() if j > k}
            out.messages.append(("abort/verdict", self.judge(est, cmd, out)))
        return out

    def judge(self, est: StateEstimate, cmd: ThrustCommand, out: Outputs) -> AbortVerdict:
        x, u = np.array(est.x), np.array(cmd.u)
        closest = self.closest(x, u)
        # Nothing to judge before the controller flies (STANDBY), nor against a retreat already flown
        watching = cmd.mode not in (Mode.STANDBY, Mode.ABORT)
        abort = watching and closest < self.limits.abort_margin
        if abort and not self.aborting:
            out.events.append(EventRecord.error(
                f"abort ordered at t = {est.t:.2f} s: a retreat after {self.limits.abort_reaction_s:g} s would come "
                f"{closest:.3g} from the keep-out sphere (margin {self.limits.abort_margin:g}); estimate "
                f"{np.linalg.norm(x[:3]):.3g} from the chief at {np.linalg.norm(x[3:]):.3g}/s, {Mode(cmd.mode).name}"))
        self.aborting = abort
        return AbortVerdict(k=est.k, t=est.t, abort=abort, closest=max(-1e15, min(1e15, closest)), mode=cmd.mode)
