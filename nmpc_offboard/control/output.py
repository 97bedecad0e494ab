"""The output modes of the offboard loop, as physical commands (no wire format).

The loop commands the vehicle in one of four ways (DESIGN.md §6): rotor speeds
(HIL_ACTUATOR_CONTROLS), thrust + body torques (SET_ACTUATOR_CONTROL_TARGET), body rates +
collective thrust, or an attitude with feed-forward body rates + collective thrust (both
SET_ATTITUDE_TARGET, what PX4 and ArduPilot accept). This module turns a controller step into a
:class:`VehicleCommand` in the paper's frames (FLU body, SI units); the normalisation and the FRD
change happen once, in :mod:`nmpc_offboard.mavlink.setpoints` and the codec. For the rates mode
the NMPC plan gives the rates: the Euler-angle rates of the predicted state at the next step,
converted to body rates with W(φ, θ) of :mod:`nmpc_offboard.frames`.

An autopilot's inner loop reaches a rate setpoint within milliseconds, so a rate held for a whole
control period turns the vehicle about twice as far as planned. A command therefore carries its
plan as a :class:`PlannedTrack`: the setpoint stream samples it between control steps (the
planned attitude and rates at the moment the setpoint applies, the thrust of that step of the
plan), so the vehicle follows the planned motion rather than its value at one instant.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from nmpc_offboard.control.interface import ControlResult
from nmpc_offboard.frames import body_rates_from_euler_rates
from nmpc_offboard.model import DPHI, DPSI, DTHETA, NX, PHI, PSI, THETA, virtual_inputs
from nmpc_offboard.params import VehicleParams


class OutputMode(str, enum.Enum):
    """How the offboard loop commands the vehicle (``--output``)."""

    ROTORS = "rotors"
    THRUST_TORQUE = "thrust-torque"
    RATES = "rates"
    ATTITUDE = "attitude"

    @property
    def inner_loop(self) -> bool:
        """Whether the vehicle's own attitude/rate loop sets the rotor speeds in this mode."""
        return self in (OutputMode.RATES, OutputMode.ATTITUDE)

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
    body_rates_flu_rad_s : rates and attitude modes: body rates [p, q, r] FLU (in the attitude
        mode the feed-forward rates); None otherwise.
    kind : "control" (the controller's), "shifted" (previous plan after an overrun),
        "hover" (estimator-unhealthy fallback) or "idle" (before the flight).
    attitude_rad : attitude mode: the target attitude (φ, θ, ψ) of the paper's frames; None
        holds the attitude loop out of it (rates + thrust only: the hover and idle commands,
        which have no heading to hold).
    track : the plan the command was taken from, for the setpoints between control steps.
    """

    mode: OutputMode
    omega_rad_s: np.ndarray
    u_tilde: np.ndarray
    body_rates_flu_rad_s: np.ndarray | None = None
    kind: str = "control"
    attitude_rad: np.ndarray | None = None
    track: PlannedTrack | None = None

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
                      next_state: np.ndarray | None, kind: str = "control",
                      track: PlannedTrack | None = None) -> VehicleCommand:
    """The command of ``mode`` for rotor speeds and (rates, attitude modes) the state planned
    for when it applies."""
    omega = np.nan_to_num(np.asarray(omega_rad_s, dtype=float), nan=0.0)
    omega = np.clip(omega, params.omega_min, params.omega_max)
    u = np.asarray(virtual_inputs(omega, params), dtype=float)
    rates = attitude = None
    if mode.inner_loop:
        rates = body_rates_of_state(next_state) if next_state is not None else None
        if rates is None:
            rates = np.zeros(3)
        elif mode is OutputMode.ATTITUDE:
            attitude = np.array(np.asarray(next_state, dtype=float)[[PHI, THETA, PSI]])
    return VehicleCommand(mode, omega, u, rates, kind, attitude, track)


def command_from_result(mode: OutputMode, result: ControlResult, params: VehicleParams,
                        t0_s: float | None = None, ts_s: float | None = None) -> VehicleCommand:
    """The command of ``mode`` for a controller step (next predicted state for the rates mode).

    With the control time ``t0_s`` of the step's first predicted state and the step length
    ``ts_s``, the command carries its :class:`PlannedTrack` (inner-loop modes only).
    """
    pred = result.predicted_states
    next_state = pred[1] if pred is not None and len(pred) > 1 else None
    track = None
    if mode.inner_loop and t0_s is not None and ts_s is not None:
        track = PlannedTrack.of(result, t0_s, ts_s)
    return command_from_plan(mode, result.omega_rad_s, params, next_state, track=track)


@dataclass(frozen=True)
class PlannedTrack:
    """A controller step's plan on the control clock: predicted states x_k at ``t0_s + k·ts_s``
    and the rotor speeds held over each step (the OCP's piecewise-constant input).

    Attributes
    ----------
    t0_s : control time of the first predicted state (where the step planned from).
    ts_s : the plan's step Ts.
    states : (H_p + 1, 12) predicted states (5a).
    omega_rows : (H_p, 4) rotor speeds of steps 0..H_p − 1.
    """

    t0_s: float
    ts_s: float
    states: np.ndarray
    omega_rows: np.ndarray

    @classmethod
    def of(cls, result: ControlResult, t0_s: float, ts_s: float) -> PlannedTrack | None:
        """The track of a controller step, or None when it has no usable plan."""
        pred, rows = result.predicted_states, result.omega_plan_rad_s
        if pred is None or rows is None or len(pred) < 2 or len(rows) < 1:
            return None
        states = np.asarray(pred, dtype=float)
        omega_rows = np.asarray(rows, dtype=float)
        if not (np.all(np.isfinite(states)) and np.all(np.isfinite(omega_rows))):
            return None
        return cls(float(t0_s), float(ts_s), states, omega_rows)

    def state_at(self, t_s: float) -> np.ndarray:
        """The planned state at control time ``t_s``: linear between the predicted states
        (clamped to the plan's span)."""
        n = len(self.states) - 1
        s = min(max((t_s - self.t0_s) / self.ts_s, 0.0), float(n))
        k = min(int(s), n - 1)
        frac = s - k
        return (1.0 - frac) * self.states[k] + frac * self.states[k + 1]

    def omega_at(self, t_s: float) -> np.ndarray:
        """The rotor speeds the plan holds at control time ``t_s``."""
        k = math.floor((t_s - self.t0_s) / self.ts_s + 1e-9)
        return self.omega_rows[min(max(k, 0), len(self.omega_rows) - 1)]

    def command_at(self, mode: OutputMode, t_s: float, params: VehicleParams,
                   attitude_lead_s: float = 0.0, thrust_lead_s: float = 0.0) -> VehicleCommand:
        """The command of ``mode`` the plan gives for the moment ``t_s``: its attitude and rates
        ``attitude_lead_s`` later, and the thrust of the step ``thrust_lead_s`` later (the
        leads: how long the vehicle takes to follow each, so that it follows the plan)."""
        return command_from_plan(mode, self.omega_at(t_s + thrust_lead_s), params,
                                 self.state_at(t_s + attitude_lead_s), track=self)


def hover_command(mode: OutputMode, params: VehicleParams) -> VehicleCommand:
    """The estimator-unhealthy fallback: four equal rotors carrying the weight, no rates."""
    omega = np.full(4, params.hover_omega_rad_s)
    return command_from_plan(mode, omega, params, None, kind="hover")


def idle_command(mode: OutputMode, params: VehicleParams) -> VehicleCommand:
    """What is streamed before the flight: the lowest rotor speeds (the vehicle is on the ground)."""
    return command_from_plan(mode, params.omega_min, params, None, kind="idle")
