"""The offboard loop's side of the MAVLink codec: our heartbeat, commands and setpoints.

:class:`OffboardWire` implements :class:`nmpc_offboard.offboard.loop.Wire` on top of
:class:`nmpc_offboard.mavlink.codec.MavlinkCodec`; the meaning of the numbers on the wire (scales, FRD)
is defined once in :mod:`nmpc_offboard.mavlink.setpoints`, shared with the vehicle side.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from nmpc_offboard.control.output import OutputMode, VehicleCommand
from nmpc_offboard.mavlink.codec import MavlinkCodec
from nmpc_offboard.mavlink.setpoints import (
    AttitudeRatesThrust,
    RatesThrust,
    RotorSpeeds,
    SetpointScales,
    TorquesThrust,
    attitude_setpoint_msg,
    rates_setpoint_msg,
    rotors_setpoint_msg,
    torques_setpoint_msg,
)
from nmpc_offboard.params import VehicleParams

# The controller's own ids: a companion computer (MAV_COMP_ID_ONBOARD_COMPUTER) of its own system.
CONTROLLER_SYSTEM_ID = 255
CONTROLLER_COMPONENT_ID = 191


class OffboardWire:
    """Frames ↔ messages for the offboard loop (one codec, nominal setpoint scales).

    ``stream=True`` for a stream link (TCP, serial: ``link.is_stream``): received bytes are
    chunks that may split a frame, so they go through ``MavlinkCodec.feed``, which keeps the
    partial tail for the next chunk; datagrams (UDP) go through ``decode``.
    """

    def __init__(self, codec: MavlinkCodec, nominal_params: VehicleParams, stream: bool = False):
        self.codec = codec
        self.scales = SetpointScales.from_params(nominal_params)
        self.params = nominal_params
        self.stream = bool(stream)

    def decode(self, data: bytes) -> list[Any]:
        if self.stream:
            return self.codec.feed(data)
        return self.codec.decode(data)

    def _pack(self, msg: Any) -> tuple[bytes, Any]:
        return self.codec.encode(msg), msg

    def message(self, msg: Any) -> tuple[bytes, Any]:
        return self._pack(msg)

    def heartbeat(self) -> tuple[bytes, Any]:
        return self._pack(self.codec.heartbeat_gcs())

    def command_long(self, target_system: int, target_component: int, command: int,
                     params: tuple[float, ...], confirmation: int) -> tuple[bytes, Any]:
        return self._pack(self.codec.command_long(target_system, target_component, command, params,
                                                  min(int(confirmation), 255)))

    def setpoint(self, command: VehicleCommand, target_system: int, target_component: int,
                 time_boot_ms: int) -> tuple[bytes, Any]:
        if command.mode is OutputMode.ROTORS:
            msg = rotors_setpoint_msg(RotorSpeeds(command.omega_rad_s), self.scales,
                                      time_usec=time_boot_ms * 1000)
        elif command.mode is OutputMode.THRUST_TORQUE:
            sp = TorquesThrust.from_virtual_inputs(command.u_tilde[:4], self.params)
            msg = torques_setpoint_msg(sp, self.scales, target_system, target_component,
                                       time_usec=time_boot_ms * 1000)
        elif command.attitude_rad is not None:
            assert command.body_rates_flu_rad_s is not None
            sp_a = AttitudeRatesThrust(command.attitude_rad, command.body_rates_flu_rad_s, command.thrust_n)
            msg = attitude_setpoint_msg(sp_a, self.scales, target_system, target_component,
                                        time_boot_ms=time_boot_ms)
        else:  # rates, or an attitude-mode command without an attitude (hover, idle)
            assert command.body_rates_flu_rad_s is not None
            sp_r = RatesThrust(command.body_rates_flu_rad_s, command.thrust_n)
            msg = rates_setpoint_msg(sp_r, self.scales, target_system, target_component,
                                     time_boot_ms=time_boot_ms)
        return self._pack(msg)

    def use_full_thrust(self, full_thrust_n: float) -> None:
        """Normalise thrust by ``full_thrust_n`` (the vehicle's collective thrust at u = 1, e.g.
        PX4's from its hover thrust, :class:`nmpc_offboard.thrust.ThrustModel`) instead of the
        parameters' T_max."""
        self.scales = dataclasses.replace(self.scales, thrust_max_n=float(full_thrust_n))

    @property
    def stats(self) -> dict[str, int]:
        return self.codec.stats.as_dict()
