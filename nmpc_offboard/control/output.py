"""The three output modes of the offboard loop, as physical commands (no wire format).

The loop commands the vehicle in one of three ways (DESIGN.md §6): rotor speeds
(HIL_ACTUATOR_CONTROLS), thrust + body torques (SET_ACTUATOR_CONTROL_TARGET) or body rates +
collective thrust (SET_ATTITUDE_TARGET, the mode PX4 and ArduPilot also accept). This module
turns a controller step into a :class:`VehicleCommand` in the paper's frames (FLU body, SI units);
the normalisation and the FRD change happen once, in :mod:`nmpc_offboard.mavlink.setpoints` and the
codec. For the rates mode the NMPC plan gives the rates: the Euler-angle rates of the predicted
state at the next step, converted to body rates with W(φ, θ) of :mod:`nmpc_offboard.frames`.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from nmpc_offboard.control.interface import ControlResult
from nmpc_offboard.frames import body_rates_from_euler_rates
from nmpc_offboard.model import DPHI, DPSI, DTHETA, NX, PHI, THETA, virtual_inputs
from nmpc_offboard.params import VehicleParams


class OutputMode(str, enum.Enum):
    """How the offboard loop commands the vehicle (``--output``)."""

    ROTORS = "rotors"
    THRUST_TORQUE = "thrust-torque"
    RATES = "rates"

    @classmethod
    def parse(cls, text: str) -> OutputMode:
        for mode in cls:
            if mode.value == text:
                return mode
        allowed = ", ".join(m.value for m in cls)
        raise ValueError(f"unknown output mode {text!r}; choose one of {allowed}")


OUTPUT_MODES: tuple[str, ...] = tuple(m.value for m in OutputMode)


@dataclass(frozen=True)
class VehicleCommand:
    """One command to the vehicle, in the paper's frames.

    Attributes
    ----------
    mode : the output mode (which message carries it).
    omega_rad_s : rotor speeds Ω1..Ω4 the command stands for (what the estimator's process
        model applies; in the rates mode, the controller's plan, not what the vehicle's rate
        loop will really do).
    u_tilde : ũ = [U1 (N), U2 (N), U3 (N), U4 (N·m), Ω_r] of ``omega_rad_s`` (3).
    body_rates_flu_rad_s : rates mode: body rates [p, q, r] FLU; None otherwise.
    kind : "control" (the controller's), "shifted" (previous plan after an overrun),
        "hover" (estimator-unhealthy fallback) or "idle" (before the flight).
    """

    mode: OutputMode
    omega_rad_s: np.ndarray
    u_tilde: np.ndarray
    body_rates_flu_rad_s: np.ndarray | None = None
    kind: str = "control"

    @property
    def thrust_n(self) -> float:
        return float(self.u_tilde[0])


def body_rates_of_state(x: np.ndarray) -> np.ndarray | None:
    """Body rates FLU [p, q, r] of a state (5a), or None if it is not a finite state."""
    s = np.asarray(x, dtype=float)
    if s.shape != (NX,) or not np.all(np.isfinite(s)):
        return None
    return body_rates_from_euler_rates(s[PHI], s[THETA], (s[DPHI], s[DTHETA], s[DPSI]))


def command_from_plan(mode: OutputMode, omega_rad_s: np.ndarray, params: VehicleParams,
                      next_state: np.ndarray | None, kind: str = "control") -> VehicleCommand:
    """The command of ``mode`` for rotor speeds and (rates mode) the state planned next."""
    omega = np.nan_to_num(np.asarray(omega_rad_s, dtype=float), nan=0.0)
    omega = np.clip(omega, params.omega_min, params.omega_max)
    u = np.asarray(virtual_inputs(omega, params), dtype=float)
    rates = None
    if mode is OutputMode.RATES:
        rates = body_rates_of_state(next_state) if next_state is not None else None
        if rates is None:
            rates = np.zeros(3)
    return VehicleCommand(mode, omega, u, rates, kind)


def command_from_result(mode: OutputMode, result: ControlResult, params: VehicleParams) -> VehicleCommand:
    """The command of ``mode`` for a controller step (next predicted state for the rates mode)."""
    pred = result.predicted_states
    next_state = pred[1] if pred is not None and len(pred) > 1 else None
    return command_from_plan(mode, result.omega_rad_s, params, next_state)


def hover_command(mode: OutputMode, params: VehicleParams) -> VehicleCommand:
    """The estimator-unhealthy fallback: four equal rotors carrying the weight, no rates."""
    omega = np.full(4, params.hover_omega_rad_s)
    return command_from_plan(mode, omega, params, None, kind="hover")


def idle_command(mode: OutputMode, params: VehicleParams) -> VehicleCommand:
    """What is streamed before the flight: the lowest rotor speeds (the vehicle is on the ground)."""
    return command_from_plan(mode, params.omega_min, params, None, kind="idle")
