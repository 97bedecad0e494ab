"""Telemetry streams as the offboard side reads them: message ids, and the measurements that
decoded messages carry, in SI units and MAVLink's frames (NED world, FRD body).

Messages arrive decoded (objects with ``get_type()`` and fields as attributes); this module reads
fields by name and never imports pymavlink, so tests can feed it simple stand-ins. Frames are
changed later, by whoever fuses a sample (:mod:`nmpc_offboard.frames`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from nmpc_offboard.params import VehicleParams

# Messages the estimators use, and the rates the loop asks for (MAV_CMD_SET_MESSAGE_INTERVAL).
MSG_ID = {"ATTITUDE_QUATERNION": 31, "LOCAL_POSITION_NED": 32, "ODOMETRY": 331,
          "EXTENDED_SYS_STATE": 245, "HIGHRES_IMU": 105, "ATTITUDE": 30,
          "ACTUATOR_OUTPUT_STATUS": 375, "GLOBAL_POSITION_INT": 33, "GPS_RAW_INT": 24}
# Streams of a PX4-like vehicle that the loop does not read (stopped in lockstep): the 50 Hz
# sensor duplicates and the 5 Hz map position for ground stations.
UNUSED_STREAMS = ("ATTITUDE", "ODOMETRY", "HIGHRES_IMU", "GLOBAL_POSITION_INT", "GPS_RAW_INT")


@dataclass(frozen=True)
class AttitudeSample:
    """Attitude (NED ← FRD) and body rates (FRD) at vehicle time ``t_s``."""

    t_s: float
    q_wxyz: np.ndarray
    body_rates_frd_rad_s: np.ndarray


@dataclass(frozen=True)
class PositionSample:
    """Position and velocity (NED) at vehicle time ``t_s``."""

    t_s: float
    position_ned_m: np.ndarray
    velocity_ned_m_s: np.ndarray


def _finite(values: list[float]) -> bool:
    return all(math.isfinite(v) for v in values)


def sample_from_message(msg: Any) -> AttitudeSample | PositionSample | None:
    """The measurement a message carries, or None (other message, or non-finite values)."""
    kind = msg.get_type()
    if kind == "ATTITUDE_QUATERNION":
        q = [float(msg.q1), float(msg.q2), float(msg.q3), float(msg.q4)]
        rates = [float(msg.rollspeed), float(msg.pitchspeed), float(msg.yawspeed)]
        if not _finite(q + rates) or sum(v * v for v in q) < 1e-6:
            return None
        return AttitudeSample(msg.time_boot_ms * 1e-3, np.array(q), np.array(rates))
    if kind == "LOCAL_POSITION_NED":
        pos = [float(msg.x), float(msg.y), float(msg.z)]
        vel = [float(msg.vx), float(msg.vy), float(msg.vz)]
        if not _finite(pos + vel):
            return None
        return PositionSample(msg.time_boot_ms * 1e-3, np.array(pos), np.array(vel))
    return None


def applied_rotor_speeds(msg: Any, params: VehicleParams) -> tuple[float, np.ndarray] | None:
    """(vehicle time s, Ω1..Ω4 rad/s) of an ACTUATOR_OUTPUT_STATUS, or None if it is not one with
    four finite, plausible rotor speeds (the stub's convention: ``actuator[0..3]`` in rad/s)."""
    if msg.get_type() != "ACTUATOR_OUTPUT_STATUS":
        return None
    try:
        values = [float(v) for v in list(msg.actuator)[:4]]
        t_s = float(msg.time_usec) * 1e-6
    except (TypeError, ValueError):
        return None
    # Plain floats: this runs for every report on the loop's critical path (twice: the
    # estimator and the fault detector), where NumPy's calls on 4 values cost ~20 µs each.
    limit = 2.0 * max(map(float, params.omega_max_rad_s))
    if (len(values) != 4 or not math.isfinite(t_s) or int(msg.active) & 0b1111 != 0b1111
            or not all(0.0 <= v <= limit for v in values)):  # NaN fails both comparisons
        return None
    return t_s, np.array(values)


def vehicle_time_s(msg: Any) -> float | None:
    """The vehicle's timestamp of a message, seconds since boot (None if it has none)."""
    if hasattr(msg, "time_boot_ms"):
        return float(msg.time_boot_ms) * 1e-3
    if hasattr(msg, "time_usec"):
        return float(msg.time_usec) * 1e-6
    return None
