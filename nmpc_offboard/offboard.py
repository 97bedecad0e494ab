"""The offboard loop: telemetry → estimator → reference → controller → setpoint, over MAVLink.

This is where I/O meets numerics (STYLE.md), so everything is injected: the :class:`Link`
(datagrams in and out, with a receive timeout), the :class:`Wire` (the MAVLink codec's view
the loop needs: decode, heartbeat, commands, setpoints), the estimator
(:class:`~nmpc_offboard.telemetry.StateEstimator`), the controller
(:class:`~nmpc_offboard.control.Controller`), the reference, the recorder
(``flight_logs.Recorder``) and the :class:`Clock`. Tests drive it with fakes.

One :meth:`OffboardLoop.run` goes through the phases of :class:`Phase`:

1. wait for the vehicle's HEARTBEAT (timeout → :class:`~nmpc_offboard.errors.LinkError`
   naming the address), ask for the telemetry with MAV_CMD_SET_MESSAGE_INTERVAL;
2. stream idle setpoints (PX4 accepts OFFBOARD only while a stream is alive) until the
   estimator has an estimate; with ``arm`` then MAV_CMD_DO_SET_MODE OFFBOARD (main 6) and
   MAV_CMD_COMPONENT_ARM_DISARM, each with COMMAND_ACK handling and retries, never blocking the
   stream; without ``arm`` wait until someone else (a GCS) arms and switches to OFFBOARD;
3. fly: each period the estimate, the reference window and one controller step give the
   command in the chosen :class:`~nmpc_offboard.output.OutputMode`; an overrun (the step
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
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from nmpc_offboard.commands import (
    MAV_CMD_COMPONENT_ARM_DISARM,
    MAV_CMD_DO_SET_MODE,
    MAV_CMD_SET_MESSAGE_INTERVAL,
    Command,
    CommandState,
    CommandTracker,
)
from nmpc_offboard.control import Controller, ControlResult
from nmpc_offboard.errors import LinkError
from nmpc_offboard.flightrecord import FlightRecord, TickRecorder
from nmpc_offboard.model import Z
from nmpc_offboard.motor_health import MotorHealth, RotorDetection
from nmpc_offboard.offboard_config import (
    LOCKSTEP_MARKERS,
    Clock,
    ExitReason,
    Link,
    OffboardConfig,
    Phase,
    Wire,
)
from nmpc_offboard.output import Command as VehicleCommand
from nmpc_offboard.output import (
    OutputMode,
    command_from_plan,
    command_from_result,
    hover_command,
    idle_command,
)
from nmpc_offboard.params import VehicleParams
from nmpc_offboard.rotor_faults import describe_consequences, fault_consequences, faulted_params
from nmpc_offboard.telemetry import (
    MSG_ID,
    UNUSED_FAST_STREAMS,
    Estimate,
    StateEstimator,
    applied_rotor_speeds,
    vehicle_time_s,
)
from nmpc_offboard.vehicle import (
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_MODE_FLAG_SAFETY_ARMED,
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    PX4_SUB_LAND,
    PX4_SUB_LOITER,
    VehicleStatus,
    is_vehicle_heartbeat,
)

# A vehicle timestamp further ahead of the vehicle clock as we know it is not believed (in
# lockstep, plus two periods: the vehicle may be one step ahead of the control time). Leads of a
# few tenths of a second already push the control time past the telemetry (stale estimate).
MAX_VEHICLE_TIME_LEAD_S = 0.25
# Datagrams taken at most from the socket before the link is called lost (see _catch_up): more
# than a second of the vehicle's telemetry and a 500/s flood together.
CATCH_UP_DATAGRAMS = 2000
# Estimated height above the ground (as estimated while disarmed) from which the vehicle is in
# the air, whatever its 1 Hz landed state still says.
LIFTOFF_HEIGHT_M = 0.05
# The codec counters of frames refused on the way in (nmpc_offboard.codec.CodecStats).
REJECTED_FRAME_COUNTERS = ("bad_crc", "truncated", "unknown_ids", "rejected_unsigned",
                           "rejected_bad_signature", "rejected_replay")


def quoted(text: str, limit: int = 80) -> str:
    """Text from the wire, shown so it cannot pass for our own output: quoted, with control
    characters, backslashes and non-ASCII escaped (``ascii``), and cut to ``limit`` characters."""
    return ascii(str(text)[:limit])


class OffboardLoop:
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

    def summary(self) -> dict:
        out = self.record.summary(self.controller_name)
        out.update({
            "output": self.config.output.value,
            "exit_reason": self._exit.value if self._exit else None,
            "ok": bool(self._exit and self._exit.ok),
            "message": self._message,
            "wall_s": self.clock.monotonic_s() - self._host_start_s,
            "sim_s": 0.0 if self._t_flight_s is None else self._t_ctrl_s - self._t_flight_s,
            "lockstep": self.config.lockstep,
            "rate_hz": 1.0 / self.config.period_s,
            "vehicle_mode": self.vehicle.mode_name,
            "motor_faults": sorted(self._faults_reported + self._detected_reported, key=lambda f: f["t_s"]),
            "fault_detection": self._fault_detection_summary(),
            "log_error": self._log_error,
        })
        return out

    def _fault_detection_summary(self) -> dict[str, Any]:
        mh = self.motor_health
        if mh is None:
            why = ("off (--no-fault-detection)" if not self.config.detect_motor_faults else
                   f"off (output {self.config.output.value}: the vehicle's own loops set the rotor speeds)")
            return {"enabled": False, "status": why}
        return {"enabled": True, "status": "on", "reports": mh.reports,
                "evidence_reports": mh.evidence_reports, "detections": len(mh.detections)}

    @property
    def controller_name(self) -> str:
        return str(getattr(self.controller, "name", type(self.controller).__name__))

    # ---- receiving -----------------------------------------------------------------------------
    def _receive(self, timeout_s: float) -> bool:
        """Take one datagram, or one frame of a stream (or time out); False on timeout.

        A stream chunk (TCP, serial) may hold several frames or part of one: its frames are
        queued and handed over one per call, each counted and logged as one ``/mavlink/rx``
        record. The loop then sees a stream exactly as a datagram link of one frame per
        datagram (what the stub sends), which is also how ``flight-log replay`` feeds the log
        back: a lockstep tick falls between the same two frames in both.
        """
        if self._pending_rx:
            data, messages = self._pending_rx.popleft()
        else:
            data = self.link.recv(max(0.0, timeout_s))
            if data is None:
                return False
            messages = self.wire.decode(data)
            if getattr(self.wire, "stream", False):
                if not messages:
                    return True  # bytes came, no whole frame yet
                self._pending_rx.extend((dm.frame, [dm]) for dm in messages[1:])
                data, messages = messages[0].frame, messages[:1]
        now = self.clock.monotonic_s()
        self.record.frames_rx += 1
        self.log.rx(data, messages, self._log_ns())
        vouched = False
        for dm in messages:
            if self.target_system is not None and dm.sysid != self.target_system:
                self.record.ignored_messages += 1
                continue
            self._last_rx_host_s = now
            self._dispatch(dm, now)
            vouched = vouched or dm.sysid == self.target_system
        if vouched:
            # Only a datagram that decoded into a valid (and, if keyed, signed) message of the
            # vehicle may move a listening link's peer; a stranger's datagram must not.
            confirm = getattr(self.link, "confirm_sender", None)
            if confirm is not None:
                confirm()
        return True

    def _dispatch(self, dm: Any, now_host_s: float) -> None:
        msg = dm.msg
        name = dm.name
        if name == "HEARTBEAT":
            if not is_vehicle_heartbeat(msg):
                return
            if self.target_system is None:
                self.target_system = dm.sysid
            self.vehicle.update(msg)
            self._on_vehicle_heartbeat()
            return
        if name == "COMMAND_ACK":
            cmd = self.commands.on_ack(msg, self._t_ctrl_s)
            if cmd is not None:
                self.log.log("info", f"{cmd.name}: {cmd.result_name}", self._log_ns())
            return
        if name in ("EXTENDED_SYS_STATE", "STATUSTEXT"):
            self.vehicle.update(msg)
            if name == "STATUSTEXT":
                self.log.log("info", f"vehicle: {quoted(self.vehicle.last_statustext)}", self._log_ns())
            return
        t_vehicle = vehicle_time_s(msg)
        if t_vehicle is not None and not self._plausible_vehicle_time(t_vehicle, now_host_s):
            self.record.ignored_messages += 1  # forged or corrupt: would move our clock for good
            return
        if t_vehicle is not None:
            offset = now_host_s - t_vehicle
            if self._clock_offset_s is None and not self.config.lockstep:
                # The control clock switches from host time to the vehicle's: restart the
                # preflight timer on it (no telemetry before, so nothing else was timed yet).
                self._phase_t_s = t_vehicle
                self._last_heartbeat_s = -math.inf
            if self._clock_offset_s is None or offset < self._clock_offset_s:
                self._clock_offset_s = offset
            if name in LOCKSTEP_MARKERS:
                if t_vehicle > self._marker_t.get(name, -math.inf):
                    self._last_progress_host_s = now_host_s
                self._marker_t[name] = max(self._marker_t.get(name, -math.inf), t_vehicle)
        if name == "ACTUATOR_OUTPUT_STATUS":
            self._check_rotors(msg)
        self.estimator.on_message(msg)

    def _rotor_limits_at(self, t_mission_s: float) -> VehicleParams | None:
        """The vehicle parameters with every declared motor fault due by ``t_mission_s`` and
        every detected one (None while there is none: the controller keeps its own). A newly
        active declared fault is reported once, with what has to be given up."""
        due = [f for f in self.config.motor_faults if f[0] <= t_mission_s]
        if not due and not self._detected_rad_s:
            return None
        params = faulted_params(self.params, due, self._detected_rad_s)
        for fault in due[len(self._faults_reported):]:
            consequences = fault_consequences(params)
            self._faults_reported.append({"t_s": fault[0], "rotor": fault[1], "fraction": fault[2],
                                          "source": "declared", **consequences})
            self.log.log("warning", f"motor fault declared: rotor {fault[1]} at {fault[2]:.0%} of "
                         f"Ω_max; {describe_consequences(consequences)}", self._log_ns())
        return params

    def _check_rotors(self, msg: Any) -> None:
        """Feed a rotor-speed report to the fault detector (flying, armed, rotors mode only)."""
        mh = self.motor_health
        if mh is None or self.phase is not Phase.FLYING or not self.vehicle.armed:
            return
        report = applied_rotor_speeds(msg, self.params)
        if report is None:
            return
        # Which command is in force is uncertain by the link latency (none in lockstep): the
        # learned latency plus half a period (jitter, a lost first copy of the setpoint). A
        # command still in force beyond that is no evidence either: the report equals it.
        lookback_s = 0.0 if self.config.lockstep else self._command_latency_s() + 0.5 * self.config.period_s
        for detection in mh.report(*report, lookback_s=lookback_s):
            self._on_rotor_detection(detection)

    def _on_rotor_detection(self, d: RotorDetection) -> None:
        """A rotor was found saturating below its maximum: from the next step on the controller
        gets the contracted bounds; the summary, the log and the status line say so."""
        self._detected_rad_s[d.rotor] = d.ceiling_rad_s
        t0 = self._t_flight_s or 0.0
        due = [f for f in self.config.motor_faults if f[0] <= self._t_ctrl_s - t0]
        consequences = fault_consequences(faulted_params(self.params, due, self._detected_rad_s))
        entry = {"t_s": d.t_s - t0, "rotor": d.rotor, "fraction": d.fraction, "source": "detected",
                 **d.as_dict(), "first_evidence_t_s": d.first_evidence_t_s - t0,
                 "delay_s": d.t_s - d.first_evidence_t_s, **consequences}
        self._detected_reported.append(entry)
        self.log.log("warning", f"motor fault detected: rotor {d.rotor} keeps {d.fraction:.1%} of Ω_max "
                     f"({d.ceiling_rad_s:.1f} rad/s) at t={entry['t_s']:.2f}s, after "
                     f"{entry['delay_s']:.2f} s of evidence; bounds re-contracted; "
                     f"{describe_consequences(consequences)}", self._log_ns())
        self._status(final=True)

    def _plausible_vehicle_time(self, t_vehicle_s: float, now_host_s: float) -> bool:
        """False for a timestamp more than MAX_VEHICLE_TIME_LEAD_S ahead of the vehicle clock as
        we know it (lockstep: the newest step marker or control time, plus two periods; else host
        time mapped by the clock offset). One such frame would otherwise move the control clock
        ahead for good (the offset is a running minimum; markers a running maximum)."""
        if self.config.lockstep:
            known = max(self._t_ctrl_s, *self._marker_t.values()) if self._marker_t else self._t_ctrl_s
            known += 2.0 * self.config.period_s
        elif self._clock_offset_s is None:
            return True
        else:
            known = self._vehicle_now_s(now_host_s)
        return t_vehicle_s <= known + MAX_VEHICLE_TIME_LEAD_S

    def _wait_for_vehicle(self) -> None:
        deadline = self._host_start_s + self.config.heartbeat_timeout_s
        while self.vehicle.heartbeats == 0:
            left = deadline - self.clock.monotonic_s()
            if left <= 0:
                who = "" if self.config.target_system is None else f" (system {self.config.target_system})"
                raise LinkError(
                    f"no HEARTBEAT from a vehicle{who} on {self.address} within "
                    f"{self.config.heartbeat_timeout_s:g} s; is it running and sending to this address?")
            self._receive(min(left, 0.2))
        self._last_rx_host_s = self.clock.monotonic_s()
        self.log.log("info", f"vehicle system {self.target_system} heard on {self.address}, "
                     f"mode {self.vehicle.mode_name}", self._log_ns())

    def _wait_tick(self) -> bool:
        """Receive until the next tick is due; False when the link is lost."""
        period = self.config.period_s
        if self.config.lockstep:
            return self._wait_lockstep(period)
        due = self._host_start_s + (self._tick + 1) * period
        now = self.clock.monotonic_s()
        if now > due + period:  # more than a whole period late: skip the missed ticks
            missed = int((now - self._host_start_s) / period) - self._tick
            self._tick += missed
            if self.phase is Phase.FLYING:
                self.record.skipped_ticks += missed
                self._recent.extend(["skipped"] * missed)
            due = self._host_start_s + (self._tick + 1) * period
        while True:
            now = self.clock.monotonic_s()
            if now - self._last_rx_host_s > self.config.telemetry_timeout_s and not self._catch_up():
                return False
            if now >= due:
                break
            self._resend_setpoint(now)
            self._receive(min(due - now, self._next_resend_host_s - now, 0.05))
        self._tick += 1
        self._t_ctrl_s = self._vehicle_now_s(self.clock.monotonic_s())
        return True

    def _wait_lockstep(self, period: float) -> bool:
        """Lockstep: wait for telemetry stamped at least one period after the last tick."""
        first = self._tick == 0
        target = self._t_ctrl_s + period - 1e-6
        settle_until: float | None = None
        while True:
            have = [self._marker_t.get(k, -math.inf) for k in LOCKSTEP_MARKERS]
            now = self.clock.monotonic_s()
            if first or min(have) >= target:
                break
            if now - self._last_rx_host_s > self.config.telemetry_timeout_s and not self._catch_up():
                return False
            stepped_s = max(self._last_progress_host_s, self._last_tick_host_s)
            # twice the link timeout: a vehicle that died is reported as a lost link first
            if now - stepped_s > 2.0 * self.config.telemetry_timeout_s:
                self._stalled = True  # heard (heartbeats) but not stepping
                return False
            if min(have) > self._t_ctrl_s:  # the vehicle advanced, but by less than a period
                settle_until = settle_until or now + self.config.lockstep_settle_s
                if now >= settle_until:
                    break
            self._receive(0.05)
        self._last_tick_host_s = self.clock.monotonic_s()
        have_t = min(self._marker_t.get(k, -math.inf) for k in LOCKSTEP_MARKERS)
        self._t_ctrl_s = max(self._t_ctrl_s, have_t) if math.isfinite(have_t) else self._t_ctrl_s
        self._tick += 1
        return True

    def _catch_up(self) -> bool:
        """Before calling the link lost, take what is waiting in the socket; True if the vehicle
        was heard in it.

        A process descheduled for most of a second (a loaded machine) wakes up with the silence
        over the timeout and the vehicle's telemetry of that second queued behind hostile or
        foreign datagrams: that is a late loop, not a lost link. At most ``CATCH_UP_DATAGRAMS``
        are taken (a flood must not hold the loop here)."""
        heard_s = self._last_rx_host_s
        for _ in range(CATCH_UP_DATAGRAMS):
            if not self._receive(0.0):
                return False
            if self._last_rx_host_s != heard_s:
                return True
        return False

    def _stalled_message(self) -> str:
        stalled_s = 2 * self.config.telemetry_timeout_s
        return (f"the lockstep vehicle (system {self.target_system} on {self.address}) stopped "
                f"advancing: no end-of-step SYSTEM_TIME for {stalled_s:g} s although "
                f"it is heard; are the setpoints rejected (check --signing-key on both sides) or is "
                f"it not in lockstep?")

    def _vehicle_now_s(self, host_s: float) -> float:
        if self._clock_offset_s is None:
            return host_s - self._host_start_s
        return host_s - self._clock_offset_s

    def _link_lost_message(self) -> str:
        silent = self.clock.monotonic_s() - self._last_rx_host_s
        return (f"link lost: nothing from system {self.target_system} on {self.address} "
                f"for {silent:.1f} s (timeout {self.config.telemetry_timeout_s:g} s); stopped "
                f"commanding, the vehicle's offboard-loss failsafe takes over")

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

    def _advance_phase(self) -> None:
        t = self._t_ctrl_s
        phase = self.phase
        if phase is Phase.PREFLIGHT:
            estimate = self.estimator.estimate(t)
            ready = estimate is not None
            if ready and not self.vehicle.armed and estimate.healthy and math.isfinite(estimate.x[Z]):
                self._ground_z_m = float(estimate.x[Z])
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
        sub = PX4_SUB_LOITER if self.config.handback == "loiter" else PX4_SUB_LAND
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

    # ---- commands to the vehicle ----------------------------------------------------------------
    def _submit(self, name: str, command_id: int, params: tuple[float, ...]) -> Command:
        cmd = self.commands.submit(name, command_id, params)
        self._submitted[command_id] = cmd
        return cmd

    def _submit_mode(self, main: int, sub: int, name: str) -> Command:
        base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MAV_MODE_FLAG_SAFETY_ARMED if self.vehicle.armed else 0)
        return self._submit(name, MAV_CMD_DO_SET_MODE, (float(base), float(main), float(sub)))

    def _request_telemetry(self) -> None:
        """Ask for the streams the loop uses; in lockstep also stop the 50 Hz ones it does not.

        A lockstep vehicle is a simulator on a link of its own: every frame on it costs both
        processes an encode, a decode and two log records per step (a third of the demo's wire
        traffic went to streams nobody read). A real vehicle's link may feed a ground station
        too, so there its other streams are left as they are.
        """
        interval_us = 1e6 / self.config.telemetry_rate_hz
        requests = [(name, interval_us) for name in ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED",
                                                      "ACTUATOR_OUTPUT_STATUS")]
        if self.config.lockstep:
            requests += [(name, -1.0) for name in UNUSED_FAST_STREAMS]  # -1: stop the stream
        for name, interval in requests:
            self._send(*self.wire.command_long(self.target_system or 1, self.config.target_component,
                                               MAV_CMD_SET_MESSAGE_INTERVAL,
                                               (float(MSG_ID[name]), interval), 0))
        self._send(*self.wire.command_long(self.target_system or 1, self.config.target_component,
                                           MAV_CMD_SET_MESSAGE_INTERVAL,
                                           (float(MSG_ID["EXTENDED_SYS_STATE"]), 1e6), 0))

    def _send_due_commands(self) -> None:
        for cmd in self.commands.due(self._t_ctrl_s):
            self._send(*self.wire.command_long(self.target_system or 1, self.config.target_component,
                                               cmd.command, cmd.params, cmd.attempts - 1))

    def _send_setpoint(self, command: VehicleCommand, time_boot_ms: int) -> None:
        """Send the period's setpoint; in real time schedule its copies (:meth:`_resend_setpoint`)."""
        self._send(*self.wire.setpoint(command, self.target_system or 1, self.config.target_component,
                                       time_boot_ms))
        copies = 1 if self.config.lockstep else self.config.setpoint_copies
        self._resend = (command, time_boot_ms)
        self._resends_left = copies - 1
        self._next_resend_host_s = (self.clock.monotonic_s() + self.config.period_s / copies
                                    if copies > 1 else math.inf)

    def _resend_setpoint(self, now_host_s: float) -> None:
        """Send the current setpoint again, ``setpoint_copies`` times a period in all.

        The vehicle holds the last setpoint it got: a lost datagram would keep the previous
        period's rotor speeds for a whole extra period (a torque held twice as long), and the
        estimator would believe the new ones. With copies, a loss delays the new setpoint by a
        fraction of the period only. Each copy is encoded afresh (new sequence number and, when
        signing, a new signature timestamp: a repeated frame would be rejected as a replay).
        """
        if self._resend is None or now_host_s < self._next_resend_host_s:
            return
        command, time_boot_ms = self._resend
        self._send(*self.wire.setpoint(command, self.target_system or 1, self.config.target_component,
                                       time_boot_ms))
        self.record.setpoint_resends += 1
        self._resends_left -= 1
        copies = self.config.setpoint_copies
        self._next_resend_host_s = (self._next_resend_host_s + self.config.period_s / copies
                                    if self._resends_left > 0 else math.inf)

    def _send(self, frame: bytes, msg: Any) -> None:
        try:
            sent = self.link.send(frame)
        except OSError as exc:  # a refused datagram (peer gone) shows up as silence: keep going
            sent, self.record.last_send_error = False, str(exc)
        if sent is False:
            self.record.send_errors += 1
            return
        self.record.frames_tx += 1
        self.log.tx(frame, msg, self._log_ns())

    # ---- computing the command -------------------------------------------------------------------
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
        result = self.controller.step(t_mission, estimate.x, ref, self._rotor_limits_at(t_mission))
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
        return bool(est.x[Z] > ground + LIFTOFF_HEIGHT_M)

    def _shifted_command(self, mode: OutputMode) -> VehicleCommand:
        """After an overrun: the previous plan's input for this tick (held when it has none)."""
        if self._plan is None:
            return self._last_command or hover_command(mode, self.params)
        result, tick = self._plan
        j = max(1, self._tick - tick)
        pred = result.predicted_states
        next_state = pred[min(j + 1, len(pred) - 1)] if pred is not None and len(pred) > 1 else None
        omega = result.omega_rad_s
        plan = result.info.get("omega_plan_rad_s") if isinstance(result.info, dict) else None
        if plan is not None and len(plan) > 0:
            omega = np.asarray(plan[min(j, len(plan) - 1)], dtype=float)
        return command_from_plan(mode, omega, self.params, next_state, kind="shifted")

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

    # ---- reporting ---------------------------------------------------------------------------------
    def _check_log(self) -> None:
        """A flight log that stopped writing (disk full, file deleted) is an error status, not a
        reason to stop flying: said once (``on_warning``), flagged on the status line, kept in
        the summary. Control goes on; the rest of the log is lost."""
        if self._log_error is not None:
            return
        failure = self.log.failure
        if failure is None:
            return
        self._log_error = failure
        if self.on_warning is not None:
            self.on_warning(f"flight log failed, control continues without it: {failure}")
        self._status(final=True)

    def _log_ns(self) -> int:
        if self.config.lockstep:
            return max(0, round(self._t_ctrl_s * 1e9))
        return self.clock.wall_ns()

    def _status(self, final: bool = False) -> None:
        if self.on_status is None:
            return
        now = self.clock.monotonic_s()
        if not final and now - self._last_status_host_s < self.config.status_interval_s:
            return
        self._last_status_host_s = now
        t_mission = 0.0 if self._t_flight_s is None else self._t_ctrl_s - self._t_flight_s
        r = self.record
        err = f"{r.last_error_m:6.3f} m" if r.steps else "   -   "
        solve = f"{r.last_solve_ms:5.1f} ms" if r.steps else "   -   "
        flags = (" EST-UNHEALTHY" if self._unhealthy else "") + (" LOG-ERROR" if self._log_error else "")
        for f in sorted(self._faults_reported + self._detected_reported, key=lambda f: f["t_s"]):
            flags += f" ROTOR{f['rotor']}={f['fraction']:.0%}({f['source']})"
        link = self._link_counters()
        text = (f"{self.phase.value}: t={t_mission:6.1f}s  err={err}  solve={solve}  "
                f"{self.vehicle.mode_name}{' armed' if self.vehicle.armed else ''}  "
                f"overruns={r.overruns} fallbacks={r.fallbacks}  "
                f"rejected={link['rejected_frames']} ignored={link['ignored_messages']}{flags}")
        self.on_status(text)

    def _link_counters(self) -> dict[str, int]:
        """What was refused on the way in: the codec's counters (bad CRC, truncated, unknown ids,
        signatures), their total, messages ignored by the loop (other systems, implausible
        timestamps) and telemetry the estimator refused; for the status line and ``/link/stats``."""
        stats = getattr(self.wire, "stats", None)
        codec = {k: int(v) for k, v in stats.items()} if isinstance(stats, dict) else {}
        rejected = sum(codec.get(k, 0) for k in REJECTED_FRAME_COUNTERS)
        return {**codec, "rejected_frames": rejected, "ignored_messages": self.record.ignored_messages,
                "estimator_rejected": int(getattr(self.estimator, "rejected", 0)),
                "frames_rx": self.record.frames_rx, "frames_tx": self.record.frames_tx}


__all__ = ["LOCKSTEP_MARKERS", "Clock", "ExitReason", "Link", "OffboardConfig", "OffboardLoop", "Phase",
           "Wire"]
