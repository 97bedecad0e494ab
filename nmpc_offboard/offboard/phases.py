"""The offboard loop's phase machine: preflight, the handshake with COMMAND_ACK retries, flying,
the vehicle leaving our mode, and the hand-back.

:class:`PhaseMachine` owns the phase, its timers, the commands it submits (to a
:class:`~nmpc_offboard.mavlink.commands.CommandTracker`, which the loop sends from and feeds the
acknowledgements to) and how the run ends. The autopilot's modes come from an
:class:`~nmpc_offboard.offboard.autopilot.AutopilotProfile`. Each method that may change the
phase returns the phase entered (None: none, or the run ended quietly), so the loop can do what
entering a phase means outside the machine: reset the controller, log, show the status line.
"""

from __future__ import annotations

from nmpc_offboard.mavlink.commands import (
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    Command,
    CommandState,
    CommandTracker,
)
from nmpc_offboard.mavlink.vehicle import VehicleStatus
from nmpc_offboard.offboard.autopilot import AutopilotProfile, ModeRequest
from nmpc_offboard.offboard.config import ExitReason, OffboardConfig, Phase
from nmpc_offboard.offboard.report import quoted

# The phases in which this loop has asked the vehicle to obey it: a hand-back is owed.
_TOOK_CONTROL = (Phase.REQUEST_OFFBOARD, Phase.ARMING, Phase.FLYING)


class PhaseMachine:
    """The phases of one run (:class:`~nmpc_offboard.offboard.config.Phase`).

    Parameters
    ----------
    config : ``arm`` (the loop does the handshake, else a pilot does), the preflight times,
        ``duration_s`` and ``handback``.
    profile : the autopilot's modes.
    commands : where the handshake's commands are submitted.
    """

    def __init__(self, config: OffboardConfig, profile: AutopilotProfile, commands: CommandTracker):
        self.config = config
        self.profile = profile
        self.commands = commands
        self.phase = Phase.WAIT_VEHICLE
        self.duration_s = config.duration_s  # the mission's, plus the take-off once placed
        self.phase_t_s = 0.0  # control time the phase began
        self.flight_t_s: float | None = None  # control time FLYING began
        self.exit: ExitReason | None = None
        self.message = ""
        self._stop: ExitReason | None = None
        self._submitted: dict[int, Command] = {}
        self._handback_cmd: Command | None = None
        self._fly_mode_seen = False  # FLYING: a HEARTBEAT showed our mode and armed
        self._other_mode_beats = 0
        self._arm_retry_at_s: float | None = None  # a refused arming is sent again then
        self._arm_attempts = 1
        self.detail = ""  # what the handshake waits for, for the status line ("" none)

    @property
    def awaits_estimate(self) -> bool:
        """Preflight ends once the estimator has an estimate."""
        return self.phase is Phase.PREFLIGHT

    @property
    def owns_flight(self) -> bool:
        """Whether the controller flies the vehicle now: flying, or handing back after a flight
        began (a hand-back before it, e.g. a stop while arming, has nothing of ours to fly)."""
        return self.phase is Phase.FLYING or (self.phase is Phase.HANDBACK and self.flight_t_s is not None)

    @property
    def mission_s(self) -> float:
        """Control time of the mission's start (0 before the flight)."""
        return self.flight_t_s or 0.0

    def flown_s(self, t_s: float) -> float:
        """Mission time flown by control time ``t_s`` (0 before the flight)."""
        return 0.0 if self.flight_t_s is None else t_s - self.flight_t_s

    def enter(self, phase: Phase, t_s: float, vehicle: VehicleStatus) -> Phase:
        """Begin ``phase`` at control time ``t_s``; FLYING also starts the mission and the watch
        on the vehicle's mode."""
        self.phase = phase
        self.phase_t_s = t_s
        self.detail = ""
        if phase is Phase.FLYING:
            self.flight_t_s = t_s
            self._fly_mode_seen = self.profile.in_fly_mode(vehicle)
            self._other_mode_beats = 0
        return phase

    def restart_timer(self, t_s: float) -> None:
        """The control clock switched from host to vehicle time: the phase began at ``t_s``."""
        self.phase_t_s = t_s

    def request_stop(self, reason: ExitReason) -> None:
        """Hand back at the next tick (safe to call from a signal handler)."""
        if self._stop is None:
            self._stop = reason

    def honour_stop(self, t_s: float, vehicle: VehicleStatus) -> Phase | None:
        """Hand back now if a stop was requested (and the run is not already ending)."""
        if self._stop is None or self.phase in (Phase.HANDBACK, Phase.DONE):
            return None
        return self.begin_handback(self._stop, "stop requested", t_s, vehicle)

    def advance(self, t_s: float, vehicle: VehicleStatus, estimate_ready: bool) -> Phase | None:
        """One tick of the machine at control time ``t_s``; ``estimate_ready`` in preflight."""
        phase = self.phase
        if phase is Phase.PREFLIGHT:
            return self._preflight(t_s, vehicle, estimate_ready)
        if phase is Phase.REQUEST_OFFBOARD:
            entered = self._await_command(MAV_CMD_DO_SET_MODE, self.profile.in_fly_mode(vehicle),
                                          Phase.ARMING, t_s, vehicle)
            if entered is Phase.ARMING:
                self._submit("arm", MAV_CMD_COMPONENT_ARM_DISARM, (1.0,))
            return entered
        if phase is Phase.ARMING:
            if self._retry_arming(t_s, vehicle):
                return None
            return self._await_command(MAV_CMD_COMPONENT_ARM_DISARM, vehicle.armed, Phase.FLYING,
                                       t_s, vehicle)
        if phase is Phase.WAIT_PILOT:
            if vehicle.armed and self.profile.in_fly_mode(vehicle):
                return self.enter(Phase.FLYING, t_s, vehicle)
        elif phase is Phase.FLYING:
            flown_s = t_s - (self.flight_t_s or t_s)
            if self.duration_s is not None and flown_s >= self.duration_s - 1e-6:
                return self.begin_handback(ExitReason.COMPLETED, "mission complete", t_s, vehicle)
        elif phase is Phase.HANDBACK:
            return self._handback(t_s, vehicle)
        return None

    def _preflight(self, t_s: float, vehicle: VehicleStatus, ready: bool) -> Phase | None:
        waited_s = t_s - self.phase_t_s
        if ready and waited_s >= self.config.preflight_stream_s:
            if not self.config.arm:
                return self.enter(Phase.WAIT_PILOT, t_s, vehicle)
            self._submit_mode(self.profile.fly, vehicle, f"set mode {self.profile.fly.name}")
            return self.enter(Phase.REQUEST_OFFBOARD, t_s, vehicle)
        if not ready and waited_s >= self.config.preflight_timeout_s:
            self.finish(ExitReason.NO_TELEMETRY,
                        f"no usable attitude/position telemetry from system {vehicle.system_id} "
                        f"within {self.config.preflight_timeout_s:g} s")
        return None

    def _retry_arming(self, t_s: float, vehicle: VehicleStatus) -> bool:
        """A refused arming, on an autopilot that refuses it while its pre-arm checks fail:
        arm again every ``arm_retry_s`` until ``arm_timeout_s`` after arming began, the
        vehicle's reason in :attr:`detail` meanwhile, then the handshake fails quoting it. True
        when this decided the tick (retrying, or failed for good); False once armed, accepted,
        still pending or unanswered (:meth:`_await_command` decides)."""
        cmd = self._submitted[MAV_CMD_COMPONENT_ARM_DISARM]
        refused = cmd.state is CommandState.REJECTED or (cmd.state is CommandState.TIMED_OUT
                                                         and cmd.last_result is not None)
        if not (self.profile.retries_arming and refused and not vehicle.armed):
            return False
        said = vehicle.last_statustext
        if t_s - self.phase_t_s >= self.config.arm_timeout_s:
            self.finish(ExitReason.HANDSHAKE_FAILED,
                        f"vehicle refused arming for {self.config.arm_timeout_s:g} s "
                        f"({self._arm_attempts} tries, last {cmd.result_name})"
                        + (f"; vehicle says: {quoted(said)}" if said else ""))
            return True
        if self._arm_retry_at_s is None:
            self._arm_retry_at_s = t_s + self.config.arm_retry_s
            self.detail = (f"arming refused ({cmd.result_name}"
                           + (f": {quoted(said)}" if said else "")
                           + f"), retrying until {self.config.arm_timeout_s:g} s")
        if t_s >= self._arm_retry_at_s:
            self._arm_retry_at_s = None
            self._arm_attempts += 1
            self._submit(f"arm (try {self._arm_attempts})", MAV_CMD_COMPONENT_ARM_DISARM, (1.0,))
        return True

    def _await_command(self, command_id: int, confirmed: bool, next_phase: Phase, t_s: float,
                       vehicle: VehicleStatus) -> Phase | None:
        pending = self.commands.pending(command_id)
        cmd = self._submitted[command_id]
        if confirmed or cmd.state is CommandState.ACCEPTED:
            self.commands.cancel(command_id)
            return self.enter(next_phase, t_s, vehicle)
        if pending is None:
            said = vehicle.last_statustext  # the vehicle's own reason, where it gave one
            self.finish(ExitReason.HANDSHAKE_FAILED, f"vehicle did not accept {cmd.name}: "
                        f"{cmd.result_name} after {cmd.attempts} attempt(s)"
                        + (f"; vehicle says: {quoted(said)}" if said else ""))
        return None

    def finish(self, reason: ExitReason, message: str) -> None:
        """End the run at once (nothing more is sent)."""
        self.exit = reason
        self.message = message
        self.phase = Phase.DONE

    def begin_handback(self, reason: ExitReason, why: str, t_s: float,
                       vehicle: VehicleStatus) -> Phase | None:
        """End the run with ``reason``: ask for the hand-back mode if this loop took control (or
        the vehicle is in our mode), else end at once."""
        took_control = self.phase in _TOOK_CONTROL
        self.exit = reason
        self.message = why
        if not (took_control or self.profile.in_fly_mode(vehicle)):
            self.phase = Phase.DONE
            return None
        target = self.profile.handback[self.config.handback]
        self._handback_cmd = self._submit_mode(target, vehicle, f"hand back ({target.name})")
        self.message = f"{why}; requested {target.name}"
        return self.enter(Phase.HANDBACK, t_s, vehicle)

    def _handback(self, t_s: float, vehicle: VehicleStatus) -> Phase | None:
        cmd = self._handback_cmd
        if cmd is None or cmd.state is CommandState.ACCEPTED:
            return self.enter(Phase.DONE, t_s, vehicle)
        if cmd.attempts > 0 and not self.profile.in_fly_mode(vehicle):
            self.message += f" (vehicle now in {self.profile.mode_name(vehicle)})"
            return self.enter(Phase.DONE, t_s, vehicle)
        if cmd.done:
            self.message += (f" (hand-back not acknowledged: {cmd.result_name}; vehicle still in "
                             f"{self.profile.fly.name})")
            return self.enter(Phase.DONE, t_s, vehicle)
        return None

    def on_heartbeat(self, vehicle: VehicleStatus) -> None:
        """While flying, a vehicle out of our mode or disarmed ends the run (two such beats
        before it was first seen in our mode: the mode switch may still be on its way)."""
        if self.phase is not Phase.FLYING:
            return
        if self.profile.in_fly_mode(vehicle) and vehicle.armed:
            self._fly_mode_seen = True
            self._other_mode_beats = 0
            return
        self._other_mode_beats += 1
        if self._fly_mode_seen or self._other_mode_beats >= 2:
            state = "disarmed" if not vehicle.armed else f"mode {self.profile.mode_name(vehicle)}"
            said = vehicle.last_statustext
            text = f"; vehicle says: {quoted(said)}" if said else ""
            self.finish(ExitReason.LEFT_OFFBOARD,
                        f"vehicle left {self.profile.fly.name} ({state}); stopped commanding{text}")

    def _submit(self, name: str, command_id: int, params: tuple[float, ...]) -> Command:
        cmd = self.commands.submit(name, command_id, params)
        self._submitted[command_id] = cmd
        return cmd

    def _submit_mode(self, request: ModeRequest, vehicle: VehicleStatus, name: str) -> Command:
        return self._submit(name, MAV_CMD_DO_SET_MODE, self.profile.set_mode_params(request, vehicle.armed))

