"""Reading an autopilot's parameters over MAVLink: PARAM_REQUEST_READ by name, PARAM_VALUE decoded.

The parameter protocol carries every value in the 4-byte float ``param_value`` whatever its
``param_type`` (MAV_PARAM_TYPE). Autopilots disagree on how an integer goes in there
(https://mavlink.io/en/services/parameter.html#parameter-encoding):

- **bytewise** (PX4; AUTOPILOT_VERSION capability MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,
  16): the integer's own little-endian bytes fill the field; read as a float they are garbage
  (INT32 5 arrives as the float 7.0e-45). UINT8/INT8/UINT16/INT16 use the low bytes.
- **C-cast** (ArduPilot; MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST, 131072): the value is
  converted to float, ``(float)value``.

A float (REAL32) is the same in both. Decoding bytewise integers from the float pymavlink has
already unpacked is not safe (some bit patterns are signalling NaNs, which the float round trip
may alter), so :func:`param_value_bytes` takes the four bytes from the frame itself.

``param_id`` is 16 bytes, NUL-padded when shorter, with no terminator when exactly 16 long.

:class:`ParamReader` is tick-driven: the caller passes the time in, sends what :meth:`poll`
returns and feeds what it receives; no sockets, no sleeping. It retries after a timeout and ends
with the value or with "no answer" (a vehicle without the parameter, or one that does not answer
the protocol, e.g. our stub).
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from nmpc_offboard.errors import ParamsError

PARAM_ID_LEN = 16
_FRAME_V2, _FRAME_V1 = 0xFD, 0xFE
_HEADER_LEN = {_FRAME_V2: 10, _FRAME_V1: 6}

# MAV_PARAM_TYPE → struct format of the value in the 4 bytes (bytewise encoding).
_BYTEWISE_FORMAT = {
    mavlink2.MAV_PARAM_TYPE_UINT8: "<B",
    mavlink2.MAV_PARAM_TYPE_INT8: "<b",
    mavlink2.MAV_PARAM_TYPE_UINT16: "<H",
    mavlink2.MAV_PARAM_TYPE_INT16: "<h",
    mavlink2.MAV_PARAM_TYPE_UINT32: "<I",
    mavlink2.MAV_PARAM_TYPE_INT32: "<i",
    mavlink2.MAV_PARAM_TYPE_REAL32: "<f",
}


class ParamEncoding(enum.Enum):
    """How integers travel in ``param_value`` (module docstring)."""

    BYTEWISE = "bytewise"
    C_CAST = "c-cast"


def encoding_for(autopilot: int, capabilities: int | None = None) -> ParamEncoding:
    """The encoding of a vehicle: from AUTOPILOT_VERSION's capability bits when known, else from
    HEARTBEAT.autopilot (ArduPilot casts; PX4 and the protocol's reference are bytewise)."""
    if capabilities is not None:
        if capabilities & mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST:
            return ParamEncoding.C_CAST
        if capabilities & mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE:
            return ParamEncoding.BYTEWISE
    if autopilot == mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return ParamEncoding.C_CAST
    return ParamEncoding.BYTEWISE


def check_param_id(name: str) -> bytes:
    """The 1..16 printable ASCII characters of a parameter name, as the bytes to send."""
    if not isinstance(name, str) or not 1 <= len(name) <= PARAM_ID_LEN \
            or not all(" " < ch <= "~" for ch in name):
        raise ParamsError("param_id", name, f"1..{PARAM_ID_LEN} printable ASCII characters")
    return name.encode("ascii")


def param_request_read(name: str, target_system: int, target_component: int
                       ) -> mavlink2.MAVLink_param_request_read_message:
    """PARAM_REQUEST_READ of ``name`` (param_index −1: by name)."""
    return mavlink2.MAVLink_param_request_read_message(target_system, target_component,
                                                      check_param_id(name), -1)


def param_id_text(raw: str | bytes) -> str:
    """A received ``param_id`` as text: up to the first NUL (16 characters when there is none)."""
    if isinstance(raw, (bytes, bytearray)):
        raw = bytes(raw).split(b"\x00", 1)[0].decode("ascii", errors="replace")
    return raw.split("\x00", 1)[0][:PARAM_ID_LEN]


def param_value_bytes(msg: Any) -> bytes:
    """The four bytes of ``param_value`` as sent: from the frame when the message has one (a
    MAVLink 2 payload may be truncated of trailing zeros), else re-packed from the float."""
    frame = msg.get_msgbuf() if hasattr(msg, "get_msgbuf") else None
    if frame and frame[0] in _HEADER_LEN:
        start = _HEADER_LEN[frame[0]]
        payload_len = frame[1]
        raw = bytes(frame[start:start + min(4, payload_len)])
        return raw + b"\x00" * (4 - len(raw))
    return struct.pack("<f", float(msg.param_value))


def decode_value(raw4: bytes, param_type: int, encoding: ParamEncoding) -> int | float:
    """The value of a PARAM_VALUE from its four ``param_value`` bytes and MAV_PARAM_TYPE.

    Raises :class:`~nmpc_offboard.errors.ParamsError` for a type that does not fit in four
    bytes (UINT64, INT64, REAL64) or is unknown.
    """
    fmt = _BYTEWISE_FORMAT.get(param_type)
    if fmt is None:
        raise ParamsError("param_type", param_type,
                          "a MAV_PARAM_TYPE of at most 4 bytes (UINT8..INT32, REAL32)")
    as_float = struct.unpack("<f", raw4)[0]
    if param_type == mavlink2.MAV_PARAM_TYPE_REAL32:
        return as_float
    if encoding is ParamEncoding.BYTEWISE:
        return struct.unpack(fmt, raw4[:struct.calcsize(fmt)])[0]
    if not math.isfinite(as_float):
        raise ParamsError("param_value", as_float, "a finite float (C-cast integer)")
    return round(as_float)


@dataclass(frozen=True)
class ParamValue:
    """One decoded PARAM_VALUE."""

    name: str
    value: int | float
    param_type: int
    index: int
    count: int


def decode_param_value(msg: Any, encoding: ParamEncoding) -> ParamValue:
    """A pymavlink PARAM_VALUE message → :class:`ParamValue` (see :func:`decode_value`)."""
    return ParamValue(
        name=param_id_text(msg.param_id),
        value=decode_value(param_value_bytes(msg), int(msg.param_type), encoding),
        param_type=int(msg.param_type),
        index=int(msg.param_index),
        count=int(msg.param_count),
    )


class ReadStatus(enum.Enum):
    """Where a parameter read stands: waiting, answered, given up, or answered with an unusable value."""
    PENDING = "pending"
    OK = "ok"
    NO_ANSWER = "no answer"
    BAD_VALUE = "undecodable value"  # answered with a type that does not fit (e.g. INT64)


@dataclass(frozen=True)
class ParamRead:
    """The outcome of a :class:`ParamReader`: the value, or why there is none."""

    name: str
    status: ReadStatus
    value: int | float | None
    requests: int  # PARAM_REQUEST_READ sent
    waited_s: float  # from the first request to the answer (or to giving up)


class ParamReader:
    """Read one parameter by name, with a timeout per request and a number of requests.

    Parameters
    ----------
    name : the parameter (1..16 ASCII characters, e.g. "MPC_THR_HOVER").
    target_system, target_component : the autopilot (PX4: 1, 1).
    encoding : how the vehicle packs integers (:func:`encoding_for`).
    timeout_s : wait for an answer this long before asking again.
    requests : how many PARAM_REQUEST_READ to send before giving up.
    """

    def __init__(self, name: str, target_system: int = 1, target_component: int = 1,
                 encoding: ParamEncoding = ParamEncoding.BYTEWISE, timeout_s: float = 0.5,
                 requests: int = 3):
        check_param_id(name)
        if not (isinstance(timeout_s, (int, float)) and math.isfinite(timeout_s) and timeout_s > 0):
            raise ParamsError("timeout_s", timeout_s, "a finite number of seconds > 0")
        if not isinstance(requests, int) or isinstance(requests, bool) or requests < 1:
            raise ParamsError("requests", requests, "an integer >= 1")
        self.name = name
        self.target_system = target_system
        self.target_component = target_component
        self.encoding = encoding
        self.timeout_s = float(timeout_s)
        self.max_requests = requests
        self._sent = 0
        self._first_s: float | None = None
        self._last_s = 0.0
        self._result: ParamRead | None = None

    @property
    def done(self) -> bool:
        return self._result is not None

    @property
    def result(self) -> ParamRead:
        """The outcome so far (status PENDING until an answer or the last timeout)."""
        if self._result is not None:
            return self._result
        waited = 0.0 if self._first_s is None else self._last_s - self._first_s
        return ParamRead(self.name, ReadStatus.PENDING, None, self._sent, waited)

    def poll(self, now_s: float) -> mavlink2.MAVLink_param_request_read_message | None:
        """The request to send now, if any: the first one, or another after a timeout."""
        if self._result is not None:
            return None
        if self._first_s is None:
            self._first_s = now_s
        elif now_s - self._last_s < self.timeout_s:
            return None
        elif self._sent >= self.max_requests:
            self._result = ParamRead(self.name, ReadStatus.NO_ANSWER, None, self._sent,
                                     now_s - self._first_s)
            return None
        self._sent += 1
        self._last_s = now_s
        return param_request_read(self.name, self.target_system, self.target_component)

    def feed(self, msg: Any, now_s: float) -> bool:
        """A received message; True when it answered the request (the reader is then done)."""
        if self._result is not None or self._first_s is None:
            return False
        if msg.get_type() != "PARAM_VALUE" or param_id_text(msg.param_id) != self.name:
            return False
        if hasattr(msg, "get_srcSystem") and msg.get_srcSystem() != self.target_system:
            return False
        try:
            value: int | float | None = decode_param_value(msg, self.encoding).value
            status = ReadStatus.OK
        except ParamsError:
            value, status = None, ReadStatus.BAD_VALUE
        self._result = ParamRead(self.name, status, value, self._sent, now_s - self._first_s)
        return True
