"""Tests of the telemetry bridges (nmpc_offboard.offboard.telemetry): the process model's input
each inner loop takes from a command, the ground substitute, and the actuator reports.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from nmpc_offboard.control.output import OutputMode, VehicleCommand, command_from_plan, hover_command
from nmpc_offboard.estimation.config import EstimatorConfig
from nmpc_offboard.estimation.ekf import Estimator
from nmpc_offboard.model import hover_state, virtual_inputs
from nmpc_offboard.offboard.telemetry import (
    EkfEstimator,
    TelemetryEstimator,
    attitude_loop_input,
    rate_loop_input,
)
from nmpc_offboard.params import VehicleParams

P = VehicleParams()
OMEGA = np.array([240.0, 210.0, 230.0, 220.0])


def _bridge(inner_loop: str) -> tuple[EkfEstimator, Estimator]:
    est = Estimator(P, EstimatorConfig(inner_loop=inner_loop))
    est.reset(hover_state((0.0, 0.0, 1.0)), t_s=0.0)
    bridge = EkfEstimator(est, P)
    bridge.set_ground_contact(False)
    return bridge, est


def _input_at(est: Estimator, t_s: float) -> np.ndarray:
    return est._inputs.at(t_s)[0]


def _rates_command(rates: np.ndarray | None) -> VehicleCommand:
    planned = hover_state((0.0, 0.0, 1.0))
    command = command_from_plan(OutputMode.RATES, OMEGA, P, planned)
    return VehicleCommand(command.mode, command.omega_rad_s, command.u_tilde, rates, command.kind)


def test_the_rotors_model_gets_the_virtual_inputs_of_the_commanded_rotor_speeds():
    bridge, est = _bridge("rotors")
    bridge.set_input(0.1, command_from_plan(OutputMode.ROTORS, OMEGA, P, None))
    np.testing.assert_array_equal(_input_at(est, 0.1), virtual_inputs(OMEGA, P))


@pytest.mark.parametrize("inner_loop", ["rates", "hold"])
def test_the_rate_loop_models_get_the_commanded_thrust_and_body_rates(inner_loop):
    bridge, est = _bridge(inner_loop)
    command = _rates_command(np.array([0.3, -0.2, 0.1]))
    bridge.set_input(0.1, command)
    np.testing.assert_array_equal(_input_at(est, 0.1), [command.thrust_n, 0.3, -0.2, 0.1, 0.0])
    np.testing.assert_array_equal(rate_loop_input(_rates_command(None)),
                                  [command.thrust_n, 0.0, 0.0, 0.0, 0.0])  # no rates: zeros


def test_in_the_rates_model_the_ground_substitute_is_hover_thrust_without_rates():
    bridge, est = _bridge("rates")
    bridge.set_ground_contact(True)
    bridge.set_input(0.1, hover_command(OutputMode.RATES, P))
    np.testing.assert_allclose(_input_at(est, 0.1), [P.hover_thrust_n, 0.0, 0.0, 0.0, 0.0], rtol=1e-12)


def _actuator(t_s: float, omega: np.ndarray) -> SimpleNamespace:
    return SimpleNamespace(get_type=lambda: "ACTUATOR_OUTPUT_STATUS", time_usec=round(t_s * 1e6),
                           active=0b1111, actuator=[*omega, *([0.0] * 28)])


def test_actuator_reports_are_the_input_of_the_rotors_model_only():
    for inner_loop, reports in (("rotors", 1), ("rates", 0)):
        bridge, est = _bridge(inner_loop)
        bridge.set_input(0.1, _rates_command(np.zeros(3)))
        before = _input_at(est, 0.2).copy()
        bridge.on_message(_actuator(0.2, OMEGA * 1.1))
        assert bridge.applied.reports == reports
        if inner_loop == "rates":  # the vehicle's rate loop sets the rotors: the command stands
            np.testing.assert_array_equal(_input_at(est, 0.2), before)


def test_the_telemetry_estimator_takes_a_command_and_ignores_it():
    TelemetryEstimator().set_input(0.1, hover_command(OutputMode.RATES, P))


def test_the_attitude_model_gets_the_target_and_the_feed_forward_rates():
    command = _rates_command(np.array([0.3, -0.2, 0.1]))
    np.testing.assert_array_equal(attitude_loop_input(command, (0.1, -0.2, 1.5)),
                                  [command.thrust_n, 0.3, -0.2, 0.1, 0.1, -0.2, 1.5, 1.0])
    bridge, est = _bridge("attitude")  # no target on the command: the rates alone
    bridge.set_input(0.1, command)
    np.testing.assert_array_equal(_input_at(est, 0.1), [command.thrust_n, 0.3, -0.2, 0.1, 0, 0, 0, 0])
