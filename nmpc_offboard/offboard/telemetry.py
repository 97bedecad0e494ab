"""Telemetry into estimators: the interface the offboard loop drives, and its two bridges.

Decoded MAVLink messages become :class:`~nmpc_offboard.mavlink.streams.AttitudeSample` /
:class:`~nmpc_offboard.mavlink.streams.PositionSample` (:mod:`nmpc_offboard.mavlink.streams`),
which the bridges convert to the paper's frames and fuse. The loop talks to any estimator
through :class:`StateEstimator`; :class:`TelemetryEstimator` is the simplest one (the latest
telemetry converted to the state (5a) through :mod:`nmpc_offboard.frames`), used when no filter
is wanted and by the tests.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np

from nmpc_offboard.control.output import VehicleCommand
from nmpc_offboard.estimation.applied_inputs import AppliedInputs, InputChange
from nmpc_offboard.estimation.config import Estimate
from nmpc_offboard.frames import NedTelemetry, attitude_from_ned, ned_to_enu, state_from_ned
from nmpc_offboard.mavlink.streams import (
    AttitudeSample,
    PositionSample,
    applied_rotor_speeds,
    sample_from_message,
)
from nmpc_offboard.model import NX, PSI, virtual_inputs
from nmpc_offboard.params import VehicleParams

# A measurement waits at most this long (vehicle time, behind the newest telemetry) for the
# actuator report that covers its time, then it is fused with the inputs as predicted.
MAX_HOLD_S = 0.06


def rate_loop_input(command: VehicleCommand) -> np.ndarray:
    """ũ = [U1 (N), p, q, r (body rates FLU, rad/s), 0] of a command to the vehicle's rate loop:
    the input of the ``"rates"`` process model (no rates in the command: zeros)."""
    rates = command.body_rates_flu_rad_s
    p, q, r = (0.0, 0.0, 0.0) if rates is None else (float(v) for v in rates)
    return np.array([command.thrust_n, p, q, r, 0.0])


def attitude_loop_input(command: VehicleCommand, attitude_target_rad: Sequence[float] | None
                        ) -> np.ndarray:
    """ũ = [U1, p_ff, q_ff, r_ff, φ_sp, θ_sp, ψ_sp, k] of a command to the vehicle's attitude
    loop, the input of the ``"attitude"`` process model: the thrust and feed-forward rates of
    :func:`rate_loop_input`, the target (ZYX Euler angles, ENU/FLU, rad) and k = 1; without a
    target (None: a hover fallback, the ground substitute) zeros and k = 0, the rates alone."""
    u = rate_loop_input(command)[:4]
    if attitude_target_rad is None:
        return np.concatenate([u, np.zeros(4)])
    return np.concatenate([u, np.asarray(attitude_target_rad, dtype=float), [1.0]])


# ũ of each model behind the vehicle's own loops, from the command (the rotors model's input is
# the rotor speeds, with the actuator reports: EkfEstimator). VehicleCommand has no attitude
# target field: until it does, the attitude model gets the feed-forward rates alone.
COMMAND_INPUTS: dict[str, Callable[[VehicleCommand], np.ndarray]] = {
    "rates": rate_loop_input,
    "hold": rate_loop_input,
    "attitude": lambda command: attitude_loop_input(command, command.attitude_rad),
}


class StateEstimator(Protocol):
    """What the offboard loop needs from an estimator."""

    def on_message(self, msg: Any) -> None:
        """Fuse a decoded message from the vehicle (ignore what is not telemetry)."""

    def set_input(self, t_s: float, command: VehicleCommand) -> None:
        """The command in force from vehicle time ``t_s`` on (the process model's input)."""

    def estimate(self, t_s: float) -> Estimate | None:
        """The estimate at vehicle time ``t_s``, or None before the first usable telemetry."""


class TelemetryEstimator:
    """No filter: the latest attitude and position telemetry, converted to the state (5a).

    Unhealthy when either stream is older than ``stale_after_s`` of vehicle time.
    """

    def __init__(self, stale_after_s: float = 0.5):
        self.stale_after_s = stale_after_s
        self._attitude: AttitudeSample | None = None
        self._position: PositionSample | None = None
        self._yaw_rad = 0.0
        self.rejected = 0

    def on_message(self, msg: Any) -> None:
        sample = sample_from_message(msg)
        if sample is None:
            if msg.get_type() in ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED"):
                self.rejected += 1
            return
        if isinstance(sample, AttitudeSample):
            if self._attitude is None or sample.t_s >= self._attitude.t_s:
                self._attitude = sample
        elif self._position is None or sample.t_s >= self._position.t_s:
            self._position = sample

    def set_input(self, t_s: float, command: VehicleCommand) -> None:
        del t_s, command  # no process model

    def estimate(self, t_s: float) -> Estimate | None:
        att, pos = self._attitude, self._position
        if att is None or pos is None:
            return None
        x = state_from_ned(NedTelemetry(pos.position_ned_m, pos.velocity_ned_m_s, att.q_wxyz,
                                        att.body_rates_frd_rad_s), yaw_reference_rad=self._yaw_rad)
        self._yaw_rad = float(x[PSI])
        age_s = t_s - min(att.t_s, pos.t_s)
        healthy = bool(np.all(np.isfinite(x))) and age_s <= self.stale_after_s
        reason = "" if healthy else f"telemetry {age_s:.2f} s old"
        return Estimate(t_s, x, np.zeros(NX), healthy, reason)


class EkfEstimator:
    """:class:`StateEstimator` over the EKF of :mod:`nmpc_offboard.estimation.ekf`.

    Telemetry is converted to the paper's frames here (through :mod:`nmpc_offboard.frames`):
    ATTITUDE_QUATERNION gives (φ, θ, ψ) and the Euler rates, LOCAL_POSITION_NED the position and
    velocity in ENU. Yaw is unwrapped against the estimate (erratum 9). With the paper's reduced
    set (20) the same messages feed ``update_reduced``-equivalent updates through the filter's own
    measurement-set switch.

    The process model's input: once the vehicle reports the rotor speeds it applies
    (ACTUATOR_OUTPUT_STATUS), the schedule of :class:`~nmpc_offboard.estimation.applied_inputs.AppliedInputs`
    (reported speeds up to the newest report, the commands in flight after it, placed by the
    learned latency), and each measurement waits (at most ``MAX_HOLD_S``) for the report that
    covers its time, so it is predicted to with the input really applied. Without reports, the
    commanded speeds from their sent time. While the loop declares ground contact
    (:meth:`set_ground_contact`; assumed until it says otherwise) its substitute input stands
    and the reports are not used.

    Which input that is depends on the filter's ``config.inner_loop``: ``"rotors"`` takes the
    rotor speeds of the command as above; behind the vehicle's own rate or attitude loop
    (``"rates"``, ``"hold"``, ``"attitude"``) the input is the commanded thrust, body rates and
    attitude target (:data:`COMMAND_INPUTS`), and the actuator reports, which our command does
    not set, are not used.
    """

    def __init__(self, ekf: Any, params: VehicleParams):
        self.ekf = ekf
        self.params = params
        self.inner_loop = str(ekf.config.inner_loop)
        self.rejected = 0
        self._yaw_rad = 0.0
        self.applied = AppliedInputs(match_tol_rad_s=1e-3 * float(np.max(params.omega_max)))
        self.ground_contact = True  # until the loop says otherwise: a vehicle at rest reports 0
        self.use_reports = True  # False: the commanded inputs' times are exact (lockstep)
        self._held: list[tuple[float, int, AttitudeSample | PositionSample]] = []
        self._order = 0
        self._newest_s = -math.inf
        # (params, Ω bytes, ũ of them): within a control period the reports repeat the speeds
        self._last_u: tuple[VehicleParams | None, bytes, np.ndarray] = (None, b"", np.zeros(0))

    def on_message(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "ACTUATOR_OUTPUT_STATUS":
            self._on_report(msg)
            return
        if kind not in ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED"):
            return
        sample = sample_from_message(msg)
        if sample is None:
            self.rejected += 1
            return
        if self.applied.reported_until_s is None:
            self._fuse(sample)  # no reports from this vehicle: nothing to wait for
            return
        self._order += 1
        self._held.append((sample.t_s, self._order, sample))
        self._newest_s = max(self._newest_s, sample.t_s)
        self._release(self.applied.reported_until_s)

    def _on_report(self, msg: Any) -> None:
        if not self.use_reports or self.inner_loop != "rotors":
            return
        report = applied_rotor_speeds(msg, self.params)
        if report is None:
            self.rejected += 1
            return
        changes = self.applied.report(*report)
        if changes is None:
            return
        if not self.ground_contact:
            for change in changes:
                self._set(change)
        self._release(report[0])

    def _release(self, covered_until_s: float) -> None:
        """Fuse, in time order, the held measurements the reports cover or that waited enough."""
        if not self._held:
            return
        limit = max(covered_until_s, self._newest_s - MAX_HOLD_S)
        due = sorted(h for h in self._held if h[0] <= limit + 1e-9)
        if not due:
            return
        self._held = [h for h in self._held if h[0] > limit + 1e-9]
        for _t, _n, sample in due:
            self._fuse(sample)

    def _fuse(self, sample: AttitudeSample | PositionSample) -> None:
        if isinstance(sample, AttitudeSample):
            try:
                angles, rates = attitude_from_ned(sample.q_wxyz, sample.body_rates_frd_rad_s,
                                                  self._yaw_reference())
            except ValueError:  # gimbal lock or an unusable quaternion
                self.rejected += 1
                return
            self.ekf.update_attitude(sample.t_s, angles, rates)
            return
        self.ekf.update_position(sample.t_s, ned_to_enu(sample.position_ned_m))
        self.ekf.update_velocity(sample.t_s, ned_to_enu(sample.velocity_ned_m_s))

    def _yaw_reference(self) -> float:
        x = self.ekf.state
        if np.isfinite(x[PSI]):
            self._yaw_rad = float(x[PSI])
        return self._yaw_rad

    @property
    def command_latency_s(self) -> float:
        """Sent → applied on the vehicle (vehicle clock), learned from its reports (0 without)."""
        return self.applied.latency_s

    def set_ground_contact(self, on_ground: bool) -> None:
        """The loop feeds a ground substitute (hover thrust) rather than the real input."""
        self.ground_contact = bool(on_ground)
        if self.ground_contact:
            self.applied.clear_commands()

    def set_input(self, t_s: float, command: VehicleCommand) -> None:
        if self.inner_loop != "rotors":
            u = COMMAND_INPUTS[self.inner_loop](command)
            if all(map(math.isfinite, u.tolist())) and math.isfinite(t_s):
                self.ekf.set_input(u, t_s)
            return
        omega = np.asarray(command.omega_rad_s, dtype=float)
        if self.ground_contact or self.applied.reported_until_s is None:
            self._set(InputChange(t_s, omega))
            return
        change = self.applied.command(t_s, omega)
        self._set(InputChange(max(change.t_s, self.applied.reported_until_s + 1e-6), omega,
                              change.timing_std_s))

    def _set(self, change: InputChange) -> None:
        omega = np.asarray(change.omega_rad_s, dtype=float)
        key = omega.tobytes()
        cached_params, cached_key, cached_u = self._last_u
        if cached_params is not self.params or cached_key != key:  # reports repeat the speeds
            cached_u = virtual_inputs(omega, self.params)
            self._last_u = (self.params, key, cached_u)
        u = cached_u.copy()
        if all(map(math.isfinite, u.tolist())) and math.isfinite(change.t_s):
            self.ekf.set_input(u, change.t_s, change.timing_std_s)

    def estimate(self, t_s: float) -> Estimate | None:
        if self._held:
            self._release(self.applied.reported_until_s or -math.inf)
        if not self.ekf.initialised:
            return None
        return self.ekf.predict_to(t_s)

    @property
    def counters(self) -> dict[str, int]:
        out = dict(self.ekf.counters)
        out["bridge.rejected"] = self.rejected
        out["bridge.actuator_reports"] = self.applied.reports
        out["bridge.actuator_matched"] = self.applied.matched
        out["bridge.held"] = len(self._held)
        return out
