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
import orjson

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
    if isinstance(value, enum.Enum):  # by value, as orjson writes them
        return to_json_value(value.value)
    if isinstance(value, bytes | bytearray | memoryview):
        return bytes(value).hex()
    raise PayloadError(f"cannot encode a {type(value).__name__} as JSON: {value!r:.80}")


# orjson: the C encoder for every payload. It writes NaN and ±inf as null (DESIGN.md §7), is
# compact, and is 5-25× faster than the standard library on our messages (~1 µs a message,
# which both processes pay per MAVLink message logged). What it refuses (ints beyond 64 bits,
# non-string keys, unknown types) goes through :func:`to_json_value` and the standard encoder.
_ORJSON_OPTIONS = 0
# One standard encoder, built once (``json.dumps`` with options builds one per call); encoders
# keep no state between calls, so the producers' threads may share it.
_STRICT_ENCODER = json.JSONEncoder(separators=(",", ":"), allow_nan=False)


def encode_json(payload: Mapping[str, Any]) -> bytes:
    """Compact UTF-8 JSON of an already converted payload; refuses NaN as a last guard."""
    return _STRICT_ENCODER.encode(payload).encode()


def _orjson_default(value: Any) -> Any:
    """Types orjson does not know natively. NumPy arrays become lists of Python numbers (not
    orjson's NumPy option: it would print float32 with float32 digits, a different double)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, bytes | bytearray | memoryview):
        return bytes(value).hex()
    raise TypeError(type(value).__name__)


def encode_payload(payload: Mapping[str, Any]) -> bytes:
    """JSON bytes of any accepted payload: the value of :func:`to_json_value` as compact JSON.

    The bytes are a snapshot: later changes to the caller's arrays do not reach the log.
    Numbers print in their shortest round-trip form (orjson's ``1e-05`` is ``0.00001``).
    """
    try:
        return orjson.dumps(payload, default=_orjson_default, option=_ORJSON_OPTIONS)
    except TypeError:  # orjson.JSONEncodeError is a TypeError
        return encode_json(to_json_value(payload))


def metadata_value(value: Any) -> str:
    """MCAP metadata is str → str: strings stay, everything else becomes its JSON text."""
    if isinstance(value, str):
        return value
    return _STRICT_ENCODER.encode(to_json_value(value))
