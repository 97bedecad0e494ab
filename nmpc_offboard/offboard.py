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
from nmpc_offboard.telemetry import MSG_ID, Estimate, StateEstimator, vehicle_time_s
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


class OffboardLoop:
    """One offboard flight; see the module docstring for the phases."""

    def __init__(self, config: OffboardConfig, link: Link, wire: Wire, estimator: StateEstimator,
                 controller: Controller, reference: Any, params: VehicleParams, recorder: Any,
                 clock: Clock, on_status: Callable[[str], None] | None = None,
                 address: str = "the link"):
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
        self.vehicle = VehicleStatus()
        self.commands = CommandTracker(config.command_timeout_s, config.command_retries)
        self.record = FlightRecord(params)
        self.log = TickRecorder(recorder)
        self.phase = Phase.WAIT_VEHICLE
        self.target_system = config.target_system
        self._stop_reason: ExitReason | None = None
        self._exit: ExitReason | None = None
        self._message = ""
        self._host_start_s = clock.monotonic_s()
        self._last_rx_host_s = self._host_start_s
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

    # ---- public --------------------------------------------------------------------------------
    def request_stop(self, reason: ExitReason = ExitReason.INTERRUPTED) -> None:
        """Ask the loop to hand back and end (safe to call from a signal handler)."""
        if self._stop_reason is None:
            self._stop_reason = reason

    def run(self) -> dict:
        """Fly; returns the summary (see :meth:`FlightRecord.summary`). Raises LinkError when no
        vehicle is heard."""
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
        })
        return out

    @property
    def controller_name(self) -> str:
        return str(getattr(self.controller, "name", type(self.controller).__name__))

    # ---- receiving -----------------------------------------------------------------------------
    def _receive(self, timeout_s: float) -> bool:
        """Take one datagram (or time out); False on timeout."""
        data = self.link.recv(max(0.0, timeout_s))
        if data is None:
            return False
        now = self.clock.monotonic_s()
        messages = self.wire.decode(data)
        self.record.frames_rx += 1
        self.log.rx(data, messages, self._log_ns())
        for dm in messages:
            if self.target_system is not None and dm.sysid != self.target_system:
                self.record.ignored_messages += 1
                continue
            self._last_rx_host_s = now
            self._dispatch(dm, now)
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
                self.log.log("info", f"vehicle: {self.vehicle.last_statustext}", self._log_ns())
            return
        t_vehicle = vehicle_time_s(msg)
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
        self.estimator.on_message(msg)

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
            if now - self._last_rx_host_s > self.config.telemetry_timeout_s:
                return False
            if now >= due:
                break
            self._receive(min(due - now, 0.05))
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
            if now - self._last_rx_host_s > self.config.telemetry_timeout_s:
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
        if self._stop_reason is not None and self.phase not in (Phase.HANDBACK, Phase.DONE):
            self._begin_handback(self._stop_reason, "stop requested")
        self._advance_phase()
        if self.phase is Phase.DONE:
            return
        command = self._command_for_tick()
        frame, msg = self.wire.setpoint(command, self.target_system or 1, self.config.target_component,
                                        round(t * 1000.0))
        self._send(frame, msg)
        self._last_command = command
        # The vehicle applies the setpoint when it arrives: in real time that is after this
        # step's computation, not at the tick (a 10-30 ms error shows in the attitude
        # innovations); in lockstep it is exactly the tick.
        t_applied = t if self.config.lockstep else max(t, self._vehicle_now_s(self.clock.monotonic_s()))
        self.estimator.set_input(t_applied, self._input_for_estimator(command))
        self._send_due_commands()
        self._status()

    def _advance_phase(self) -> None:
        t = self._t_ctrl_s
        phase = self.phase
        if phase is Phase.PREFLIGHT:
            ready = self.estimator.estimate(t) is not None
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
            text = f"; vehicle says: {self.vehicle.last_statustext}" if self.vehicle.last_statustext else ""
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
        interval_us = 1e6 / self.config.telemetry_rate_hz
        for name in ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED"):
            self._send(*self.wire.command_long(self.target_system or 1, self.config.target_component,
                                               MAV_CMD_SET_MESSAGE_INTERVAL,
                                               (float(MSG_ID[name]), interval_us), 0))
        self._send(*self.wire.command_long(self.target_system or 1, self.config.target_component,
                                           MAV_CMD_SET_MESSAGE_INTERVAL,
                                           (float(MSG_ID["EXTENDED_SYS_STATE"]), 1e6), 0))

    def _send_due_commands(self) -> None:
        for cmd in self.commands.due(self._t_ctrl_s):
            self._send(*self.wire.command_long(self.target_system or 1, self.config.target_component,
                                               cmd.command, cmd.params, cmd.attempts - 1))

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
        # Real time: the command reaches the vehicle one step computation after the tick, so plan
        # from where the vehicle will be then (median of the recent step times, at most a period).
        lead_s = 0.0 if self.config.lockstep else self._expected_step_s()
        t_mission = self._t_ctrl_s + lead_s - (self._t_flight_s or 0.0)
        estimate = self.estimator.estimate(self._t_ctrl_s + lead_s)
        if estimate is None or not estimate.healthy:
            return self._hover(estimate)
        if self._unhealthy:
            self._unhealthy = False
            self.log.log("info", "estimator healthy again: resuming control", self._log_ns())
        ref = np.asarray(self.reference.window(t_mission, self.config.ts_s, self.config.horizon))
        host_before = self.clock.monotonic_s()
        result = self.controller.step(t_mission, estimate.x, ref)
        step_s = self.clock.monotonic_s() - host_before
        overrun = not self.config.lockstep and step_s > self.config.period_s
        command = self._shifted_command(mode) if overrun else command_from_result(mode, result, self.params)
        self._plan = (result, self._tick)
        if self.phase is Phase.FLYING:  # the hand-back's few steps are not part of the mission
            self.record.add_step(t_mission, estimate, ref[0], result, step_s * 1e3, overrun)
            self._check_safety("overrun" if overrun else "ok")
        self.log.step(self._log_ns(), estimate, ref, result, self.config.ts_s, command)
        return command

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
        """
        on_ground = not self.vehicle.armed or bool(self.vehicle.landed)
        if on_ground and command.thrust_n < self.params.hover_thrust_n:
            return np.full(4, self.params.hover_omega_rad_s)
        return command.omega_rad_s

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
        flags = " EST-UNHEALTHY" if self._unhealthy else ""
        text = (f"{self.phase.value}: t={t_mission:6.1f}s  err={err}  solve={solve}  "
                f"{self.vehicle.mode_name}{' armed' if self.vehicle.armed else ''}  "
                f"overruns={r.overruns} fallbacks={r.fallbacks}{flags}")
        self.on_status(text)


__all__ = ["LOCKSTEP_MARKERS", "Clock", "ExitReason", "Link", "OffboardConfig", "OffboardLoop", "Phase",
           "Wire"]
