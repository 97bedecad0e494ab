"""The offboard loop: telemetry → estimator → reference → controller → setpoint, over MAVLink.

This is where I/O meets numerics (STYLE.md), so everything is injected: the :class:`Link`
(datagrams in and out, with a receive timeout), the :class:`Wire` (the MAVLink codec's view
the loop needs: decode, heartbeat, commands, setpoints), the estimator
(:class:`~nmpc_offboard.offboard.telemetry.StateEstimator`), the controller
(:class:`~nmpc_offboard.control.interface.Controller`), the reference, the recorder
(``flight_logs.Recorder``) and the :class:`Clock`. Tests drive it with fakes.

One :meth:`OffboardLoop.run` goes through the phases of :class:`Phase`:

1. wait for the vehicle's HEARTBEAT (timeout → :class:`~nmpc_offboard.errors.LinkError`
   naming the address), ask for the telemetry with MAV_CMD_SET_MESSAGE_INTERVAL;
2. stream idle setpoints (PX4 accepts OFFBOARD only while a stream is alive) until the
   estimator has an estimate; with ``arm`` then MAV_CMD_DO_SET_MODE OFFBOARD (main 6) and
   MAV_CMD_COMPONENT_ARM_DISARM, each with COMMAND_ACK handling and retries, never blocking the
   stream; without ``arm`` wait until someone else (a GCS) arms and switches to OFFBOARD;
3. fly: each period the estimate, the reference window and one controller step give the
   command in the chosen :class:`~nmpc_offboard.control.output.OutputMode`; an overrun (the step
   took longer than the period, real time only) is counted and the previous plan's next input
   is sent instead; an unhealthy estimator gives a hover command; the vehicle leaving OFFBOARD
   ends the flight;
4. hand back (at the end of the mission or on :meth:`OffboardLoop.request_stop`, i.e. SIGINT
   or SIGTERM): request AUTO.LOITER (or AUTO.LAND) and stop.

Safety: more than ``max_overrun_fraction`` of the last ``overrun_window`` steps overrunning,
or a position error beyond ``max_tracking_error_m``, hands the vehicle back as well (the run
then ends as a failure). No telemetry for ``telemetry_timeout_s`` ends the run at once: the
loop stops commanding (the vehicle's offboard-loss failsafe takes over), reports ``link_lost``.

In ``lockstep`` the vehicle advances one period per setpoint (PX4 lockstep SITL): a tick
happens when the telemetry of the next period has arrived, and the control time is the
vehicle's clock. Otherwise ticks follow the host's monotonic clock.

The loop is split by job into mixins of :class:`OffboardLoop`, each a module of its own:
:mod:`~nmpc_offboard.offboard.link` (frames in and out), :mod:`~nmpc_offboard.offboard.clock`
(waiting for ticks, the control clock), :mod:`~nmpc_offboard.offboard.phases` (the phase
machine and the handshake), :mod:`~nmpc_offboard.offboard.command` (the command of a tick and
its safety checks), :mod:`~nmpc_offboard.offboard.faults` (motor faults) and
:mod:`~nmpc_offboard.offboard.report` (summary, status line, counters). Mixins rather than
collaborator objects because the pieces share one run's mutable state and call each other in
cycles (see :mod:`nmpc_offboard.offboard.link`); the state is all created here, in
:meth:`OffboardLoop.__init__`, and the run's top level (:meth:`OffboardLoop.run`, one tick in
``_on_tick``) stays here.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from typing import Any

from nmpc_offboard.control.interface import Controller, ControlResult
from nmpc_offboard.control.output import OutputMode, VehicleCommand
from nmpc_offboard.estimation.motor_health import MotorHealth
from nmpc_offboard.mavlink.commands import Command, CommandTracker
from nmpc_offboard.mavlink.vehicle import VehicleStatus
from nmpc_offboard.offboard.clock import CATCH_UP_DATAGRAMS as CATCH_UP_DATAGRAMS
from nmpc_offboard.offboard.clock import MAX_VEHICLE_TIME_LEAD_S as MAX_VEHICLE_TIME_LEAD_S
from nmpc_offboard.offboard.clock import ClockMixin
from nmpc_offboard.offboard.command import LIFTOFF_HEIGHT_M as LIFTOFF_HEIGHT_M
from nmpc_offboard.offboard.command import CommandMixin
from nmpc_offboard.offboard.config import (
    LOCKSTEP_MARKERS,
    Clock,
    ExitReason,
    Link,
    OffboardConfig,
    Phase,
    Wire,
)
from nmpc_offboard.offboard.faults import MotorFaultMixin
from nmpc_offboard.offboard.flightrecord import FlightRecord, TickRecorder
from nmpc_offboard.offboard.link import LinkMixin
from nmpc_offboard.offboard.phases import PhaseMixin
from nmpc_offboard.offboard.report import REJECTED_FRAME_COUNTERS as REJECTED_FRAME_COUNTERS
from nmpc_offboard.offboard.report import ReportMixin
from nmpc_offboard.offboard.report import quoted as quoted
from nmpc_offboard.offboard.telemetry import Estimate, StateEstimator
from nmpc_offboard.params import VehicleParams


class OffboardLoop(LinkMixin, ClockMixin, PhaseMixin, CommandMixin, MotorFaultMixin, ReportMixin):
    """One offboard flight; see the module docstring for the phases."""

    def __init__(self, config: OffboardConfig, link: Link, wire: Wire, estimator: StateEstimator,
                 controller: Controller, reference: Any, params: VehicleParams, recorder: Any,
                 clock: Clock, on_status: Callable[[str], None] | None = None,
                 address: str = "the link", on_warning: Callable[[str], None] | None = None):
        self.config = config
        self.address = address
        self.link = link
        self.wire = wire
        self.estimator = estimator
        self.controller = controller
        self.reference = reference
        self.params = params
        self.clock = clock
        self.on_status = on_status
        self.on_warning = on_warning  # once per problem that does not stop the flight (the log)
        self._log_error: str | None = None
        self.vehicle = VehicleStatus()
        self.commands = CommandTracker(config.command_timeout_s, config.command_retries)
        self.record = FlightRecord(params)
        # Lockstep: the tick's records are written once its setpoint is out (see _on_tick).
        self.log = TickRecorder(recorder, defer=config.lockstep)
        self.phase = Phase.WAIT_VEHICLE
        self.target_system = config.target_system
        self._stop_reason: ExitReason | None = None
        self._exit: ExitReason | None = None
        self._message = ""
        self._host_start_s = clock.monotonic_s()
        self._heard_host_s: float | None = None  # when the vehicle's first HEARTBEAT came
        self._last_rx_host_s = self._host_start_s
        self._faults_reported: list[dict[str, Any]] = []  # declared faults, once active
        self._detected_reported: list[dict[str, Any]] = []  # faults detected from telemetry
        self._detected_rad_s: dict[int, float] = {}  # rotor → the maximum speed it was seen to keep
        detect = config.detect_motor_faults and config.output is OutputMode.ROTORS
        self.motor_health = MotorHealth(params.omega_max) if detect else None
        self._pending_rx: deque[tuple[bytes, list[Any]]] = deque()  # decoded stream frames not yet taken
        self._clock_offset_s: float | None = None  # min(host − vehicle) over telemetry
        self._marker_t: dict[str, float] = {}
        self._t_ctrl_s = 0.0
        self._t_flight_s: float | None = None
        self._phase_t_s = 0.0
        self._last_heartbeat_s = -math.inf
        self._last_status_host_s = -math.inf
        self._plan: tuple[ControlResult, int] | None = None
        self._tick = 0
        self._offboard_seen = False
        self._non_offboard_beats = 0
        self._unhealthy = False
        self._unhealthy_since_s = 0.0
        self._last_command: VehicleCommand | None = None
        self._submitted: dict[int, Command] = {}
        self._stalled = False
        self._recent: list[str] = []  # last ticks in flight: "ok", "overrun", "skipped", "hover"
        self._last_progress_host_s = -math.inf  # lockstep: host time the vehicle last stepped
        self._last_tick_host_s = -math.inf
        self._handback_cmd: Command | None = None
        self._last_estimate: Estimate | None = None
        self._ground_z_m: float | None = None  # estimated z while disarmed: the ground
        self._resend: tuple[VehicleCommand, int] | None = None  # (setpoint, its time_boot_ms)
        self._setpoint_sent_host_s = math.inf  # lockstep: when the step's setpoint last went out
        self._resends_left = 0
        self._next_resend_host_s = math.inf
        if config.lockstep and config.output is not OutputMode.ROTORS and hasattr(estimator, "use_reports"):
            # Each setpoint applies exactly at its step. In the rotors mode the vehicle's reports
            # are still used: they equal the commands exactly while every rotor follows, and they
            # are the truth when one saturates below its command (a degraded motor): fed the
            # command instead, the EKF gates the attitude out for half a second (measured).
            estimator.use_reports = False

    # ---- public --------------------------------------------------------------------------------
    def request_stop(self, reason: ExitReason = ExitReason.INTERRUPTED) -> None:
        """Ask the loop to hand back and end (safe to call from a signal handler)."""
        if self._stop_reason is None:
            self._stop_reason = reason

    def run(self) -> dict:
        """Fly; returns the summary (see :meth:`FlightRecord.summary`). Raises LinkError when no
        vehicle is heard."""
        try:
            return self._run()
        finally:  # deferred records (lockstep) are written whatever ends the run
            self.log.flush()

    def _run(self) -> dict:
        self._wait_for_vehicle()
        self._request_telemetry()
        if not self.config.lockstep:  # phase timers run on the control clock from here on
            self._t_ctrl_s = self._vehicle_now_s(self.clock.monotonic_s())
        self._enter(Phase.PREFLIGHT)
        while self.phase is not Phase.DONE:
            if not self._wait_tick():
                if self._stalled:
                    self._finish(ExitReason.VEHICLE_STALLED, self._stalled_message())
                else:
                    self._finish(ExitReason.LINK_LOST, self._link_lost_message())
                break
            self._on_tick()
        self._check_log()
        self._status(final=True)
        self.log.log("info" if self._exit and self._exit.ok else "error",
                     f"offboard run ended: {self._exit.value if self._exit else '?'}: {self._message}",
                     self._log_ns())
        return self.summary()

    # ---- the tick ------------------------------------------------------------------------------
    def _on_tick(self) -> None:
        t = self._t_ctrl_s
        if t - self._last_heartbeat_s >= 1.0:
            self._send(*self.wire.heartbeat())
            self._last_heartbeat_s = t
            self.log.link_stats(self._link_counters(), self._log_ns())
            self._check_log()
        if self._stop_reason is not None and self.phase not in (Phase.HANDBACK, Phase.DONE):
            self._begin_handback(self._stop_reason, "stop requested")
        self._advance_phase()
        if self.phase is Phase.DONE:
            return
        command = self._command_for_tick()
        self._send_setpoint(command, round(t * 1000.0))
        self._last_command = command
        # The vehicle applies the setpoint when it arrives: in real time that is after this
        # step's computation, not at the tick (a 10-30 ms error shows in the attitude
        # innovations); in lockstep it is exactly the tick.
        t_applied = t if self.config.lockstep else max(t, self._vehicle_now_s(self.clock.monotonic_s()))
        self.estimator.set_input(t_applied, self._input_for_estimator(command))
        if self.motor_health is not None:
            if self.phase is Phase.FLYING and self.vehicle.armed:
                self.motor_health.command(t_applied, command.omega_rad_s)
            else:
                self.motor_health.pause()
        self._send_due_commands()
        self._status()
        # Lockstep: the vehicle now computes its step; meanwhile this tick's records (the
        # frames received for it, its prediction and solver statistics, what was sent) are
        # built and queued for the writer (TickRecorder.defer), off the critical path.
        self.log.flush()


__all__ = ["LOCKSTEP_MARKERS", "Clock", "ExitReason", "Link", "OffboardConfig", "OffboardLoop", "Phase",
           "Wire"]
