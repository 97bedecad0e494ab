"""The offboard loop's phase machine: preflight, the OFFBOARD/arm handshake with COMMAND_ACK
retries, flying, the vehicle leaving OFFBOARD, and the hand-back to AUTO.LOITER/LAND.

A mixin of :class:`~nmpc_offboard.offboard.loop.OffboardLoop` (see :mod:`nmpc_offboard.offboard.link`
for why not a collaborator object): the safety checks, the receiver and the tick all begin a
hand-back or end the run, and entering a phase resets the controller and reports on the status
line. It holds no state: it reads and writes the loop's ``phase``, ``commands``, ``_submitted``,
``_handback_cmd``, ``_exit``, ``_message``, the phase and flight start times, the ground height
(``_ground_z_m``) and the OFFBOARD watch (``_offboard_seen``, ``_non_offboard_beats``).
"""

from __future__ import annotations

import math

from nmpc_offboard.mavlink.commands import (
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    Command,
    CommandState,
)
from nmpc_offboard.mavlink.modes import (
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    PX4_SUB_AUTO_LAND,
    PX4_SUB_AUTO_LOITER,
)
from nmpc_offboard.mavlink.vehicle import MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MAV_MODE_FLAG_SAFETY_ARMED
from nmpc_offboard.model import Z
from nmpc_offboard.offboard.config import ExitReason, Phase
from nmpc_offboard.offboard.report import quoted


class PhaseMixin:
    """The phases of one run (:class:`~nmpc_offboard.offboard.config.Phase`); no state of its own."""

    def _advance_phase(self) -> None:
        t = self._t_ctrl_s
        phase = self.phase
        if phase is Phase.PREFLIGHT:
            estimate = self.estimator.estimate(t)
            ready = estimate is not None
            if ready and not self.vehicle.armed and estimate.healthy and math.isfinite(estimate.state[Z]):
                self._ground_z_m = float(estimate.state[Z])
            if ready and t - self._phase_t_s >= self.config.preflight_stream_s:
                if self.config.arm:
                    self._submit_mode(PX4_MAIN_OFFBOARD, 0, "set mode OFFBOARD")
                    self._enter(Phase.REQUEST_OFFBOARD)
                else:
                    self._enter(Phase.WAIT_PILOT)
            elif not ready and t - self._phase_t_s >= self.config.preflight_timeout_s:
                self._finish(ExitReason.NO_TELEMETRY,
                             f"no usable attitude/position telemetry from system {self.target_system} "
                             f"within {self.config.preflight_timeout_s:g} s")
        elif phase is Phase.REQUEST_OFFBOARD:
            self._await_command(MAV_CMD_DO_SET_MODE, self.vehicle.in_offboard, Phase.ARMING)
            if self.phase is Phase.ARMING:
                self._submit("arm", MAV_CMD_COMPONENT_ARM_DISARM, (1.0,))
        elif phase is Phase.ARMING:
            self._await_command(MAV_CMD_COMPONENT_ARM_DISARM, self.vehicle.armed, Phase.FLYING)
        elif phase is Phase.WAIT_PILOT:
            if self.vehicle.armed and self.vehicle.in_offboard:
                self._enter(Phase.FLYING)
        elif phase is Phase.FLYING:
            flown_s = t - (self._t_flight_s or t)
            if self.config.duration_s is not None and flown_s >= self.config.duration_s - 1e-6:
                self._begin_handback(ExitReason.COMPLETED, "mission complete")
        elif phase is Phase.HANDBACK:
            self._advance_handback()

    def _await_command(self, command_id: int, confirmed: bool, next_phase: Phase) -> None:
        pending = self.commands.pending(command_id)
        cmd = self._submitted[command_id]
        if confirmed or cmd.state is CommandState.ACCEPTED:
            self.commands.cancel(command_id)
            self._enter(next_phase)
        elif pending is None:
            self._finish(ExitReason.HANDSHAKE_FAILED,
                         f"vehicle did not accept {cmd.name}: {cmd.result_name} after "
                         f"{cmd.attempts} attempt(s)")

    def _enter(self, phase: Phase) -> None:
        self.phase = phase
        self._phase_t_s = self._t_ctrl_s
        if phase is Phase.FLYING:
            self._t_flight_s = self._t_ctrl_s
            self.record.flight_start_vehicle_s = self._t_ctrl_s
            self._offboard_seen = self.vehicle.in_offboard
            self._non_offboard_beats = 0
            self.controller.reset()
        self.log.log("info", f"phase: {phase.value}", self._log_ns())
        self._status(final=True)

    def _finish(self, reason: ExitReason, message: str) -> None:
        self._exit = reason
        self._message = message
        self.phase = Phase.DONE

    def _begin_handback(self, reason: ExitReason, why: str) -> None:
        took_control = self.phase in (Phase.REQUEST_OFFBOARD, Phase.ARMING, Phase.FLYING)
        self._exit = reason
        self._message = why
        if not (took_control or self.vehicle.in_offboard):
            self.phase = Phase.DONE
            return
        sub = PX4_SUB_AUTO_LOITER if self.config.handback == "loiter" else PX4_SUB_AUTO_LAND
        target = f"AUTO.{self.config.handback.upper()}"
        self._handback_cmd = self._submit_mode(PX4_MAIN_AUTO, sub, f"hand back ({target})")
        self._message = f"{why}; requested {target}"
        self._enter(Phase.HANDBACK)

    def _advance_handback(self) -> None:
        cmd = self._handback_cmd
        if cmd is None or cmd.state is CommandState.ACCEPTED:
            self._enter(Phase.DONE)
        elif cmd.attempts > 0 and not self.vehicle.in_offboard:
            self._message += f" (vehicle now in {self.vehicle.mode_name})"
            self._enter(Phase.DONE)
        elif cmd.done:
            self._message += f" (hand-back not acknowledged: {cmd.result_name}; vehicle still in OFFBOARD)"
            self._enter(Phase.DONE)

    def _on_vehicle_heartbeat(self) -> None:
        if self.phase is not Phase.FLYING:
            return
        if self.vehicle.in_offboard and self.vehicle.armed:
            self._offboard_seen = True
            self._non_offboard_beats = 0
            return
        self._non_offboard_beats += 1
        if self._offboard_seen or self._non_offboard_beats >= 2:
            state = "disarmed" if not self.vehicle.armed else f"mode {self.vehicle.mode_name}"
            said = self.vehicle.last_statustext
            text = f"; vehicle says: {quoted(said)}" if said else ""
            self._finish(ExitReason.LEFT_OFFBOARD,
                         f"vehicle left OFFBOARD ({state}); stopped commanding{text}")

    def _submit(self, name: str, command_id: int, params: tuple[float, ...]) -> Command:
        cmd = self.commands.submit(name, command_id, params)
        self._submitted[command_id] = cmd
        return cmd

    def _submit_mode(self, main: int, sub: int, name: str) -> Command:
        base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MAV_MODE_FLAG_SAFETY_ARMED if self.vehicle.armed else 0)
        return self._submit(name, MAV_CMD_DO_SET_MODE, (float(base), float(main), float(sub)))
