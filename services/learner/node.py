"""The ADP learner process: ``python -m services.learner``.

Collects the exostate v over the learning window [k0, k1]; once it has v_k1 it asks the estimator for the
smoothed trajectory over the window (states and held inputs) — again shortly if the estimator has not yet
filtered step k1 — runs data-driven value iteration on it and publishes gains. When the data cannot give a
controller (the rank condition, no convergence) it publishes learner/status "refused" and an event saying
why and what would fix it.
"""

from __future__ import annotations

import queue
import sys
import time
from typing import NoReturn

import msgspec
import numpy as np

from bus_schema.messages import (
    Exostate,
    GainSet,
    InvalidMessageError,
    LearnerStatus,
    SmoothedTrajectory,
    SmoothRequest,
    decode,
    encode,
)
from bus_schema.runtime import Node, bus_config, load_config, log, service_main
from numerics.value_iteration import ViCallback
from services.learner.core import LearnedController, LearningError, Trajectory, value_iteration_from_data

SERVICE = "learner"


class LearnerConfig(msgspec.Struct, forbid_unknown_fields=True):
    dt: float
    hold: int
    k0: int
    k1: int
    C: list[list[float]]
    F: list[list[float]]
    Q: list[list[float]]
    R: list[list[float]]
    Qbar: list[list[float]]
    Rbar: list[list[float]]
    P0: list[list[float]]
    interval_steps: int
    threshold: float
    step: str
    reset_bound: float
    max_evaluations: int
    algorithm: str
    pi_max_iterations: int
    query_timeout_s: float = 30.0


def learn_trajectory(cfg: LearnerConfig, traj: Trajectory, callback: ViCallback | None = None) -> LearnedController:
    """Algorithm 2 with the learner's settings: the one place they meet the core (bus, in-process, adpdock learn)."""
    m = {name: np.array(getattr(cfg, name)) for name in ("C", "F", "Q", "R", "Qbar", "Rbar", "P0")}
    return value_iteration_from_data(
        traj, C=m["C"], F=m["F"], Q=m["Q"], R=m["R"], Qbar=m["Qbar"], Rbar=m["Rbar"],
        interval_steps=cfg.interval_steps, P0=m["P0"], threshold=cfg.threshold, step=cfg.step,
        reset_bound=cfg.reset_bound, max_evaluations=cfg.max_evaluations, algorithm=cfg.algorithm,
        pi_max_iterations=cfg.pi_max_iterations, callback=callback)


def learn(cfg: LearnerConfig, window: SmoothedTrajectory, v: np.ndarray) -> LearnedController:
    """Algorithm 2 on the smoothed window and the exostate over it."""
    n_steps = window.k1 - window.k0
    t = (window.k0 + np.arange(n_steps + 1)) * cfg.dt
    traj = Trajectory(t=t, x=np.array(window.x).reshape(n_steps + 1, 6), u=np.array(window.u).reshape(n_steps, 3),
                      v=v, hold=cfg.hold)
    return learn_trajectory(cfg, traj)


def gains_message(lc: LearnedController, cfg: LearnerConfig, k: int, t: float) -> GainSet:
    """The gains release of a learned controller (version 1: one window per run)."""
    return GainSet(k=k, t=t, version=1, K=lc.K.reshape(-1).tolist(), L=lc.L.reshape(-1).tolist(),
                   P=lc.P.reshape(-1).tolist(), q=lc.L.shape[1], rank=lc.rank, rank_required=lc.rank_required,
                   window_k0=cfg.k0, window_k1=cfg.k1, algorithm=cfg.algorithm, converged=lc.vi.converged)


def fetch_window(node: Node, cfg: LearnerConfig) -> SmoothedTrajectory:
    """Ask estimator/smoothed for the window; the estimator may still be filtering step k1, so ask again."""
    where = node.key("estimator/smoothed")
    request = encode(SmoothRequest(k0=cfg.k0, k1=cfg.k1))
    deadline = time.monotonic() + cfg.query_timeout_s
    refusal = "no answer"
    while time.monotonic() < deadline and not node.stop.is_set():
        for reply in node.session.get(where, payload=request, timeout=max(0.1, deadline - time.monotonic())):
            if reply.ok:
                return decode(reply.ok.payload.to_bytes(), SmoothedTrajectory, where)
            refusal = reply.err.payload.to_bytes().decode()
        node.stop.wait(0.002)
    raise LearningError(f"the estimator did not serve steps {cfg.k0}..{cfg.k1} within {cfg.query_timeout_s:g} s "
                        f"({refusal})")


def run(args) -> int:
    cfg: LearnerConfig = load_config(args.config, LearnerConfig)
    inbox: queue.Queue = queue.Queue()
    with Node(SERVICE, args.vehicle, bus_config(args)) as node:
        node.subscribe_queue("exostate", Exostate, inbox)  # the only per-step input: every delivery costs CPU
        node.ready()
        v: dict[int, list[float]] = {}
        done = False
        last_report = -1.0
        while not node.stop.is_set():
            try:
                _, msg = inbox.get(timeout=0.2)
            except queue.Empty:
                continue
            node.last_k, node.sim_t = msg.k, msg.t
            if cfg.k0 <= msg.k <= cfg.k1:
                v[msg.k] = msg.v
            if done:
                continue
            if msg.t - last_report >= 1.0:
                last_report = msg.t
                progress = min(1.0, max(0.0, (msg.k - cfg.k0) / (cfg.k1 - cfg.k0)))
                state = "waiting" if msg.k < cfg.k0 else "collecting"
                node.publish("learner/status", LearnerStatus(k=msg.k, t=msg.t, state=state, progress=progress,
                                                             evaluations=0, message=""))
            if msg.k == cfg.k1:
                done = True
                publish_result(node, cfg, msg, v)
    return 0


def publish_result(node: Node, cfg: LearnerConfig, at: Exostate, v: dict[int, list[float]]) -> None:
    node.publish("learner/status", LearnerStatus(k=at.k, t=at.t, state="learning", progress=1.0, evaluations=0,
                                                 message=f"window {cfg.k0}..{cfg.k1}"))
    try:
        missing = [k for k in range(cfg.k0, cfg.k1 + 1) if k not in v]
        if missing:
            raise LearningError(f"{len(missing)} exostate samples of the window are missing (first: step {missing[0]})")
        window = fetch_window(node, cfg)
        lc = learn(cfg, window, np.array([v[k] for k in range(cfg.k0, cfg.k1 + 1)]))
    except (LearningError, InvalidMessageError) as exc:
        text = f"learning refused: {exc}"
        log(SERVICE, "error", text)
        node.publish("learner/status", LearnerStatus(k=at.k, t=at.t, state="refused", progress=1.0,
                                                     evaluations=0, message=text[:2000]))
        node.event(2, text)
        return
    node.publish("gains", gains_message(lc, cfg, at.k, at.t))
    node.publish("learner/status", LearnerStatus(k=at.k, t=at.t, state="published", progress=1.0,
                                                 evaluations=lc.vi.evaluations, message=lc.vi.stop_reason[:2000]))
    node.event(0 if lc.vi.converged else 1, f"gains v1 published: {lc.vi.stop_reason}")


def main(argv: list[str] | None = None) -> NoReturn:
    service_main(SERVICE, run, argv, __doc__.splitlines()[0])


if __name__ == "__main__":
    sys.exit(main())
