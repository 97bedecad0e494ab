"""Where the mission is flown: the vehicle's start frame (with a take-off) or the local frame.

A mission is written in its own frame (:mod:`nmpc_offboard.placement`): origin where the flight
begins, x along the vehicle's heading then, z up, t = 0 at that moment. :class:`MissionPlacement`
places it when the flight begins, from the estimate of that moment: in the start frame the
origin is the estimated position and the x axis the estimated heading, and the mission is
preceded by a take-off when it starts in the air (a hover at 1 m, a circle), so a landed vehicle
climbs before it moves; in the local frame the mission is flown as written, in the autopilot's
local ENU frame (the bundled stub starts at its origin facing east, where both are the same).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from nmpc_offboard.estimation.config import Estimate
from nmpc_offboard.model import PSI, X, Y, Z
from nmpc_offboard.placement import StartFrame, with_takeoff

FRAMES = ("start", "local")


class MissionPlacement:
    """The mission of one run and where it is flown.

    Parameters
    ----------
    mission : the reference as written (mission frame).
    start_frame : True to fly it in the start frame, False in the local frame.
    """

    def __init__(self, mission: Any, start_frame: bool):
        self.mission = mission
        self.start_frame = bool(start_frame)
        self.frame: StartFrame | None = None
        self.takeoff_s = 0.0

    def place(self, estimate_now: Callable[[], Estimate | None]) -> Any:
        """The reference to fly from now on (control frame); ``estimate_now`` gives the estimate
        at the start (asked for in the start frame only).

        Without a usable estimate the local frame is kept (the loop does not start a flight
        without one; this is the safe reading if it ever did).
        """
        if not self.start_frame:
            return self.mission
        estimate = estimate_now()
        if estimate is None or not np.all(np.isfinite(estimate.state)):
            return self.mission
        x = estimate.state
        self.frame = StartFrame((float(x[X]), float(x[Y]), float(x[Z])), float(x[PSI]))
        placed = with_takeoff(self.mission)
        self.takeoff_s = float(placed.duration_s - self.mission.duration_s)
        return self.frame.place(placed)

    def summary(self) -> dict[str, Any] | None:
        """The summary's ``start_frame`` (None: the local frame was flown)."""
        if self.frame is None:
            return None
        return {"origin_enu_m": list(self.frame.origin_enu_m), "heading_rad": self.frame.heading_rad}
