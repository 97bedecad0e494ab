"""The offboard setpoint modes and their wire scales (DESIGN.md §6), in ONE place.

Both the controller's bridge (encoding) and the SITL stub (decoding) import this module, so the
meaning of a normalised number on the wire is defined exactly once:

* body rates + thrust (SET_ATTITUDE_TARGET, type_mask 128): rates FRD in rad/s, thrust 0..1 of
  T_max = b·ΣΩ_max,i² (= 4bΩ_max² for equal rotors; against PX4 the collective thrust at
  u = 1 from its hover thrust, :mod:`nmpc_offboard.thrust`);
* attitude + feed-forward rates + thrust (SET_ATTITUDE_TARGET, type_mask 0): the attitude as a
  quaternion NED ← FRD, rates and thrust as above (the bundled stub does not take it);
* thrust + torques (SET_ACTUATOR_CONTROL_TARGET group 0): controls = [τx, τy, τz, T, 0, 0, 0, 0],
  torques FRD, −1..1 of ℓbΩ_max², ℓbΩ_max², 2dΩ_max²; T 0..1 of T_max;
* rotor speeds (HIL_ACTUATOR_CONTROLS): controls[i−1] = Ω_i / Ω_max,i (0..1), rotor i of (3).

The messages that carry them are built and parsed here too (``*_setpoint_msg``,
:func:`parse_setpoint`).

The scales come from the NOMINAL parameters (before any motor fault): a fault changes what the
vehicle can do, not the meaning of the numbers on the wire. Ω_max in the torque scales is the
largest per-rotor maximum.

Physical setpoints are expressed in the paper's frames (FLU body); the FLU ↔ FRD change goes
through :mod:`nmpc_offboard.frames`. Conversions here do not clamp or validate: the receiving
side decides what to do with out-of-range or non-finite values (the stub clamps or rejects and
counts them).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from nmpc_offboard.frames import (
    flu_to_frd,
    frd_to_flu,
    quaternion_wxyz_from_rotation,
    rotation_enu_flu_to_ned_frd,
    rotation_from_euler_zyx,
)
from nmpc_offboard.mavlink.dialect import mavlink2
from nmpc_offboard.params import NUM_ROTORS, VehicleParams

ACTUATOR_CONTROLS_LEN = 8  # SET_ACTUATOR_CONTROL_TARGET.controls
HIL_CONTROLS_LEN = 16  # HIL_ACTUATOR_CONTROLS.controls


@dataclass(frozen=True)
class SetpointScales:
    """The full-scale values that the normalised wire quantities refer to."""

    thrust_max_n: float  # T_max
    roll_pitch_torque_max_nm: float  # ℓ·b·Ω_max²
    yaw_torque_max_nm: float  # 2·d·Ω_max²
    omega_max_rad_s: tuple[float, float, float, float]  # per rotor, for HIL_ACTUATOR_CONTROLS

    @classmethod
    def from_params(cls, params: VehicleParams) -> SetpointScales:
        """Scales of the nominal parameters (pass the parameters before any fault)."""
        w2 = max(params.omega_max_rad_s) ** 2
        return cls(
            thrust_max_n=params.max_thrust_n,
            roll_pitch_torque_max_nm=params.arm_length_m * params.thrust_coeff_n_s2 * w2,
            yaw_torque_max_nm=2.0 * params.drag_coeff_nm_s2 * w2,
            omega_max_rad_s=tuple(params.omega_max_rad_s),  # type: ignore[arg-type]
        )

    @property
    def torque_max_frd_nm(self) -> np.ndarray:
        """Full-scale torques about the body axes (the same magnitudes in FLU and FRD)."""
        return np.array([self.roll_pitch_torque_max_nm, self.roll_pitch_torque_max_nm,
                         self.yaw_torque_max_nm])


@dataclass(frozen=True)
class RatesThrust:
    """Body rates (FLU, rad/s) and collective thrust (N): SET_ATTITUDE_TARGET."""

    body_rates_flu_rad_s: np.ndarray
    thrust_n: float


@dataclass(frozen=True)
class TorquesThrust:
    """Body torques (FLU, N·m) and collective thrust (N): SET_ACTUATOR_CONTROL_TARGET.

    In the paper's virtual inputs (3): τ = [ℓ·U2, ℓ·U3, U4], thrust = U1.
    """

    torques_flu_nm: np.ndarray
    thrust_n: float

    @classmethod
    def from_virtual_inputs(cls, u14: Sequence[float], params: VehicleParams) -> TorquesThrust:
        u = np.asarray(u14, dtype=float)
        ell = params.arm_length_m
        return cls(torques_flu_nm=np.array([ell * u[1], ell * u[2], u[3]]), thrust_n=float(u[0]))

    def virtual_inputs(self, params: VehicleParams) -> np.ndarray:
        """[U1, U2, U3, U4] of (3)."""
        ell = params.arm_length_m
        t = self.torques_flu_nm
        return np.array([self.thrust_n, t[0] / ell, t[1] / ell, t[2]])


@dataclass(frozen=True)
class RotorSpeeds:
    """Rotor speeds Ω1..Ω4 (rad/s), rotor numbering of (3): HIL_ACTUATOR_CONTROLS."""

    omega_rad_s: np.ndarray


@dataclass(frozen=True)
class AttitudeRatesThrust:
    """A target attitude (ZYX Euler angles φ, θ, ψ of the paper's frames, rad), feed-forward body
    rates (FLU, rad/s) and collective thrust (N): SET_ATTITUDE_TARGET with every field used."""

    attitude_rad: np.ndarray
    body_rates_flu_rad_s: np.ndarray
    thrust_n: float


Setpoint = RatesThrust | TorquesThrust | RotorSpeeds


# ---- body rates + thrust ---------------------------------------------------------------------
def rates_to_wire(sp: RatesThrust, scales: SetpointScales) -> tuple[np.ndarray, float]:
    """(body rates FRD rad/s, thrust 0..1) for SET_ATTITUDE_TARGET."""
    return flu_to_frd(sp.body_rates_flu_rad_s), float(sp.thrust_n) / scales.thrust_max_n


def rates_from_wire(rates_frd_rad_s: Sequence[float], thrust_norm: float,
                    scales: SetpointScales) -> RatesThrust:
    """The body rates (FLU) and thrust (N) of SET_ATTITUDE_TARGET's FRD rates and normalised thrust."""
    return RatesThrust(body_rates_flu_rad_s=frd_to_flu(rates_frd_rad_s),
                       thrust_n=float(thrust_norm) * scales.thrust_max_n)


# ---- thrust + torques ------------------------------------------------------------------------
def torques_to_wire(sp: TorquesThrust, scales: SetpointScales) -> list[float]:
    """The 8 controls of SET_ACTUATOR_CONTROL_TARGET group 0."""
    tau_norm = flu_to_frd(sp.torques_flu_nm) / scales.torque_max_frd_nm
    return [*(float(v) for v in tau_norm), float(sp.thrust_n) / scales.thrust_max_n, 0.0, 0.0,
            0.0, 0.0]


def torques_from_wire(controls: Sequence[float], scales: SetpointScales) -> TorquesThrust:
    """The torques (FLU, N·m) and thrust (N) of SET_ACTUATOR_CONTROL_TARGET's normalised controls."""
    c = np.asarray(controls, dtype=float)
    if c.shape[0] < 4:
        raise ValueError(f"need at least 4 actuator controls, got {c.shape[0]}")
    tau_frd = c[:3] * scales.torque_max_frd_nm
    return TorquesThrust(torques_flu_nm=frd_to_flu(tau_frd), thrust_n=float(c[3]) * scales.thrust_max_n)


# ---- rotor speeds ----------------------------------------------------------------------------
def rotors_to_wire(sp: RotorSpeeds, scales: SetpointScales) -> list[float]:
    """The 16 controls of HIL_ACTUATOR_CONTROLS (rotors 1..4 first, the rest zero)."""
    w = np.asarray(sp.omega_rad_s, dtype=float) / np.asarray(scales.omega_max_rad_s)
    return [*(float(v) for v in w), *([0.0] * (HIL_CONTROLS_LEN - NUM_ROTORS))]


def rotors_from_wire(controls: Sequence[float], scales: SetpointScales) -> RotorSpeeds:
    """The rotor speeds (rad/s) of HIL_ACTUATOR_CONTROLS's normalised controls."""
    c = np.asarray(controls, dtype=float)
    if c.shape[0] < NUM_ROTORS:
        raise ValueError(f"need at least {NUM_ROTORS} rotor controls, got {c.shape[0]}")
    return RotorSpeeds(omega_rad_s=c[:NUM_ROTORS] * np.asarray(scales.omega_max_rad_s))


# SET_ATTITUDE_TARGET type_mask: ignore the attitude, use rates and thrust.
ATTITUDE_TARGET_IGNORE_ATTITUDE = 128
ATTITUDE_TARGET_RATES_THRUST = ATTITUDE_TARGET_IGNORE_ATTITUDE
ATTITUDE_TARGET_ALL = 0  # attitude, rates and thrust all used


# ---- setpoint messages (DESIGN.md §6) ----------------------------------------------------------
def attitude_setpoint_msg(sp: AttitudeRatesThrust, scales: SetpointScales, target_system: int = 1,
                          target_component: int = 1, time_boot_ms: int = 0) -> Any:
    """SET_ATTITUDE_TARGET, type_mask 0: attitude (q NED ← FRD), feed-forward rates FRD, thrust 0..1."""
    rates_frd, thrust = rates_to_wire(RatesThrust(sp.body_rates_flu_rad_s, sp.thrust_n), scales)
    phi, theta, psi = (float(v) for v in sp.attitude_rad)
    R = rotation_enu_flu_to_ned_frd(rotation_from_euler_zyx(phi, theta, psi))
    q = quaternion_wxyz_from_rotation(R)
    return mavlink2.MAVLink_set_attitude_target_message(
        int(time_boot_ms) & 0xFFFFFFFF, target_system, target_component, ATTITUDE_TARGET_ALL,
        [float(v) for v in q], float(rates_frd[0]), float(rates_frd[1]), float(rates_frd[2]), thrust)


def rates_setpoint_msg(sp: RatesThrust, scales: SetpointScales, target_system: int = 1,
                       target_component: int = 1, time_boot_ms: int = 0) -> Any:
    """SET_ATTITUDE_TARGET, type_mask 128: body rates FRD + thrust 0..1 (q sent as identity)."""
    rates_frd, thrust = rates_to_wire(sp, scales)
    return mavlink2.MAVLink_set_attitude_target_message(
        int(time_boot_ms) & 0xFFFFFFFF, target_system, target_component, ATTITUDE_TARGET_RATES_THRUST,
        [1.0, 0.0, 0.0, 0.0], float(rates_frd[0]), float(rates_frd[1]), float(rates_frd[2]), thrust)


def torques_setpoint_msg(sp: TorquesThrust, scales: SetpointScales, target_system: int = 1,
                         target_component: int = 1, time_usec: int = 0) -> Any:
    """SET_ACTUATOR_CONTROL_TARGET group 0: [τx, τy, τz (FRD, −1..1), T (0..1), 0, 0, 0, 0]."""
    return mavlink2.MAVLink_set_actuator_control_target_message(
        int(time_usec), 0, target_system, target_component, torques_to_wire(sp, scales))


def rotors_setpoint_msg(sp: RotorSpeeds, scales: SetpointScales, time_usec: int = 0) -> Any:
    """HIL_ACTUATOR_CONTROLS: controls[i−1] = Ω_i/Ω_max,i (it has no target fields)."""
    return mavlink2.MAVLink_hil_actuator_controls_message(
        int(time_usec), rotors_to_wire(sp, scales), mavlink2.MAV_MODE_FLAG_SAFETY_ARMED, 0)


def parse_setpoint(msg: Any, scales: SetpointScales) -> RatesThrust | TorquesThrust | RotorSpeeds | None:
    """The physical setpoint (paper frames) of a setpoint message; None if not one of ours.

    SET_ATTITUDE_TARGET counts only with the attitude ignored and rates + thrust used;
    SET_ACTUATOR_CONTROL_TARGET only for group 0. No clamping: values may be out of range or
    non-finite, the receiver validates.
    """
    name = msg.get_type()
    if name == "SET_ATTITUDE_TARGET":
        mask = int(msg.type_mask)
        if not mask & ATTITUDE_TARGET_IGNORE_ATTITUDE or mask & (1 | 2 | 4 | 64):
            return None
        rates = (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate)
        return rates_from_wire(rates, msg.thrust, scales)
    if name == "SET_ACTUATOR_CONTROL_TARGET":
        if int(msg.group_mlx) != 0:
            return None
        return torques_from_wire(msg.controls, scales)
    if name == "HIL_ACTUATOR_CONTROLS":
        return rotors_from_wire(msg.controls, scales)
    return None
