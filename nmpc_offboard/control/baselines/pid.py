"""The cascaded PID baseline: position PID with feed-forward → thrust vector and tilt → attitude P →
Euler-rate P → torques, then the lower level Ω = √(M⁻¹U) of (18)/erratum 3 with the saturation
priority of :func:`nmpc_offboard.allocation.allocate` (thrust, then roll/pitch, then yaw).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nmpc_offboard import model
from nmpc_offboard.allocation import allocate
from nmpc_offboard.control.baselines.common import (
    check_fields_positive,
    check_positive,
    checked_inputs,
    hover_command,
)
from nmpc_offboard.control.interface import ControlResult, SolveStatus
from nmpc_offboard.errors import ParamsError
from nmpc_offboard.model import DPHI, DPSI, DTHETA, DX, DY, DZ, PHI, PSI, THETA, X, Y, Z
from nmpc_offboard.params import VehicleParams


def pd_gains_for_pole(pole: float, ts_s: float) -> tuple[float, float]:
    """(k_p, k_d) putting both poles of a double integrator under a zero-order hold at ``pole``.

    With a = −k_p·e − k_d·ė held over Ts, the closed loop has the characteristic polynomial
    z² + (k_p Ts²/2 + k_d Ts − 2) z + (k_p Ts²/2 − k_d Ts + 1); matching (z − pole)² gives
    k_p = (1 − pole)²/Ts² and k_d = (1 − pole)(3 + pole)/(2 Ts). pole = 0 is dead-beat.
    """
    if not 0.0 <= pole < 1.0:
        raise ParamsError("pole", pole, "a number in [0, 1)")
    return (1.0 - pole) ** 2 / ts_s**2, (1.0 - pole) * (3.0 + pole) / (2.0 * ts_s)


@dataclass(frozen=True)
class PidConfig:
    """Gains of :class:`CascadedPid` (SI units; continuous-time gains tuned for Ts = 0.1 s).

    The attitude loop is α = k_rate·(k_att·(angle_sp − angle) − rate), a PD (k_p = k_att·k_rate,
    k_d = k_rate). The defaults are :meth:`from_poles` with attitude pole 0 (dead-beat at the
    NMPC's 0.1 s period), position xy 0.7, z 0.5, yaw 0.4, and a 55° tilt limit. They were chosen
    by a grid search over poles and tilt limit on the paper mission and the fast figure-eight
    (with and without friction), keeping only gains whose linearised closed loop at hover is
    well damped (spectral radius ≈ 0.81, damping ≈ 0.3) and that stay stable with 30 % inertia
    and 10 % mass error. Faster xy poles (0.55–0.65) tracked the missions up to 15 % better
    but ring for seconds after a perturbation (spectral radius 0.86–0.96), so they were not
    taken; a free search over raw gains did better still on the missions but crashed with model
    error.
    """

    ts_s: float = 0.1
    kp_xy_per_s2: float = 9.0
    kd_xy_per_s: float = 5.55
    ki_xy_per_s3: float = 0.3
    kp_z_per_s2: float = 25.0
    kd_z_per_s: float = 8.75
    ki_z_per_s3: float = 0.5
    integral_limit_m_s2: float = 2.0  # anti-windup: cap on the integral's acceleration
    max_tilt_rad: float = math.radians(55.0)
    k_att_per_s: float = 100.0 / 15.0
    k_rate_per_s: float = 15.0
    k_yaw_per_s: float = 36.0 / 10.2
    k_yaw_rate_per_s: float = 10.2
    feedforward: bool = True  # reference velocity/acceleration from the window

    def __post_init__(self) -> None:
        check_fields_positive(self, allow_zero=("ki_xy_per_s3", "ki_z_per_s3", "integral_limit_m_s2",
                                                 "kd_xy_per_s", "kd_z_per_s"))
        if self.max_tilt_rad >= math.pi / 2.0:
            raise ParamsError("max_tilt_rad", self.max_tilt_rad, "a number in (0, pi/2)")

    @classmethod
    def for_period(cls, ts_s: float, **others: object) -> PidConfig:
        """The defaults moved to another period with the same continuous-time closed-loop poles.

        A discrete pole p at 0.1 s is the continuous rate −ln(p)/0.1, i.e. p^(Ts/0.1) at Ts; the
        dead-beat attitude pole has no such rate, so below 0.1 s the attitude loop gets a double
        pole at 36 rad/s (rate-loop gain ≈ 55 rad/s at 100 Hz, typical of small multirotors).
        """
        check_positive("ts_s", ts_s)
        if ts_s >= 0.1:
            return cls(ts_s=ts_s, **others)  # type: ignore[arg-type]
        ratio = ts_s / 0.1
        return cls.from_poles(attitude=math.exp(-36.0 * ts_s), xy=0.7**ratio, z=0.5**ratio,
                              yaw=0.4**ratio, ts_s=ts_s, **others)

    @classmethod
    def from_poles(cls, attitude: float = 0.0, xy: float = 0.7, z: float = 0.5, yaw: float = 0.4,
                   ts_s: float = 0.1, **others: object) -> PidConfig:
        """Gains from discrete pole locations at period ``ts_s`` (see :func:`pd_gains_for_pole`)."""
        kp_a, kd_a = pd_gains_for_pole(attitude, ts_s)
        kp_xy, kd_xy = pd_gains_for_pole(xy, ts_s)
        kp_z, kd_z = pd_gains_for_pole(z, ts_s)
        kp_y, kd_y = pd_gains_for_pole(yaw, ts_s)
        return cls(ts_s=ts_s, kp_xy_per_s2=kp_xy, kd_xy_per_s=kd_xy, kp_z_per_s2=kp_z, kd_z_per_s=kd_z,
                   k_att_per_s=kp_a / kd_a, k_rate_per_s=kd_a, k_yaw_per_s=kp_y / kd_y,
                   k_yaw_rate_per_s=kd_y, **others)  # type: ignore[arg-type]


class CascadedPid:
    """Position PID → thrust and roll/pitch setpoints → attitude/rate loops → torques → rotors."""

    name = "pid"
    horizon = 2  # reference rows used: the present and two more for the feed-forward

    def __init__(self, params: VehicleParams, config: PidConfig | None = None):
        self._initial_params = params
        self.config = config or PidConfig()
        self.reset()

    @property
    def ts_s(self) -> float:
        return self.config.ts_s

    def reset(self) -> None:
        """Clear the integrators; restore the construction parameters."""
        self.params = self._initial_params
        self._integral_m_s = np.zeros(3)  # ∫ position error dt
        self.fallbacks = 0

    def step(self, t_s: float, x_hat: np.ndarray, reference: np.ndarray,
             params: VehicleParams | None = None) -> ControlResult:
        """One period of the cascade; never leaves the rotor bounds (saturating allocation)."""
        if params is not None:
            self.params = params
        p = self.params
        rows = 3 if np.ndim(reference) == 2 and np.shape(reference)[0] >= 3 else 1
        checked = checked_inputs(x_hat, reference, rows)
        if isinstance(checked, str):
            self.fallbacks += 1
            return hover_command(p, SolveStatus.FALLBACK_HOVER, checked, self.fallbacks)
        x, ref = checked
        acc_des, yaw_rate_ff = self._outer_loop(x, ref)
        u14, tilt_sp = self._inner_loop(x, ref[0, 3], yaw_rate_ff, acc_des)
        alloc = allocate(u14, p)  # (18) with thrust > roll/pitch > yaw priority
        omega = np.array(alloc.omega_rad_s)
        return ControlResult(omega_rad_s=omega, u_tilde=model.virtual_inputs(omega, p),
                             status=SolveStatus.OK, solve_ms=0.0, saturated=alloc.saturated,
                             info={"roll_sp_rad": tilt_sp[0], "pitch_sp_rad": tilt_sp[1],
                                   "given_up": list(alloc.given_up)})

    def _outer_loop(self, x: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, float]:
        """Desired world acceleration (ENU) from the position PID plus feed-forward."""
        cfg = self.config
        pos, vel = x[[X, Y, Z]], x[[DX, DY, DZ]]
        v_ff, a_ff, yaw_rate_ff = np.zeros(3), np.zeros(3), 0.0
        if cfg.feedforward and ref.shape[0] >= 3:
            v_ff = (ref[1, :3] - ref[0, :3]) / cfg.ts_s
            a_ff = (ref[2, :3] - 2.0 * ref[1, :3] + ref[0, :3]) / cfg.ts_s**2
            yaw_rate_ff = (ref[1, 3] - ref[0, 3]) / cfg.ts_s
        err = ref[0, :3] - pos
        kp = np.array([cfg.kp_xy_per_s2, cfg.kp_xy_per_s2, cfg.kp_z_per_s2])
        kd = np.array([cfg.kd_xy_per_s, cfg.kd_xy_per_s, cfg.kd_z_per_s])
        ki = np.array([cfg.ki_xy_per_s3, cfg.ki_xy_per_s3, cfg.ki_z_per_s3])
        self._integral_m_s += err * cfg.ts_s
        cap = cfg.integral_limit_m_s2 / np.maximum(ki, 1e-12)
        self._integral_m_s = np.clip(self._integral_m_s, -cap, cap)
        return kp * err + kd * (v_ff - vel) + ki * self._integral_m_s + a_ff, yaw_rate_ff

    def _inner_loop(self, x: np.ndarray, psi_ref: float, yaw_rate_ff: float,
                    acc_des: np.ndarray) -> tuple[np.ndarray, tuple[float, float]]:
        """Thrust vector → (U1, roll/pitch setpoints) → Euler-rate loops → U2..U4 of (2a)-(2c)."""
        p, cfg = self.params, self.config
        g = p.gravity_m_s2
        force = p.mass_kg * (acc_des + np.array([0.0, 0.0, g]))
        force[2] = max(force[2], 0.1 * p.mass_kg * g)  # keep the thrust axis pointing up
        horiz_max = force[2] * math.tan(cfg.max_tilt_rad)
        horiz = math.hypot(force[0], force[1])
        if horiz > horiz_max:
            force[:2] *= horiz_max / horiz
        n = force / np.linalg.norm(force)
        cpsi, spsi = math.cos(x[PSI]), math.sin(x[PSI])
        n_x, n_y = cpsi * n[0] + spsi * n[1], -spsi * n[0] + cpsi * n[1]  # R_z(−ψ)·n
        roll_sp = math.asin(float(np.clip(-n_y, -1.0, 1.0)))  # body z = [cφsθ, −sφ, cφcθ] (2e)-(2f)
        pitch_sp = math.atan2(n_x, n[2])
        phi, theta = x[PHI], x[THETA]
        body_z = np.array([math.cos(phi) * math.sin(theta) * cpsi + math.sin(phi) * spsi,
                           math.cos(phi) * math.sin(theta) * spsi - math.sin(phi) * cpsi,
                           math.cos(phi) * math.cos(theta)])
        u1 = max(float(force @ body_z), 0.0)  # the part of the demanded force the rotors can give now
        alpha_phi = cfg.k_rate_per_s * (cfg.k_att_per_s * (roll_sp - phi) - x[DPHI])
        alpha_theta = cfg.k_rate_per_s * (cfg.k_att_per_s * (pitch_sp - theta) - x[DTHETA])
        yaw_rate_sp = cfg.k_yaw_per_s * (psi_ref - x[PSI]) + yaw_rate_ff
        alpha_psi = cfg.k_yaw_rate_per_s * (yaw_rate_sp - x[DPSI])
        u14 = np.array([u1, alpha_phi / p.b1, alpha_theta / p.b2, alpha_psi / p.b3])  # (2a)-(2c)
        return u14, (roll_sp, pitch_sp)
