"""The command of each tick: one controller step on the estimate and the reference window, the
previous plan after an overrun, hover on a bad estimate, and the input the estimator gets.

:class:`Pilot` owns what one tick leaves for the next (the plan, the last command, the latest
estimate, the ground height) and returns a :class:`TickCommand`: the command, what to log, and
whether the safety monitor asks for a hand-back. It never changes the phase itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from nmpc_offboard.control.interface import Controller, ControlResult
from nmpc_offboard.control.output import (
    OutputMode,
    VehicleCommand,
    command_from_plan,
    command_from_result,
    hover_command,
    idle_command,
)
from nmpc_offboard.estimation.config import Estimate
from nmpc_offboard.mavlink.vehicle import VehicleStatus
from nmpc_offboard.model import Z
from nmpc_offboard.offboard.config import Clock, OffboardConfig, Phase, TickOutcome
from nmpc_offboard.offboard.faults import FaultMonitor
from nmpc_offboard.offboard.flightrecord import FlightRecord
from nmpc_offboard.offboard.safety import Handback, SafetyMonitor
from nmpc_offboard.offboard.telemetry import StateEstimator
from nmpc_offboard.offboard.ticks import TickSource
from nmpc_offboard.params import VehicleParams

# Estimated height above the ground (as estimated while disarmed) from which the vehicle is in
# the air, whatever its 1 Hz landed state still says.
LIFTOFF_HEIGHT_M = 0.05


class Plan(NamedTuple):
    """A controller step and the tick it was computed at (the fallback after an overrun)."""

    result: ControlResult
    tick: int


class StepLog(NamedTuple):
    """A controller step's records for the flight log (:meth:`TickRecorder.step`)."""

    estimate: Estimate
    reference: np.ndarray
    result: ControlResult
    command: VehicleCommand


@dataclass
class TickCommand:
    """The command of one tick, the log lines (level, text) and step records that go with it,
    and the hand-back the safety monitor asks for (None: fly on)."""

    command: VehicleCommand
    notes: list[tuple[str, str]] = field(default_factory=list)
    handback: Handback | None = None
    step: StepLog | None = None


def shifted_command(plan: Plan | None, tick: int, held: VehicleCommand | None, mode: OutputMode,
                    params: VehicleParams) -> VehicleCommand:
    """After an overrun: the previous plan's input for tick ``tick`` (its applied input when it
    has no plan; ``held``, else hover, without a plan at all)."""
    if plan is None:
        return held or hover_command(mode, params)
    result, planned_at = plan
    j = max(1, tick - planned_at)
    pred = result.predicted_states
    next_state = pred[min(j + 1, len(pred) - 1)] if pred is not None and len(pred) > 1 else None
    omega = result.omega_rad_s
    rows = result.omega_plan_rad_s
    if rows is not None and len(rows) > 0:
        omega = np.asarray(rows[min(j, len(rows) - 1)], dtype=float)
    return command_from_plan(mode, omega, params, next_state, kind="shifted")


class Pilot:
    """The command of each tick, from the estimator, the reference and the controller."""

    def __init__(self, config: OffboardConfig, params: VehicleParams, estimator: StateEstimator,
                 reference: Any, host: Clock, ticks: TickSource, faults: FaultMonitor,
                 safety: SafetyMonitor, record: FlightRecord):
        self.config, self.params, self.estimator, self.reference = config, params, estimator, reference
        self.host, self.ticks, self.faults, self.safety, self.record = host, ticks, faults, safety, record
        self._plan: Plan | None = None
        self._last_command: VehicleCommand | None = None
        self._last_estimate: Estimate | None = None
        self._ground_z_m: float | None = None  # estimated z while disarmed: the ground
        exact = ticks.inputs_exact and config.output is not OutputMode.ROTORS
        if exact and hasattr(estimator, "use_reports"):
            # Each setpoint applies exactly at its step. In the rotors mode the vehicle's reports
            # are still used: they equal the commands exactly while every rotor follows, and they
            # are the truth when one saturates below its command (a degraded motor): fed the
            # command instead, the EKF gates the attitude out for half a second (measured).
            estimator.use_reports = False

    def estimate_ready(self, t_s: float, armed: bool) -> bool:
        """Preflight: whether there is an estimate at ``t_s``; while disarmed a healthy one also
        gives the ground height."""
        estimate = self.estimator.estimate(t_s)
        if estimate is not None and not armed and estimate.healthy and math.isfinite(estimate.state[Z]):
            self._ground_z_m = float(estimate.state[Z])
        return estimate is not None

    def command(self, t_s: float, phase: Phase, flight_t_s: float, controller: Controller,
                airborne: bool = False) -> TickCommand:
        """The command of the tick at control time ``t_s``: before the flight idle on the ground
        and hover in the air (``airborne``: armed and not landed — a pilot may switch the
        vehicle to our mode at any moment, and it obeys the latest setpoint at once), the
        controller's while flying and handing back (the hand-back's steps are not the mission's)."""
        out = self._command(t_s, phase, flight_t_s, controller, airborne)
        self._last_command = out.command
        return out

    def _command(self, t_s: float, phase: Phase, flight_t_s: float, controller: Controller,
                 airborne: bool) -> TickCommand:
        mode = self.config.output
        if phase not in (Phase.FLYING, Phase.HANDBACK):
            hold = hover_command(mode, self.params) if airborne else idle_command(mode, self.params)
            return TickCommand(hold)
        flying = phase is Phase.FLYING
        # Real time: the command reaches the vehicle one step computation plus the link's latency
        # after the tick, so plan from where the vehicle will be then.
        lead_s = self.ticks.command_lead_s(self._expected_delay_s)
        t_mission = t_s + lead_s - flight_t_s
        estimate = self.estimator.estimate(t_s + lead_s)
        self._last_estimate = estimate
        if estimate is None or not estimate.healthy:
            return self._hover(t_s, estimate, flying)
        out = TickCommand(idle_command(mode, self.params))
        if self.safety.estimate_good():
            out.notes.append(("info", "estimator healthy again: resuming control"))
        ref = np.asarray(self.reference.window(t_mission, self.config.ts_s, self.config.horizon))
        host_before_s = self.host.monotonic_s()
        limits, warnings = self.faults.rotor_limits(t_mission)
        out.notes += [("warning", text) for text in warnings]
        result = controller.step(t_mission, estimate.state, ref, limits)
        step_s = self.host.monotonic_s() - host_before_s
        overrun = self.ticks.overran(step_s)
        out.command = (shifted_command(self._plan, self.ticks.count, self._last_command, mode, self.params)
                       if overrun else command_from_result(mode, result, self.params, t_s + lead_s,
                                                           self.config.ts_s))
        self._plan = Plan(result, self.ticks.count)
        if flying:
            self.record.add_step(t_mission, estimate, ref[0], result, step_s * 1e3, overrun)
            outcome = TickOutcome.OVERRUN if overrun else TickOutcome.OK
            out.handback = self.safety.judge(outcome, self.record.last_error_m, self.record.solve_ms)
        out.step = StepLog(estimate, ref, result, out.command)
        return out

    def _hover(self, t_s: float, estimate: Estimate | None, flying: bool) -> TickCommand:
        """Hover on a bad estimate; the safety monitor says when that has lasted too long."""
        self.record.hover_steps += 1
        out = TickCommand(hover_command(self.config.output, self.params))
        bad = self.safety.estimate_bad(t_s, estimate, flying)
        if bad.alarm is not None:
            self.record.estimator_alarms += 1
            out.notes.append(("warning", bad.alarm))
        out.handback = bad.handback
        if flying and out.handback is None:  # a hand-back ends the mission's periods
            out.handback = self.safety.judge(TickOutcome.HOVER, self.record.last_error_m,
                                             self.record.solve_ms)
        return out

    def _expected_delay_s(self) -> float:
        """The expected step time (median of the recent ones) plus the command latency the
        estimator learned from the vehicle's reports, each at most a period."""
        return self._expected_step_s() + self.command_latency_s()

    def command_latency_s(self) -> float:
        """Sent → applied on the vehicle, as the estimator learned it (0 if it does not know)."""
        latency = getattr(self.estimator, "command_latency_s", 0.0)
        return min(max(float(latency), 0.0), self.config.period_s) if math.isfinite(latency) else 0.0

    def _expected_step_s(self) -> float:
        recent = self.record.solve_ms[-10:]
        if not recent:
            return 0.0
        return min(float(np.median(recent)) * 1e-3, self.config.period_s)

    def estimator_input(self, command: VehicleCommand, vehicle: VehicleStatus) -> VehicleCommand:
        """The command the process model should apply from now on.

        On the ground (disarmed or reported landed) the ground carries whatever the rotors do not:
        the EKF's model has no ground contact, so less than hover thrust there is fed as hover
        (and the estimator is told: the reported rotor speeds are not the input then). The
        landed state comes at 1 Hz and lags the take-off by up to a second: once the estimate is
        ``LIFTOFF_HEIGHT_M`` above the ground (its height while disarmed) the vehicle is in the
        air and gets the real input (feeding hover thrust there while the controller brakes the
        climb made the EKF gate every attitude sample).
        """
        on_ground = not vehicle.armed or (bool(vehicle.landed) and not self._airborne())
        substitute = on_ground and command.thrust_n < self.params.hover_thrust_n
        declare = getattr(self.estimator, "set_ground_contact", None)
        if declare is not None:
            declare(substitute)
        if substitute:
            return hover_command(command.mode, self.params)
        return command

    def _airborne(self) -> bool:
        """The latest healthy estimate is clearly above the ground (unknown ground: False)."""
        est, ground = self._last_estimate, self._ground_z_m
        if est is None or ground is None or not est.healthy:
            return False
        return bool(est.state[Z] > ground + LIFTOFF_HEIGHT_M)
