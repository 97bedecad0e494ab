"""Autopilot profiles: the stub's and PX4's modes and outputs, the choice from HEARTBEAT.autopilot,
and a new autopilot as a new profile object."""

from __future__ import annotations

import pytest

from nmpc_offboard.control.output import OutputMode
from nmpc_offboard.errors import VehicleRefusedError
from nmpc_offboard.mavlink.dialect import mavlink2
from nmpc_offboard.mavlink.modes import px4_custom_mode
from nmpc_offboard.mavlink.vehicle import VehicleStatus
from nmpc_offboard.offboard.autopilot import (
    ARDUPILOT,
    PX4,
    PX4_STUB,
    AutopilotProfile,
    ModeRequest,
    profile_for,
)
from nmpc_offboard.offboard.loop import OffboardConfig, OffboardLoop
from nmpc_offboard.offboard.telemetry import TelemetryEstimator
from nmpc_offboard.params import VehicleParams
from tests.support import fake_vehicle as fake

# An ArduPilot-like profile (DESIGN.md §6a): GUIDED is custom mode 4, the mode number itself.
GUIDED_ONLY = AutopilotProfile(
    name="a GUIDED-mode autopilot", fly=ModeRequest("GUIDED", (4.0,)),
    handback={"loiter": ModeRequest("LOITER", (5.0,)), "land": ModeRequest("LAND", (9.0,))},
    outputs=frozenset({OutputMode.RATES}),
    describe_mode=lambda m: {4: "GUIDED", 5: "LOITER"}.get(m, f"MODE({m})"), flies_in=lambda m: m == 4)


def test_the_stub_profile_reads_px4_custom_modes():
    offboard = VehicleStatus(heartbeats=1, custom_mode=px4_custom_mode(6))
    loiter = VehicleStatus(heartbeats=1, custom_mode=px4_custom_mode(4, 3))
    assert PX4_STUB.in_fly_mode(offboard) and not PX4_STUB.in_fly_mode(loiter)
    assert PX4_STUB.mode_name(loiter) == "AUTO.LOITER"
    assert PX4_STUB.mode_name(VehicleStatus()) == "UNKNOWN" and not PX4_STUB.in_fly_mode(VehicleStatus())
    assert PX4_STUB.handback["land"].name == "AUTO.LAND"


def test_set_mode_keeps_the_armed_flag_and_carries_the_profiles_numbers():
    assert PX4_STUB.set_mode_params(PX4_STUB.fly, armed=False) == (1.0, 6.0, 0.0)
    assert PX4_STUB.set_mode_params(PX4_STUB.handback["loiter"], armed=True) == (129.0, 4.0, 3.0)
    assert GUIDED_ONLY.set_mode_params(GUIDED_ONLY.fly, armed=True) == (129.0, 4.0)


def test_each_profile_obeys_its_own_outputs_and_refuses_the_others():
    for mode in (OutputMode.ROTORS, OutputMode.THRUST_TORQUE, OutputMode.RATES):
        PX4_STUB.check_output(mode)
    with pytest.raises(VehicleRefusedError, match="--output attitude: the PX4-like SITL stub"):
        PX4_STUB.check_output(OutputMode.ATTITUDE)
    for mode in (OutputMode.ATTITUDE, OutputMode.RATES):
        PX4.check_output(mode)
    for mode in (OutputMode.ROTORS, OutputMode.THRUST_TORQUE):
        with pytest.raises(VehicleRefusedError, match="PX4 does not obey it; choose one of attitude, rates"):
            PX4.check_output(mode)
    GUIDED_ONLY.check_output(OutputMode.RATES)
    with pytest.raises(VehicleRefusedError, match="output.*rates"):
        GUIDED_ONLY.check_output(OutputMode.ROTORS)


def test_the_default_output_is_the_profiles_and_an_asked_one_is_checked():
    assert PX4_STUB.output_for(None) is OutputMode.ROTORS
    assert PX4.output_for(None) is OutputMode.ATTITUDE
    assert PX4.output_for(OutputMode.RATES) is OutputMode.RATES
    with pytest.raises(VehicleRefusedError):
        PX4.output_for(OutputMode.ROTORS)


def test_the_profile_is_chosen_from_heartbeat_autopilot():
    assert profile_for(mavlink2.MAV_AUTOPILOT_PX4) is PX4
    assert profile_for(mavlink2.MAV_AUTOPILOT_GENERIC) is PX4_STUB
    assert not PX4.reports_rotor_speeds and PX4.hover_thrust_param == "MPC_THR_HOVER" and PX4.start_frame
    assert PX4_STUB.reports_rotor_speeds and PX4_STUB.hover_thrust_param is None and not PX4_STUB.start_frame
    assert profile_for(mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA) is ARDUPILOT
    assert not ARDUPILOT.streams_before_handshake and ARDUPILOT.retries_arming
    assert ARDUPILOT.hover_thrust_param == "MOT_THST_HOVER" and ARDUPILOT.start_frame
    with pytest.raises(VehicleRefusedError, match="autopilot type 20 .* not supported"):
        profile_for(20)


def test_the_loop_refuses_an_output_mode_its_autopilot_would_not_obey():
    clock = fake.FakeClock()
    params = VehicleParams()
    with pytest.raises(VehicleRefusedError, match="GUIDED-mode autopilot"):
        OffboardLoop(OffboardConfig(output=OutputMode.ROTORS), fake.FakeLink(fake.FakeVehicle(clock), clock),
                     fake.FakeWire(), TelemetryEstimator(), fake.FakeController(params), fake.HoldReference(),
                     params, None, clock, profile=GUIDED_ONLY)
