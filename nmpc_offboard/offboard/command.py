"""The offboard loop's command for each tick and the safety around it: one controller step on
the estimate and the reference window, the previous plan after an overrun, hover on a bad
estimate, the hand-back when the loop cannot fly the vehicle, and the input the estimator gets.

A mixin of :class:`~nmpc_offboard.offboard.loop.OffboardLoop` (see :mod:`nmpc_offboard.offboard.link`
for why not a collaborator object): the safety checks begin a hand-back (the phase machine) and
the command depends on the phase, the tick counter and the vehicle status. It holds no state: it
reads and writes the loop's ``_plan``, ``_recent``, ``_unhealthy*``, ``_last_estimate`` and the
flight record.
"""

from __future__ import annotations

import math

import numpy as np

from nmpc_offboard.control.output import (
    OutputMode,
    VehicleCommand,
    command_from_plan,
    command_from_result,
    hover_command,
    idle_command,
)
from nmpc_offboard.estimation.config import Estimate
from nmpc_offboard.model import Z
from nmpc_offboard.offboard.config import ExitReason, Phase

# Estimated height above the ground (as estimated while disarmed) from which the vehicle is in
# the air, whatever its 1 Hz landed state still says.
LIFTOFF_HEIGHT_M = 0.05


class CommandMixin:
    """The command of a tick and the checks that hand the vehicle back (no state of its own)."""

    def _command_for_tick(self) -> VehicleCommand:
        mode = self.config.output
        if self.phase not in (Phase.FLYING, Phase.HANDBACK):
            return idle_command(mode, self.params)
        # Real time: the command reaches the vehicle one step computation plus the link's latency
        # after the tick, so plan from where the vehicle will be then (median of the recent step
        # times, at most a period; the latency the estimator learned from the vehicle's reports).
        lead_s = 0.0 if self.config.lockstep else self._expected_step_s() + self._command_latency_s()
        t_mission = self._t_ctrl_s + lead_s - (self._t_flight_s or 0.0)
        estimate = self.estimator.estimate(self._t_ctrl_s + lead_s)
        self._last_estimate = estimate
        if estimate is None or not estimate.healthy:
            return self._hover(estimate)
        if self._unhealthy:
            self._unhealthy = False
            self.log.log("info", "estimator healthy again: resuming control", self._log_ns())
        ref = np.asarray(self.reference.window(t_mission, self.config.ts_s, self.config.horizon))
        host_before = self.clock.monotonic_s()
        result = self.controller.step(t_mission, estimate.state, ref, self._rotor_limits_at(t_mission))
        step_s = self.clock.monotonic_s() - host_before
        overrun = not self.config.lockstep and step_s > self.config.period_s
        command = self._shifted_command(mode) if overrun else command_from_result(mode, result, self.params)
        self._plan = (result, self._tick)
        if self.phase is Phase.FLYING:  # the hand-back's few steps are not part of the mission
            self.record.add_step(t_mission, estimate, ref[0], result, step_s * 1e3, overrun)
            self._check_safety("overrun" if overrun else "ok")
        self.log.step(self._log_ns(), estimate, ref, result, self.config.ts_s, command)
        return command

    def _command_latency_s(self) -> float:
        """Sent → applied on the vehicle, as the estimator learned it (0 if it does not know)."""
        latency = getattr(self.estimator, "command_latency_s", 0.0)
        return min(max(float(latency), 0.0), self.config.period_s) if math.isfinite(latency) else 0.0

    def _expected_step_s(self) -> float:
        recent = self.record.solve_ms[-10:]
        if not recent:
            return 0.0
        return min(float(np.median(recent)) * 1e-3, self.config.period_s)

    def _check_safety(self, kind: str) -> None:
        """Give the vehicle back when this loop cannot fly it: late, blind, or off track.

        Every flying tick is "ok", "overrun", "skipped" (a period missed entirely) or "hover" (a
        bad estimate). More than ``max_overrun_fraction`` bad ticks in the last
        ``overrun_window`` means the vehicle flies stale or open-loop commands; a position error
        beyond ``max_tracking_error_m`` means it is not where it should be. Either way its own
        autopilot (AUTO.LOITER) does better, so the loop hands back.
        """
        cfg = self.config
        self._recent = [*self._recent, kind][-cfg.overrun_window:]
        bad = [k for k in self._recent if k != "ok"]
        seen = len(self._recent)
        if seen >= cfg.overrun_window // 2 and len(bad) > cfg.max_overrun_fraction * cfg.overrun_window:
            hover = bad.count("hover")
            late = len(bad) - hover
            steps = self.record.solve_ms[-seen:]
            median = f", median step {float(np.median(steps)):.0f} ms" if steps else ""
            reason = ExitReason.ESTIMATOR_UNHEALTHY if hover > late else ExitReason.DEADLINE_MISSED
            self._begin_handback(reason, f"{late} of the last {seen} periods of {cfg.period_s * 1e3:.0f} ms "
                                 f"were late and {hover} flew on a bad estimate{median}")
        elif kind != "hover" and self.record.last_error_m > cfg.max_tracking_error_m:
            self._begin_handback(ExitReason.TRACKING_LOST,
                                 f"position error {self.record.last_error_m:.2f} m exceeds "
                                 f"{cfg.max_tracking_error_m:g} m")

    def _hover(self, estimate: Estimate | None) -> VehicleCommand:
        """Hover on a bad estimate; if it lasts, hand the vehicle back to its own autopilot.

        A hover command holds thrust, not position: a vehicle moving when the estimate went bad
        keeps moving. So after ``unhealthy_handback_s`` the loop requests AUTO.LOITER (or LAND).
        """
        self.record.hover_steps += 1
        why = "no estimate" if estimate is None else (estimate.reason or "unhealthy")
        if not self._unhealthy:
            self._unhealthy = True
            self._unhealthy_since_s = self._t_ctrl_s
            self.record.estimator_alarms += 1
            self.log.log("warning", f"estimator unhealthy ({why}): hover setpoint", self._log_ns())
        elif (self.phase is Phase.FLYING
              and self._t_ctrl_s - self._unhealthy_since_s >= self.config.unhealthy_handback_s):
            self._begin_handback(ExitReason.ESTIMATOR_UNHEALTHY,
                                 f"estimator unhealthy for {self._t_ctrl_s - self._unhealthy_since_s:.1f} s "
                                 f"({why})")
        if self.phase is Phase.FLYING:
            self._check_safety("hover")
        return hover_command(self.config.output, self.params)

    def _shifted_command(self, mode: OutputMode) -> VehicleCommand:
        """After an overrun: the previous plan's input for this tick (held when it has none)."""
        if self._plan is None:
            return self._last_command or hover_command(mode, self.params)
        result, tick = self._plan
        j = max(1, self._tick - tick)
        pred = result.predicted_states
        next_state = pred[min(j + 1, len(pred) - 1)] if pred is not None and len(pred) > 1 else None
        omega = result.omega_rad_s
        plan = result.omega_plan_rad_s
        if plan is not None and len(plan) > 0:
            omega = np.asarray(plan[min(j, len(plan) - 1)], dtype=float)
        return command_from_plan(mode, omega, self.params, next_state, kind="shifted")

    def _input_for_estimator(self, command: VehicleCommand) -> np.ndarray:
        """The rotor speeds the process model should apply from now on.

        On the ground (disarmed or reported landed) the ground carries whatever the rotors do not:
        the EKF's model has no ground contact, so less than hover thrust there is fed as hover.
        The landed state comes at 1 Hz and lags the take-off by up to a second: once the estimate
        is ``LIFTOFF_HEIGHT_M`` above the ground (its height while disarmed) the vehicle is in
        the air and gets the real input (feeding hover thrust there while the controller brakes
        the climb made the EKF gate every attitude sample).
        """
        on_ground = not self.vehicle.armed or (bool(self.vehicle.landed) and not self._airborne())
        substitute = on_ground and command.thrust_n < self.params.hover_thrust_n
        declare = getattr(self.estimator, "set_ground_contact", None)
        if declare is not None:  # the vehicle's reported rotor speeds are not the input then
            declare(substitute)
        if substitute:
            return np.full(4, self.params.hover_omega_rad_s)
        return command.omega_rad_s

    def _airborne(self) -> bool:
        """The latest healthy estimate is clearly above the ground (unknown ground: False)."""
        est, ground = self._last_estimate, self._ground_z_m
        if est is None or ground is None or not est.healthy:
            return False
        return bool(est.state[Z] > ground + LIFTOFF_HEIGHT_M)
