"""JSON encoding of log payloads: no NaN, ``{sec, nsec}`` stamps, NumPy accepted.

JSON readers in JavaScript (Foxglove) choke on NaN and lose precision on integers above 2^53,
so non-finite floats become ``null`` and times are split into seconds and nanoseconds.
"""

from __future__ import annotations

import enum
import json
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from flight_logs.errors import PayloadError

_NS_PER_S = 1_000_000_000


def stamp_from_ns(time_ns: int) -> dict[str, int]:
    """``{"sec", "nsec"}`` of a non-negative integer-nanosecond time."""
    sec, nsec = divmod(int(time_ns), _NS_PER_S)
    return {"sec": sec, "nsec": nsec}


def ns_from_stamp(stamp: Mapping[str, Any]) -> int:
    """Inverse of :func:`stamp_from_ns`."""
    return int(stamp["sec"]) * _NS_PER_S + int(stamp["nsec"])


def check_time_ns(time_ns: Any) -> int:
    """A log time must be a non-negative integer (MCAP times are uint64 nanoseconds)."""
    if isinstance(time_ns, bool) or not isinstance(time_ns, int | np.integer):
        raise PayloadError(f"log_time_ns must be an integer number of nanoseconds, got {time_ns!r}")
    if not 0 <= int(time_ns) < 2**64:
        raise PayloadError(f"log_time_ns must be in [0, 2^64), got {time_ns}")
    return int(time_ns)


def to_json_value(value: Any) -> Any:
    """A copy of ``value`` made of JSON types only (NaN/inf → None, arrays → lists).

    Copying also snapshots the caller's (possibly mutable) arrays at enqueue time.
    """
    if value is None or isinstance(value, bool | str):
        return value
    if isinstance(value, int):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): to_json_value(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [to_json_value(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_json_value(value.tolist())
    if isinstance(value, np.generic):
        return to_json_value(value.item())
    if isinstance(value, enum.Enum):
        return value.name
    if isinstance(value, bytes | bytearray | memoryview):
        return bytes(value).hex()
    raise PayloadError(f"cannot encode a {type(value).__name__} as JSON: {value!r:.80}")


def to_json_flat(payload: Mapping[str, Any]) -> dict[str, Any]:
    """``to_json_value(payload)`` for a mapping, fast when its values are plain numbers, strings
    and lists of numbers — a decoded MAVLink message (ODOMETRY's unknown covariances are NaN by
    the protocol's convention, so that one goes this way on every message). Anything else
    (nested mappings, NumPy, enums, bytes) takes :func:`to_json_value`: the result is the same.
    """
    out = {}
    for key, value in payload.items():
        cls = value.__class__
        if cls is float:
            out[str(key)] = value if _isfinite(value) else None
        elif cls is int or cls is str or cls is bool or value is None:
            out[str(key)] = value
        elif cls is list:
            out[str(key)] = _json_number_list(value)
        else:
            out[str(key)] = to_json_value(value)
    return out


def _json_number_list(values: list[Any]) -> list[Any]:
    """``to_json_value`` of a list, fast for a list of plain floats and ints."""
    if not _NUMBER_CLASSES.issuperset(map(type, values)):
        return to_json_value(values)
    try:
        if all(map(_isfinite, values)):
            return list(values)
        return [v if _isfinite(v) else None for v in values]
    except OverflowError:  # an int beyond float range: finite, kept as it is
        return to_json_value(values)


_isfinite = math.isfinite
_NUMBER_CLASSES = frozenset((float, int))
# One encoder each, built once: ``json.dumps`` with options builds a JSONEncoder per call.
# Encoders keep no state between calls, so the producers' threads may share them.
_STRICT_ENCODER = json.JSONEncoder(separators=(",", ":"), allow_nan=False)


def encode_json(payload: Mapping[str, Any]) -> bytes:
    """Compact UTF-8 JSON of an already converted payload; refuses NaN as a last guard."""
    return _STRICT_ENCODER.encode(payload).encode()


def _fast_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, enum.Enum):
        return value.name
    if isinstance(value, bytes | bytearray | memoryview):
        return bytes(value).hex()
    raise TypeError(type(value).__name__)


_FAST_ENCODER = json.JSONEncoder(separators=(",", ":"), allow_nan=False, default=_fast_default)


def encode_payload(payload: Mapping[str, Any]) -> bytes:
    """JSON bytes of any accepted payload, as :func:`encode_json` of :func:`to_json_value` gives.

    The common case (finite numbers, arrays) goes straight through the C encoder, several times
    faster than converting first; a NaN or an unusual type falls back to the converting path.
    The bytes are a snapshot: later changes to the caller's arrays do not reach the log.
    """
    data = encode_fast(payload)
    return data if data is not None else encode_json(to_json_value(payload))


def encode_fast(payload: Mapping[str, Any]) -> bytes | None:
    """The fast path of :func:`encode_payload` alone: None when the payload needs converting
    (a NaN or infinity, or a type only :func:`to_json_value` knows)."""
    try:
        return _FAST_ENCODER.encode(payload).encode()
    except (ValueError, TypeError):
        return None


def encode_flat_payload(payload: Mapping[str, Any]) -> bytes:
    """The same bytes as :func:`encode_payload`, converting first with :func:`to_json_flat`:
    for payloads known to carry NaN (a MAVLink type that had one), where the fast path's failed
    attempt plus the recursive walk cost several times more."""
    return encode_json(to_json_flat(payload))


def metadata_value(value: Any) -> str:
    """MCAP metadata is str → str: strings stay, everything else becomes its JSON text."""
    if isinstance(value, str):
        return value
    return _STRICT_ENCODER.encode(to_json_value(value))
