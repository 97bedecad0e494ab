"""``RecordEncoder``: the producers' side of a :class:`~flight_logs.recorder.Recorder`.

Validates each write, adds the stamp, encodes the payload to JSON bytes once and picks the
channel's schema (Foxglove's, a documented one, or one derived from the first payload). What
becomes of a channel and of a message's bytes is the subclass's: the MCAP writer queues them for
its file (:class:`~flight_logs.writer.FlightLogWriter`), the live view publishes them
(:class:`~flight_logs.live.LiveRecorder`). One encoder for both is what keeps a live channel the
same as the logged one, byte for byte.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Mapping, Sequence
from typing import Any, Protocol

import numpy as np

from flight_logs import schemas, topics
from flight_logs.encoding import (
    check_time_ns,
    encode_payload,
    stamp_from_ns,
    to_json_value,
)
from flight_logs.errors import PayloadError

_MSG_NAME = re.compile(r"^[A-Z0-9_]+$")
_TIME_LIMIT_NS = 2**64


class Mirror(Protocol):
    """Where a writer copies its channels and messages (the live view's sink). Both calls come
    from the producer's thread and must not block it."""

    def declare(self, topic: str, encoding: str, schema_name: str | None, schema: bytes | None,
                metadata: dict[str, str]) -> None:
        ...

    def put(self, topic: str, log_time_ns: int, publish_ns: int, data: bytes) -> None:
        ...


class RecordEncoder:
    """The write methods of :class:`~flight_logs.recorder.Recorder`, on :meth:`_declare` (a
    channel, before its first message) and :meth:`_put` (one message's bytes)."""

    def __init__(self) -> None:
        self._known_topics: set[str] = set()
        # Per (direction, message name): the raw and decoded topics, validated once.
        self._routes: dict[tuple[str, Any, bool], tuple[str, str | None]] = {}
        self._enqueue_ns = 0
        self._calls = 0

    # -- the Recorder's writes -------------------------------------------------------------------------

    def write_mavlink(self, direction: str, data: bytes, log_time_ns: int,
                      decoded: Mapping[str, Any] | None = None, msg_name: str | None = None) -> None:
        """Record one datagram's exact bytes on ``/mavlink/<direction>``, and its decoded fields.

        ``decoded`` (pymavlink's ``msg.to_dict()``) goes to ``/mavlink/<direction>/<msg_name>`` as
        JSON; ``msg_name`` defaults to ``decoded["mavpackettype"]``.
        """
        t0 = time.perf_counter_ns()
        if not isinstance(data, bytes | bytearray | memoryview):
            raise PayloadError(f"data must be bytes, got {type(data).__name__}")
        if log_time_ns.__class__ is not int or not 0 <= log_time_ns < _TIME_LIMIT_NS:
            log_time_ns = check_time_ns(log_time_ns)
        name = None
        if decoded is not None:
            name = msg_name if msg_name is not None else decoded.get("mavpackettype")
        route = self._routes.get((direction, name, decoded is not None))
        if route is None:  # validate everything before queueing anything
            route = self._route(direction, name, decoded is not None)
        raw_topic, topic = route
        if decoded is not None:
            payload = _with_stamp(decoded, log_time_ns)
            data_json = encode_payload(payload)
        publish_ns = time.time_ns()
        if raw_topic not in self._known_topics:
            self._declare(raw_topic, topics.MAVLINK_ENCODING, None, None,
                          {"mavlink_version": "2", "dialect": "common"})
        self._put(raw_topic, log_time_ns, publish_ns, bytes(data))
        if decoded is not None:
            if topic not in self._known_topics:
                schema_name = f"mavlink.{name}"
                self._declare(topic, schemas.MESSAGE_ENCODING, schema_name,
                              schemas.derive_schema(to_json_value(payload), schema_name), {})
            self._put(topic, log_time_ns, publish_ns, data_json)
        self._account(t0)

    def _route(self, direction: str, name: Any, with_decoded: bool) -> tuple[str, str | None]:
        """The topics of a (direction, message name) seen for the first time, validated."""
        if direction not in topics.DIRECTIONS:
            raise PayloadError(f"direction must be one of {topics.DIRECTIONS}, got {direction!r}")
        topic = None
        if with_decoded:
            if not isinstance(name, str) or not _MSG_NAME.match(name):
                raise PayloadError(f"msg_name must be a MAVLink message name like 'HEARTBEAT', "
                                   f"got {name!r}")
            topic = topics.mavlink_decoded_topic(direction, name)
        route = (topics.mavlink_topic(direction), topic)
        self._routes[(direction, name, with_decoded)] = route
        return route

    def write_json(self, topic: str, payload: Mapping[str, Any], log_time_ns: int,
                   schema_name: str | None = None, schema: Mapping[str, Any] | None = None) -> None:
        """Record ``payload`` as JSON on ``topic``; ``stamp`` is added from the log time if absent.

        The channel's schema is ``schema`` if given, else the documented schema of a known topic
        (:data:`flight_logs.schemas.TOPIC_SCHEMAS`), else one derived from this first payload.
        """
        t0 = time.perf_counter_ns()
        if not isinstance(topic, str) or not topic:
            raise PayloadError(f"topic must be a non-empty string, got {topic!r}")
        log_time_ns = check_time_ns(log_time_ns)
        body = _with_stamp(payload, log_time_ns)
        data = encode_payload(body)
        if topic not in self._known_topics:
            self._declare_json(topic, to_json_value(body), schema_name, schema)
        self._put(topic, log_time_ns, time.time_ns(), data)
        self._account(t0)

    def write_pose(self, topic: str, position_m: Sequence[float], q_wxyz: Sequence[float],
                   frame_id: str, log_time_ns: int) -> None:
        """Record a ``foxglove.PoseInFrame`` (position in m, quaternion w, x, y, z)."""
        t0 = time.perf_counter_ns()
        log_time_ns = check_time_ns(log_time_ns)
        body = {"timestamp": stamp_from_ns(log_time_ns), "frame_id": str(frame_id),
                "pose": _pose(position_m, q_wxyz)}
        self._write_foxglove(topic, schemas.POSE_IN_FRAME, body, log_time_ns)
        self._account(t0)

    def write_poses(self, topic: str, positions: Any, quaternions: Any, frame_id: str,
                    log_time_ns: int) -> None:
        """Record a ``foxglove.PosesInFrame``: N positions (N×3, m) and N quaternions (N×4, wxyz)
        or one quaternion (4,) shared by all poses — e.g. the NMPC's predicted path."""
        t0 = time.perf_counter_ns()
        log_time_ns = check_time_ns(log_time_ns)
        try:
            p = np.asarray(positions, dtype=float).reshape(-1, 3)
            q = np.asarray(quaternions, dtype=float)
            q = np.broadcast_to(q, (len(p), 4)) if q.shape == (4,) else q.reshape(-1, 4)
        except (TypeError, ValueError) as exc:
            raise PayloadError(f"write_poses: positions must be N×3, quaternions N×4 or 4 ({exc})") from None
        if len(q) != len(p):
            raise PayloadError(f"write_poses: {len(p)} positions but {len(q)} quaternions")
        if not (np.isfinite(p).all() and np.isfinite(q).all()):
            raise PayloadError("write_poses: positions and quaternions must be finite")
        body = {"timestamp": stamp_from_ns(log_time_ns), "frame_id": str(frame_id),
                "poses": [{"position": {"x": x, "y": y, "z": z},
                           "orientation": {"x": qx, "y": qy, "z": qz, "w": qw}}
                          for (x, y, z), (qw, qx, qy, qz) in zip(p.tolist(), q.tolist(), strict=True)]}
        self._write_foxglove(topic, schemas.POSES_IN_FRAME, body, log_time_ns)
        self._account(t0)

    def write_log(self, level: str, message: str, name: str, log_time_ns: int) -> None:
        """Record a ``foxglove.Log`` line on ``/log``; ``level`` is debug/info/warning/error/fatal."""
        t0 = time.perf_counter_ns()
        log_time_ns = check_time_ns(log_time_ns)
        level_id = schemas.LOG_LEVELS.get(str(level).lower())
        if level_id is None:
            raise PayloadError(f"log level must be one of debug, info, warning, error, fatal; "
                               f"got {level!r}")
        body = {"timestamp": stamp_from_ns(log_time_ns), "level": level_id, "message": str(message),
                "name": str(name), "file": "", "line": 0}
        self._write_foxglove(topics.LOG, schemas.LOG, body, log_time_ns)
        self._account(t0)

    def _write_foxglove(self, topic: str, schema_name: str, body: dict[str, Any], log_time_ns: int) -> None:
        if topic not in self._known_topics:
            self._declare(topic, schemas.MESSAGE_ENCODING, schema_name,
                          schemas.FOXGLOVE_SCHEMAS[schema_name], {})
        self._put(topic, log_time_ns, time.time_ns(), encode_payload(body))

    def _declare_json(self, topic: str, body: dict[str, Any], schema_name: str | None,
                      schema: Mapping[str, Any] | None) -> None:
        if schema is None and topic in schemas.TOPIC_SCHEMAS:
            known_name, known = schemas.TOPIC_SCHEMAS[topic]
            schema_name, schema = schema_name or known_name, known
        name = schema_name or schemas.schema_title(topic)
        if schema is None:
            schema = schemas.derive_schema(body, name)
        self._declare(topic, schemas.MESSAGE_ENCODING, name, schema, {})

    # -- what a subclass does with channels and messages ----------------------------------------

    def _declare(self, topic: str, encoding: str, schema_name: str | None,
                 schema: Mapping[str, Any] | None, metadata: dict[str, str]) -> None:
        """Make ``topic`` known (add it to ``_known_topics``) before its first message."""
        raise NotImplementedError

    def _put(self, topic: str, log_time_ns: int, publish_ns: int, data: bytes) -> None:
        """Take one message's encoded bytes; must not block (the caller is the control loop)."""
        raise NotImplementedError

    def _account(self, t0_ns: int) -> None:
        self._enqueue_ns += time.perf_counter_ns() - t0_ns
        self._calls += 1


def _with_stamp(payload: Mapping[str, Any], log_time_ns: int) -> Mapping[str, Any]:
    """The payload with ``stamp`` = its log time unless the producer set one (shallow copy)."""
    if not isinstance(payload, Mapping):
        raise PayloadError(f"payload must be a dict, got {type(payload).__name__}")
    return payload if "stamp" in payload else {**payload, "stamp": stamp_from_ns(log_time_ns)}


def _pose(position_m: Sequence[float], q_wxyz: Sequence[float]) -> dict[str, Any]:
    try:
        x, y, z = (float(v) for v in position_m)
        qw, qx, qy, qz = (float(v) for v in q_wxyz)
    except (TypeError, ValueError) as exc:
        raise PayloadError(f"a pose needs 3 position and 4 quaternion (w, x, y, z) numbers ({exc})") from None
    # Foxglove's pose fields are plain numbers: a NaN pose is refused rather than logged.
    if not all(math.isfinite(v) for v in (x, y, z, qw, qx, qy, qz)):
        raise PayloadError(f"position and quaternion must be finite, got {(x, y, z)}, {(qw, qx, qy, qz)}")
    return {"position": {"x": x, "y": y, "z": z}, "orientation": {"x": qx, "y": qy, "z": qz, "w": qw}}
