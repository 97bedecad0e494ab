"""A minimal MAVLink client of the stub for tests: in-process (no sockets) or over UDP."""

from __future__ import annotations

import time
from collections.abc import Iterable
from typing import Any

import numpy as np

from nmpc_offboard.mavlink.codec import DecodedMessage, MavlinkCodec
from nmpc_offboard.mavlink.dialect import mavlink2
from nmpc_offboard.mavlink.modes import px4_custom_mode
from nmpc_offboard.mavlink.setpoints import (
    RatesThrust,
    RotorSpeeds,
    SetpointScales,
    TorquesThrust,
    rates_setpoint_msg,
    rotors_setpoint_msg,
    torques_setpoint_msg,
)
from sitl_stub.vehicle import Vehicle

GCS_SYSID, GCS_COMPID = 255, 190


class Client:
    """Sends to an in-process :class:`Vehicle` and keeps the latest of every message type."""

    def __init__(self, vehicle: Vehicle, signing_key: bytes | None = None):
        self.vehicle = vehicle
        self.codec = MavlinkCodec(GCS_SYSID, GCS_COMPID, signing_key=signing_key)
        self.scales: SetpointScales = vehicle.scales
        self.latest: dict[str, Any] = {}
        self.received: list[DecodedMessage] = []
        self.take(vehicle.start())

    def take(self, frames: Iterable[bytes]) -> list[DecodedMessage]:
        out = []
        for f in frames:
            out += self.codec.decode(f)
        for m in out:
            self.latest[m.name] = m.msg
        self.received += out
        return out

    def send(self, msg: Any) -> list[DecodedMessage]:
        return self.take(self.vehicle.receive(self.codec.encode(msg)))

    def advance(self, dt_s: float) -> list[DecodedMessage]:
        return self.take(self.vehicle.advance_by(dt_s))

    def command(self, command: int, *params: float, target: tuple[int, int] = (1, 1)) -> int | None:
        replies = self.send(self.codec.command_long(target[0], target[1], command, params))
        acks = [m.msg for m in replies if m.name == "COMMAND_ACK" and m.msg.command == command]
        return acks[-1].result if acks else None

    def arm(self, force: bool = False) -> int | None:
        return self.command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196 if force else 0)

    def set_mode(self, main: int, sub: int = 0) -> int | None:
        return self.command(mavlink2.MAV_CMD_DO_SET_MODE, 1, main, sub)

    # ---- setpoints ----
    def rates(self, rates_flu: Iterable[float], thrust_n: float) -> list[DecodedMessage]:
        sp = RatesThrust(np.asarray(list(rates_flu), dtype=float), thrust_n)
        return self.send(rates_setpoint_msg(sp, self.scales))

    def torques(self, torques_flu: Iterable[float], thrust_n: float) -> list[DecodedMessage]:
        sp = TorquesThrust(np.asarray(list(torques_flu), dtype=float), thrust_n)
        return self.send(torques_setpoint_msg(sp, self.scales))

    def rotors(self, omega: Iterable[float]) -> list[DecodedMessage]:
        return self.send(rotors_setpoint_msg(RotorSpeeds(np.asarray(list(omega), dtype=float)), self.scales))

    # ---- telemetry views (NED) ----
    @property
    def z_ned(self) -> float:
        return float(self.latest["LOCAL_POSITION_NED"].z)

    @property
    def mode(self) -> int:
        return int(self.latest["HEARTBEAT"].custom_mode)

    def is_mode(self, main: int, sub: int = 0) -> bool:
        return self.mode == px4_custom_mode(main, sub)


class UdpClient:
    """The same idea over a real UDP socket (the GCS role: listen, learn the vehicle)."""

    def __init__(self, link: Any, signing_key: bytes | None = None):
        self.link = link
        self.codec = MavlinkCodec(GCS_SYSID, GCS_COMPID, signing_key=signing_key)
        self.latest: dict[str, Any] = {}

    def pump(self, timeout_s: float) -> list[DecodedMessage]:
        out = []
        data = self.link.recv(timeout_s)
        while data is not None:
            out += self.codec.decode(data)
            data = self.link.recv(0.0)
        for m in out:
            self.latest[m.name] = m.msg
        return out

    def wait_for(self, name: str, timeout_s: float = 5.0, predicate: Any = None) -> Any:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for m in self.pump(0.05):
                if m.name == name and (predicate is None or predicate(m.msg)):
                    return m.msg
        raise TimeoutError(f"no {name} within {timeout_s} s")

    def send(self, msg: Any) -> None:
        self.link.send(self.codec.encode(msg))
