"""The bridge's small pieces: output modes, the wire round trip, telemetry parsing, commands."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nmpc_offboard.control.interface import ControlResult, SolveStatus
from nmpc_offboard.control.output import OutputMode, command_from_result, hover_command, idle_command
from nmpc_offboard.frames import body_rates_from_euler_rates, state_to_ned
from nmpc_offboard.mavlink.codec import MavlinkCodec
from nmpc_offboard.mavlink.commands import CommandState, CommandTracker
from nmpc_offboard.mavlink.modes import px4_custom_mode, px4_mode_name
from nmpc_offboard.mavlink.setpoints import RatesThrust, RotorSpeeds, TorquesThrust, parse_setpoint
from nmpc_offboard.mavlink.streams import AttitudeSample, sample_from_message
from nmpc_offboard.model import DPHI, DPSI, DTHETA, PHI, THETA, hover_state, virtual_inputs
from nmpc_offboard.offboard.telemetry import TelemetryEstimator
from nmpc_offboard.offboard.wire import OffboardWire
from nmpc_offboard.params import VehicleParams
from tests.support.fake_vehicle import FakeMsg

PARAMS = VehicleParams()


def result_with(omega, pred=None):
    omega = np.asarray(omega, dtype=float)
    return ControlResult(omega, virtual_inputs(omega, PARAMS), SolveStatus.OK, 1.0, 1, pred)


def test_rates_mode_takes_the_body_rates_of_the_next_predicted_state():
    x1 = hover_state((0, 0, 1))
    x1[PHI], x1[THETA] = 0.2, -0.1
    x1[DPHI], x1[DTHETA], x1[DPSI] = 0.3, -0.2, 0.5
    pred = np.stack([hover_state(), x1])
    cmd = command_from_result(OutputMode.RATES, result_with([230, 220, 230, 220], pred), PARAMS)
    expected = body_rates_from_euler_rates(0.2, -0.1, (0.3, -0.2, 0.5))
    assert cmd.body_rates_flu_rad_s == pytest.approx(expected)
    assert cmd.thrust_n == pytest.approx(PARAMS.thrust_coeff_n_s2 * (2 * 230**2 + 2 * 220**2))


def test_commands_are_kept_inside_the_rotor_box_even_from_bad_input():
    cmd = command_from_result(OutputMode.ROTORS, result_with([500, -3, math.nan, 200]), PARAMS)
    assert np.all(cmd.omega_rad_s >= 0) and np.all(cmd.omega_rad_s <= 400)
    assert hover_command(OutputMode.ROTORS, PARAMS).thrust_n == pytest.approx(PARAMS.hover_thrust_n)
    assert idle_command(OutputMode.RATES, PARAMS).thrust_n == 0.0


@pytest.mark.parametrize("mode", list(OutputMode))
def test_setpoints_survive_the_wire_in_every_mode(mode):
    """What the loop means is what a vehicle decoding the frame gets (scales, FRD, ids)."""
    x1 = hover_state()
    x1[DPSI] = 0.4
    omega = np.array([240.0, 210.0, 235.0, 215.0])
    cmd = command_from_result(mode, result_with(omega, np.stack([hover_state(), x1])), PARAMS)
    wire = OffboardWire(MavlinkCodec(255, 191), PARAMS)
    frame, _ = wire.setpoint(cmd, 1, 1, 1234)
    (decoded,) = MavlinkCodec(1, 1).decode(frame)
    sp = parse_setpoint(decoded.msg, wire.scales)
    if mode is OutputMode.ROTORS:
        assert isinstance(sp, RotorSpeeds) and sp.omega_rad_s == pytest.approx(omega, rel=1e-5)
    elif mode is OutputMode.THRUST_TORQUE:
        assert isinstance(sp, TorquesThrust)
        assert sp.virtual_inputs(PARAMS) == pytest.approx(cmd.u_tilde[:4], rel=1e-4, abs=1e-6)
    elif mode is OutputMode.ATTITUDE:  # the stub does not take it; PX4 reads every field
        m = decoded.msg
        assert sp is None and m.type_mask == 0
        east = [math.sqrt(0.5), 0, 0, math.sqrt(0.5)]  # ψ = 0 in ENU is NED yaw +90°
        assert list(m.q) == pytest.approx(east, abs=1e-6)
        assert [m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate] == pytest.approx([0, 0, -0.4], abs=1e-6)
        assert m.thrust == pytest.approx(cmd.thrust_n / wire.scales.thrust_max_n, rel=1e-5)
    else:
        assert isinstance(sp, RatesThrust)
        assert sp.body_rates_flu_rad_s == pytest.approx([0, 0, 0.4], abs=1e-6)
        assert sp.thrust_n == pytest.approx(cmd.thrust_n, rel=1e-5)


def test_an_attitude_command_without_a_plan_holds_rates_and_thrust_only():
    """Hover and idle have no heading to hold: PX4 gets zero rates and the thrust, no attitude."""
    wire = OffboardWire(MavlinkCodec(255, 191), PARAMS)
    for cmd in (hover_command(OutputMode.ATTITUDE, PARAMS), idle_command(OutputMode.ATTITUDE, PARAMS)):
        assert cmd.attitude_rad is None
        (decoded,) = MavlinkCodec(1, 1).decode(wire.setpoint(cmd, 1, 1, 0)[0])
        assert decoded.msg.type_mask == 128
        assert isinstance(parse_setpoint(decoded.msg, wire.scales), RatesThrust)


def test_the_vehicles_thrust_scale_replaces_the_files():
    wire = OffboardWire(MavlinkCodec(255, 191), PARAMS)
    cmd = hover_command(OutputMode.RATES, PARAMS)
    wire.use_full_thrust(2.0 * PARAMS.hover_thrust_n)  # a vehicle that hovers at half thrust
    (decoded,) = MavlinkCodec(1, 1).decode(wire.setpoint(cmd, 1, 1, 0)[0])
    assert decoded.msg.thrust == pytest.approx(0.5, rel=1e-6)


def test_heartbeat_and_commands_carry_our_ids():
    wire = OffboardWire(MavlinkCodec(255, 191), PARAMS)
    frame, _ = wire.heartbeat()
    (hb,) = MavlinkCodec(1, 1).decode(frame)
    assert (hb.sysid, hb.compid, hb.msg.type) == (255, 191, 18)
    frame, _ = wire.command_long(1, 1, 176, (1.0, 6.0, 0.0), 300)
    (cmd,) = MavlinkCodec(1, 1).decode(frame)
    assert cmd.msg.command == 176 and cmd.msg.param2 == 6.0 and cmd.msg.confirmation == 255


def attitude_msg(**overrides):
    ned = state_to_ned(hover_state())
    q, r = ned.q_wxyz, ned.body_rates_frd_rad_s
    fields = {"time_boot_ms": 1000, "q1": q[0], "q2": q[1], "q3": q[2], "q4": q[3],
              "rollspeed": r[0], "pitchspeed": r[1], "yawspeed": r[2]}
    fields.update(overrides)
    return FakeMsg("ATTITUDE_QUATERNION", **fields)


def test_telemetry_with_nan_or_a_zero_quaternion_is_rejected_and_counted():
    assert isinstance(sample_from_message(attitude_msg()), AttitudeSample)
    est = TelemetryEstimator()
    for bad in (attitude_msg(q1=math.nan), attitude_msg(q1=0.0, q2=0.0, q3=0.0, q4=0.0),
                FakeMsg("LOCAL_POSITION_NED", time_boot_ms=1, x=math.inf, y=0, z=0, vx=0, vy=0, vz=0)):
        est.on_message(bad)
    assert est.rejected == 3 and est.estimate(1.0) is None


def test_px4_mode_names():
    assert px4_mode_name(px4_custom_mode(6)) == "OFFBOARD"
    assert px4_mode_name(px4_custom_mode(4, 3)) == "AUTO.LOITER"
    assert px4_mode_name(px4_custom_mode(4, 6)) == "AUTO.LAND"
    assert px4_mode_name(px4_custom_mode(9)) == "MODE(9)"


def ack(command, result):
    return FakeMsg("COMMAND_ACK", command=command, result=result)


def test_command_tracker_retries_temporary_refusals_and_stops_at_final_ones():
    tracker = CommandTracker(timeout_s=0.5, retries=2)
    cmd = tracker.submit("mode", 176, (1.0, 6.0))
    assert tracker.due(0.0) == [cmd] and tracker.due(0.1) == []
    tracker.on_ack(ack(176, 1), 0.1)  # TEMPORARILY_REJECTED: resent after the timeout
    assert cmd.state is CommandState.PENDING and tracker.due(0.6) == [cmd]
    tracker.on_ack(ack(176, 2), 0.7)  # DENIED: final
    assert cmd.state is CommandState.REJECTED and cmd.result_name == "DENIED"
    other = tracker.submit("arm", 400, (1.0,))
    for t in (0.0, 0.5, 1.0):
        assert tracker.due(t) == [other]
    assert tracker.due(1.5) == [] and other.state is CommandState.TIMED_OUT
    assert tracker.on_ack(ack(999, 0), 2.0) is None  # an ACK nobody waits for
