"""PlannedTrack: a controller step's plan on the control clock, sampled between steps."""

from __future__ import annotations

import numpy as np
import pytest

from nmpc_offboard.control.interface import ControlResult, SolveStatus
from nmpc_offboard.control.output import OutputMode, PlannedTrack, command_from_result
from nmpc_offboard.model import DPHI, PHI, PSI, hover_state, virtual_inputs
from nmpc_offboard.params import VehicleParams

PARAMS = VehicleParams()


def plan(n: int = 3):
    states = np.stack([hover_state((0.0, 0.0, 1.0)) for _ in range(n + 1)])
    states[:, PHI] = 0.1 * np.arange(n + 1)
    states[:, DPHI] = 1.0
    states[:, PSI] = 0.3
    rows = np.array([[200.0 + 10 * k] * 4 for k in range(n)])
    return ControlResult(rows[0], virtual_inputs(rows[0], PARAMS), SolveStatus.OK, 1.0, 1, states,
                         omega_plan_rad_s=rows)


def test_states_are_interpolated_and_inputs_held_per_step_clamped_to_the_plan():
    track = PlannedTrack.of(plan(), t0_s=10.0, ts_s=0.1)
    assert track.state_at(10.05)[PHI] == pytest.approx(0.05)
    assert track.state_at(10.0)[PHI] == pytest.approx(0.0) and track.state_at(9.0)[PHI] == pytest.approx(0.0)
    assert track.state_at(99.0)[PHI] == pytest.approx(0.3)  # past the horizon: its last state
    assert track.omega_at(10.0)[0] == 200.0 and track.omega_at(10.1)[0] == 210.0
    assert track.omega_at(10.199)[0] == 210.0 and track.omega_at(50.0)[0] == 220.0


def test_a_sampled_command_leads_attitude_and_thrust_by_their_own_times():
    track = PlannedTrack.of(plan(), t0_s=0.0, ts_s=0.1)
    cmd = track.command_at(OutputMode.ATTITUDE, 0.0, PARAMS, attitude_lead_s=0.15, thrust_lead_s=0.05)
    assert cmd.attitude_rad == pytest.approx([0.15, 0.0, 0.3])
    assert cmd.omega_rad_s == pytest.approx([200.0] * 4)  # 0.05 s: still the first step
    assert cmd.track is track and cmd.body_rates_flu_rad_s[0] == pytest.approx(1.0)
    rates = track.command_at(OutputMode.RATES, 0.0, PARAMS, 0.03, 0.12)
    assert rates.attitude_rad is None and rates.omega_rad_s == pytest.approx([210.0] * 4)


def test_only_inner_loop_commands_carry_a_track_and_a_bad_plan_has_none():
    assert command_from_result(OutputMode.ROTORS, plan(), PARAMS, 0.0, 0.1).track is None
    assert command_from_result(OutputMode.RATES, plan(), PARAMS, 0.0, 0.1).track is not None
    assert command_from_result(OutputMode.ATTITUDE, plan(), PARAMS).track is None  # no time given
    bad = plan()
    bad.predicted_states[1, PHI] = np.nan
    assert PlannedTrack.of(bad, 0.0, 0.1) is None
