"""Frame conversions between the paper (ENU world, FLU body) and MAVLink (NED world, FRD body).

This is the only module that converts frames (DESIGN.md §2). It follows MAVROS: positions and
velocities map as ``ned = (enu.y, enu.x, -enu.z)``; body vectors as ``frd = (flu.x, -flu.y,
-flu.z)``; attitudes go through rotation matrices, ``R_ned_frd = T · R_enu_flu · B`` with ``T``
the ENU→NED and ``B`` the FRD→FLU change of basis, never by patching Euler angles. The paper's
states carry Euler-angle rates (ZYX), telemetry carries body rates: :func:`body_rates_from_euler_rates`
and its inverse are the kinematic matrix W(φ, θ) both ways.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from nmpc_offboard.model import DPHI, DPSI, DTHETA, DX, DY, DZ, NX, PHI, PSI, THETA, X, Y, Z

# Change of basis ENU -> NED (its own inverse) and FLU <-> FRD (its own inverse).
ENU_TO_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
FLU_TO_FRD = np.diag([1.0, -1.0, -1.0])

TWO_PI = 2.0 * math.pi


def enu_to_ned(v_enu: Sequence[float]) -> np.ndarray:
    """A world vector (position, velocity) from ENU to NED."""
    v = np.asarray(v_enu, dtype=float)
    return np.array([v[1], v[0], -v[2]])


def ned_to_enu(v_ned: Sequence[float]) -> np.ndarray:
    """A world vector (position, velocity) from NED to ENU (the same swap as the way there)."""
    return enu_to_ned(v_ned)


def flu_to_frd(v_flu: Sequence[float]) -> np.ndarray:
    """A body vector (rates, forces, torques) from FLU to FRD."""
    v = np.asarray(v_flu, dtype=float)
    return np.array([v[0], -v[1], -v[2]])


def frd_to_flu(v_frd: Sequence[float]) -> np.ndarray:
    """A body vector from FRD to FLU."""
    return flu_to_frd(v_frd)


# The four conversions below are written out instead of going through scipy's Rotation: they run
# for every telemetry sample on both sides of the link (≈ 20 µs each with Rotation, ≈ 2 µs
# here). tests/nmpc_offboard/test_frames.py checks them against Rotation on random attitudes.
GIMBAL_LOCK_EPS = 1e-7  # cos θ below this (θ within 1e-7 rad of ±π/2): roll is not observable, 0


def rotation_from_euler_zyx(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """R (world ← body) for ZYX Euler angles: R = Rz(ψ) · Ry(θ) · Rx(φ)."""
    sphi, cphi = math.sin(roll_rad), math.cos(roll_rad)
    sth, cth = math.sin(pitch_rad), math.cos(pitch_rad)
    spsi, cpsi = math.sin(yaw_rad), math.cos(yaw_rad)
    return np.array([
        [cpsi * cth, cpsi * sth * sphi - spsi * cphi, cpsi * sth * cphi + spsi * sphi],
        [spsi * cth, spsi * sth * sphi + cpsi * cphi, spsi * sth * cphi - cpsi * sphi],
        [-sth, cth * sphi, cth * cphi],
    ])


def euler_zyx_from_rotation(R: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) of R (world ← body), yaw in (−π, π]."""
    (m00, m01, _), (m10, m11, _), (m20, m21, m22) = np.asarray(R, dtype=float).tolist()
    cth = math.hypot(m00, m10)
    pitch = math.atan2(-m20, cth)
    if cth < GIMBAL_LOCK_EPS:  # gimbal lock: only ψ ∓ φ is defined; take φ = 0
        return 0.0, pitch, math.atan2(-m01, m11)
    return math.atan2(m21, m22), pitch, math.atan2(m10, m00)


def quaternion_wxyz_from_rotation(R: np.ndarray) -> np.ndarray:
    """Unit quaternion [w, x, y, z] of R, with w ≥ 0 (MAVLink's ordering).

    Shepperd's method: start from the largest of w², x², y², z² (numerically safe everywhere).
    """
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = np.asarray(R, dtype=float).tolist()
    trace = m00 + m11 + m22
    k = max(range(4), key=(trace, m00, m11, m22).__getitem__)
    if k == 0:
        q = (1.0 + trace, m21 - m12, m02 - m20, m10 - m01)
    elif k == 1:
        q = (m21 - m12, 1.0 + 2.0 * m00 - trace, m01 + m10, m02 + m20)
    elif k == 2:
        q = (m02 - m20, m01 + m10, 1.0 + 2.0 * m11 - trace, m12 + m21)
    else:
        q = (m10 - m01, m02 + m20, m12 + m21, 1.0 + 2.0 * m22 - trace)
    scale = 1.0 / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if q[0] < 0.0:
        scale = -scale
    return np.array([q[0] * scale, q[1] * scale, q[2] * scale, q[3] * scale])


def quaternions_wxyz_from_euler_zyx(angles_rad: np.ndarray) -> np.ndarray:
    """Unit quaternions [w, x, y, z] (N×4, w ≥ 0) of N ZYX Euler triples (N×3: φ, θ, ψ), the
    rotation of :func:`rotation_from_euler_zyx`: q = q_z(ψ) ⊗ q_y(θ) ⊗ q_x(φ) from half angles.

    Vectorised for the logs' predicted paths (a pose per horizon step, every control step): one
    call instead of a rotation matrix and Shepperd's method per state.
    """
    a = np.asarray(angles_rad, dtype=float).reshape(-1, 3) * 0.5
    c, s = np.cos(a), np.sin(a)
    q = np.stack(_quaternion_of_half_angles(c[:, 0], c[:, 1], c[:, 2], s[:, 0], s[:, 1], s[:, 2]), axis=1)
    q[q[:, 0] < 0.0] *= -1.0
    return q


def quaternion_wxyz_from_euler_zyx_symbolic(roll: ca.SX, pitch: ca.SX, yaw: ca.SX) -> ca.SX:
    """The quaternion [w, x, y, z] of :func:`quaternions_wxyz_from_euler_zyx` on CasADi symbols
    (sign not normalised: w may be negative), for models that need exact derivatives."""
    c = [ca.cos(0.5 * v) for v in (roll, pitch, yaw)]
    s = [ca.sin(0.5 * v) for v in (roll, pitch, yaw)]
    return ca.vertcat(*_quaternion_of_half_angles(*c, *s))


def _quaternion_of_half_angles(cr: Any, cp: Any, cy: Any, sr: Any, sp: Any, sy: Any) -> tuple[Any, ...]:
    """q_z(ψ) ⊗ q_y(θ) ⊗ q_x(φ) from the cosines and sines of the half angles (NumPy or CasADi)."""
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def rotation_from_quaternion_wxyz(q_wxyz: Sequence[float]) -> np.ndarray:
    """R of a quaternion [w, x, y, z]; normalises, rejects a zero or non-finite one."""
    q = np.asarray(q_wxyz, dtype=float)
    norm = float(np.linalg.norm(q)) if q.shape == (4,) else 0.0
    if not math.isfinite(norm) or norm < 1e-9:
        raise ValueError(f"not a usable quaternion: {list(q_wxyz)!r}")
    w, x, y, z = (float(v) / norm for v in q)
    return np.array([
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
        [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
        [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)],
    ])


def rotation_enu_flu_to_ned_frd(R_enu_flu: np.ndarray) -> np.ndarray:
    """An attitude matrix from the paper's frames to MAVLink's."""
    return ENU_TO_NED @ R_enu_flu @ FLU_TO_FRD


def rotation_ned_frd_to_enu_flu(R_ned_frd: np.ndarray) -> np.ndarray:
    """An attitude matrix from MAVLink's frames to the paper's."""
    return ENU_TO_NED @ R_ned_frd @ FLU_TO_FRD


def euler_rate_matrix(roll_rad: float | ca.SX, pitch_rad: float | ca.SX) -> np.ndarray | ca.SX:
    """W(φ, θ) with ω_body = W · [φ̇, θ̇, ψ̇] for ZYX Euler angles (FLU or FRD alike).

    On CasADi symbols it is the same matrix as a CasADi expression, so a model written with it
    (the estimator's rate-loop process model) keeps exact derivatives.
    """
    if isinstance(roll_rad, (ca.SX, ca.MX)) or isinstance(pitch_rad, (ca.SX, ca.MX)):
        sphi, cphi, sth, cth = ca.sin(roll_rad), ca.cos(roll_rad), ca.sin(pitch_rad), ca.cos(pitch_rad)
        return ca.vertcat(ca.horzcat(1.0, 0.0, -sth),
                          ca.horzcat(0.0, cphi, sphi * cth),
                          ca.horzcat(0.0, -sphi, cphi * cth))
    sphi, cphi = math.sin(roll_rad), math.cos(roll_rad)
    sth, cth = math.sin(pitch_rad), math.cos(pitch_rad)
    return np.array([
        [1.0, 0.0, -sth],
        [0.0, cphi, sphi * cth],
        [0.0, -sphi, cphi * cth],
    ])


def body_rates_from_euler_rates(roll_rad: float, pitch_rad: float,
                                euler_rates_rad_s: Sequence[float]) -> np.ndarray:
    """Body angular velocity [p, q, r] from Euler-angle rates [φ̇, θ̇, ψ̇]."""
    return euler_rate_matrix(roll_rad, pitch_rad) @ np.asarray(euler_rates_rad_s, dtype=float)


def euler_rates_from_body_rates(roll_rad: float, pitch_rad: float,
                                body_rates_rad_s: Sequence[float]) -> np.ndarray:
    """Euler-angle rates [φ̇, θ̇, ψ̇] from body rates [p, q, r] (singular at θ = ±π/2)."""
    sphi, cphi = math.sin(roll_rad), math.cos(roll_rad)
    tth, cth = math.tan(pitch_rad), math.cos(pitch_rad)
    if abs(cth) < 1e-6:
        raise ValueError(f"Euler rates undefined at pitch {pitch_rad!r} rad (gimbal lock)")
    p, q, r = (float(v) for v in body_rates_rad_s)
    return np.array([
        p + sphi * tth * q + cphi * tth * r,
        cphi * q - sphi * r,
        (sphi * q + cphi * r) / cth,
    ])


def wrap_to_pi(angle_rad: float) -> float:
    """An angle in [−π, π)."""
    return (angle_rad + math.pi) % TWO_PI - math.pi


def unwrap_to(angle_rad: float, reference_rad: float) -> float:
    """The angle equivalent to ``angle_rad`` (mod 2π) nearest to ``reference_rad``.

    Heading is a continuous state (erratum 9): a reported yaw in (−π, π] is unwrapped against
    the current estimate before it is used.
    """
    return reference_rad + wrap_to_pi(angle_rad - reference_rad)


@dataclass(frozen=True)
class NedTelemetry:
    """A vehicle state as MAVLink carries it (NED world, FRD body, SI units)."""

    position_ned_m: np.ndarray
    velocity_ned_m_s: np.ndarray
    q_wxyz: np.ndarray  # attitude, NED ← FRD
    body_rates_frd_rad_s: np.ndarray

    @property
    def euler_ned_rad(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) in the NED/FRD convention of the ATTITUDE message."""
        return euler_zyx_from_rotation(rotation_from_quaternion_wxyz(self.q_wxyz))


def state_to_ned(x: Sequence[float]) -> NedTelemetry:
    """The paper's state (5a) as MAVLink telemetry quantities."""
    s = np.asarray(x, dtype=float)
    if s.shape != (NX,):
        raise ValueError(f"state must have {NX} entries, got shape {s.shape}")
    R = rotation_enu_flu_to_ned_frd(rotation_from_euler_zyx(s[PHI], s[THETA], s[PSI]))
    rates_flu = body_rates_from_euler_rates(s[PHI], s[THETA], (s[DPHI], s[DTHETA], s[DPSI]))
    return NedTelemetry(
        position_ned_m=enu_to_ned((s[X], s[Y], s[Z])),
        velocity_ned_m_s=enu_to_ned((s[DX], s[DY], s[DZ])),
        q_wxyz=quaternion_wxyz_from_rotation(R),
        body_rates_frd_rad_s=flu_to_frd(rates_flu),
    )


def attitude_from_ned(q_wxyz: Sequence[float], body_rates_frd_rad_s: Sequence[float] | None,
                      yaw_reference_rad: float = 0.0) -> tuple[np.ndarray, np.ndarray | None]:
    """(φ, θ, ψ) in the paper's frames and, if rates are given, their Euler rates (φ̇, θ̇, ψ̇).

    ψ is unwrapped against ``yaw_reference_rad`` (erratum 9).
    """
    # Written out (it runs for every attitude sample the EKF fuses): the entries of
    # R_enu_flu = ENU_TO_NED · R_ned_frd · FLU_TO_FRD are entries of R_ned_frd, swapped and negated,
    # and only the five that the ZYX angles need are formed. Same values as composing
    # rotation_from_quaternion_wxyz, rotation_ned_frd_to_enu_flu and euler_zyx_from_rotation
    # (tests/nmpc_offboard/test_frames.py), without the 3×3 arrays.
    w, x, y, z = (float(v) for v in q_wxyz) if len(q_wxyz) == 4 else (math.nan,) * 4
    norm = math.sqrt(w * w + x * x + y * y + z * z)
    if not math.isfinite(norm) or norm < 1e-9:
        raise ValueError(f"not a usable quaternion: {list(q_wxyz)!r}")
    w, x, y, z = w / norm, x / norm, y / norm, z / norm
    m00 = 2.0 * (x * y + z * w)  # R_ned_frd[1][0]
    m10 = 1.0 - 2.0 * (y * y + z * z)  # R_ned_frd[0][0]
    m20 = -2.0 * (x * z - y * w)  # −R_ned_frd[2][0]
    m21 = 2.0 * (y * z + x * w)  # R_ned_frd[2][1]
    m22 = 1.0 - 2.0 * (x * x + y * y)  # R_ned_frd[2][2]
    cth = math.hypot(m00, m10)
    pitch = math.atan2(-m20, cth)
    if cth < GIMBAL_LOCK_EPS:  # gimbal lock: only ψ ∓ φ is defined; take φ = 0
        m01 = -(1.0 - 2.0 * (x * x + z * z))  # −R_ned_frd[1][1]
        m11 = -2.0 * (x * y - z * w)  # −R_ned_frd[0][1]
        roll, yaw = 0.0, math.atan2(-m01, m11)
    else:
        roll, yaw = math.atan2(m21, m22), math.atan2(m10, m00)
    angles = np.array([roll, pitch, unwrap_to(yaw, yaw_reference_rad)])
    if body_rates_frd_rad_s is None:
        return angles, None
    p, q, r = (float(v) for v in body_rates_frd_rad_s)
    return angles, euler_rates_from_body_rates(roll, pitch, (p, -q, -r))  # FRD → FLU


def state_from_ned(t: NedTelemetry, yaw_reference_rad: float = 0.0) -> np.ndarray:
    """The paper's state (5a) from MAVLink telemetry quantities (inverse of :func:`state_to_ned`)."""
    angles, rates = attitude_from_ned(t.q_wxyz, t.body_rates_frd_rad_s, yaw_reference_rad)
    assert rates is not None
    pos = ned_to_enu(t.position_ned_m)
    vel = ned_to_enu(t.velocity_ned_m_s)
    x = np.zeros(NX)
    x[PHI], x[THETA], x[PSI] = angles
    x[DPHI], x[DTHETA], x[DPSI] = rates
    x[X], x[Y], x[Z] = pos
    x[DX], x[DY], x[DZ] = vel
    return x
