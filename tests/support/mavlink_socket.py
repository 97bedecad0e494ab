"""A UDP socket on loopback with a pymavlink codec, the ground-station end a test talks to a
real autopilot SITL through (tests only; no retries)."""

from __future__ import annotations

import socket
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

HOST = "127.0.0.1"
GCS_SYSID, GCS_COMPID = 255, 190


class MavlinkSocket:
    """A UDP socket bound on loopback with a pymavlink codec (tests only; no retries)."""

    def __init__(self, port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((HOST, port))
        self.mav = mavlink2.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
        self.mav.robust_parsing = True
        self.peer: tuple[str, int] | None = None

    def recv(self, timeout_s: float) -> list[Any]:
        """The messages of the datagrams that arrive within ``timeout_s`` (at least one wait)."""
        self.sock.settimeout(max(timeout_s, 1e-4))
        out: list[Any] = []
        try:
            data, self.peer = self.sock.recvfrom(65535)
        except TimeoutError:
            return out
        while True:
            out += [m for m in (self.mav.parse_buffer(data) or []) if m.get_type() != "BAD_DATA"]
            self.sock.settimeout(0.0)
            try:
                data, self.peer = self.sock.recvfrom(65535)
            except (BlockingIOError, TimeoutError):
                return out

    def send(self, msg: Any, address: tuple[str, int]) -> None:
        self.sock.sendto(msg.pack(self.mav), address)

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> MavlinkSocket:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
