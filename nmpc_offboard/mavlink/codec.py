"""MAVLink 2 frames ↔ messages, without sockets (DESIGN.md §6).

Bytes in, messages out; messages in, bytes out. The transport (:mod:`nmpc_offboard.mavlink.transport`)
moves the bytes; this module never touches a socket or mavutil's process-wide state. It uses
the generated ``common`` dialect explicitly (``MAVLINK20=1`` is set before the import).

Typical use::

    codec = MavlinkCodec(system_id=255, component_id=191, signing_key=None)
    for m in codec.decode(datagram):          # one UDP datagram -> whole frames
        if m.name == "ODOMETRY": ...          # m.msg is the pymavlink message, m.frame its bytes
    link.send(codec.encode(codec.heartbeat_gcs()))
    link.send(codec.encode(rates_setpoint_msg(RatesThrust(...), scales, target_system=1)))  # setpoints

Robust parsing: garbage bytes, bad CRCs, truncated frames and unknown message ids are counted in
:attr:`MavlinkCodec.stats`, never raised; the scanner resynchronises byte by byte after a bad
frame, so a corrupted frame cannot swallow the good ones behind it.

Signing (MAVLink 2): with a 32-byte key every outgoing frame is signed and every incoming frame
must carry a valid signature (unless ``accept_unsigned(msg_id)`` says otherwise). pymavlink's own
check stores a stream's timestamp BEFORE it verifies the signature, so one forged packet with a
far-future timestamp locks out the genuine sender. This codec does its own check in the safe
order: signature first, then the per-stream (link, sysid, compid) monotonic timestamp (replays
rejected), then a new stream must not be more than one minute older than our own timestamp.
"""

from __future__ import annotations

import hashlib
import hmac
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from nmpc_offboard.frames import NedTelemetry, rotation_from_quaternion_wxyz
from nmpc_offboard.mavlink.dialect import MAVLink, mavlink2
from nmpc_offboard.mavlink.signing import (
    NEW_STREAM_MAX_AGE_TICKS,
    SIGNING_KEY_LEN,
    signing_ticks,
)

MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
HEADER_LEN_V1 = 6
HEADER_LEN_V2 = 10
CRC_LEN = 2
SIGNATURE_LEN = 13
IFLAG_SIGNED = 0x01





_UNVERIFIED = object()  # a frame of an unknown id: counted, its length not trusted


@dataclass(frozen=True)
class DecodedMessage:
    """One received frame: the pymavlink message, its exact bytes and where it came from."""

    name: str  # message type, e.g. "HEARTBEAT"
    msg: Any  # pymavlink MAVLink_message
    frame: bytes  # the exact frame bytes (header .. CRC [.. signature])
    msg_id: int
    sysid: int
    compid: int
    signed: bool  # True when it carried a signature that verified

    def to_dict(self) -> dict[str, Any]:
        """The message fields as plain data (for logs); bytes become text."""
        out = {}
        for key in self.msg.get_fieldnames():
            value = getattr(self.msg, key)
            if isinstance(value, (bytes, bytearray)):
                value = value.decode("utf-8", errors="replace")
            out[key] = value
        return out


@dataclass
class CodecStats:
    """Counters of what the codec saw; nothing malformed is ever raised."""

    frames_ok: int = 0
    frames_sent: int = 0
    garbage_bytes: int = 0  # bytes skipped while looking for a frame start
    bad_crc: int = 0  # complete frames whose checksum (or header) did not verify
    truncated: int = 0  # frame starts without enough bytes behind them
    unknown_ids: int = 0  # good frames of a message id the dialect does not know
    rejected_unsigned: int = 0
    rejected_bad_signature: int = 0
    rejected_replay: int = 0  # timestamp not newer than the stream's last (or stale new stream)

    @property
    def rejected_signature(self) -> int:
        """All frames dropped by signing (unsigned, wrong signature, replayed)."""
        return self.rejected_unsigned + self.rejected_bad_signature + self.rejected_replay

    def as_dict(self) -> dict[str, int]:
        keys = ("frames_ok", "frames_sent", "garbage_bytes", "bad_crc", "truncated", "unknown_ids",
                "rejected_unsigned", "rejected_bad_signature", "rejected_replay")
        return {k: int(getattr(self, k)) for k in keys}


class MavlinkCodec:
    """Encoder/decoder of one MAVLink 2 endpoint (our system/component id, optional signing).

    Parameters
    ----------
    system_id, component_id : the ids our outgoing frames carry.
    signing_key : 32 bytes; enables signing of outgoing and verification of incoming frames.
    link_id : the signing link id of our outgoing frames.
    accept_unsigned : with a key, ``accept_unsigned(msg_id) -> bool`` may let some unsigned
        messages through (default: none).
    clock_s : Unix time source for signing timestamps (default ``time.time``).
    """

    def __init__(self, system_id: int, component_id: int, signing_key: bytes | None = None,
                 link_id: int = 0, accept_unsigned: Callable[[int], bool] | None = None,
                 clock_s: Callable[[], float] = time.time):
        if signing_key is not None and len(signing_key) != SIGNING_KEY_LEN:
            raise ValueError(f"signing key must be {SIGNING_KEY_LEN} bytes, got {len(signing_key)}")
        self.system_id = int(system_id)
        self.component_id = int(component_id)
        self.stats = CodecStats()
        self._key = signing_key
        self._accept_unsigned = accept_unsigned
        self._clock_s = clock_s
        self._stream_ts: dict[tuple[int, int, int], int] = {}
        self._stream_buf = bytearray()
        # Two generated-codec instances: one packs our frames (and signs them), one decodes.
        # The decoder never gets the key, so pymavlink's unsafe signature check never runs.
        self._tx = MAVLink(None, srcSystem=self.system_id, srcComponent=self.component_id)
        self._rx = MAVLink(None)
        if signing_key is not None:
            self._tx.signing.secret_key = bytes(signing_key)
            self._tx.signing.sign_outgoing = True
            self._tx.signing.link_id = int(link_id) & 0xFF
            self._tx.signing.timestamp = self._now_ticks()

    @property
    def signing(self) -> bool:
        return self._key is not None

    @property
    def mav(self) -> Any:
        """The generated encoder (for ``codec.mav.xxx_encode(...)`` builders)."""
        return self._tx

    # ---- encoding ------------------------------------------------------------------------------
    def encode(self, msg: Any) -> bytes:
        """One frame of ``msg`` with our ids, the next sequence number and (if keyed) a signature."""
        if self._key is not None:
            self._tx.signing.timestamp = max(self._tx.signing.timestamp, self._now_ticks())
        data = bytes(msg.pack(self._tx))
        self._tx.seq = (self._tx.seq + 1) % 256
        self.stats.frames_sent += 1
        return data

    # ---- decoding ------------------------------------------------------------------------------
    def decode(self, datagram: bytes) -> list[DecodedMessage]:
        """Every valid frame in one datagram (a partial frame at the end is counted, dropped)."""
        out, _ = self._scan(bytes(datagram), stream=False)
        return out

    def feed(self, data: bytes) -> list[DecodedMessage]:
        """Stream variant (TCP, serial): keeps an incomplete trailing frame for the next call."""
        self._stream_buf.extend(data)
        out, consumed = self._scan(bytes(self._stream_buf), stream=True)
        del self._stream_buf[:consumed]
        return out

    def _scan(self, buf: bytes, stream: bool) -> tuple[list[DecodedMessage], int]:
        out: list[DecodedMessage] = []
        i, n = 0, len(buf)
        while i < n:
            magic = buf[i]
            if magic not in (MAGIC_V1, MAGIC_V2):
                self.stats.garbage_bytes += 1
                i += 1
                continue
            total = _frame_length(buf, i)
            if total is None or n - i < total:
                if stream:
                    return out, i  # wait for more bytes
                self.stats.truncated += 1
                self.stats.garbage_bytes += 1
                i += 1
                continue
            decoded = self._decode_frame(buf[i:i + total])
            if decoded is False:
                self.stats.garbage_bytes += 1
                i += 1  # resynchronise inside the bad frame
                continue
            if decoded is _UNVERIFIED:
                # An unknown id has no CRC extra, so its claimed length is unchecked: a forged
                # header must not swallow the real frames behind it. Resynchronise byte-wise.
                i += 1
                continue
            if decoded is not None:
                out.append(decoded)
            i += total
        return out, n

    def _decode_frame(self, frame: bytes) -> DecodedMessage | bool | object | None:
        """The message of one complete frame; None if dropped (counted); False if not a frame."""
        if frame[0] == MAGIC_V2 and frame[2] & ~IFLAG_SIGNED:  # unknown incompat flag: must drop
            self.stats.bad_crc += 1
            return False
        try:
            msg = self._rx.decode(bytearray(frame))
        except mavlink2.MAVError:
            self.stats.bad_crc += 1
            return False
        except Exception:  # a malformed payload must never escape as a traceback
            self.stats.bad_crc += 1
            return False
        hdr = msg.get_header()
        if isinstance(msg, mavlink2.MAVLink_unknown):
            self.stats.unknown_ids += 1
            return _UNVERIFIED
        signed = frame[0] == MAGIC_V2 and bool(frame[2] & IFLAG_SIGNED)
        if self._key is not None and not self._authenticate(frame, signed, hdr):
            return None
        self.stats.frames_ok += 1
        return DecodedMessage(name=msg.get_type(), msg=msg, frame=bytes(frame), msg_id=hdr.msgId,
                              sysid=hdr.srcSystem, compid=hdr.srcComponent,
                              signed=signed and self._key is not None)

    def _authenticate(self, frame: bytes, signed: bool, hdr: Any) -> bool:
        """Signature FIRST, then the timestamp: a forged packet changes no state."""
        if not signed:
            if self._accept_unsigned is not None and self._accept_unsigned(hdr.msgId):
                return True
            self.stats.rejected_unsigned += 1
            return False
        assert self._key is not None
        link_id = frame[-13]
        ticks = int.from_bytes(frame[-12:-6], "little")
        expected = hashlib.sha256(self._key + frame[:-6]).digest()[:6]
        if not hmac.compare_digest(expected, frame[-6:]):
            self.stats.rejected_bad_signature += 1
            return False
        stream = (link_id, hdr.srcSystem, hdr.srcComponent)
        last = self._stream_ts.get(stream)
        if last is not None and ticks <= last:
            self.stats.rejected_replay += 1
            return False
        if last is None and ticks + NEW_STREAM_MAX_AGE_TICKS < self._now_ticks():
            self.stats.rejected_replay += 1
            return False
        self._stream_ts[stream] = ticks
        # MAVLink 2: we next sign with at least the newest authenticated timestamp.
        self._tx.signing.timestamp = max(self._tx.signing.timestamp, ticks)
        return True

    def _now_ticks(self) -> int:
        return max(signing_ticks(self._clock_s()), self._tx.signing.timestamp)

    # ---- common builders -----------------------------------------------------------------------
    def heartbeat_gcs(self) -> Any:
        """The HEARTBEAT of an offboard computer (type ONBOARD_CONTROLLER, no autopilot)."""
        return mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
            mavlink2.MAV_STATE_ACTIVE, 3)

    def command_long(self, target_system: int, target_component: int, command: int,
                     params: Sequence[float] = (), confirmation: int = 0) -> Any:
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        return mavlink2.MAVLink_command_long_message(target_system, target_component, command,
                                                     confirmation, *p[:7])


# ---- frame helpers ---------------------------------------------------------------------------
def _frame_length(buf: bytes, i: int) -> int | None:
    """Total length of the frame starting at ``buf[i]`` (None: header incomplete or invalid)."""
    if buf[i] == MAGIC_V2:
        if len(buf) - i < 3:
            return None
        incompat = buf[i + 2]
        if incompat & ~IFLAG_SIGNED:
            return HEADER_LEN_V2 + buf[i + 1] + CRC_LEN  # not valid; the decoder will refuse it
        sig = SIGNATURE_LEN if incompat & IFLAG_SIGNED else 0
        return HEADER_LEN_V2 + buf[i + 1] + CRC_LEN + sig
    if len(buf) - i < 2:
        return None
    return HEADER_LEN_V1 + buf[i + 1] + CRC_LEN


# ---- telemetry parsers -------------------------------------------------------------------------
def odometry_to_ned(msg: Any) -> NedTelemetry:
    """NED/FRD quantities of an ODOMETRY (frame LOCAL_NED, child BODY_FRD).

    Per the MAVLink spec the velocity of ODOMETRY is expressed in ``child_frame_id``; with child
    BODY_FRD it is rotated back into NED with the message's own attitude.
    """
    q = np.asarray(msg.q, dtype=float)
    vel = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
    if int(msg.child_frame_id) == mavlink2.MAV_FRAME_BODY_FRD:
        vel = rotation_from_quaternion_wxyz(q) @ vel
    return NedTelemetry(
        position_ned_m=np.array([msg.x, msg.y, msg.z], dtype=float),
        velocity_ned_m_s=vel,
        q_wxyz=q,
        body_rates_frd_rad_s=np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=float),
    )
