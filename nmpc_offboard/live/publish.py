"""The scene as a live channel: a :class:`flight_logs.live.Derivation` publishing
``foxglove.SceneUpdate`` messages on :data:`SCENE_TOPIC`.

:class:`VehicleScene` keeps the latest record of each topic it needs, as bytes, and at the last
record of a control step (``/nmpc/solver_stats``; ``/sim/pose`` for a stub's log) publishes the
step's scene (:class:`~nmpc_offboard.live.scene.SceneInputs` decoded from them), while a client
watches it and at most every SCENE_PERIOD_S of wall time: a lockstep flight runs its steps ten
times faster than a screen shows them, and building a scene costs a few hundred µs of the GIL
the control thread shares. It runs where the view publishes, never on the control path.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import orjson
from foxglove import Context
from foxglove.channels import SceneUpdateChannel
from foxglove.messages import (
    Color,
    CubePrimitive,
    CylinderPrimitive,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from flight_logs.topics import (
    ESTIMATOR_POSE,
    FRAME_WORLD,
    NMPC_PREDICTION,
    NMPC_REFERENCE,
    NMPC_SOLVER_STATS,
    NMPC_STATE_BOUNDS,
    SIM_GROUND_TRUTH,
    SIM_POSE,
)
from nmpc_offboard.live.scene import Entity, Label, Polyline, Rgba, SceneInputs, Solid, describe
from nmpc_offboard.params import VehicleParams

SCENE_TOPIC = "/scene"
# The records that end a step: the scene is published then, with everything of that step.
STEP_END_TOPICS = frozenset({NMPC_SOLVER_STATS, SIM_POSE})
SCENE_PERIOD_S = 0.05  # at most 20 scenes a second of wall time (a real-time flight: every step)


def _pose(centre_m: tuple[float, float, float], q_wxyz: tuple[float, float, float, float]) -> Pose:
    w, x, y, z = q_wxyz
    return Pose(position=Vector3(x=centre_m[0], y=centre_m[1], z=centre_m[2]),
                orientation=Quaternion(x=x, y=y, z=z, w=w))


def _color(rgba: Rgba) -> Color:
    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _size(s: Solid) -> Vector3:
    return Vector3(x=s.size_m[0], y=s.size_m[1], z=s.size_m[2])


def _cube(s: Solid) -> CubePrimitive:
    return CubePrimitive(pose=_pose(s.centre_m, s.q_wxyz), size=_size(s), color=_color(s.rgba))


def _cylinder(s: Solid) -> CylinderPrimitive:
    return CylinderPrimitive(pose=_pose(s.centre_m, s.q_wxyz), size=_size(s), bottom_scale=1.0,
                             top_scale=1.0, color=_color(s.rgba))


def _line(p: Polyline) -> LinePrimitive:
    kind = LinePrimitiveLineType.LineLoop if p.loop else LinePrimitiveLineType.LineStrip
    return LinePrimitive(type=kind, pose=_pose((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)),
                         thickness=p.thickness_m, points=[Point3(x=a, y=b, z=c) for a, b, c in p.points_m],
                         color=_color(p.rgba), colors=[_color(c) for c in p.point_rgba] or None)


def _text(label: Label) -> TextPrimitive:
    return TextPrimitive(pose=_pose(label.anchor_m, (1.0, 0.0, 0.0, 0.0)), billboard=True,
                         font_size=label.size_m, color=_color(label.rgba), text=label.text)


def scene_update(entities: list[Entity], log_time_ns: int, frame_id: str = FRAME_WORLD) -> SceneUpdate:
    """The SDK message of a described scene at ``log_time_ns``."""
    stamp = Timestamp(sec=log_time_ns // 1_000_000_000, nsec=log_time_ns % 1_000_000_000)
    return SceneUpdate(entities=[
        SceneEntity(timestamp=stamp, frame_id=frame_id, id=e.id,
                    cubes=[_cube(s) for s in e.solids if s.shape == "cube"],
                    cylinders=[_cylinder(s) for s in e.solids if s.shape == "cylinder"],
                    lines=[_line(p) for p in e.lines], texts=[_text(t) for t in e.labels])
        for e in entities])


def _pose_of(payload: dict) -> tuple[list[float], list[float]]:
    """(position, q wxyz) of a ``foxglove.PoseInFrame`` payload."""
    pose = payload["pose"]
    p, q = pose["position"], pose["orientation"]
    return [p["x"], p["y"], p["z"]], [q["w"], q["x"], q["y"], q["z"]]


class VehicleScene:
    """The 3-D scene of a controller's (or a stub's) records; a :class:`flight_logs.live.Derivation`."""

    topics = frozenset({ESTIMATOR_POSE, NMPC_REFERENCE, NMPC_PREDICTION, NMPC_STATE_BOUNDS,
                        SIM_POSE, SIM_GROUND_TRUTH}) | STEP_END_TOPICS

    def __init__(self, params: VehicleParams, period_s: float = SCENE_PERIOD_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.params = params
        self.period_s = period_s
        self._clock = clock
        self._records: dict[str, bytes] = {}  # the latest record of each topic, undecoded
        self._next_s = -float("inf")
        self.published = 0
        self._channel: SceneUpdateChannel | None = None

    def start(self, context: Context) -> None:
        self._channel = SceneUpdateChannel(SCENE_TOPIC, context=context)

    def watched(self) -> bool:
        """Whether a client subscribes to the scene."""
        return self._channel is not None and self._channel.has_sinks()

    def observe(self, topic: str, data: bytes, log_time_ns: int) -> None:
        """Keep one record; publish the scene when it ends a step, is watched and is due."""
        self._records[topic] = data
        if topic not in STEP_END_TOPICS or self._channel is None:
            return
        now_s = self._clock()
        if now_s < self._next_s or not self.watched():
            return
        self._next_s = now_s + self.period_s
        self._channel.log(scene_update(describe(self.inputs(), self.params), log_time_ns),
                          log_time=log_time_ns)
        self.published += 1

    def inputs(self) -> SceneInputs:
        """The scene's inputs, decoded from the latest records (see :class:`SceneInputs`)."""
        records = {topic: orjson.loads(data) for topic, data in self._records.items()}
        inputs = SceneInputs()
        pose = records.get(ESTIMATOR_POSE) or records.get(SIM_POSE)
        if pose is not None:
            inputs.pose = _pose_of(pose)
        prediction = records.get(NMPC_PREDICTION)
        if prediction is not None:
            inputs.predicted = prediction.get("x")
            plan = prediction.get("omega_rad_s") or []
            inputs.omega_rad_s = plan[0] if plan else None
        elif SIM_GROUND_TRUTH in records:
            inputs.omega_rad_s = records[SIM_GROUND_TRUTH].get("omega_rad_s")
        if NMPC_REFERENCE in records:
            inputs.reference = records[NMPC_REFERENCE].get("ref")
        if NMPC_STATE_BOUNDS in records:
            inputs.bounds = (records[NMPC_STATE_BOUNDS]["lo"], records[NMPC_STATE_BOUNDS]["hi"])
        return inputs
