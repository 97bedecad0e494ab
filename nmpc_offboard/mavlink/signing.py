"""MAVLink 2 message signing: keys, timestamps and the signature block (DESIGN.md §6).

The codec (:mod:`nmpc_offboard.mavlink.codec`) signs and verifies with these, in the safe order
(signature first, then the stream's timestamp).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from nmpc_offboard.errors import ConfigFileError

SIGNING_KEY_LEN = 32
# Signing timestamps count 10 µs units since 2015-01-01 00:00:00 UTC (MAVLink 2 spec).
SIGNING_EPOCH_UNIX_S = 1_420_070_400
SIGNING_TICKS_PER_S = 100_000
NEW_STREAM_MAX_AGE_TICKS = 60 * SIGNING_TICKS_PER_S


def load_signing_key(path: str | Path) -> bytes:
    """A 32-byte signing key from a file: 64 hex digits (whitespace ignored) or 32 raw bytes."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise ConfigFileError(str(p), f"cannot read signing key ({exc.strerror or exc})") from None
    return parse_signing_key(data, source=str(p))


def parse_signing_key(data: bytes, source: str = "signing key") -> bytes:
    """32 raw bytes, or their 64-digit hex form."""
    text = data.strip()
    if len(text) == 2 * SIGNING_KEY_LEN:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    if len(data) == SIGNING_KEY_LEN:
        return bytes(data)
    raise ConfigFileError(source, f"a signing key is 32 raw bytes or 64 hex digits, got {len(data)} bytes")


def signing_ticks(unix_time_s: float) -> int:
    """A MAVLink 2 signing timestamp (10 µs since 2015-01-01) of a Unix time."""
    return max(0, int((unix_time_s - SIGNING_EPOCH_UNIX_S) * SIGNING_TICKS_PER_S))


def frame_signature(key: bytes, frame_without_signature: bytes, link_id: int, ticks: int) -> bytes:
    """The 13-byte signature block of a frame: link id, 48-bit timestamp, 48-bit SHA-256 MAC."""
    head = bytes([link_id & 0xFF]) + int(ticks).to_bytes(6, "little")
    mac = hashlib.sha256(key + frame_without_signature + head).digest()[:6]
    return head + mac
