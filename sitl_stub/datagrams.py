"""Packing outgoing MAVLink frames into UDP datagrams, as PX4's mavlink module does.

PX4 writes the frames of a burst into one buffer and sends it as one datagram up to about the
MTU; one datagram per frame would cost the receiver a system call, a decode call and a log
record per frame (~33 frames per 0.1 s lockstep step). A receiver must decode every
frame of a datagram (``MavlinkCodec.decode`` does).

The vehicle flushes at each telemetry instant (``Vehicle.advance_to``), as PX4 sends what its
streams produced in each pass of its loop: a lockstep client then fuses one sample while the
stub integrates the next (≈ 5 datagrams per 0.1 s step at 50 Hz instead of 1-2 at its end).
"""

from __future__ import annotations

from collections.abc import Callable

MAX_DATAGRAM_BYTES = 1400  # below the 1500-byte Ethernet MTU minus IP/UDP headers, with margin


class DatagramPacker:
    """Appends frames to a datagram; hands it on when the next frame would not fit, or on flush.

    Frame order is kept. A frame longer than ``max_bytes`` (none in MAVLink 2: ≤ 280 bytes)
    goes out alone.
    """

    def __init__(self, emit: Callable[[bytes], object], max_bytes: int = MAX_DATAGRAM_BYTES):
        if max_bytes < 1:
            raise ValueError(f"max_bytes must be >= 1, got {max_bytes}")
        self.max_bytes = int(max_bytes)
        self._emit = emit
        self._buf = bytearray()
        self.datagrams = 0

    def add(self, frame: bytes) -> None:
        if self._buf and len(self._buf) + len(frame) > self.max_bytes:
            self.flush()
        self._buf += frame

    def flush(self) -> None:
        """Hand on what is pending (nothing if empty)."""
        if not self._buf:
            return
        data = bytes(self._buf)
        self._buf.clear()
        self.datagrams += 1
        self._emit(data)

    @property
    def pending_bytes(self) -> int:
        return len(self._buf)
