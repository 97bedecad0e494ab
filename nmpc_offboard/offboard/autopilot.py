"""Autopilot profiles: what the phase machine must know of the autopilot it hands over with.

The handshake is the same on every autopilot (DESIGN.md §6): stream setpoints, ask with
MAV_CMD_DO_SET_MODE for the mode that obeys them, arm, fly, and at the end ask for a mode in
which the autopilot flies the vehicle itself. What differs (DESIGN.md §6a) is data: the mode
numbers, how HEARTBEAT.custom_mode says which mode the vehicle is in, and which setpoint
messages the vehicle obeys. An :class:`AutopilotProfile` holds exactly that, so another
autopilot is another profile object; none of the loop's logic changes.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

from nmpc_offboard.control.output import OutputMode
from nmpc_offboard.errors import ParamsError
from nmpc_offboard.mavlink.modes import (
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    PX4_SUB_AUTO_LAND,
    PX4_SUB_AUTO_LOITER,
    px4_mode_name,
    px4_mode_parts,
)
from nmpc_offboard.mavlink.vehicle import (
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_MODE_FLAG_SAFETY_ARMED,
    VehicleStatus,
)


@dataclass(frozen=True)
class ModeRequest:
    """A mode to ask for: its name (in logs and messages) and MAV_CMD_DO_SET_MODE's param2 on.

    PX4 takes (main mode, sub mode); ArduPilot the mode number alone.
    """

    name: str
    params: tuple[float, ...]


@dataclass(frozen=True)
class AutopilotProfile:
    """Mode numbers and accepted outputs of one autopilot.

    Attributes
    ----------
    name : short name of the profile (messages).
    fly : the mode in which the vehicle obeys our setpoints (PX4: OFFBOARD).
    handback : the modes to hand the vehicle back to, by ``OffboardConfig.handback``
        (``"loiter"``, ``"land"``).
    outputs : the output modes whose setpoint messages the vehicle obeys.
    describe_mode : HEARTBEAT.custom_mode → the mode's name.
    flies_in : HEARTBEAT.custom_mode → whether that is the ``fly`` mode.
    """

    name: str
    fly: ModeRequest
    handback: Mapping[str, ModeRequest]
    outputs: frozenset[OutputMode]
    describe_mode: Callable[[int], str]
    flies_in: Callable[[int], bool]

    def mode_name(self, vehicle: VehicleStatus) -> str:
        """The vehicle's mode as its latest HEARTBEAT says (``UNKNOWN`` before one came)."""
        return self.describe_mode(vehicle.custom_mode) if vehicle.heartbeats else "UNKNOWN"

    def in_fly_mode(self, vehicle: VehicleStatus) -> bool:
        """Whether the vehicle's latest HEARTBEAT puts it in the mode that obeys our setpoints."""
        return vehicle.heartbeats > 0 and self.flies_in(vehicle.custom_mode)

    def set_mode_params(self, request: ModeRequest, armed: bool) -> tuple[float, ...]:
        """MAV_CMD_DO_SET_MODE's parameters for ``request``: param1 the base mode (custom modes
        on, the armed flag kept as it is: a set-mode must not disarm), then the profile's own."""
        base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        return (float(base), *request.params)

    def check_output(self, output: OutputMode) -> None:
        """Refuse an output mode whose setpoints this autopilot would not obey."""
        if output not in self.outputs:
            allowed = ", ".join(sorted(m.value for m in self.outputs))
            raise ParamsError("output", output.value, f"one of {allowed} (what {self.name} obeys)")


def _px4_in_offboard(custom_mode: int) -> bool:
    return px4_mode_parts(custom_mode)[0] == PX4_MAIN_OFFBOARD


# The SITL stub (and PX4's custom-mode encoding): OFFBOARD to fly, AUTO.LOITER or AUTO.LAND to
# hand back; the stub obeys all three output modes.
PX4_STUB = AutopilotProfile(
    name="the PX4-like SITL stub",
    fly=ModeRequest("OFFBOARD", (float(PX4_MAIN_OFFBOARD), 0.0)),
    handback={"loiter": ModeRequest("AUTO.LOITER", (float(PX4_MAIN_AUTO), float(PX4_SUB_AUTO_LOITER))),
              "land": ModeRequest("AUTO.LAND", (float(PX4_MAIN_AUTO), float(PX4_SUB_AUTO_LAND)))},
    outputs=frozenset(OutputMode),
    describe_mode=px4_mode_name,
    flies_in=_px4_in_offboard,
)
