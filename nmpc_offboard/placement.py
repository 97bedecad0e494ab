"""Missions placed where the vehicle stands: the start frame, and a take-off before the mission.

A mission (a :class:`~nmpc_offboard.reference.Reference`) is written in its own frame: origin on
the ground where the flight begins, x along the vehicle's heading at that moment, z up, t = 0
at the start. A real vehicle boots wherever it is, facing wherever it faces (PX4's SIH faces
north, ψ = +π/2 in ENU, and its local origin is where its estimator started), so the mission is
mapped into the vehicle's local ENU frame by the :class:`StartFrame` of that moment: a rotation
by the initial heading ψ₀ about z and a translation to the initial position,

    p_local = p₀ + R_z(ψ₀) · p_mission,    ψ_local = ψ₀ + ψ_mission.

The bundled stub starts at the local origin facing east (ψ₀ = 0), where this is the identity.

A vehicle on the ground cannot jump to a mission whose first point is in the air (a hover at
1 m, a circle): :func:`with_takeoff` puts a minimum-jerk climb from the ground point below the
vehicle to the mission's first point before it, and starts the mission when the climb ends.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from nmpc_offboard.errors import ParamsError
from nmpc_offboard.reference import NREF, Reference, minimum_jerk

# A mission that starts lower than this above the ground takes off by itself (the paper's does).
TAKEOFF_MIN_HEIGHT_M = 0.05


@dataclass(frozen=True)
class StartFrame:
    """Where the flight begins, in the vehicle's local ENU frame.

    Attributes
    ----------
    origin_enu_m : the vehicle's position at the start (m); the mission's origin.
    heading_rad : the vehicle's heading ψ₀ at the start (rad, ENU: 0 = east, counter-clockwise);
        the mission's x axis.
    """

    origin_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    heading_rad: float = 0.0

    def __post_init__(self) -> None:
        origin = tuple(float(v) for v in np.asarray(self.origin_enu_m, dtype=float).reshape(-1))
        if len(origin) != 3 or not all(map(math.isfinite, origin)):
            raise ParamsError("origin_enu_m", self.origin_enu_m, "three finite numbers (m)")
        if not math.isfinite(float(self.heading_rad)):
            raise ParamsError("heading_rad", self.heading_rad, "a finite angle (rad)")
        object.__setattr__(self, "origin_enu_m", origin)
        object.__setattr__(self, "heading_rad", float(self.heading_rad))

    @property
    def is_identity(self) -> bool:
        """The mission frame is the local frame (the stub's start: origin, facing east)."""
        return self.origin_enu_m == (0.0, 0.0, 0.0) and self.heading_rad == 0.0

    def to_local(self, rows: np.ndarray) -> np.ndarray:
        """Reference rows [x, y, z, ψ] of the mission frame in the local ENU frame."""
        r = np.asarray(rows, dtype=float).reshape(-1, NREF)
        c, s = math.cos(self.heading_rad), math.sin(self.heading_rad)
        x0, y0, z0 = self.origin_enu_m
        out = np.empty_like(r)
        out[:, 0] = x0 + c * r[:, 0] - s * r[:, 1]
        out[:, 1] = y0 + s * r[:, 0] + c * r[:, 1]
        out[:, 2] = z0 + r[:, 2]
        out[:, 3] = self.heading_rad + r[:, 3]
        return out

    def to_mission(self, rows: np.ndarray) -> np.ndarray:
        """The inverse of :meth:`to_local`: local ENU rows in the mission frame."""
        r = np.asarray(rows, dtype=float).reshape(-1, NREF)
        c, s = math.cos(self.heading_rad), math.sin(self.heading_rad)
        x0, y0, z0 = self.origin_enu_m
        dx, dy = r[:, 0] - x0, r[:, 1] - y0
        out = np.empty_like(r)
        out[:, 0] = c * dx + s * dy
        out[:, 1] = -s * dx + c * dy
        out[:, 2] = r[:, 2] - z0
        out[:, 3] = r[:, 3] - self.heading_rad
        return out

    def place(self, reference: Reference) -> Reference:
        """``reference`` (mission frame) as the controller flies it (local frame)."""
        if self.is_identity:
            return reference
        return Reference(name=reference.name, duration_s=reference.duration_s,
                         sampler=lambda t: self.to_local(reference.sample(t)))


def takeoff_duration_s(start: Sequence[float], climb_speed_m_s: float, min_duration_s: float) -> float:
    """How long the climb from the ground point (0, 0, 0) of the mission frame to ``start``
    takes: its distance at ``climb_speed_m_s`` (the minimum-jerk blend's mean speed), at least
    ``min_duration_s``."""
    if not (math.isfinite(climb_speed_m_s) and climb_speed_m_s > 0.0):
        raise ParamsError("climb_speed_m_s", climb_speed_m_s, "a finite number > 0 (m/s)")
    if not (math.isfinite(min_duration_s) and min_duration_s >= 0.0):
        raise ParamsError("min_duration_s", min_duration_s, "a finite number >= 0 (s)")
    distance = float(np.linalg.norm(np.asarray(start, dtype=float)[:3]))
    return max(min_duration_s, distance / climb_speed_m_s)


def with_takeoff(reference: Reference, climb_speed_m_s: float = 0.5, min_duration_s: float = 2.0
                 ) -> Reference:
    """``reference`` (mission frame, ground at z = 0) preceded by a take-off when it starts in
    the air; unchanged when it starts on the ground (it takes off by itself).

    The climb blends x, y, z from (0, 0, 0) to the mission's first point with a minimum-jerk
    profile (zero velocity and acceleration at both ends) and holds the first heading; the
    mission then runs from its own t = 0, so the whole reference lasts the climb longer.
    """
    first = reference.sample([0.0])[0]
    if first[2] < TAKEOFF_MIN_HEIGHT_M:
        return reference
    climb_s = takeoff_duration_s(first, climb_speed_m_s, min_duration_s)
    ground = np.array([0.0, 0.0, 0.0, first[3]])

    def sampler(t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        out = reference.sample(np.maximum(t - climb_s, 0.0))
        climbing = t < climb_s
        if np.any(climbing):
            frac = minimum_jerk(t[climbing] / climb_s)[:, None]
            out[climbing] = ground + (first - ground) * frac
        return out

    return Reference(name=f"{reference.name}+takeoff", duration_s=reference.duration_s + climb_s,
                     sampler=sampler)


__all__ = ["TAKEOFF_MIN_HEIGHT_M", "StartFrame", "takeoff_duration_s", "with_takeoff"]
