"""The offboard loop: telemetry → estimator → reference → controller → setpoint, over MAVLink.

This is where I/O meets numerics (STYLE.md), so everything is injected: the :class:`Link`
(datagrams in and out, with a receive timeout), the :class:`Wire` (the MAVLink codec's view
the loop needs: decode, heartbeat, commands, setpoints), the estimator
(:class:`~nmpc_offboard.offboard.telemetry.StateEstimator`), the controller
(:class:`~nmpc_offboard.control.interface.Controller`), the reference, the recorder
(``flight_logs.Recorder``), the :class:`Clock` and the autopilot's
:class:`~nmpc_offboard.offboard.autopilot.AutopilotProfile`. Tests drive it with fakes.

One :meth:`OffboardLoop.run` goes through the phases of :class:`Phase`:

1. wait for the vehicle's HEARTBEAT (timeout → :class:`~nmpc_offboard.errors.LinkError`
   naming the address), choose the autopilot's profile from it and with it the output (an
   output or autopilot it cannot fly is refused here, before any setpoint), ask for the
   telemetry with MAV_CMD_SET_MESSAGE_INTERVAL;
2. read the profile's parameters (its thrust scale; option bits the setpoints' meaning depends
   on: a vehicle without them is refused here) and stream idle setpoints (PX4 accepts OFFBOARD
   only while a stream is alive; hover thrust to a vehicle already in the air) until the
   estimator has an estimate; with ``arm`` then ask for the profile's flying mode and arm, each
   with COMMAND_ACK handling and retries (arming also while the pre-arm checks fail, where the
   profile says so), never blocking the stream; without ``arm`` wait until someone else (a GCS)
   arms and switches to that mode. A profile that does not stream before the handshake
   (ArduPilot obeys any setpoint in GUIDED at once) gets nothing until the controller owns the
   flight: its first setpoint is the controller's, from the current state;
3. fly: each period the estimate, the reference window and one controller step give the
   command in the chosen :class:`~nmpc_offboard.control.output.OutputMode`; an overrun (the step
   took longer than the period, real time only) is counted and the previous plan's input is
   sent instead; an unhealthy estimator gives a hover command; the vehicle leaving the mode
   ends the flight;
4. hand back (at the end of the mission or on :meth:`OffboardLoop.request_stop`, i.e. SIGINT
   or SIGTERM): request the profile's hand-back mode (AUTO.LOITER or AUTO.LAND) and stop.

Safety (:mod:`~nmpc_offboard.offboard.safety`): too many late or blind periods, or a position
error beyond ``max_tracking_error_m``, hands the vehicle back as well (the run then ends as a
failure). No telemetry for ``telemetry_timeout_s`` ends the run at once: the loop stops
commanding (the vehicle's offboard-loss failsafe takes over), reports ``link_lost``.

The loop is built from parts that own their state: the vehicle clock
(:mod:`~nmpc_offboard.offboard.clock`), the tick source of the timing, real time or lockstep
(:mod:`~nmpc_offboard.offboard.ticks`), the link's end (:mod:`~nmpc_offboard.offboard.link`), the
setpoint stream (:mod:`~nmpc_offboard.offboard.stream`), the phase machine
(:mod:`~nmpc_offboard.offboard.phases`), the safety and fault monitors, the command of each tick
(:mod:`~nmpc_offboard.offboard.command`) and the reports (:mod:`~nmpc_offboard.offboard.report`).
The parts return what they decide; this module routes the vehicle's messages to them and
carries their decisions out, in an order that keeps a lockstep flight's log byte for byte.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

from nmpc_offboard.control.interface import Controller
from nmpc_offboard.control.output import OutputMode, VehicleCommand
from nmpc_offboard.mavlink.commands import CommandTracker
from nmpc_offboard.mavlink.parameters import encoding_for
from nmpc_offboard.mavlink.streams import vehicle_time_s
from nmpc_offboard.mavlink.vehicle import VehicleStatus, is_vehicle_heartbeat
from nmpc_offboard.offboard.autopilot import PX4_STUB, AutopilotProfile, profile_for
from nmpc_offboard.offboard.clock import VehicleClock
from nmpc_offboard.offboard.command import Pilot
from nmpc_offboard.offboard.config import (
    LOCKSTEP_MARKERS,
    Clock,
    ExitReason,
    Link,
    OffboardConfig,
    Phase,
    TickOutcome,
    Wire,
)
from nmpc_offboard.offboard.faults import FaultMonitor
from nmpc_offboard.offboard.flightrecord import FlightRecord, TickRecorder
from nmpc_offboard.offboard.link import LinkPort
from nmpc_offboard.offboard.mission import MissionPlacement
from nmpc_offboard.offboard.phases import PhaseMachine
from nmpc_offboard.offboard.report import Reporter, RunSummary, quoted
from nmpc_offboard.offboard.safety import Handback, SafetyMonitor
from nmpc_offboard.offboard.setup import RequiredBitsCheck, ThrustScaleReader
from nmpc_offboard.offboard.stream import SetpointStream
from nmpc_offboard.offboard.telemetry import StateEstimator
from nmpc_offboard.offboard.ticks import TickWait, tick_source
from nmpc_offboard.params import VehicleParams

EstimatorFactory = Callable[[AutopilotProfile, OutputMode], StateEstimator]


class OffboardLoop:
    """One offboard flight; see the module docstring for the phases.

    ``estimator`` is a :class:`StateEstimator`, or a function ``(profile, output) -> estimator``
    called once the vehicle is known (what to estimate with, and with which process model,
    depends on the autopilot and the output flown).
    """

    def __init__(self, config: OffboardConfig, link: Link, wire: Wire,
                 estimator: StateEstimator | EstimatorFactory,
                 controller: Controller, reference: Any, params: VehicleParams, recorder: Any,
                 clock: Clock, on_status: Callable[[str], None] | None = None,
                 address: str = "the link", on_warning: Callable[[str], None] | None = None,
                 profile: AutopilotProfile | None = None):
        # profile None: chosen from the vehicle's first HEARTBEAT (until then, the stub's)
        self._choose_profile = profile is None
        self.asked = config
        self.address = address
        self.link, self.wire, self.clock = link, wire, clock
        self._estimator_for: EstimatorFactory | None = None
        self._estimating_for: tuple[AutopilotProfile, OutputMode] | None = None
        if hasattr(estimator, "on_message"):
            self.estimator = estimator
        else:
            self._estimator_for = estimator  # type: ignore[assignment]
        self.controller = controller
        self.reference, self.params = reference, params
        self.on_status = on_status
        self.on_warning = on_warning  # once per problem that does not stop the flight (the log)
        self.vehicle = VehicleStatus()
        self.record = FlightRecord(params)
        self.vclock = VehicleClock(clock.monotonic_s(), fit_rate=not config.lockstep)
        self.ticks = tick_source(config, clock, self.vclock)
        # Lockstep: the tick's records are written once its setpoint is out (see tick).
        self.log = TickRecorder(recorder, defer=self.ticks.defers_records)
        self.port = LinkPort(link, wire, clock, self.record, self.log, self.ticks.log_ns,
                             config.target_system, config.target_component, self.vclock.host_start_s)
        self.stream = SetpointStream(self.port, clock, config.period_s, self.ticks.setpoint_copies)
        self.safety = SafetyMonitor(config)
        self._adopt(profile or PX4_STUB, CommandTracker(config.command_timeout_s, config.command_retries),
                    check=profile is not None)
        self._heard_host_s: float | None = None  # when the vehicle's first HEARTBEAT came
        self._heartbeat_t_s = -math.inf  # control time our last HEARTBEAT went out
        self._flight_start_wall_ns: int | None = None

    def _adopt(self, profile: AutopilotProfile, commands: CommandTracker | None = None,
               check: bool = True) -> None:
        """Build the parts that depend on the autopilot: the output flown (refused here, before
        any setpoint, if the vehicle would not obey it; ``check`` False for the stand-in profile
        until the vehicle is heard), the phase machine's modes, the fault monitor, the pilot, the
        reports, the thrust scale and where the mission is flown."""
        self.profile = profile
        output = (profile.output_for(self.asked.output) if check
                  else self.asked.output or profile.default_output)
        config = self.config = dataclasses.replace(self.asked, output=output)
        if self._estimator_for is not None and (profile, output) != self._estimating_for:
            # a new estimator: what the stand-in's took in before the vehicle was known is dropped
            self.estimator = self._estimator_for(profile, output)
            self._estimating_for = (profile, output)
        if commands is not None:
            self.phases = PhaseMachine(config, profile, commands)
        else:  # the machine has not left WAIT_VEHICLE: a stop request is kept
            self.phases.config, self.phases.profile = config, profile
            self.phases.duration_s = config.duration_s
        self.faults = FaultMonitor(config, self.params, rotor_reports=profile.reports_rotor_speeds)
        self.pilot = Pilot(config, self.params, self.estimator, self.reference, self.clock, self.ticks,
                           self.faults, self.safety, self.record)
        self.report = Reporter(config, self.clock, self.record, self.log, self.wire, self.estimator,
                               self.vehicle, profile, self.safety, self.faults)
        self.stream.copies = self.ticks.copies_for(config.output)
        self.stream.resample = self._sample_plan if self.ticks.samples_between_steps(config.output) else None
        frame = config.frame if config.frame is not None else ("start" if profile.start_frame else "local")
        self.placement = MissionPlacement(self.reference, frame == "start")
        encoding = encoding_for(self.vehicle.autopilot or 0)
        self.thrust = ThrustScaleReader(profile.hover_thrust_param, self.params,
                                        self.vehicle.system_id or 1, config.target_component, encoding)
        self.options = RequiredBitsCheck(profile.required_bits, self.vehicle.system_id or 1,
                                         config.target_component, encoding)

    @property
    def phase(self) -> Phase:
        return self.phases.phase

    @property
    def target_system(self) -> int | None:
        return self.port.target_system

    @property
    def controller_name(self) -> str:
        return str(getattr(self.controller, "name", type(self.controller).__name__))

    def request_stop(self, reason: ExitReason = ExitReason.INTERRUPTED) -> None:
        """Ask the loop to hand back and end (safe to call from a signal handler)."""
        self.phases.request_stop(reason)

    def run(self) -> dict:
        """Fly; the summary (:meth:`RunSummary.as_dict`). Raises LinkError when no vehicle is heard."""
        try:
            return self._fly().as_dict()
        finally:  # deferred records (lockstep) are written whatever ends the run
            self.log.flush()

    def _fly(self) -> RunSummary:
        self._heard_host_s = self.ticks.wait_for_vehicle(self.receive, self.port,
                                                         lambda: self.vehicle.heartbeats > 0, self.address)
        if self._choose_profile:
            self._adopt(profile_for(self.vehicle.autopilot or 0))
        self._note("info", f"vehicle system {self.target_system} heard on {self.address}: "
                   f"{self.profile.name}, mode {self.profile.mode_name(self.vehicle)}; "
                   f"output {self.config.output.value}")
        self.port.request_telemetry(self.config.telemetry_rate_hz, self.ticks.stops_unused_streams)
        self.ticks.start()
        self._entered(self.phases.enter(Phase.PREFLIGHT, self.vclock.t_s, self.vehicle))
        while self.phases.phase is not Phase.DONE:
            missed = self.ticks.skip_missed()
            if missed and self.phases.phase is Phase.FLYING:
                self.record.skipped_ticks += missed
                self.safety.skipped(missed)
            wait = self.ticks.wait(self.receive, self.port, self.stream)
            if wait is not TickWait.TICK:
                self.phases.finish(wait.exit_reason, self.ticks.explain(wait, self.port, self.address))
                break
            self.tick()
        self._check_log()
        self._status(final=True)
        ended = self.phases.exit
        self._note("info" if ended and ended.ok else "error",
                   f"offboard run ended: {ended.value if ended else '?'}: {self.phases.message}")
        return self.summary()

    def receive(self, timeout_s: float) -> bool:
        """Take one datagram (or stream frame) and act on the vehicle's messages in it; False
        when ``timeout_s`` passed without one. The tick sources wait by calling it."""
        inbound = self.port.receive(timeout_s)
        if inbound is None:
            return False
        for dm in inbound.messages:
            self._dispatch(dm, inbound.host_s)
        return True

    def _dispatch(self, dm: Any, now_host_s: float) -> None:
        msg, name = dm.msg, dm.name
        if name == "HEARTBEAT":
            if is_vehicle_heartbeat(msg):
                self.vehicle.update(msg)
                self.phases.on_heartbeat(self.vehicle)
        elif name == "COMMAND_ACK":
            cmd = self.phases.commands.on_ack(msg, self.vclock.t_s)
            if cmd is not None:
                self._note("info", f"{cmd.name}: {cmd.result_name}")
        elif name == "PARAM_VALUE":
            if self.thrust.feed(msg, self.vclock.t_s):
                self._thrust_scale_known()
            elif self.options.feed(msg, self.vclock.t_s):
                self._options_read()
        elif name in ("EXTENDED_SYS_STATE", "STATUSTEXT"):
            self.vehicle.update(msg)
            if name == "STATUSTEXT":
                self._note("info", f"vehicle: {quoted(self.vehicle.last_statustext)}")
        elif self._believe(name, vehicle_time_s(msg), now_host_s):
            if name == "ACTUATOR_OUTPUT_STATUS":
                if not self.profile.reports_rotor_speeds:
                    return  # not rotor speeds (PX4: PWM): neither the estimator nor the detector reads it
                self._check_rotors(msg)
            self.estimator.on_message(msg)
        else:
            self.record.ignored_messages += 1  # forged or corrupt: would move our clock for good

    def _believe(self, name: str, t_vehicle_s: float | None, now_host_s: float) -> bool:
        """Take a telemetry timestamp into the vehicle clock unless it is implausible."""
        if t_vehicle_s is None:
            return True
        if not self.ticks.plausible(t_vehicle_s, now_host_s):
            return False
        if self.vclock.observe(name, t_vehicle_s, now_host_s) and self.ticks.starts_on_host_time:
            # The control clock switches from host time to the vehicle's: restart the preflight
            # timer on it (no telemetry before, so nothing else was timed yet).
            self.phases.restart_timer(t_vehicle_s)
            self._heartbeat_t_s = -math.inf
        return True

    def _check_rotors(self, msg: Any) -> None:
        flying = self.phases.phase is Phase.FLYING and self.vehicle.armed
        lookback_s = self.ticks.rotor_lookback_s(self.pilot.command_latency_s())
        for warning in self.faults.report(msg, flying, lookback_s, self.phases.mission_s, self.vclock.t_s):
            self._note("warning", warning)
            self._status(final=True)

    def tick(self) -> None:
        """One control period: our HEARTBEAT, the phase machine, the command and its setpoint,
        the estimator's input, the due commands."""
        t = self.vclock.t_s
        if t - self._heartbeat_t_s >= 1.0:
            self.port.send_heartbeat()
            self._heartbeat_t_s = t
            self.log.link_stats(self.report.link_counters(), self.ticks.log_ns())
            self._check_log()
        self._entered(self.phases.honour_stop(t, self.vehicle))
        if self.phases.awaits_estimate and not self.thrust.done:
            request = self.thrust.poll(t)
            if request is not None:
                self.port.send_message(request)
            elif self.thrust.done:
                self._thrust_scale_known()
        if self.phases.awaits_estimate and not self.options.done:
            request = self.options.poll(t)
            if request is not None:
                self.port.send_message(request)
            elif self.options.done:
                self._options_read()
        ready = (self.phases.awaits_estimate and self.pilot.estimate_ready(t, self.vehicle.armed)
                 and self.thrust.done and self.options.done)
        self._entered(self.phases.advance(t, self.vehicle, ready))
        if self.phases.phase is Phase.DONE:
            return
        airborne = self.vehicle.armed and self.vehicle.landed is False
        out = self.pilot.command(t, self.phases.phase, self.phases.mission_s, self.controller, airborne)
        for level, text in out.notes:
            self._note(level, text)
        self._hand_back(out.handback, t)
        if out.step is not None:
            s = out.step
            self.log.step(self.ticks.log_ns(), s.estimate, s.reference, s.result, self.config.ts_s, s.command)
        if self.profile.streams_before_handshake or self.phases.owns_flight:
            self.stream.send(out.command, round(t * 1000.0))
        t_applied = self.ticks.applied_at_s(t)
        self.estimator.set_input(t_applied, self.pilot.estimator_input(out.command, self.vehicle))
        flying = self.phases.phase is Phase.FLYING and self.vehicle.armed
        self.faults.commanded(t_applied, out.command.omega_rad_s, flying)
        for cmd in self.phases.commands.due(t):
            self.port.send_command(cmd)
        self._status()
        # Lockstep: the vehicle now computes its step; meanwhile this tick's records (the
        # frames received for it, its prediction and solver statistics, what was sent) are
        # built and queued for the writer (TickRecorder.defer), off the critical path.
        self.log.flush()

    def _entered(self, phase: Phase | None) -> None:
        """What entering ``phase`` means outside the phase machine."""
        if phase is None:
            return
        if phase is Phase.FLYING:
            self.record.flight_start_vehicle_s = self.phases.flight_t_s
            self._flight_start_wall_ns = self.clock.wall_ns()
            self._place_mission()
            self.controller.reset()
        self._note("info", f"phase: {phase.label(self.profile.fly.name)}")
        self._status(final=True)

    def _sample_plan(self, command: VehicleCommand, host_s: float) -> VehicleCommand:
        """The setpoint that a command's plan gives for the moment it is sent (real time)."""
        assert command.track is not None
        lead = self.profile.setpoint_leads_s.get(command.mode.value, (0.0, 0.0))
        return command.track.command_at(command.mode, self.vclock.now_s(host_s), self.params, *lead)

    def _thrust_scale_known(self) -> None:
        """The vehicle's thrust scale is known: normalise by it from now on, and say which."""
        model = self.thrust.model
        if model is None:
            return
        use = getattr(self.wire, "use_full_thrust", None)
        if use is not None and self.profile.hover_thrust_param is not None:
            use(model.full_thrust_n)
        self._note("info", self.thrust.describe())

    def _options_read(self) -> None:
        """Every option the setpoints' meaning depends on is set: say so once."""
        if self.options.done and self.options.confirmed:
            self._note("info", "vehicle options as required: " + ", ".join(self.options.confirmed))

    def _place_mission(self) -> None:
        """The flight begins: the mission is placed (start frame and take-off, or local frame)
        from the estimate of this moment, and the flight lasts the take-off longer."""
        t = self.vclock.t_s
        self.pilot.reference = self.placement.place(lambda: self.estimator.estimate(t))
        if self.placement.takeoff_s > 0.0 and self.phases.duration_s is not None:
            self.phases.duration_s += self.placement.takeoff_s
        frame = self.placement.summary()
        if frame is not None:
            o = frame["origin_enu_m"]
            self._note("info", f"mission in the start frame: origin ({o[0]:.2f}, {o[1]:.2f}, {o[2]:.2f}) m "
                       f"local ENU, heading {math.degrees(frame['heading_rad']):.1f}°"
                       + (f", take-off {self.placement.takeoff_s:.1f} s" if self.placement.takeoff_s else ""))

    def _hand_back(self, handback: Handback | None, t_s: float) -> None:
        if handback is not None:
            self._entered(self.phases.begin_handback(handback.reason, handback.why, t_s, self.vehicle))

    def _note(self, level: str, text: str) -> None:
        self.log.log(level, text, self.ticks.log_ns())

    def _status(self, final: bool = False) -> None:
        if self.on_status is not None:
            text = self.report.status(self.phases.phase, self.phases.flown_s(self.vclock.t_s), final,
                                      self.phases.detail)
            if text is not None:
                self.on_status(text)

    def _check_log(self) -> None:
        """A failed flight log is said once (``on_warning``) and flagged on the status line."""
        warning = self.report.check_log()
        if warning is not None:
            if self.on_warning is not None:
                self.on_warning(warning)
            self._status(final=True)

    def summary(self) -> RunSummary:
        """How the run went so far (:meth:`run` returns it as a dict)."""
        summary = self.report.summary(self.controller_name, self.phases.exit, self.phases.message,
                                      self.phases.flown_s(self.vclock.t_s), self.vclock.host_start_s,
                                      self._heard_host_s)
        return dataclasses.replace(summary, autopilot=self.profile.name,
                                   thrust_scale=self.thrust.summary(),
                                   start_frame=self.placement.summary(),
                                   takeoff_s=self.placement.takeoff_s,
                                   flight_start_wall_ns=self._flight_start_wall_ns,
                                   vehicle_clock_rate=self.vclock.rate)


__all__ = ["LOCKSTEP_MARKERS", "Clock", "ExitReason", "Link", "OffboardConfig", "OffboardLoop", "Phase",
           "TickOutcome", "Wire"]
