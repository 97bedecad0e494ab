"""Pilot: the command of each tick (idle, the controller's, the shifted plan, hover) and the
estimator's input on the ground; shifted_command: the previous plan after an overrun."""

from __future__ import annotations

import numpy as np
import pytest

from nmpc_offboard.control.interface import ControlResult, SolveStatus
from nmpc_offboard.control.output import OutputMode, hover_command
from nmpc_offboard.estimation.config import Estimate
from nmpc_offboard.mavlink.vehicle import VehicleStatus
from nmpc_offboard.model import hover_state, virtual_inputs
from nmpc_offboard.offboard.clock import VehicleClock
from nmpc_offboard.offboard.command import LIFTOFF_HEIGHT_M, Pilot, Plan, shifted_command
from nmpc_offboard.offboard.config import ExitReason, OffboardConfig, Phase
from nmpc_offboard.offboard.faults import FaultMonitor
from nmpc_offboard.offboard.flightrecord import FlightRecord
from nmpc_offboard.offboard.safety import SafetyMonitor
from nmpc_offboard.offboard.ticks import tick_source
from nmpc_offboard.params import VehicleParams
from tests.support.fake_vehicle import FakeClock, FakeController, HoldReference

P = VehicleParams()


class ScriptedEstimator:
    """Returns ``state`` (healthy unless ``reason``), and keeps what the loop declares."""

    def __init__(self, z_m: float = 1.0, reason: str = ""):
        self.z_m, self.reason = z_m, reason
        self.ground: list[bool] = []

    def estimate(self, t_s: float) -> Estimate:
        return Estimate(t_s, hover_state((0.0, 0.0, self.z_m)), np.zeros(12), not self.reason, self.reason)

    def set_ground_contact(self, on_ground: bool) -> None:
        self.ground.append(on_ground)


def pilot(estimator=None, lockstep=True, **config):
    host = FakeClock()
    cfg = OffboardConfig(lockstep=lockstep, **config)
    ticks = tick_source(cfg, host, VehicleClock(host.t_s))
    record = FlightRecord(P)
    p = Pilot(cfg, P, estimator or ScriptedEstimator(), HoldReference(), host, ticks, FaultMonitor(cfg, P),
              SafetyMonitor(cfg), record)
    return p, host, record


def result_with(plan: np.ndarray | None) -> ControlResult:
    omega = np.full(4, 230.0)
    pred = np.tile(hover_state((0.0, 0.0, 1.0)), (11, 1))
    return ControlResult(omega, virtual_inputs(omega, P), SolveStatus.OK, 1.0, 1, pred, omega_plan_rad_s=plan)


def test_after_an_overrun_the_previous_plans_row_of_this_period_flies():
    plan = np.outer(200.0 + np.arange(10.0), np.ones(4))
    cmd = shifted_command(Plan(result_with(plan), tick=4), 6, None, OutputMode.ROTORS, P)
    assert cmd.kind == "shifted" and np.allclose(cmd.omega_rad_s, 202.0)
    last = shifted_command(Plan(result_with(plan), tick=4), 40, None, OutputMode.ROTORS, P)
    assert np.allclose(last.omega_rad_s, 209.0)  # past the plan: its last row


def test_without_a_plan_the_applied_input_or_the_held_command_or_hover_flies():
    applied = shifted_command(Plan(result_with(None), tick=4), 5, None, OutputMode.ROTORS, P)
    assert np.allclose(applied.omega_rad_s, 230.0)
    held = hover_command(OutputMode.ROTORS, P)
    assert shifted_command(None, 5, held, OutputMode.ROTORS, P) is held
    assert shifted_command(None, 5, None, OutputMode.ROTORS, P).kind == "hover"


def test_idle_before_the_flight_and_the_controllers_command_flying():
    p, _, record = pilot()
    controller = FakeController(P)
    assert p.command(1.0, Phase.PREFLIGHT, 0.0, controller).command.kind == "idle"
    out = p.command(3.0, Phase.FLYING, 2.0, controller)
    assert out.command.kind == "control" and out.handback is None and out.step.result.status is SolveStatus.OK
    assert controller.calls[0][0] == pytest.approx(1.0) and record.steps == 1  # mission time
    p.command(3.1, Phase.HANDBACK, 2.0, controller)
    assert record.steps == 1  # the hand-back's steps are not the mission's


def test_a_step_longer_than_the_period_flies_the_shifted_command_in_real_time():
    p, host, record = pilot(lockstep=False)
    slow = FakeController(P, host, cost_s=0.15)
    out = p.command(3.0, Phase.FLYING, 2.0, slow)
    assert out.command.kind == "hover" and record.overruns == 1  # no plan yet: hover
    assert p.command(3.1, Phase.FLYING, 2.0, slow).command.kind == "shifted"


def test_a_bad_estimate_hovers_with_one_alarm_and_resumes_with_a_note():
    estimator = ScriptedEstimator(reason="innovation check failed")
    p, _, record = pilot(estimator)
    controller = FakeController(P)
    first = p.command(3.0, Phase.FLYING, 2.0, controller)
    assert first.command.kind == "hover" and first.notes == [
        ("warning", "estimator unhealthy (innovation check failed): hover setpoint")]
    assert p.command(3.1, Phase.FLYING, 2.0, controller).notes == []
    estimator.reason = ""
    resumed = p.command(3.2, Phase.FLYING, 2.0, controller)
    assert resumed.notes == [("info", "estimator healthy again: resuming control")]
    assert (record.hover_steps, record.estimator_alarms, controller.calls[0][0]) == (2, 1, pytest.approx(1.2))


def test_a_vehicle_far_off_its_reference_is_given_back():
    p, _, _ = pilot(ScriptedEstimator(z_m=5.0))
    out = p.command(3.0, Phase.FLYING, 2.0, FakeController(P))
    assert out.handback.reason is ExitReason.TRACKING_LOST and out.step is not None


def test_on_the_ground_the_estimator_gets_hover_until_the_vehicle_is_clearly_airborne():
    estimator = ScriptedEstimator(z_m=0.0)
    p, _, _ = pilot(estimator)
    assert p.estimate_ready(0.5, armed=False)  # the ground: z = 0
    idle = p.command(1.0, Phase.PREFLIGHT, 0.0, FakeController(P)).command
    ground = p.estimator_input(idle, VehicleStatus(armed=False))
    assert ground.kind == "hover" and np.allclose(ground.omega_rad_s, P.hover_omega_rad_s)
    landed = VehicleStatus(armed=True, landed=True)
    estimator.z_m = LIFTOFF_HEIGHT_M * 2
    p.command(2.0, Phase.FLYING, 1.0, FakeController(P))  # the latest estimate: above ground
    assert p.estimator_input(idle, landed) is idle
    assert estimator.ground == [True, False]


def test_in_the_rates_mode_the_ground_substitute_is_hover_thrust_without_rates():
    p, _, _ = pilot(ScriptedEstimator(z_m=0.0), output=OutputMode.RATES)
    idle = p.command(1.0, Phase.PREFLIGHT, 0.0, FakeController(P)).command
    ground = p.estimator_input(idle, VehicleStatus(armed=False))
    assert ground.mode is OutputMode.RATES and ground.kind == "hover"
    assert ground.thrust_n == pytest.approx(P.hover_thrust_n)
    assert np.array_equal(ground.body_rates_flu_rad_s, np.zeros(3))
