"""The 3-D scene of an approach, in the chief's Hill frame, as Foxglove's well-known messages (a pure core).

Fed the messages the bus carries (the estimate or the controller's telemetry, truth, the thrust command, the
exostate), :class:`Scene` draws what an operator watches: the chief at the origin, its docking port where the
reference puts it (−F v, swaying with the exostate), the deputy at its estimate with the estimate's 3σ
ellipsoid, the true position where a simulation has one, the thrust vector, the trajectory so far, and the
keep-out sphere and approach corridor a scenario declares. Frames: ``hill`` (the root, x radial, y along-track,
z cross-track) and ``deputy`` (the estimate's position). Lengths are metres whatever the scenario's unit. The
live bridge and the recorder both draw with it.
"""

from __future__ import annotations

import numpy as np
from foxglove.messages import (
    ArrowPrimitive,
    Color,
    CubePrimitive,
    CylinderPrimitive,
    FrameTransform,
    FrameTransforms,
    KeyValuePair,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    Timestamp,
    Vector3,
)

from bus_schema.messages import ControllerTelemetry, Exostate, StateEstimate, ThrustCommand, Truth
from services.scene.spec import SceneSettings

ROOT, DEPUTY = "hill", "deputy"  # frame ids
SCENE_TOPIC, TRANSFORMS_TOPIC = "/scene", "/tf"
CHIEF_SIZE_M = 1.5  # the chief's cube; the scene is about the last tens of metres
PORT_SIZE_M, DEPUTY_SIZE_M, TRUTH_SIZE_M = 0.3, 0.5, 0.2
ARROW_AT_LIMIT_M = 2.0  # a thrust arrow at the thrust limit is this long
IDENTITY = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
X, Z = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])


def _color(r: float, g: float, b: float, a: float = 1.0) -> Color:
    return Color(r=r, g=g, b=b, a=a)


def _pose(p: np.ndarray, q: Quaternion = IDENTITY) -> Pose:
    return Pose(position=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])), orientation=q)


def _vec(p: np.ndarray) -> Vector3:
    return Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def rotation(a: np.ndarray, d: np.ndarray) -> np.ndarray:
    """The unit quaternion (x, y, z, w) of the shortest rotation taking the unit vector a onto the unit vector d:
    an arrow points along its +x, a cylinder's axis is its +z."""
    c = float(np.dot(a, d))
    if c < -1.0 + 1e-12:  # opposite: half a turn about any axis normal to a
        n = np.cross(a, [0.0, 1.0, 0.0] if abs(a[1]) < 0.9 else [1.0, 0.0, 0.0])
        return np.append(n / np.linalg.norm(n), 0.0)
    q = np.append(np.cross(a, d), 1.0 + c)
    return q / np.linalg.norm(q)


def _quaternion(q: np.ndarray) -> Quaternion:
    return Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))


def _stamp(t: float) -> Timestamp:
    sec = int(np.floor(t))
    return Timestamp(sec=sec, nsec=min(round((t - sec) * 1e9), 999_999_999))


class Scene:
    """The latest deputy state (estimate or the controller's telemetry), truth, command and exostate, and the
    trajectory so far; :meth:`update` draws them."""

    def __init__(self, cfg: SceneSettings) -> None:
        self.cfg = cfg
        self.m = cfg.length_m
        self.F = np.array(cfg.F, dtype=float)
        self.k: int | None = None  # the step of the deputy state drawn (None: nothing to draw yet)
        self.t = 0.0
        self.r = np.zeros(3)  # the deputy's estimated position, m
        self.sigma = np.zeros(3)  # its standard deviations, m
        self.true_r: np.ndarray | None = None
        self.u: np.ndarray | None = None
        self.v: np.ndarray | None = None
        # The trajectory so far, at most cfg.trail points spread over the whole flight: one position in ``every``
        # is kept, and when the trail is full every other point goes and ``every`` doubles. A scene re-sends its
        # trajectory whole, so a last-N trail of 3,000 made a 300 s docking recording 298 MB (252 MB of scene).
        self.trail: list[Point3] = []
        self.every, self.seen = 1, 0
        self.here: Point3 | None = None  # the latest position: where the line ends, kept or not

    def _deputy(self, k: int, t: float, x: list[float], sigma: np.ndarray) -> None:
        self.k, self.t = k, t
        self.r = self.m * np.asarray(x[:3], dtype=float)
        self.sigma = self.m * sigma
        self.here = Point3(x=float(self.r[0]), y=float(self.r[1]), z=float(self.r[2]))
        if self.seen % self.every == 0:
            self.trail.append(self.here)
            if len(self.trail) > self.cfg.trail:
                self.trail, self.every = self.trail[::2], 2 * self.every
        self.seen += 1

    def on_estimate(self, msg: StateEstimate) -> None:
        P = np.asarray(msg.P, dtype=float).reshape(6, 6)
        self._deputy(msg.k, msg.t, msg.x, np.sqrt(np.maximum(P.diagonal()[:3], 0.0)))

    def on_telemetry(self, msg: ControllerTelemetry) -> None:
        """The controller's 10 Hz view carries the estimate, its σ, the exostate and the command at once."""
        self._deputy(msg.k, msg.t, msg.x, np.asarray(msg.sigma[:3], dtype=float))
        self.u = np.asarray(msg.u, dtype=float)
        self._exostate(msg.v)

    def on_truth(self, msg: Truth) -> None:
        self.true_r = self.m * np.asarray(msg.x[:3], dtype=float)

    def on_command(self, msg: ThrustCommand) -> None:
        self.u = np.asarray(msg.u, dtype=float)

    def on_exostate(self, msg: Exostate) -> None:
        self._exostate(msg.v)

    def _exostate(self, v: list[float]) -> None:
        if len(v) == self.F.shape[1]:
            self.v = np.asarray(v, dtype=float)

    def update(self) -> SceneUpdate | None:
        """Every entity as it stands now (None before the first deputy state)."""
        if self.k is None:
            return None
        stamp = _stamp(self.t)
        step = [KeyValuePair(key="k", value=str(self.k)), KeyValuePair(key="t", value=f"{self.t:.3f}")]

        def entity(eid: str, frame: str = ROOT, **shapes) -> SceneEntity:
            return SceneEntity(timestamp=stamp, frame_id=frame, id=eid, metadata=step, frame_locked=True, **shapes)

        r = self.r
        out = [
            entity("chief", cubes=[CubePrimitive(pose=_pose(np.zeros(3)), size=_vec(np.full(3, CHIEF_SIZE_M)),
                                                 color=_color(0.6, 0.6, 0.6))]),
            entity("deputy", cubes=[CubePrimitive(pose=_pose(r), size=_vec(np.full(3, DEPUTY_SIZE_M)),
                                                  color=_color(0.2, 0.4, 1.0))]),
            # the estimate's 3σ ellipsoid: a sphere primitive sized by diameter, 2 × 3σ per axis
            entity("deputy_3sigma", spheres=[SpherePrimitive(pose=_pose(r), size=_vec(np.maximum(6 * self.sigma, 1e-3)),
                                                             color=_color(0.2, 0.4, 1.0, 0.25))]),
            entity("trajectory", lines=[LinePrimitive(
                type=LinePrimitiveLineType.LineStrip, pose=_pose(np.zeros(3)), thickness=2.0, scale_invariant=True,
                points=self.trail if self.trail[-1] is self.here else [*self.trail, self.here],
                color=_color(0.2, 0.4, 1.0, 0.8))]),
        ]
        if self.v is not None:
            port = -self.m * (self.F @ self.v)
            out.append(entity("port", spheres=[SpherePrimitive(pose=_pose(port), size=_vec(np.full(3, PORT_SIZE_M)),
                                                               color=_color(1.0, 0.8, 0.1))]))
        if self.true_r is not None:
            out.append(entity("truth", spheres=[SpherePrimitive(
                pose=_pose(self.true_r), size=_vec(np.full(3, TRUTH_SIZE_M)), color=_color(0.1, 0.8, 0.2))]))
        norm = 0.0 if self.u is None else float(np.linalg.norm(self.u))
        if norm > 0:
            length = ARROW_AT_LIMIT_M * norm / (self.cfg.thrust_limit * np.sqrt(3))
            out.append(entity("thrust", arrows=[ArrowPrimitive(
                pose=_pose(r, _quaternion(rotation(X, self.u / norm))), shaft_length=0.8 * length,
                shaft_diameter=0.05, head_length=0.2 * length, head_diameter=0.15, color=_color(1.0, 0.3, 0.1))]))
        out.extend(self._constraints(entity))
        return SceneUpdate(entities=out)

    def _constraints(self, entity) -> list[SceneEntity]:
        c, out = self.cfg, []
        if c.keep_out_radius > 0:
            d = 2 * self.m * c.keep_out_radius
            out.append(entity("keep_out", spheres=[SpherePrimitive(pose=_pose(np.zeros(3)), size=_vec(np.full(3, d)),
                                                                   color=_color(1.0, 0.1, 0.1, 0.15))]))
        if c.corridor_range > 0:
            axis = np.asarray(c.docking_axis, dtype=float)
            axis /= np.linalg.norm(axis)
            length = self.m * c.corridor_range
            width = 2 * length * np.tan(np.radians(c.corridor_half_angle_deg))
            # a cone: the cylinder's −z end (scale 0) at the chief's centre, its +z end r_c out along the axis
            out.append(entity("corridor", cylinders=[CylinderPrimitive(
                pose=_pose(0.5 * length * axis, _quaternion(rotation(Z, axis))),
                size=Vector3(x=width, y=width, z=length), bottom_scale=0.0, top_scale=1.0,
                color=_color(0.1, 0.9, 0.9, 0.12))]))
        return out

    def transforms(self) -> FrameTransforms | None:
        """``hill`` → ``deputy``: the frame a camera can follow."""
        if self.k is None:
            return None
        return FrameTransforms(transforms=[FrameTransform(
            timestamp=_stamp(self.t), parent_frame_id=ROOT, child_frame_id=DEPUTY, translation=_vec(self.r),
            rotation=IDENTITY)])
