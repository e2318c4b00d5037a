"""The report's figures from one :class:`~deploy.analysis.report.RunData`: |P_k − P*| against the VI iteration k,
the relative positions against time, y against x, the deputy against the chief's port (the paper's four), then
thrust, the mode timeline and the estimation error with its 3σ band."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from bus_schema.messages import MODES, Mode
from deploy.analysis.closed_loop import UNKNOWN_SIGMA, within_3sigma
from deploy.scenario import Scenario
from numerics.kron import Array
from sim_bridge.oracle import optimum

if TYPE_CHECKING:
    from deploy.analysis.report import RunData

AXES = ("x", "y", "z")


def length_unit(s: Scenario) -> str:
    return {1.0: "m", 1000.0: "km"}.get(s.units.length_m, f"{s.units.length_m:g} m")


def estimate_errors(data: RunData) -> tuple[Array, Array, Array]:
    """(steps, estimate − truth, σ) where the estimator knew something (its "nothing known" estimates left out)."""
    keep = (data.est_k < len(data.t)) & np.all(data.est_sigma < UNKNOWN_SIGMA, axis=1)
    k = data.est_k[keep]
    return k, data.est_x[keep] - data.x[k], data.est_sigma[keep]


def figures(data: RunData) -> dict[str, tuple[str, Any]]:
    """name -> (caption, matplotlib Figure), in the order the report shows them."""
    import matplotlib

    matplotlib.use("Agg")  # headless: no display is needed or used
    import matplotlib.pyplot as plt

    s, t, x = data.scenario, data.t, data.x
    unit = length_unit(s)
    ref = -(data.v @ s.F.T)  # the reference −Fv: where the chief's port is
    k0, k1 = s.window_steps()
    window = (k0 * s.dt, k1 * s.dt)
    out: dict[str, tuple[str, Any]] = {}

    def shade(ax: Any) -> None:
        if window[0] < t[-1]:
            ax.axvspan(window[0], min(window[1], t[-1]), color="0.9", label="learning window")

    if data.traces:
        best = optimum(s.model(), s.Q, s.R, s.Qbar, s.Rbar)
        fig, ax = plt.subplots(figsize=(8, 4.5))
        for tr in data.traces:
            ax.semilogy(tr.evaluations, np.linalg.norm(tr.P - best.P, axis=(1, 2)), label=f"gains v{tr.version}")
        ax.set(xlabel="iteration k (evaluations of the VI map)", ylabel="‖P_k − P*‖ (Frobenius)",
               title="Convergence of the learned value matrix P_k to P* (data-driven VI)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
        out["vi_convergence"] = ("The norm of P_k − P* at each iteration k of the data-driven value iteration "
                                 "(P* from the model's ARE, which the learner never sees).", fig)

    fig, ax = plt.subplots(figsize=(8, 4.5))
    shade(ax)
    for i, axis in enumerate(AXES):
        ax.plot(t, x[:, i], label=axis)
    ax.set(xlabel="time t [s]", ylabel=f"relative position [{unit}]",
           title="Relative positions of the deputy in the chief's Hill frame")
    ax.grid(True, alpha=0.3)
    ax.legend()
    out["positions"] = ("The relative positions x (radial), y (along-track) and z (cross-track) against time.", fig)

    fig, ax = plt.subplots(figsize=(6.5, 5))
    ax.plot(x[:, 0], x[:, 1], label="deputy")
    ax.plot(x[0, 0], x[0, 1], "o", label="start")
    ax.plot(x[-1, 0], x[-1, 1], "s", label="end")
    ax.plot(ref[:, 0], ref[:, 1], "k.", markersize=2, label="chief's port (reference −Fv)")
    ax.set(xlabel=f"x (radial) [{unit}]", ylabel=f"y (along-track) [{unit}]", title="y against x (z left free)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    out["y_against_x"] = ("The approach in the orbital plane: y-position against x-position.", fig)

    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for i, (ax, axis) in enumerate(zip(axes, AXES, strict=True)):
        shade(ax)
        ax.plot(t, x[:, i], label=f"deputy {axis}")
        ax.plot(t, ref[:, i], "--", label=f"chief's port {axis}_ref")
        ax.set_ylabel(f"{axis} [{unit}]")
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper right", fontsize="small")
    axes[0].set_title("Deputy's position against the chief's port (x_ref, y_ref, z_ref) = −Fv")
    axes[-1].set_xlabel("time t [s]")
    out["deputy_vs_chief"] = ("The deputy's position and the reference it must track, per axis.", fig)

    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for i, (ax, axis) in enumerate(zip(axes, AXES, strict=True)):
        shade(ax)
        ax.plot(t, data.u[:, i], label="commanded")
        if data.u_applied is not None and not np.array_equal(data.u_applied, data.u):
            ax.plot(t, data.u_applied[:, i], "--", label="applied (thruster faults)")
        for sign in (1, -1):
            ax.axhline(sign * s.controller.thrust_limit, color="r", linewidth=0.8, linestyle=":",
                       label="thrust limit" if sign > 0 else None)
        ax.set_ylabel(f"u_{axis} [{unit}/s²]")
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper right", fontsize="small")
    axes[0].set_title("Thrust (acceleration) per axis")
    axes[-1].set_xlabel("time t [s]")
    out["thrust"] = ("The commanded thrust per axis (and what the thrusters delivered, where a fault changed it).",
                     fig)

    if s.safety.keep_out_radius > 0 or s.safety.corridor_range > 0 or s.safety.speeds:
        out["safety"] = ("The run-time assurance constraints against the truth: the approach against the keep-out "
                         "sphere and the corridor, and speed against range with its limit; red marks the steps "
                         "flown on a command the safety filter changed.", safety_figure(plt, data, unit))

    fig, ax = plt.subplots(figsize=(8, 2.8))
    ax.step(t, data.mode, where="post")
    ax.set_yticks(range(len(MODES)), MODES)
    ax.set_ylim(-0.5, len(MODES) - 0.5)
    ax.set(xlabel="time t [s]", ylabel="mode", title="Controller mode")
    ax.grid(True, alpha=0.3)
    fig.tight_layout()
    out["modes"] = ("The controller's mode machine: STANDBY, EXPLORE (the learning window), TRACK, SAFE.", fig)

    k, err, sigma = estimate_errors(data)
    if len(k):
        fig, axes = plt.subplots(3, 2, figsize=(10, 7), sharex=True)
        names = [*(f"{a}" for a in AXES), *(f"{a}̇" for a in AXES)]
        units = [unit] * 3 + [f"{unit}/s"] * 3
        for j in range(6):
            ax = axes[j % 3, j // 3]
            ax.fill_between(k * s.dt, -3 * sigma[:, j], 3 * sigma[:, j], color="C0", alpha=0.25, label="±3σ")
            ax.plot(k * s.dt, err[:, j], "C1", linewidth=0.6, label="estimate − truth")
            ax.set_ylabel(f"{names[j]} error [{units[j]}]")
            # The start-up transient (σ from the initial covariance) would flatten the rest: clip the axis to it.
            lim = 1.5 * max(np.percentile(np.abs(err[:, j]), 99), np.median(3 * sigma[:, j]))
            if lim > 0:
                ax.set_ylim(-lim, lim)
            ax.grid(True, alpha=0.3)
        axes[0, 0].legend(loc="upper right", fontsize="small")
        within = within_3sigma(err, sigma)
        axes[0, 0].set_title("Position estimation error")
        axes[0, 1].set_title("Velocity estimation error")
        for ax in axes[-1]:
            ax.set_xlabel("time t [s]")
        fig.suptitle(f"Kalman filter error with its 3σ band ({100 * within:.1f} % of errors inside)")
        fig.tight_layout()
        out["estimation_error"] = ("The filtered estimate minus the truth, per state, with ±3σ from the filter's "
                                   "own covariance.", fig)
    for _caption, f in out.values():
        if not f.get_layout_engine():
            f.tight_layout()
    return out


def safety_figure(plt: Any, data: RunData, unit: str) -> Any:
    """Left: the approach in the plane of the docking axis and the radial direction, with the keep-out circle and
    the corridor's cone out to its range. Right: speed against range with the limit ν₀ + ν₁‖r‖. The steps flown
    on a command the filter changed are marked on both, and the retreat (ABORT) with its start."""
    lim, x = data.scenario.safety, data.x
    axis = lim.axis
    radial = np.array([1.0, 0.0, 0.0]) - axis[0] * axis  # the radial direction, made orthogonal to the axis
    radial = radial / np.linalg.norm(radial) if np.linalg.norm(radial) > 1e-9 else np.array([0.0, 0.0, 1.0])
    along, across = x[:, :3] @ axis, x[:, :3] @ radial
    dist, speed = np.linalg.norm(x[:, :3], axis=1), np.linalg.norm(x[:, 3:], axis=1)
    changed = data.intervened if data.intervened is not None else np.zeros(len(x), bool)
    retreat = data.mode == Mode.ABORT
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.8))
    left.plot(along, across, label="deputy (truth)")
    if changed.any():
        left.plot(along[changed], across[changed], "r.", markersize=2, label="command changed by the filter")
    if retreat.any():
        first = int(np.argmax(retreat))
        left.plot(along[retreat], across[retreat], "m.", markersize=2, label="retreat (ABORT)")
        left.plot(along[first], across[first], "mx", markersize=9, label=f"abort at t = {data.t[first]:.1f} s")
    if lim.keep_out_radius > 0:
        a = np.linspace(0, 2 * np.pi, 200)
        left.fill(lim.keep_out_radius * np.cos(a), lim.keep_out_radius * np.sin(a), color="r", alpha=0.25,
                  label="keep-out sphere")
    if lim.corridor_range > 0:
        th = np.radians(lim.corridor_half_angle_deg)
        a = np.linspace(-th, th, 50)
        left.fill(np.r_[0, lim.corridor_range * np.cos(a), 0], np.r_[0, lim.corridor_range * np.sin(a), 0],
                  color="g", alpha=0.15, label="approach corridor")
    left.set(xlabel=f"along the docking axis [{unit}]", ylabel=f"radial, across it [{unit}]",
             title="Approach, keep-out sphere and corridor")
    left.set_aspect("equal", adjustable="datalim")
    left.grid(True, alpha=0.3)
    left.legend(fontsize="small")
    right.plot(dist, speed, label="deputy (truth)")
    if changed.any():
        right.plot(dist[changed], speed[changed], "r.", markersize=2, label="command changed by the filter")
    if retreat.any():
        right.plot(dist[retreat], speed[retreat], "m.", markersize=2, label="retreat (ABORT)")
    if lim.speeds:
        r = np.linspace(0, dist.max(), 100)
        right.plot(r, lim.speed_base + lim.speed_slope * r, "k--", label="speed limit ν₀ + ν₁‖r‖")
    right.set(xlabel=f"range ‖r‖ [{unit}]", ylabel=f"speed ‖ṙ‖ [{unit}/s]", title="Speed against range")
    right.grid(True, alpha=0.3)
    right.legend(fontsize="small")
    fig.tight_layout()
    return fig
