"""JSON Schemas of the log channels: Foxglove's well-known schemas, ours, derived ones.

Foxglove's 3-D, plot and log panels recognise a channel by its schema *name*
(``foxglove.PoseInFrame`` ...) and read the JSON fields its definition lists, so the three
Foxglove schemas below follow the field names and types of Foxglove's published JSON Schemas
(optional ``message_id``/``lineage`` fields left out). For channels without a declared schema the
recorder derives a permissive one from the first payload (:func:`derive_schema`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from flight_logs import topics

SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"

POSE_IN_FRAME = "foxglove.PoseInFrame"
POSES_IN_FRAME = "foxglove.PosesInFrame"
LOG = "foxglove.Log"

# foxglove.LogLevel
LOG_LEVELS = {"unknown": 0, "debug": 1, "info": 2, "warning": 3, "warn": 3, "error": 4,
              "fatal": 5, "critical": 5}

TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
    },
    "required": ["sec", "nsec"],
}
NUMBER_OR_NULL = {"type": ["number", "null"]}


def _xyz_object(title: str, names: tuple[str, ...]) -> dict[str, Any]:
    return {"title": title, "type": "object",
            "properties": {n: {"type": "number"} for n in names}, "required": list(names)}


POSE = {
    "title": "foxglove.Pose",
    "type": "object",
    "properties": {
        "position": _xyz_object("foxglove.Vector3", ("x", "y", "z")),
        "orientation": _xyz_object("foxglove.Quaternion", ("x", "y", "z", "w")),
    },
    "required": ["position", "orientation"],
}


def _object(title: str, properties: Mapping[str, Any], required: list[str]) -> dict[str, Any]:
    return {"title": title, "type": "object", "properties": dict(properties), "required": required}


FOXGLOVE_SCHEMAS: dict[str, dict[str, Any]] = {
    POSE_IN_FRAME: _object(POSE_IN_FRAME,
                           {"timestamp": TIME, "frame_id": {"type": "string"}, "pose": POSE},
                           ["timestamp", "frame_id", "pose"]),
    POSES_IN_FRAME: _object(POSES_IN_FRAME,
                            {"timestamp": TIME, "frame_id": {"type": "string"},
                             "poses": {"type": "array", "items": POSE}},
                            ["timestamp", "frame_id", "poses"]),
    LOG: _object(LOG,
                 {"timestamp": TIME,
                  "level": {"title": "foxglove.LogLevel",
                            "oneOf": [{"title": t, "const": i} for i, t in enumerate(
                                ("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"))]},
                  "message": {"type": "string"}, "name": {"type": "string"},
                  "file": {"type": "string"}, "line": {"type": "integer", "minimum": 0}},
                 ["timestamp", "level", "message", "name", "file", "line"]),
}


def _vector(size: int | None = None) -> dict[str, Any]:
    schema: dict[str, Any] = {"type": "array", "items": NUMBER_OR_NULL}
    if size is not None:
        schema.update(minItems=size, maxItems=size)
    return schema


def _matrix(columns: int) -> dict[str, Any]:
    return {"type": "array", "items": _vector(columns)}


# Schemas of our own JSON topics (payloads documented in flight_logs.topics).
TOPIC_SCHEMAS: dict[str, tuple[str, dict[str, Any]]] = {
    topics.ESTIMATOR_STATE: ("nmpc_offboard.EstimatorState", _object(
        "nmpc_offboard.EstimatorState",
        {"stamp": TIME, "x": _vector(topics.STATE_SIZE), "P_diag": _vector()}, ["stamp", "x"])),
    topics.NMPC_REFERENCE: ("nmpc_offboard.Reference", _object(
        "nmpc_offboard.Reference", {"stamp": TIME, "ref": _matrix(4)}, ["stamp", "ref"])),
    topics.NMPC_PREDICTION: ("nmpc_offboard.Prediction", _object(
        "nmpc_offboard.Prediction",
        {"stamp": TIME, "dt_s": NUMBER_OR_NULL, "x": _matrix(topics.STATE_SIZE),
         "omega_rad_s": _matrix(4)}, ["stamp"])),
    topics.NMPC_SOLVER_STATS: ("nmpc_offboard.SolverStats", _object(
        "nmpc_offboard.SolverStats",
        {"stamp": TIME, "status": {"type": "string"}, "solve_ms": NUMBER_OR_NULL,
         "iterations": {"type": ["integer", "null"]}}, ["stamp", "status"])),
    topics.NMPC_STATE_BOUNDS: ("nmpc_offboard.StateBounds", _object(
        "nmpc_offboard.StateBounds",
        {"stamp": TIME, "lo": _matrix(topics.STATE_SIZE), "hi": _matrix(topics.STATE_SIZE)},
        ["stamp", "lo", "hi"])),
    topics.SIM_GROUND_TRUTH: ("sitl_stub.GroundTruth", _object(
        "sitl_stub.GroundTruth",
        {"stamp": TIME, "x": _vector(topics.STATE_SIZE), "omega_rad_s": _vector(4),
         "mode": {"type": "string"}}, ["stamp", "x"])),
}


def derive_schema(value: Any, title: str | None = None) -> dict[str, Any]:
    """A permissive JSON Schema describing ``value`` (already converted by ``to_json_value``).

    Numbers may be null (NaN is logged as null), objects list their properties without
    requiring them, arrays take their item schema from the first element: every later message
    with the same field types validates.
    """
    schema = _derive(value)
    if title is not None:
        schema["title"] = title
    return schema


def _derive(value: Any) -> dict[str, Any]:
    if isinstance(value, bool):
        return {"type": "boolean"}
    if value is None:
        return {}  # a NaN logged as null says nothing about the type
    if isinstance(value, int | float):
        return dict(NUMBER_OR_NULL)
    if isinstance(value, str):
        return {"type": "string"}
    if isinstance(value, list):
        return {"type": "array", "items": _derive(value[0]) if value else {}}
    if isinstance(value, dict):
        props = {k: (TIME if k == "stamp" else _derive(v)) for k, v in value.items()}
        return {"type": "object", "properties": props}
    return {}


def schema_title(topic: str) -> str:
    """Default schema name of a JSON topic without a declared schema: ``/a/b`` → ``a.b``.

    A decoded MAVLink topic ``/mavlink/<rx|tx>/<MSG>`` is ``mavlink.<MSG>``, the name
    ``write_mavlink`` gives it: the message of a multi-frame datagram, recorded with
    ``write_json``, lands on the same channel as that of a one-frame datagram.
    """
    parts = topic.strip("/").split("/")
    if len(parts) == 3 and parts[0] == "mavlink" and parts[1] in ("rx", "tx"):
        return f"mavlink.{parts[2]}"
    return ".".join(parts) if topic.strip("/") else "root"
