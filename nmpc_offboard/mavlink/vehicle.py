"""What the offboard loop knows about the vehicle from its messages: mode, arming, liveness.

Messages arrive decoded (pymavlink-style objects: ``get_type()``, ``get_srcSystem()`` and fields
as attributes); this module reads fields by name and never imports pymavlink, so tests can feed
it simple stand-ins. What ``custom_mode`` means depends on the autopilot
(:mod:`nmpc_offboard.offboard.autopilot`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

# MAVLink constants used here (common dialect values; kept numeric so this module needs no codec).
MAV_TYPE_GCS = 6
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_LANDED_STATE_ON_GROUND = 1

def is_vehicle_heartbeat(msg: Any) -> bool:
    """A HEARTBEAT from an autopilot (not from a ground station or another companion)."""
    return (msg.get_type() == "HEARTBEAT"
            and int(msg.type) not in (MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER)
            and int(msg.autopilot) != MAV_AUTOPILOT_INVALID)


@dataclass
class VehicleStatus:
    """The latest mode (``custom_mode``, as the autopilot encodes it), arming and landed state
    reported by the vehicle."""

    system_id: int | None = None
    component_id: int | None = None
    armed: bool = False
    custom_mode: int = 0
    autopilot: int | None = None  # HEARTBEAT.autopilot (MAV_AUTOPILOT): whose modes these are
    landed: bool | None = None
    heartbeats: int = 0
    last_statustext: str = ""

    def update(self, msg: Any) -> None:
        """Take in a message from the vehicle (ignores the ones that do not concern status)."""
        kind = msg.get_type()
        if kind == "HEARTBEAT" and is_vehicle_heartbeat(msg):
            self.system_id = msg.get_srcSystem()
            self.component_id = msg.get_srcComponent()
            self.armed = bool(int(msg.base_mode) & MAV_MODE_FLAG_SAFETY_ARMED)
            self.custom_mode = int(msg.custom_mode)
            self.autopilot = int(msg.autopilot)
            self.heartbeats += 1
        elif kind == "EXTENDED_SYS_STATE":
            self.landed = int(msg.landed_state) == MAV_LANDED_STATE_ON_GROUND
        elif kind == "STATUSTEXT":
            text = msg.text
            self.last_statustext = text.decode(errors="replace") if isinstance(text, bytes) else str(text)
