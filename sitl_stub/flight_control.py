"""The stub's own inner loops: mixer, body-rate controller, position hold and landing.

These play the autopilot's part (PX4's rate controller and its hold/land modes) so the stub can
fly the rates setpoint mode and its failsafe on its own. Pure numerics on the paper's state
(5a); the Euler-acceleration rows of (19a-c) are inverted exactly (feedback linearisation with
the nominal parameters), so the loops are simple and their gains mean bandwidths.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import lru_cache

import numpy as np

from nmpc_offboard.frames import euler_rates_from_body_rates, wrap_to_pi
from nmpc_offboard.model import DPHI, DPSI, DTHETA, DX, DY, DZ, PHI, PSI, THETA, X, Y, Z
from nmpc_offboard.params import VehicleParams

MAX_TILT_RAD = 0.4
MAX_HORIZONTAL_ACC_M_S2 = 3.0
MAX_VERTICAL_ACC_M_S2 = 4.0
# Gains: attitude ω_n = 12 rad/s, ζ = 0.9; position ω_n = 1.2 rad/s, ζ = 1; vertical ζ = 1.
ATT_KP, ATT_KD = 144.0, 21.6
POS_KP, POS_KD = 1.44, 2.4
ALT_KP, ALT_KD = 2.25, 3.0
VZ_GAIN_PER_S = 3.0


def allocate(u14: Sequence[float], params: VehicleParams) -> np.ndarray:
    """Rotor speeds for [U1..U4] (erratum 3: Ω² = M⁻¹U), keeping thrust when torques saturate.

    Torques are scaled down by the largest common factor k ∈ [0, 1] that keeps every Ω_i² within
    [Ω_min², Ω_max²]; whatever still violates a bound (thrust alone out of range) is clipped.
    """
    u = np.asarray(u14, dtype=float)
    inv, lo, hi = _allocation_constants(params)
    base = inv @ np.array([u[0], 0.0, 0.0, 0.0])
    delta = inv @ np.array([0.0, u[1], u[2], u[3]])
    base = np.minimum(np.maximum(base, lo), hi)
    k = 1.0
    for i in range(4):
        if delta[i] > 0.0:
            k = min(k, (hi[i] - base[i]) / delta[i])
        elif delta[i] < 0.0:
            k = min(k, (lo[i] - base[i]) / delta[i])
    w2 = np.minimum(np.maximum(base + max(k, 0.0) * delta, lo), hi)
    return np.sqrt(w2)


@lru_cache(maxsize=16)
def _allocation_constants(params: VehicleParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """M⁻¹, Ω_min², Ω_max² (derived in properties: computed once per parameter set, not per
    call — the rate loop allocates every physics step)."""
    return np.linalg.inv(params.mixer), params.omega_min**2, params.omega_max**2


def torques_for_euler_acc(x: np.ndarray, euler_acc: Sequence[float], omega_r_rad_s: float,
                          params: VehicleParams) -> tuple[float, float, float]:
    """[U2, U3, U4] that produce the Euler accelerations ``euler_acc`` per (19a-c), ω = 0."""
    p = params
    dphi, dtheta, dpsi = x[DPHI], x[DTHETA], x[DPSI]
    u2 = (euler_acc[0] - dtheta * dpsi * p.a1 - dtheta * p.a2 * omega_r_rad_s) / p.b1  # (19a)
    u3 = (euler_acc[1] - dphi * dpsi * p.a3 + dphi * p.a4 * omega_r_rad_s) / p.b2  # (19b)
    u4 = (euler_acc[2] - dphi * dtheta * p.a5) / p.b3  # (19c)
    return u2, u3, u4


def rate_control(x: np.ndarray, body_rates_flu_rad_s: Sequence[float], thrust_n: float,
                 omega_r_rad_s: float, params: VehicleParams, gain_per_s: float) -> np.ndarray:
    """[U1..U4] tracking body rates (FLU) with first-order response of bandwidth ``gain_per_s``."""
    try:
        euler_rates_des = euler_rates_from_body_rates(x[PHI], x[THETA], body_rates_flu_rad_s)
    except ValueError:  # gimbal lock: command the body rates as Euler rates
        euler_rates_des = np.asarray(body_rates_flu_rad_s, dtype=float)
    current = np.array([x[DPHI], x[DTHETA], x[DPSI]])
    acc = gain_per_s * (euler_rates_des - current)
    return np.array([thrust_n, *torques_for_euler_acc(x, acc, omega_r_rad_s, params)])


def hold_control(x: np.ndarray, target_enu_m: Sequence[float], target_yaw_rad: float,
                 params: VehicleParams, climb_rate_m_s: float | None = None) -> np.ndarray:
    """[U1..U4] holding a position and heading; with ``climb_rate_m_s`` the vertical axis
    tracks that vertical speed (ENU, negative = descend) instead of the target altitude."""
    p = params
    pos = np.array([x[X], x[Y], x[Z]])
    vel = np.array([x[DX], x[DY], x[DZ]])
    err = np.asarray(target_enu_m, dtype=float) - pos
    acc_xy = POS_KP * err[:2] - POS_KD * vel[:2]
    norm = math.hypot(acc_xy[0], acc_xy[1])
    if norm > MAX_HORIZONTAL_ACC_M_S2:
        acc_xy *= MAX_HORIZONTAL_ACC_M_S2 / norm
    if climb_rate_m_s is None:
        acc_z = ALT_KP * err[2] - ALT_KD * vel[2]
    else:
        acc_z = VZ_GAIN_PER_S * (climb_rate_m_s - vel[2])
    acc_z = _limit(float(acc_z), MAX_VERTICAL_ACC_M_S2)
    psi = x[PSI]
    c, s = math.cos(psi), math.sin(psi)
    # Small-angle inverse of (19e-f): [θ, φ] = A·[ẍ, ÿ]/g with A = [[cψ, sψ], [sψ, −cψ]].
    theta_des = _limit((c * acc_xy[0] + s * acc_xy[1]) / p.gravity_m_s2, MAX_TILT_RAD)
    phi_des = _limit((s * acc_xy[0] - c * acc_xy[1]) / p.gravity_m_s2, MAX_TILT_RAD)
    tilt = max(math.cos(x[PHI]) * math.cos(x[THETA]), 0.5)
    thrust = max(0.0, p.mass_kg * (p.gravity_m_s2 + acc_z) / tilt)  # (19d)
    euler_acc = (
        ATT_KP * (phi_des - x[PHI]) - ATT_KD * x[DPHI],
        ATT_KP * (theta_des - x[THETA]) - ATT_KD * x[DTHETA],
        ATT_KP * 0.25 * wrap_to_pi(target_yaw_rad - psi) - ATT_KD * 0.5 * x[DPSI],
    )
    return np.array([thrust, *torques_for_euler_acc(x, euler_acc, 0.0, p)])


def _limit(value: float, bound: float) -> float:
    return min(max(float(value), -bound), bound)
